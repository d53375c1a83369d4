"""Atomic writes: of files (a temporary sibling, then ``os.replace``) and of whole
results folders (:class:`ResultsFolder`: a temporary sibling folder swapped in when
complete, under a lock).

An interrupted run never leaves a half-written file under the final name, and a results
folder is either the previous complete run or the new complete run, never a mix.
Files are created readable by others (``0666`` and ``0777`` minus the umask, as ``open``
and ``mkdir`` would), not with ``mkstemp``'s private ``0600``.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

COMPLETE_MARKER = "COMPLETE"
"""Written last into a results folder; ``apc report`` and sweep resumption require it."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_open(path, mode: str = "w"):
    """Open a temporary sibling of ``path`` for writing; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path, text: str) -> None:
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


class OutputError(OSError):
    """A results path that cannot be used (not writable, a file where a folder should be,
    another run writing it)."""


def check_output_folder(target) -> Path:
    """Raise :class:`OutputError` unless ``target`` can become a results folder: it is
    a folder or does not exist, and its parent can be created and written."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise OutputError(f"{target}: exists and is not a folder")
    parent = target.absolute().parent
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise OutputError(f"{target}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{target}: {existing} is not writable")
    return target


def check_output_file(path) -> Path:
    """Raise :class:`OutputError` unless a file can be written at ``path``."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a file name")
    parent = path.absolute().parent
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: {existing} is not a writable folder")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{path}: exists and is not writable")
    return path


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


class ResultsFolder:
    """Write a results folder completely or not at all.

    ``with ResultsFolder(target) as tmp:`` takes an exclusive lock
    (``.<name>.lock`` beside the target; a second run into the same folder gets
    :class:`OutputError` at once; ``lock=False`` for a caller that holds a lock on the
    whole parent, as a Monte Carlo study does), removes what an interrupted earlier run left
    (``.<name>.tmp-*`` and ``.<name>.old-*`` siblings; a target lost between two
    renames is restored from its ``.old-*``), and gives a fresh temporary sibling folder
    to write into.  :meth:`commit` writes the :data:`COMPLETE_MARKER` and puts the folder
    in place: an atomic exchange with the old folder where the system has one
    (``renameat2``), else two renames. Without a commit (an error, Ctrl-C) the temporary
    folder is removed and the old one stays as it was."""

    def __init__(self, target, lock: bool = True):
        self.target = Path(target)
        self._use_lock = lock
        self._lock = None
        self.tmp = None
        self._committed = False

    # -- the lock and the leftovers
    def __enter__(self) -> Path:
        check_output_folder(self.target)
        parent = self.target.absolute().parent
        parent.mkdir(parents=True, exist_ok=True)
        name = self.target.name
        if self._use_lock:
            self._lock = take_lock(parent / f".{name}.lock", f"{self.target}: another run is "
                                                             "writing this folder")
        self._clean_leftovers(parent, name)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-{os.getpid()}-", dir=parent))
        os.chmod(self.tmp, 0o777 & ~_umask())
        return self.tmp

    def _clean_leftovers(self, parent: Path, name: str) -> None:
        olds = sorted(parent.glob(f".{name}.old-*"))
        if not self.target.exists() and olds:
            os.rename(olds[-1], self.target)      # killed between the two renames
            olds = olds[:-1]
        for p in olds + sorted(parent.glob(f".{name}.tmp-*")):
            shutil.rmtree(p, ignore_errors=True)

    def commit(self, manifest: dict | None = None) -> Path:
        """Mark the temporary folder complete and put it in place of the target."""
        info = dict(manifest or {})
        info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        info["files"] = sorted(p.name for p in self.tmp.iterdir())
        write_json(self.tmp / COMPLETE_MARKER, info)
        _fsync_dir(self.tmp)
        parent = self.target.absolute().parent
        if self.target.exists():
            if _exchange(self.tmp, self.target):
                shutil.rmtree(self.tmp, ignore_errors=True)   # now the old run
            else:
                old = parent / f".{self.target.name}.old-{os.getpid()}"
                os.rename(self.target, old)
                os.rename(self.tmp, self.target)
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(self.tmp, self.target)
        _fsync_dir(parent)
        self._committed = True
        return self.target

    def __exit__(self, exc_type, exc, tb):
        if not self._committed and self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            os.close(self._lock)
            self._lock = None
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
