"""Plots of runs in the style of the paper's figures (matplotlib, Agg backend)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from apc_drake import io as aio  # noqa: E402
from apc_drake.analysis.metrics import impedance_errors  # noqa: E402
from apc_drake.nmpc.ocp import REF  # noqa: E402


def save_figure(fig, path) -> None:
    """Save atomically as PNG and close the figure."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    with aio.atomic_open(path, "wb") as f:
        f.write(buffer.getvalue())


def plot_run(scenario, signals: dict, out_dir) -> list[Path]:
    """``run.png``: x position / velocity against the ideal impedance (Fig. 4 style),
    the impedance errors, the rotor thrusts and the force on the tool tip."""
    out_dir = Path(out_dir)
    st, ref, ideal = signals["state"], signals["reference"], signals["ideal_impedance"]
    n = min(len(st.t), len(ref.t), len(ideal.t))
    t = st.t[:n]
    fig, ax = plt.subplots(5, 1, figsize=(8, 12), sharex=True)
    ax[0].plot(t, st.col("p_WE_x")[:n], label="robot $p_x$")
    ax[0].plot(t, ref.data[:n, REF.p.start] + ideal.col("delta_x")[:n], "--",
               label=r"ideal $p_{r,x} + \delta_x$")
    ax[0].plot(t, ref.data[:n, REF.p.start], ":", label="reference $p_{r,x}$")
    if "impedance_state" in signals:
        imp = signals["impedance_state"]
        ax[0].plot(imp.t, np.interp(imp.t, t, ref.data[:n, REF.p.start]) + imp.col("delta_x"),
                   "-.", label=r"controller $p_{r,x} + \delta_x$", alpha=0.8)
    ax[0].set_ylabel("x (m)")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, st.col("v_WE_x")[:n], label=r"robot $\dot p_x$")
    ax[1].plot(t, ref.data[:n, REF.v.start] + ideal.col("delta_dot_x")[:n], "--",
               label=r"ideal $\dot p_{r,x} + \dot\delta_x$")
    ax[1].set_ylabel("v_x (m/s)")
    ax[1].legend(fontsize=8)
    te, e_p, e_v = impedance_errors(signals)
    ax[2].plot(te, e_p, label="$e_p$ (m)")
    ax[2].plot(te, e_v, label="$e_v$ (m/s)")
    ax[2].axhline(0.0, color="k", lw=0.5)
    ax[2].legend(fontsize=8)
    th = signals["thrust"]
    for i in range(6):
        ax[3].plot(th.t, th.data[:, i], label=f"rotor {i + 1}")
    r = scenario.robot
    ax[3].axhline(r.thrust_min, color="k", ls=":", lw=0.8)
    ax[3].axhline(r.thrust_max, color="k", ls=":", lw=0.8)
    ax[3].set_ylabel("thrust (N)")
    ax[3].legend(fontsize=7, ncol=3)
    f = signals["force"]
    for i, a in enumerate("xyz"):
        ax[4].plot(f.t, f.data[:, i], label=f"$f_{a}$")
    ax[4].set_ylabel("force on tool (N)")
    ax[4].set_xlabel("t (s)")
    ax[4].legend(fontsize=8)
    fig.suptitle(f"{scenario.name}: controller {scenario.controller}")
    path = out_dir / "run.png"
    save_figure(fig, path)
    return [path]
