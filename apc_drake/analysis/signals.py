"""Logged signals of a run: the :class:`Signal` type and the ``signals.npz`` file format.

A run's signals are a dict ``name -> Signal``.  ``signals.npz`` stores each as
``<name>_t`` (sample times), ``<name>`` (data, one row per sample) and
``<name>_columns`` (column names).
"""

from __future__ import annotations

import dataclasses as dc
import io
from pathlib import Path

import numpy as np

from apc_drake import io as aio


@dc.dataclass
class Signal:
    """A logged signal: sample times (n,), data (n, k) and column names (k)."""

    t: np.ndarray
    data: np.ndarray
    columns: list

    def col(self, name: str) -> np.ndarray:
        """The column called ``name``."""
        return self.data[:, self.columns.index(name)]


def signals_bytes(signals: dict) -> bytes:
    """``signals`` as the bytes of a compressed npz (what :func:`load_signals` reads)."""
    arrays = {}
    for name, s in signals.items():
        arrays[f"{name}_t"] = s.t
        arrays[name] = s.data
        arrays[f"{name}_columns"] = np.array(s.columns)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def save_signals(path: Path, signals: dict) -> None:
    """Write ``signals`` to ``path`` (compressed npz, written atomically)."""
    aio.write_bytes(path, signals_bytes(signals))


def load_signals(path) -> dict:
    """Read ``signals.npz`` back into ``name -> Signal``."""
    with np.load(path) as z:
        names = [k for k in z.files if not k.endswith("_t") and not k.endswith("_columns")]
        return {n: Signal(z[f"{n}_t"], z[n], list(z[f"{n}_columns"])) for n in names}
