"""Where a result comes from: the code (apc_drake version and git commit), Drake, Python
and the machine.  Every run folder holds it as ``provenance.json`` and ``apc report``
stamps its pages with it, so a number on a page can be traced to what produced it."""

from __future__ import annotations

import functools
import importlib.metadata as metadata
import os
import platform
import subprocess
import sys
from pathlib import Path


def _git(*args: str) -> str | None:
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None          # an installed package: no checkout to ask
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.lru_cache(maxsize=None)
def provenance() -> dict:
    """The code, library versions and machine of this process (computed once)."""
    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    commit = _git("rev-parse", "HEAD")
    dirty = None
    if commit is not None:
        status = _git("status", "--porcelain", "--untracked-files=no")
        dirty = bool(status) if status is not None else None
    return {"apc_drake": version("apc_drake"), "commit": commit, "dirty": dirty,
            "drake": version("drake"), "python": platform.python_version(),
            "numpy": version("numpy"), "platform": platform.platform(),
            "cpu": _cpu(), "cores": os.cpu_count(), "executable": sys.executable}


def stamp(p: dict | None) -> str:
    """One line naming the code, Drake, Python and machine of provenance ``p``."""
    if not p:
        return "Provenance: not recorded."
    commit = p.get("commit")
    code = f"apc_drake {p.get('apc_drake')}"
    if commit:
        code += f" at commit {commit[:10]}" + (" (with uncommitted changes)" if p.get("dirty") else "")
    else:
        code += " (installed, no git checkout)"
    return (f"Produced by {code}, Drake {p.get('drake')}, Python {p.get('python')}, on "
            f"{p.get('cpu')} ({p.get('cores')} cores, {p.get('platform')}).")
