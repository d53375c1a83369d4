"""Plots of runs in the style of the paper's figures.

Figures are built as ``matplotlib.figure.Figure`` objects and rendered straight to PNG
(no pyplot, no change of the global backend, so importing this module leaves a user's
notebook plotting alone).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from apc_drake import io as aio
from apc_drake.analysis.metrics import CONTACT_THRESHOLD, impedance_errors, pitch_angles
from apc_drake.analysis.signals import load_signals
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.model import X
from apc_drake.hexarotor.rotation import quat_to_rotation
from apc_drake.nmpc.ocp import REF


def subplots(rows: int, cols: int = 1, **kwargs):
    """A new ``Figure`` and its axes (``Figure.subplots``), without pyplot."""
    fig = Figure(figsize=kwargs.pop("figsize", (8, 6)))
    return fig, fig.subplots(rows, cols, **kwargs)


def save_figure(fig, path) -> None:
    """Render ``fig`` to a PNG file, written atomically."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    with aio.atomic_open(path, "wb") as f:
        f.write(buffer.getvalue())


def plot_run(scenario, signals: dict, out_dir) -> list[Path]:
    """``run.png``: x position / velocity against the ideal impedance (Fig. 4 style),
    the impedance errors, the rotor thrusts and the force on the tool tip."""
    out_dir = Path(out_dir)
    st, ref, ideal = signals["state"], signals["reference"], signals["ideal_impedance"]
    n = min(len(st.t), len(ref.t), len(ideal.t))
    t = st.t[:n]
    fig, ax = subplots(5, 1, figsize=(8, 12), sharex=True)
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
    r = RobotModel.from_config(scenario.robot)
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
    paths = [path]
    if scenario.wall.enabled:
        paths += plot_wall(scenario, signals, out_dir)
    return paths


def _load_cell(out_dir: Path, name: str):
    path = out_dir / name / "signals.npz"
    return load_signals(path) if path.is_file() else None


def actuator_force_x(signals: dict, robot) -> tuple[np.ndarray, np.ndarray]:
    """(t, x_W component of the rotor force R_WB G_f gamma)."""
    G_f = RobotModel.from_config(robot).G_f
    st, th = signals["state"], signals["thrust"]
    n = min(len(st.t), len(th.t))
    R = quat_to_rotation(st.data[:n, 6:10])
    f_B = th.data[:n] @ G_f.T
    return st.t[:n], np.einsum("nij,nj->ni", R, f_B)[:, 0]


def _base_cell_figure(out_dir, cell_name, curves, ylabels, title, path) -> Path:
    """One Fig. 4: the base cell (factor 1, zeta = 1) of both controllers, two axes;
    ``curves(signals) -> (t, y0, y1, ideal0, ideal1)``, the ideal response drawn once
    (from PAC's run).  Returns the figure's path."""
    colors = {"pac": "tab:blue", "sota": "tab:red"}
    labels = {"pac": "PAC", "sota": "SoTA"}
    fig, ax = subplots(2, 1, figsize=(8, 6), sharex=True)
    for c in ("pac", "sota"):
        sig = _load_cell(out_dir, cell_name(c, 1.0, 1.0))
        if sig is None:
            continue
        t, y0, y1, ideal0, ideal1 = curves(sig)
        ax[0].plot(t, y0, color=colors[c], label=labels[c])
        ax[1].plot(t, y1, color=colors[c], label=labels[c])
        if c == "pac":
            ax[0].plot(t, ideal0, "k--", label="ideal impedance")
            ax[1].plot(t, ideal1, "k--", label="ideal impedance")
    ax[0].set_ylabel(ylabels[0])
    ax[1].set_ylabel(ylabels[1])
    ax[1].set_xlabel("t (s)")
    if ax[0].get_legend_handles_labels()[0]:
        ax[0].legend()
    fig.suptitle(title)
    save_figure(fig, path)
    return path


def _error_grids(out_dir, factors, damping_ratios, cell_name, errors_of, which, ylabel,
                 cell_title, title, path, zero_line=False) -> Path:
    """One Fig. 5 grid (a row per inertia or mass factor, a column per damping ratio):
    error ``which`` (0 or 1) of ``errors_of(signals) -> (t, e0, e1)`` (or None) for both
    controllers in every cell; ``cell_title`` is formatted with the cell's ``m`` and
    ``z``.  Returns the figure's path."""
    colors = {"pac": "tab:blue", "sota": "tab:red"}
    labels = {"pac": "PAC", "sota": "SoTA"}
    rows, cols = len(factors), len(damping_ratios)
    fig, axes = subplots(rows, cols, figsize=(4 * cols, 3 * rows), sharex=True, squeeze=False)
    for i, m in enumerate(factors):
        for j, z in enumerate(damping_ratios):
            a = axes[i, j]
            for c in ("pac", "sota"):
                sig = _load_cell(out_dir, cell_name(c, m, z))
                errors = None if sig is None else errors_of(sig)
                if errors is None:
                    continue
                a.plot(errors[0], errors[1 + which], color=colors[c], label=labels[c], lw=1)
            a.set_title(cell_title.format(m=m, z=z), fontsize=9)
            if zero_line:
                a.axhline(0.0, color="k", lw=0.5)
            if j == 0:
                a.set_ylabel(ylabel)
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    save_figure(fig, path)
    return path


def plot_sweep_figures(out_dir, base, mass_factors, damping_ratios, cell_name) -> list[Path]:
    """Fig. 4 (base cell), Fig. 5 (grids of e_p and e_v), Fig. 6 (mbar = 0.1 m,
    zeta = 1.5 thrusts and actuator force) from the sweep's saved signals.
    ``cell_name(controller, mass_factor, damping_ratio)`` names a cell's folder."""
    mass_factors, damping_ratios = tuple(mass_factors), tuple(damping_ratios)
    out_dir = Path(out_dir)
    colors = {"pac": "tab:blue", "sota": "tab:red"}
    labels = {"pac": "PAC", "sota": "SoTA"}
    # Fig. 4: base case mbar = m, zeta = 1
    def translational(sig):
        st, ref, ideal = sig["state"], sig["reference"], sig["ideal_impedance"]
        n = min(len(st.t), len(ref.t), len(ideal.t))
        return (st.t[:n], st.col("p_WE_x")[:n], st.col("v_WE_x")[:n],
                ref.data[:n, REF.p.start] + ideal.col("delta_x")[:n],
                ref.data[:n, REF.v.start] + ideal.col("delta_dot_x")[:n])

    written = [_base_cell_figure(
        out_dir, cell_name, translational, ("$p_x$ (m)", r"$\dot p_x$ (m/s)"),
        r"Fig. 4: free-flight pulse, $\bar m = m$, $\zeta = 1$", out_dir / "fig4_base.png")]
    # Fig. 5: grids
    for k, (which, title) in enumerate((("e_p", "$e_p$ (m)"), ("e_v", "$e_v$ (m/s)"))):
        written.append(_error_grids(
            out_dir, mass_factors, damping_ratios, cell_name, impedance_errors, k, title,
            r"$\bar m$ = {m:g} m, $\zeta$ = {z:g}", f"Fig. 5: {title} against the ideal "
            "impedance", out_dir / f"fig5_{which}.png", zero_line=True))
    # Fig. 6: mbar = 0.1 m, zeta = 1.5
    fig, ax = subplots(2, 1, figsize=(8, 6), sharex=True)
    for c, ls in (("pac", "-"), ("sota", "--")):
        sig = _load_cell(out_dir, cell_name(c, 0.1, 1.5))
        if sig is None:
            continue
        th = sig["thrust"]
        for i in range(3):
            ax[0].plot(th.t, th.data[:, i], ls, color=f"C{i}", label=f"{labels[c]} rotor {i + 1}")
        t, fx = actuator_force_x(sig, base.robot)
        ax[1].plot(t, fx, ls, color=colors[c], label=labels[c])
    ax[0].set_ylabel("thrust (N)")
    if ax[0].get_legend_handles_labels()[0]:
        ax[0].legend(fontsize=7, ncol=2)
    ax[1].set_ylabel("rotor force along $x_W$ (N)")
    ax[1].set_xlabel("t (s)")
    if ax[1].get_legend_handles_labels()[0]:
        ax[1].legend()
    fig.suptitle(r"Fig. 6: $\bar m$ = 0.1 m, $\zeta$ = 1.5")
    save_figure(fig, out_dir / "fig6_thrusts.png")
    written.append(out_dir / "fig6_thrusts.png")
    return written


def plot_rotational_sweep_figures(out_dir, inertia_factors, damping_ratios,
                                  cell_name) -> list[Path]:
    """The Fig. 4 and 5 analogues of the rotational-impedance sweep (``apc sweep --field
    rotational``): ``fig4_rot_base.png``, the base cell's rotation about the tool x axis
    and its rate against the ideal rotational impedance; ``fig5_e_rot.png`` and
    ``fig5_e_w.png``, |e_rot| (rad) and |e_w| (rad/s) of every cell (see
    :func:`apc_drake.analysis.metrics.rotational_errors`)."""
    from apc_drake.analysis.metrics import rotational_errors
    from apc_drake.hexarotor.rotation import quat_conjugate, quat_log, quat_multiply

    out_dir = Path(out_dir)

    def base(sig):
        st, ref, ideal = sig["state"], sig["reference"], sig["ideal_rotational_impedance"]
        n = min(len(st.t), len(ideal.t))
        q = np.column_stack([st.col(k)[:n] for k in ("q_w", "q_x", "q_y", "q_z")])
        rot = quat_log(quat_multiply(quat_conjugate(ref.data[:n, REF.q]), q))
        return (st.t[:n], rot[:, 0], st.col("w_x")[:n], ideal.col("theta_x")[:n],
                ideal.col("theta_dot_x")[:n])

    written = [_base_cell_figure(
        out_dir, cell_name, base, (r"rotation about $x_E$ (rad)", r"$\omega_x$ (rad/s)"),
        r"Fig. 4 (rotational): torque pulse, $\bar J$ = base, $\zeta = 1$",
        out_dir / "fig4_rot_base.png")]

    def rotational(sig):
        errors = rotational_errors(sig)
        if errors is None:
            return None
        t, e_rot, e_w = errors
        return t, np.linalg.norm(e_rot, axis=1), np.linalg.norm(e_w, axis=1)

    for k, (which, title) in enumerate((("e_rot", r"$|e_{rot}|$ (rad)"),
                                        ("e_w", r"$|e_\omega|$ (rad/s)"))):
        written.append(_error_grids(
            out_dir, inertia_factors, damping_ratios, cell_name, rotational, k, title,
            r"$\bar J$ = {m:g} x base, $\zeta$ = {z:g}", f"Fig. 5 (rotational): {title} "
            "against the ideal rotational impedance", out_dir / f"fig5_{which}.png"))
    return written


def _shade_contact(ax, t, in_contact):
    """Shade the in-contact intervals."""
    edges = np.flatnonzero(np.diff(np.r_[0, in_contact.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", lw=0, zorder=0)


def _draw_fig8(ax, scenario, signals: dict, legends: bool = True) -> None:
    """Fig. 8 of one run into 4 axes: reference and modified reference with the tool tip
    and the wall face, pitch, normal force, thrusts (contact shaded)."""
    st, ref, f, th = signals["state"], signals["reference"], signals["force"], signals["thrust"]
    n = min(len(st.t), len(ref.t), len(f.t))
    t = st.t[:n]
    normal = -f.data[:n, 0]
    contact = normal > CONTACT_THRESHOLD
    for a in ax:
        _shade_contact(a, t, contact)
    ax[0].plot(t, ref.data[:n, REF.p.start], "k:", label="reference $p_{r,x}$")
    if "impedance_state" in signals:
        imp = signals["impedance_state"]
        ax[0].plot(imp.t, np.interp(imp.t, t, ref.data[:n, REF.p.start]) + imp.col("delta_x"),
                   "--", color="tab:orange", label=r"modified reference $p_{r,x} + \delta_x$")
    ax[0].plot(t, st.col("p_WE_x")[:n], color="tab:blue", label="tool tip $p_x$")
    ax[0].axhline(scenario.wall.face_x, color="tab:brown", lw=1.0, label="wall face")
    ax[0].set_ylabel("x (m)")
    ax[1].plot(t, np.rad2deg(pitch_angles(st.data[:n, 6:10])))
    ax[1].set_ylabel("pitch (deg)")
    ax[2].plot(t, normal)
    ax[2].set_ylabel("normal force (N)")
    for i in range(6):
        ax[3].plot(th.t, th.data[:, i], label=f"rotor {i + 1}", lw=1)
    r = RobotModel.from_config(scenario.robot)
    ax[3].axhline(r.thrust_min, color="k", ls=":", lw=0.8)
    ax[3].axhline(r.thrust_max, color="k", ls=":", lw=0.8)
    ax[3].set_ylabel("thrust (N)")
    ax[3].set_xlabel("t (s)  (shaded: in contact)")
    if legends:
        ax[0].legend(fontsize=8)
        ax[3].legend(fontsize=7, ncol=3)


def _draw_fig9(ax, scenario, signals: dict) -> bool:
    """Fig. 9 of one run into one axis: the predicted position (solid) and predicted
    modified reference (dashed) over the horizon at successive instants.  False when
    the run logged no prediction."""
    if "prediction" not in signals:
        return False
    pred, ref = signals["prediction"], signals["reference"]
    N = scenario.nmpc.num_intervals
    h = scenario.nmpc.interval
    width = pred.data.shape[1] // (N + 1)
    instants = [x for x in (1.0, 1.5, 2.0, 3.0, 12.0, 12.5, 13.0, 14.0) if x < pred.t[-1]]
    for k, t0 in enumerate(instants):
        i = int(np.argmin(np.abs(pred.t - t0)))
        rows = pred.data[i].reshape(N + 1, width)
        tt = pred.t[i] + h * np.arange(N + 1)
        j = int(np.argmin(np.abs(ref.t - pred.t[i])))
        p_r = ref.data[j].reshape(N + 1, REF.size)[:, REF.p.start]
        color = f"C{k % 10}"
        ax.plot(tt, rows[:, X.p.start], "-", color=color, label=f"t = {pred.t[i]:.1f} s")
        ax.plot(tt, p_r + rows[:, X.size], "--", color=color)
    ax.axhline(scenario.wall.face_x, color="tab:brown", lw=1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("x (m)")
    ax.legend(fontsize=8, ncol=2)
    return True


def plot_wall(scenario, signals: dict, out_dir) -> list[Path]:
    """Fig. 8 (reference, modified reference, pitch, normal force, thrusts, contact shaded)
    and Fig. 9 (the NMPC's predicted modified reference and position at successive
    instants)."""
    out_dir = Path(out_dir)
    fig, ax = subplots(4, 1, figsize=(8, 10), sharex=True)
    _draw_fig8(ax, scenario, signals)
    fig.suptitle(f"Fig. 8: wall push, controller {scenario.controller}")
    paths = [out_dir / "fig8_wall.png"]
    save_figure(fig, paths[0])
    fig, ax = subplots(1, 1, figsize=(9, 5))
    if _draw_fig9(ax, scenario, signals):
        ax.set_title("Fig. 9: predicted position (solid) and predicted modified reference "
                     "(dashed) over the horizon")
        paths.append(out_dir / "fig9_prediction.png")
        save_figure(fig, paths[-1])
    return paths


def plot_wall_side_by_side(runs, out_dir) -> list[Path]:
    """Fig. 8 and Fig. 9 of several wall runs side by side, one column per run, with
    shared axes: ``runs`` is a list of (label, scenario, signals)."""
    out_dir = Path(out_dir)
    cols = len(runs)
    fig, ax = subplots(4, cols, figsize=(6 * cols, 10), sharex=True, sharey="row",
                       squeeze=False)
    for c, (label, scenario, signals) in enumerate(runs):
        _draw_fig8(ax[:, c], scenario, signals, legends=(c == 0))
        ax[0, c].set_title(label)
    fig.suptitle("Fig. 8: wall push")
    paths = [out_dir / "fig8_side_by_side.png"]
    save_figure(fig, paths[0])
    fig, ax = subplots(1, cols, figsize=(7 * cols, 5), sharey=True, squeeze=False)
    drawn = [_draw_fig9(ax[0, c], scenario, signals)
             for c, (label, scenario, signals) in enumerate(runs)]
    for c, (label, _, _) in enumerate(runs):
        ax[0, c].set_title(label)
    if any(drawn):
        fig.suptitle("Fig. 9: predicted position (solid) and predicted modified reference "
                     "(dashed) over the horizon")
        paths.append(out_dir / "fig9_side_by_side.png")
        save_figure(fig, paths[-1])
    return paths
