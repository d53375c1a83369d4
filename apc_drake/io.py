"""Safe writes: atomic files, whole results folders, and ownership of what apc writes.

* :func:`atomic_open` writes a temporary sibling and renames it onto the final name, so an
  interrupted write never leaves a half-written file under that name.
* :class:`ResultsFolder` writes a run's folder as a whole: a temporary sibling folder is
  filled, marked complete and swapped in, under a lock.
* **Ownership.** apc replaces or changes only what it wrote.  Every folder apc writes
  holds a manifest (:data:`MANIFEST`, JSON) that names apc as its writer, the folder's
  kind (``run``, ``sweep``, ``montecarlo``, ``grid``, ``compare``, ``container`` for a
  study's ``runs/``, ``partial`` for a folder being written) and every file apc put there
  with its SHA-256.  A folder is apc's (:func:`foreign_content` returns None) only if
  every entry in it is listed with matching content, or is itself a folder apc wrote.
  A single output file (a Meshcat recording, a diagram) carries its own marker: a
  trailing comment (HTML, SVG, Graphviz) or a PNG text chunk holding the SHA-256 of the
  rest of the file (:func:`write_owned_file`).  A file name alone never makes anything
  apc's: a user's file named like one of apc's has no matching manifest entry.
* **Targets.**  :func:`check_folder_target` decides whether a folder may be written:
  one that does not exist, an empty folder, or a folder of the same kind that apc wrote.
  Anything else, and always the current folder, its ancestors, the home folder, a
  repository root and ``/``, raises :class:`OutputError` (the command exits 2) before
  any simulation, naming the folder and what is in it.

Files are created readable by others (``0666`` and ``0777`` minus the umask, as ``open``
and ``mkdir`` would), not with ``mkstemp``'s private ``0600``.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import hashlib
import json
import math
import os
import secrets
import shutil
import struct
import time
import zlib
from pathlib import Path

COMPLETE_MARKER = "COMPLETE"
"""Written last into a results folder; ``apc report`` and sweep resumption require it."""

MANIFEST = ".apc-manifest.json"
"""The manifest of a folder apc wrote (see the module docstring)."""

WRITER = "apc_drake"
FOLDER_KINDS = ("run", "sweep", "montecarlo", "grid", "compare", "container", "partial")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class OutputError(OSError):
    """A results path that cannot be used (not writable, a file where a folder should be,
    a folder that holds files apc did not write, another run writing it)."""


# ----------------------------------------------------------------- manifests

def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(folder) -> dict | None:
    """The manifest of ``folder`` if apc wrote one there (a regular file naming apc as its
    writer and a known kind), else None."""
    path = Path(folder) / MANIFEST
    try:
        if path.is_symlink() or not path.is_file():
            return None
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not (isinstance(data, dict) and data.get("writer") == WRITER
            and data.get("kind") in FOLDER_KINDS and isinstance(data.get("entries"), dict)):
        return None
    return data


def _write_manifest(folder: Path, data: dict) -> None:
    """Write the manifest atomically (a temporary file whose name is random and which
    the manifest need not list: it is renamed at once)."""
    tmp = folder / f".apc-manifest.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~_umask())
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(data, indent=1, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, folder / MANIFEST)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def new_manifest(folder, kind: str) -> None:
    """Make ``folder`` (which apc has just created, or found empty) a folder of ``kind``."""
    assert kind in FOLDER_KINDS, kind
    _write_manifest(Path(folder), {"writer": WRITER, "kind": kind, "entries": {},
                                   "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


@contextlib.contextmanager
def _folder_lock(folder: Path):
    """An exclusive flock on the folder itself while its manifest is read and changed."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _update_entries(folder: Path, changes: dict) -> bool:
    """Apply ``{name: entry or None}`` to the manifest of ``folder`` if it has one that
    tracks its files (not a ``partial`` folder, whose manifest is written at commit).
    Returns whether it did."""
    with _folder_lock(folder):
        data = read_manifest(folder)
        if data is None or data["kind"] == "partial":
            return False
        for name, entry in changes.items():
            if entry is None:
                data["entries"].pop(name, None)
            else:
                data["entries"][name] = entry
        _write_manifest(folder, data)
    return True


def _own_temporary(name: str) -> bool:
    return name.startswith(".apc-manifest.") and name.endswith(".tmp")


def foreign_content(folder, kind: str | None = None, _depth: int = 0) -> str | None:
    """None if ``folder`` is a folder apc wrote (of ``kind``, when given) and everything
    in it is apc's; else a short description of what is not (for the refusal)."""
    folder = Path(folder)
    data = read_manifest(folder)
    if data is None:
        names = sorted(p.name for p in folder.iterdir())
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        return f"holds {shown}, and apc did not write it (no apc manifest)"
    if kind is not None and data["kind"] != kind:
        return f"holds an apc {data['kind']} folder, not a {kind} folder"
    entries = data["entries"]
    partial = data["kind"] == "partial"
    for p in sorted(folder.iterdir()):
        name = p.name
        if name == MANIFEST or (_own_temporary(name) and p.is_file() and not p.is_symlink()):
            continue
        entry = entries.get(name)
        if p.is_symlink():
            return f"holds the symbolic link {name}, which apc did not write"
        if p.is_dir():
            if (entry is not None and entry.get("type") == "folder" and _depth < 8
                    and not any(p.iterdir())):
                continue                                 # an apc folder not yet written
            inner = foreign_content(p, None, _depth + 1) if _depth < 8 else "too deep"
            if inner is not None:
                return f"holds {name}/, which {inner}"
            continue
        if partial:
            continue              # a folder being written: its manifest comes at commit
        if entry is None:
            return f"holds {name}, which apc did not write"
        kind_ = entry.get("type")
        if kind_ in ("pending", "temporary", "lock"):
            continue
        if kind_ != "file" or _sha256_file(p) != entry.get("sha256"):
            return f"holds {name}, changed since apc wrote it"
    return None


def _seal(folder: Path, kind: str, info: dict) -> None:
    """The complete manifest of a folder apc has just filled: every file with its hash."""
    entries = {}
    for p in sorted(folder.iterdir()):
        if p.name == MANIFEST or p.is_dir():
            continue
        entries[p.name] = {"type": "file", "sha256": _sha256_file(p)}
    data = {"writer": WRITER, "kind": kind, "entries": entries,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    data.update(info)
    _write_manifest(folder, data)


# ----------------------------------------------------------------- targets

def _protected_folders() -> set[Path]:
    cwd = Path.cwd().resolve()
    protected = {cwd, *cwd.parents, Path.home().resolve(), Path("/")}
    for start in (cwd, Path(__file__).resolve().parent):
        for d in (start, *start.parents):
            if (d / ".git").exists() or (d / "pyproject.toml").is_file():
                protected.add(d)
                break
    return protected


def _resolved(target: Path) -> Path:
    return Path(os.path.abspath(target)).resolve()


def check_folder_target(target, kind: str) -> Path:
    """Raise :class:`OutputError` unless ``target`` may become (or stay) a results folder
    of ``kind``: it does not exist, is an empty folder, or is a folder of that kind that
    apc wrote with nothing else in it; never the current folder, its ancestors, the home
    folder, a repository root or ``/``; and its parent can be created and written."""
    target = Path(target)
    if _resolved(target) in _protected_folders():
        raise OutputError(f"{target}: refusing to write results into {_resolved(target)} "
                          "(the current folder, one of its ancestors, the home folder, a "
                          "repository root or /); give a new folder")
    if target.is_symlink():
        raise OutputError(f"{target}: is a symbolic link; give the folder itself")
    if target.exists():
        if not target.is_dir():
            raise OutputError(f"{target}: exists and is not a folder")
        if any(target.iterdir()):
            problem = foreign_content(target, kind)
            if problem is not None:
                raise OutputError(f"{target}: {problem}; apc writes only into a new or "
                                  f"empty folder or one of its own {kind} folders")
    existing = target.absolute().parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise OutputError(f"{target}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{target}: {existing} is not writable")
    return target


def claim_folder(target, kind: str) -> Path:
    """Check ``target`` (:func:`check_folder_target`) and make it a folder of ``kind``
    that apc writes into file by file (studies, comparisons): created with its manifest
    if new or empty, kept as it is if apc's already."""
    target = check_folder_target(target, kind)
    target.mkdir(parents=True, exist_ok=True)
    with _folder_lock(target):
        if read_manifest(target) is None:
            if any(p.name != MANIFEST for p in target.iterdir()):  # appeared meanwhile
                raise OutputError(f"{target}: {foreign_content(target, kind)}")
            new_manifest(target, kind)
    return target


def subfolder(parent: Path, name: str) -> Path:
    """A container folder (kind ``container``) inside an apc folder, e.g. a study's
    ``runs/``: created with its manifest if missing."""
    folder = Path(parent) / name
    _update_entries(Path(parent), {name: {"type": "folder"}})
    folder.mkdir(exist_ok=True)
    if read_manifest(folder) is None:
        if any(folder.iterdir()):
            raise OutputError(f"{folder}: {foreign_content(folder, 'container')}")
        new_manifest(folder, "container")
    return folder


# ----------------------------------------------------------------- files

@contextlib.contextmanager
def atomic_open(path, mode: str = "w"):
    """Open a temporary sibling of ``path`` for writing; rename it onto ``path`` on success.

    Inside a folder apc wrote, the manifest names the file (and the temporary sibling)
    before anything is written, and records the file's hash after it is in place; a
    kill between the two leaves an entry marked pending, which stays apc's."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    tracked = _update_entries(path.parent, {path.name: {"type": "pending"},
                                            tmp.name: {"type": "temporary"}})
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~_umask())
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if tracked:
            _update_entries(path.parent, {tmp.name: None} if path.exists() else
                            {tmp.name: None, path.name: None})
        raise
    if tracked:
        _update_entries(path.parent, {tmp.name: None,
                                      path.name: {"type": "file",
                                                  "sha256": _sha256_file(path)}})


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path, "w") as f:
        f.write(text)


def _finite_or_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def json_text(data) -> str:
    """Strict JSON: NaN and infinities (e.g. a metric with no samples) become null."""
    return json.dumps(_finite_or_none(data), indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_json(path, data) -> None:
    """Write :func:`json_text` of ``data`` atomically."""
    write_text(path, json_text(data))


# -- single output files that carry their own marker

_TEXT_MARKS = {".html": ("<!-- apc_drake sha256:", " -->\n"),
               ".htm": ("<!-- apc_drake sha256:", " -->\n"),
               ".svg": ("<!-- apc_drake sha256:", " -->\n"),
               ".dot": ("// apc_drake sha256:", "\n"),
               ".md": ("<!-- apc_drake sha256:", " -->\n")}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_KEY = b"apc_drake sha256\x00"
OWNED_FILE_SUFFIXES = tuple(_TEXT_MARKS) + (".png",)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(
        ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _marked(path: Path, data: bytes) -> bytes:
    digest = hashlib.sha256(data).hexdigest().encode()
    suffix = path.suffix.lower()
    if suffix == ".png":
        if not data.startswith(_PNG_SIGNATURE):
            raise ValueError(f"{path}: not PNG data")
        end_of_header = 8 + 25                                 # signature + IHDR chunk
        return (data[:end_of_header] + _png_chunk(b"tEXt", _PNG_KEY + digest)
                + data[end_of_header:])
    head, tail = _TEXT_MARKS[suffix]
    sep = b"" if data.endswith(b"\n") else b"\n"
    return data + sep + head.encode() + digest + tail.encode()


def is_owned_file(path) -> bool:
    """Whether ``path`` is a file apc wrote with :func:`write_owned_file` and nobody has
    changed since (its marker holds the hash of the rest)."""
    path = Path(path)
    if path.is_symlink() or not path.is_file():
        return False
    suffix = path.suffix.lower()
    try:
        raw = path.read_bytes()
    except OSError:
        return False
    if suffix == ".png":
        i = 8
        while raw.startswith(_PNG_SIGNATURE) and i + 8 <= len(raw):
            (n,) = struct.unpack(">I", raw[i:i + 4])
            kind, body = raw[i + 4:i + 8], raw[i + 8:i + 8 + n]
            if kind == b"tEXt" and body.startswith(_PNG_KEY):
                rest = raw[:i] + raw[i + 12 + n:]
                return hashlib.sha256(rest).hexdigest().encode() == body[len(_PNG_KEY):]
            i += 12 + n
        return False
    if suffix not in _TEXT_MARKS:
        return False
    head, tail = (s.encode() for s in _TEXT_MARKS[suffix])
    if not raw.endswith(tail):
        return False
    start = raw.rfind(head)
    if start < 0:
        return False
    digest = raw[start + len(head):len(raw) - len(tail)]
    body = raw[:start]
    for candidate in (body, body[:-1] if body.endswith(b"\n") else None):
        if candidate is not None and hashlib.sha256(candidate).hexdigest().encode() == digest:
            return True
    return False


def check_output_file(path) -> Path:
    """Raise :class:`OutputError` unless a file can be written at ``path``: a new file, or
    one apc wrote (:func:`is_owned_file`) in a writable folder."""
    path = Path(path)
    if path.is_symlink():
        raise OutputError(f"{path}: is a symbolic link; give the file itself")
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a file name")
    if path.suffix.lower() not in OWNED_FILE_SUFFIXES:
        raise OutputError(f"{path}: apc writes {', '.join(OWNED_FILE_SUFFIXES)} files here")
    parent = path.absolute().parent
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: {existing} is not a writable folder")
    if path.exists() and not is_owned_file(path):
        raise OutputError(f"{path}: exists and apc did not write it (or it was changed "
                          "since); give a new file name")
    return path


def write_owned_file(path, data: bytes | str) -> None:
    """Write a single output file (recording, diagram) with apc's marker, atomically;
    refuses (:class:`OutputError`) to replace a file apc did not write."""
    path = check_output_file(path)
    if isinstance(data, str):
        data = data.encode()
    write_bytes(path, _marked(path, data))


# ----------------------------------------------------------------- results folders

_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where the
    system does not support it."""
    libc_name = ctypes.util.find_library("c")
    if not libc_name:
        return False
    try:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD = -100
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_uint]
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP if hasattr(errno, "ENOTSUP")
               else errno.EINVAL):
        return False
    raise OSError(err, f"renameat2 {a} <-> {b}: {os.strerror(err)}")


def _remove_own_folder(path: Path) -> None:
    """Remove a folder apc wrote (checked again just before: never a user's files)."""
    if path.is_dir() and not path.is_symlink() and (
            not any(path.iterdir()) or foreign_content(path) is None):
        shutil.rmtree(path, ignore_errors=True)


class ResultsFolder:
    """Write a results folder completely or not at all.

    ``with ResultsFolder(target) as tmp:`` checks the target
    (:func:`check_folder_target`: new, empty, or a ``run`` folder apc wrote), takes an
    exclusive lock (``.<name>.lock`` beside the target; a second run into the same folder
    gets :class:`OutputError` at once; ``lock=False`` for a caller that holds a lock on
    the whole parent, as a study does), removes what an interrupted earlier run left
    (``.<name>.tmp-*`` and ``.<name>.old-*`` siblings that hold apc's manifest; a target
    lost between two renames is restored from its ``.old-*``), and gives a fresh
    temporary sibling folder to write into.  :meth:`commit` writes the
    :data:`COMPLETE_MARKER` and the manifest and puts the folder in place: an atomic
    exchange with the old folder where the system has one (``renameat2``), else two
    renames. Without a commit (an error, Ctrl-C) the temporary folder is removed and the
    old one stays as it was."""

    kind = "run"

    def __init__(self, target, lock: bool = True):
        self.target = Path(target)
        self._use_lock = lock
        self._lock = None
        self.tmp = None
        self._committed = False

    # -- the lock and the leftovers
    def __enter__(self) -> Path:
        check_folder_target(self.target, self.kind)
        parent = self.target.absolute().parent
        parent.mkdir(parents=True, exist_ok=True)
        name = self.target.name
        if self._use_lock:
            lock_path = parent / f".{name}.lock"
            _update_entries(parent, {lock_path.name: {"type": "lock"}})
            self._lock = take_lock(lock_path, f"{self.target}: another run is writing this "
                                              "folder")
        try:
            self._clean_leftovers(parent, name)
            check_folder_target(self.target, self.kind)     # again, under the lock
            self.tmp = parent / f".{name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
            self.tmp.mkdir(0o777 & ~_umask())
            new_manifest(self.tmp, "partial")
        except BaseException:
            self._unlock()
            raise
        return self.tmp

    def _clean_leftovers(self, parent: Path, name: str) -> None:
        olds = sorted(p for p in parent.glob(f".{name}.old-*") if read_manifest(p))
        if not self.target.exists() and olds:
            os.rename(olds[-1], self.target)      # killed between the two renames
            olds = olds[:-1]
        for p in olds + sorted(parent.glob(f".{name}.tmp-*")):
            data = read_manifest(p)
            if data is not None and (data["kind"] == "partial" or foreign_content(p) is None):
                shutil.rmtree(p, ignore_errors=True)

    def commit(self, manifest: dict | None = None) -> Path:
        """Mark the temporary folder complete and put it in place of the target."""
        info = dict(manifest or {})
        info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        info["files"] = sorted(p.name for p in self.tmp.iterdir() if p.name != MANIFEST)
        write_json(self.tmp / COMPLETE_MARKER, info)
        _seal(self.tmp, self.kind, {"info": info})
        _fsync_dir(self.tmp)
        parent = self.target.absolute().parent
        if self.target.exists():
            if _exchange(self.tmp, self.target):
                _remove_own_folder(self.tmp)                  # now the old run
            else:
                old = parent / f".{self.target.name}.old-{os.getpid()}"
                os.rename(self.target, old)
                os.rename(self.tmp, self.target)
                _remove_own_folder(old)
        else:
            os.rename(self.tmp, self.target)
        _fsync_dir(parent)
        self._committed = True
        return self.target

    def _unlock(self) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            os.close(self._lock)
            self._lock = None

    def __exit__(self, exc_type, exc, tb):
        if not self._committed and self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
        self._unlock()
        return False


def take_lock(lock_path: Path, busy: str) -> int:
    """An exclusive ``flock`` on ``lock_path`` (created if needed): returns its file
    descriptor (close it to release); raises :class:`OutputError` with ``busy`` and the
    lock's path when another process holds it."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OutputError(f"{busy} (lock {lock_path})") from None
    return fd


@contextlib.contextmanager
def study_folder(target, kind: str, container: str | None = None):
    """``with study_folder(out, "grid", "runs") as out:`` claims ``out`` as a study
    folder of ``kind`` (:func:`claim_folder`), holds its lock (``.lock`` inside it,
    listed in its manifest: a second study into it gets :class:`OutputError`) and makes
    the ``container`` subfolder for its runs (:func:`subfolder`)."""
    folder = claim_folder(target, kind)
    _update_entries(folder, {".lock": {"type": "lock"}})
    lock = take_lock(folder / ".lock", f"{folder}: another study is writing this folder")
    try:
        if container is not None:
            subfolder(folder, container)
        yield folder
    finally:
        os.close(lock)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def is_complete(folder) -> bool:
    """Whether ``folder`` is a complete results folder (holds the marker)."""
    return (Path(folder) / COMPLETE_MARKER).is_file()
