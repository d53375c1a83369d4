"""Metrics of a run, computed from its logged signals.

Signals are a dict ``name -> Signal`` (see :mod:`apc_drake.scenarios.run`).  Definitions
(paper eq. 9-10, along world x):

* ``e_p = (p_x - p_r,x) - delta_x`` and ``e_v = (v_x - v_r,x) - delta_dot_x``: the robot's
  deviation from its unmodified reference, minus the *ideal* impedance response to the
  same true force (a LinearSystem driven by the true force).
* ``e_p_own``, ``e_v_own``: the same with the impedance state the controller itself uses
  (PAC: its chi_0, eq. 6e; SoTA: its admittance filter), i.e. how well each controller
  tracks its own modified reference.  With the sensor chain the two differ by what the
  estimator and the force path do to the force.
* With the rotational impedance (``impedance.rotational.enabled``): ``e_rot`` (rad), the
  rotation vector of the body attitude away from the ideal one, ``log((q_r ⊗
  exp(theta / 2))^* ⊗ q)``, with ``theta`` the *ideal* rotational impedance response to
  the true torque (the LinearSystem ``ideal_rotational_impedance``); ``e_w`` (rad/s),
  ``w - (w_r + theta_dot)``.  Their RMS and maxima are of the vector norms;
  ``e_rot_own`` uses the controller's own theta instead.
"""

from __future__ import annotations

import numpy as np

from apc_drake.analysis.signals import Signal  # noqa: F401  (re-exported for users)
from apc_drake.config import Scenario
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.rotation import quat_conjugate, quat_exp, quat_log, quat_multiply
from apc_drake.nmpc.ocp import REF
from apc_drake.sensing.ukf import NE, local


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


def _max_abs(x):
    return float(np.max(np.abs(x))) if x.size else float("nan")


def impedance_errors(signals: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, e_p, e_v) along world x."""
    st, ref, ideal = signals["state"], signals["reference"], signals["ideal_impedance"]
    n = min(len(st.t), len(ref.t), len(ideal.t))
    e_p = (st.col("p_WE_x")[:n] - ref.data[:n, REF.p.start]) - ideal.col("delta_x")[:n]
    e_v = (st.col("v_WE_x")[:n] - ref.data[:n, REF.v.start]) - ideal.col("delta_dot_x")[:n]
    return st.t[:n], e_p, e_v


def own_impedance_errors(signals: dict):
    """(t, e_p_own, e_v_own) along world x, against the controller's own impedance state
    (interpolated to the state's sample times; the controller's ``impedance_state``
    port is time-consistent, see :mod:`apc_drake.control.blocks`).  None without a
    controller."""
    if "impedance_state" not in signals:
        return None
    st, ref, imp = signals["state"], signals["reference"], signals["impedance_state"]
    n = min(len(st.t), len(ref.t))
    t = st.t[:n]
    delta = np.interp(t, imp.t, imp.col("delta_x"))
    delta_dot = np.interp(t, imp.t, imp.col("delta_dot_x"))
    e_p = (st.col("p_WE_x")[:n] - ref.data[:n, REF.p.start]) - delta
    e_v = (st.col("v_WE_x")[:n] - ref.data[:n, REF.v.start]) - delta_dot
    return t, e_p, e_v


def rotational_errors(signals: dict, own: bool = False):
    """(t, e_rot (n, 3) rad, e_w (n, 3) rad/s) against the ideal rotational impedance
    (``own``: the controller's own ``rotational_impedance_state``, interpolated to the
    state's sample times); None without the rotational impedance's signals."""
    key = "rotational_impedance_state" if own else "ideal_rotational_impedance"
    if key not in signals:
        return None
    st, ref, rot = signals["state"], signals["reference"], signals[key]
    n = min(len(st.t), len(ref.t), len(rot.t)) if not own else min(len(st.t), len(ref.t))
    t = st.t[:n]
    axes = ("x", "y", "z")
    if own:
        theta = np.column_stack([np.interp(t, rot.t, rot.col(f"theta_{a}")) for a in axes])
        theta_dot = np.column_stack([np.interp(t, rot.t, rot.col(f"theta_dot_{a}"))
                                     for a in axes])
    else:
        theta = np.column_stack([rot.col(f"theta_{a}")[:n] for a in axes])
        theta_dot = np.column_stack([rot.col(f"theta_dot_{a}")[:n] for a in axes])
    q = np.column_stack([st.col(c)[:n] for c in ("q_w", "q_x", "q_y", "q_z")])
    w = np.column_stack([st.col(f"w_{a}")[:n] for a in axes])
    q_d = quat_multiply(ref.data[:n, REF.q], quat_exp(theta))
    e_rot = quat_log(quat_multiply(quat_conjugate(q_d), q))
    e_w = w - ref.data[:n, REF.w] - theta_dot
    return t, e_rot, e_w


def rotational_metrics(scenario: Scenario, signals: dict) -> dict:
    """``e_rot_rms_window`` (rad), ``e_rot_max_window``, ``e_w_rms_window`` (rad/s),
    ``e_w_max_window``, over the external force/torque window, and the same over the whole
    run (no ``_window``) and against the controller's own theta (``e_rot_own_*``); empty
    without the rotational impedance."""
    errors = rotational_errors(signals)
    if errors is None:
        return {}
    ef = scenario.external_force
    m = {}
    for suffix, own in (("", False), ("_own", True)):
        errors = rotational_errors(signals, own=own)
        if errors is None:
            continue
        t, e_rot, e_w = errors
        window = (t >= ef.start) & (t <= ef.end) if ef.enabled else np.zeros_like(t, bool)
        nr, nw = np.linalg.norm(e_rot, axis=1), np.linalg.norm(e_w, axis=1)
        m.update({f"e_rot{suffix}_rms": _rms(nr), f"e_rot{suffix}_max": _max_abs(nr),
                  f"e_rot{suffix}_rms_window": _rms(nr[window]),
                  f"e_rot{suffix}_max_window": _max_abs(nr[window]),
                  f"e_w{suffix}_rms_window": _rms(nw[window]),
                  f"e_w{suffix}_max_window": _max_abs(nw[window])})
    return m


def solve_time_table(signals: dict) -> dict:
    """min / median / p90 / p99 / max of each timing field of ``solve_times`` (ms, the
    controller's wall-clock timings, recorded outside the Context)."""
    if "solve_times" not in signals:
        return {}
    s = signals["solve_times"]
    table = {}
    for name in ("linearize_ms", "condense_ms", "qp_ms", "total_ms", "step_ms"):
        v = s.col(name)
        if v.size == 0:
            continue
        table[name] = {"min": float(np.min(v)), "median": float(np.median(v)),
                       "p90": float(np.percentile(v, 90)), "p99": float(np.percentile(v, 99)),
                       "max": float(np.max(v))}
    return table


def step_budget(scenario: Scenario) -> float:
    """The deadline of each control step (s): ``nmpc.step_budget``, or the control period."""
    n = scenario.nmpc
    return 1.0 / n.rate if n.step_budget is None else float(n.step_budget)


def deadline_metrics(scenario: Scenario, signals: dict) -> dict:
    """The solve-time and deadline metrics of a run with a controller.

    ``solve_ms_median``, ``solve_ms_p99``, ``solve_ms_max``: of the whole control step
    (``step_ms`` of ``solve_times``: shift, RTI step, bookkeeping; wall-clock);
    ``steps_over_period``: the steps whose ``step_ms`` exceeded the deadline
    (:func:`step_budget`); ``deadline_fallbacks``: those of them whose late result was
    replaced by the deadline fallback (``nmpc.deadline_fallback``; 0 without it);
    ``qp_cond_max``: the largest condition number of a step's QP (``qp_cond`` of
    ``solver_status``; a property of the data, not of the machine)."""
    step = signals["solve_times"].col("step_ms")
    s = signals["solver_status"]
    cond = s.col("qp_cond")
    cond = cond[~np.isnan(cond)]
    return {"solve_ms_median": float(np.median(step)) if step.size else float("nan"),
            "solve_ms_p99": float(np.percentile(step, 99)) if step.size else float("nan"),
            "solve_ms_max": float(np.max(step)) if step.size else float("nan"),
            "steps_over_period": int(np.count_nonzero(step > 1e3 * step_budget(scenario))),
            "deadline_fallbacks": int(s.col("deadline_fallbacks")[-1]) if len(s.t) else 0,
            "qp_cond_max": float(np.max(cond)) if cond.size else float("nan")}


def compute_metrics(scenario: Scenario, signals: dict, wall_time: float,
                    sim_time: float) -> dict:
    """The metrics written to ``metrics.json``."""
    m: dict = {"sim_time": float(sim_time), "wall_time": float(wall_time),
               "realtime_factor": float(sim_time / wall_time) if wall_time > 0 else float("nan")}
    t, e_p, e_v = impedance_errors(signals)
    ef = scenario.external_force
    window = (t >= ef.start) & (t <= ef.end) if ef.enabled else np.zeros_like(t, bool)
    m.update(e_p_rms=_rms(e_p), e_p_max=_max_abs(e_p), e_v_rms=_rms(e_v), e_v_max=_max_abs(e_v),
             e_p_rms_window=_rms(e_p[window]), e_p_max_window=_max_abs(e_p[window]),
             e_v_rms_window=_rms(e_v[window]), e_v_max_window=_max_abs(e_v[window]))
    own = own_impedance_errors(signals)
    if own is not None:
        _, e_p_own, e_v_own = own
        w = window[:e_p_own.size]
        m.update(e_p_own_rms=_rms(e_p_own), e_p_own_max=_max_abs(e_p_own),
                 e_v_own_rms=_rms(e_v_own), e_v_own_max=_max_abs(e_v_own),
                 e_p_own_rms_window=_rms(e_p_own[w]), e_p_own_max_window=_max_abs(e_p_own[w]),
                 e_v_own_rms_window=_rms(e_v_own[w]), e_v_own_max_window=_max_abs(e_v_own[w]))
    r = RobotModel.from_config(scenario.robot)
    thrust = signals["thrust"].data
    at_limit = np.any((thrust <= r.thrust_min + 1e-3) | (thrust >= r.thrust_max - 1e-3), axis=1)
    m["thrust_saturated_fraction"] = float(np.mean(at_limit))
    if "solver_status" in signals:
        s = signals["solver_status"]
        m.update(deadline_metrics(scenario, signals))
        total = signals["solve_times"].col("total_ms")
        m["qp_failures"] = int(s.col("failures")[-1])
        m["qp_inaccurate"] = int(s.col("inaccurate")[-1])
        m["controller_steps"] = int(total.size)
        steps = max(int(total.size), 1)
        m["qp_failed_or_inaccurate_fraction"] = (m["qp_failures"] + m["qp_inaccurate"]) / steps
        cmd = signals["command"]
        n = min(len(cmd.t), len(s.t))
        # thrusts at the controller samples, for the (possibly thrust-dependent) rate bounds
        thrust_at = np.array([np.interp(cmd.t[:n], signals["thrust"].t, thrust[:, i])
                              for i in range(6)]).T
        lo, hi = r.thrust_rate_bounds(thrust_at)
        at_rate = np.any((cmd.data[:n] <= lo + 1e-3) | (cmd.data[:n] >= hi - 1e-3), axis=1)
        m["rate_saturated_fraction"] = float(np.mean(at_rate))
        at_thrust = np.any((thrust_at <= r.thrust_min + 1e-3)
                           | (thrust_at >= r.thrust_max - 1e-3), axis=1)
        m["any_limit_fraction"] = float(np.mean(at_rate | at_thrust))
    else:
        m.update(solve_ms_median=float("nan"), solve_ms_p99=float("nan"),
                 solve_ms_max=float("nan"), steps_over_period=0, deadline_fallbacks=0,
                 qp_cond_max=float("nan"), qp_failures=0,
                 qp_inaccurate=0, qp_failed_or_inaccurate_fraction=0.0,
                 rate_saturated_fraction=0.0, any_limit_fraction=float(np.mean(at_limit)))
    m.update(rotational_metrics(scenario, signals))
    st = signals["state"]
    m["tracking_error_max"] = float(np.max(np.linalg.norm(
        st.data[:, 0:3] - signals["reference"].data[:len(st.t), REF.p], axis=1)))
    return m




TIP_RADIUS = 0.015
"""Radius of the tool's spherical tip (m; ``models/hexarotor.sdf``, centre 0.015 m behind
E along the body x axis)."""
CONTACT_THRESHOLD = 0.05
"""Normal force (N) above which the tool counts as in contact."""
SETTLE_TIME = 1.0
"""Seconds after a reference move before its steady window starts."""


def pitch_angles(quaternions: np.ndarray) -> np.ndarray:
    """Pitch (rad, about y, positive nose down for a tool along +x) of w-first quaternions."""
    w, x, y, z = quaternions.T
    return np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))


MIN_STEADY_WINDOW = 1.0
"""Shortest steady window measured (s): a window the end of a (shortened) run cuts
below this is left out, and the run's warnings say so."""


def steady_windows(scenario: Scenario, t_end: float,
                   min_length: float = MIN_STEADY_WINDOW) -> list[tuple[float, float]]:
    """Windows where the reference holds still after a move: from the end of each move
    plus :data:`SETTLE_TIME` to the start of the next move (or the end of the run), each
    at least ``min_length`` long after the end of the run cuts it."""
    wp = np.asarray(scenario.reference.waypoints, float).reshape(-1, 4)
    windows = []
    for i in range(1, len(wp)):
        if np.all(wp[i, 1:] == wp[i - 1, 1:]):
            continue                     # not the end of a move
        start = wp[i, 0] + SETTLE_TIME
        stop = t_end
        for j in range(i + 1, len(wp)):  # the next move starts at wp[j - 1, 0]
            if np.any(wp[j, 1:] != wp[j - 1, 1:]):
                stop = wp[j - 1, 0]
                break
        if stop > start and min(stop, t_end) - start >= min_length:
            windows.append((float(start), float(min(stop, t_end))))
    return windows


def contact_metrics(scenario: Scenario, signals: dict) -> dict:
    """Wall-contact metrics: first contact, contact losses, steady normal force, pitch."""
    from apc_drake.config import wall_normal

    f = signals["force"]
    n_in = wall_normal(scenario.wall)
    normal = -f.data @ n_in           # the wall pushes the tool out, along -n_in
    t = f.t
    in_contact = normal > CONTACT_THRESHOLD
    m: dict = {}
    if not np.any(in_contact):
        m.update(first_contact_time=None, contact_losses=0, contact_loss_duration=0.0,
                 peak_force=float(np.max(normal, initial=0.0)))
    else:
        first = int(np.argmax(in_contact))
        m["first_contact_time"] = float(t[first])
        after = in_contact[first:]
        losses = int(np.sum(after[:-1] & ~after[1:]))
        dt = np.diff(t).mean() if len(t) > 1 else 0.0
        m["contact_losses"] = losses
        m["contact_loss_duration"] = float(np.sum(~after) * dt)
        m["peak_force"] = float(np.max(normal))
    windows = []
    for i, (a, b) in enumerate(steady_windows(scenario, float(t[-1]))):
        sel = (t >= a) & (t <= b)
        if not np.any(sel):
            continue
        fn = normal[sel]
        windows.append({"start": a, "end": b, "normal_force_mean": float(np.mean(fn)),
                        "normal_force_std": float(np.std(fn)),
                        "normal_force_peak_to_peak": float(np.ptp(fn))})
    m["steady_windows"] = windows
    # the windows of the whole reference that this run does not measure (cut by its end)
    measured = [w["start"] for w in windows]
    m["steady_windows_cut"] = [
        [a, b if np.isfinite(b) else None]
        for a, b in steady_windows(scenario, np.inf, min_length=0.0) if a not in measured]
    st = signals["state"]
    # the deepest point of the tip sphere (models/hexarotor.sdf: radius TIP_RADIUS, its
    # centre TIP_RADIUS behind E along x_B) beyond the face, along the normal
    q = st.data[:, 6:10]
    w, x, y, z = q.T
    x_B = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
    deepest = st.data[:, 0:3] - TIP_RADIUS * x_B + TIP_RADIUS * n_in
    pivot = np.array([scenario.wall.face_x, 0.0, scenario.wall.tilt_height])
    m["max_penetration"] = float(np.max((deepest - pivot) @ n_in, initial=-np.inf))
    m["max_pitch_deg"] = float(np.rad2deg(np.max(np.abs(pitch_angles(st.data[:, 6:10])))))
    return m


def surface_metrics(scenario: Scenario, signals: dict) -> dict:
    """The contact-surface estimate (``surface_estimate``) against the true wall: at the
    end of the run the offset error of the estimated surface point along the true normal
    (m), the angle between the normals (deg), the stiffness and damping, the accepted
    and refused samples, the updates at which the estimate was not credible (the
    ``environment`` prediction then held the measured force instead) and at which the
    surface was moved back to the bound the tool's motion sets, and the first time after
    which the offset error stays below 1 mm (None if it never does)."""
    from apc_drake.config import wall_normal
    from apc_drake.sensing.surface import SURFACE_FIELDS

    s = signals["surface_estimate"]
    col = {name: i for i, name in enumerate(SURFACE_FIELDS)}
    n_true = wall_normal(scenario.wall)
    pivot = np.array([scenario.wall.face_x, 0.0, scenario.wall.tilt_height])
    point = s.data[:, col["point_x"]:col["point_z"] + 1]
    error = (point - pivot) @ n_true
    final = s.data[-1]
    cos = float(np.clip(final[0:3] @ n_true, -1.0, 1.0))
    bad = np.nonzero(np.abs(error) >= 1e-3)[0]
    settled = (float(s.t[0]) if bad.size == 0 else
               float(s.t[bad[-1] + 1]) if bad[-1] + 1 < len(s.t) else None)
    return {"surface_offset_error": float(error[-1]),
            "surface_normal_error_deg": float(np.degrees(np.arccos(cos))),
            "surface_stiffness": float(final[col["k"]]),
            "surface_damping": float(final[col["d"]]),
            "surface_updates": int(final[col["updates"]]),
            "surface_refused": int(final[col["refused"]]),
            "surface_not_credible": int(final[col["not_credible"]]),
            "surface_bounded": int(final[col["bounded"]]),
            "surface_within_1mm_from": settled}


def estimation_errors(signals: dict) -> dict:
    """UKF against the truth: errors (n,15) in the error-state coordinates, NEES (n,)."""
    est, truth_plant, bias = (signals["body_estimate"], signals["plant_state"],
                              signals["imu_bias"])
    n = min(len(est.t), len(truth_plant.t), len(bias.t), len(signals["covariance"].t))
    # a log sample at t holds the estimate of the last update, made for estimate_time;
    # compare with the truth interpolated to that time
    t_est = signals["estimate_time"].data[:n, 0]
    ps = np.column_stack([np.interp(t_est, truth_plant.t, truth_plant.data[:, j])
                          for j in range(truth_plant.data.shape[1])])
    ps[:, 0:4] /= np.linalg.norm(ps[:, 0:4], axis=1, keepdims=True)
    b = np.column_stack([np.interp(t_est, bias.t, bias.data[:, j]) for j in range(6)])
    truth = np.hstack([ps[:, 4:7], ps[:, 10:13], ps[:, 0:4], b])
    err = local(est.data[:n], truth)
    P = signals["covariance"].data[:n].reshape(n, NE, NE)
    # (pseudo-inverse: a state with zero initial uncertainty, a bias with no random walk
    # and no initial spread, leaves P singular; those directions then count for nothing)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.pinv(P, rcond=1e-12, hermitian=True), err)
    return {"t": t_est, "errors": err, "nees": nees, "covariance": P}


def estimation_metrics(signals: dict, skip: float = 1.0) -> dict:
    """RMS position (m) and attitude (deg) errors of the UKF after ``skip`` seconds, the
    NEES fraction inside its two-sided 95 % chi-square interval (15 dof)."""
    from scipy.stats import chi2

    e = estimation_errors(signals)
    sel = e["t"] >= min(skip, 0.5 * e["t"][-1])   # short runs: skip the first half only
    err = e["errors"][sel]
    lo, hi = chi2.ppf([0.025, 0.975], 15)
    nees = e["nees"][sel]
    return {"ukf_position_rms": float(np.sqrt(np.mean(np.sum(err[:, 0:3] ** 2, axis=1)))),
            "ukf_velocity_rms": float(np.sqrt(np.mean(np.sum(err[:, 3:6] ** 2, axis=1)))),
            "ukf_attitude_rms_deg": float(np.rad2deg(np.sqrt(np.mean(np.sum(err[:, 6:9] ** 2,
                                                                                axis=1))))),
            "ukf_nees_mean": float(np.mean(nees)),
            "ukf_nees_in_95": float(np.mean((nees >= lo) & (nees <= hi))),
            "ukf_nees_below_upper": float(np.mean(nees <= hi)),
            **estimator_health(signals)}


def estimator_health(signals: dict) -> dict:
    """From the UKF's ``estimator_status`` log: the fractions of IMU and motion-capture
    samples rejected, the pose re-initializations, the share of the run (and seconds)
    during which the estimate was degraded, ``estimate_degraded`` (degraded at any
    time) and ``estimate_failed`` (degraded at the end, for more than half the run, or
    for more than :data:`ESTIMATE_FAILED_AFTER` at a stretch)."""
    st = signals["estimator_status"]
    last = st.data[-1]
    f = dict(zip(st.columns, last))
    degraded = st.col("degraded") > 0.5
    dt = np.diff(st.t, append=st.t[-1])
    fraction = float(np.mean(degraded)) if degraded.size else 0.0
    longest, run_start = 0.0, None
    for t, d in zip(st.t, degraded):
        if d and run_start is None:
            run_start = t
        elif not d and run_start is not None:
            longest, run_start = max(longest, t - run_start), None
    if run_start is not None:
        longest = max(longest, st.t[-1] - run_start)
    return {"ukf_imu_rejected_fraction": float(f["imu_rejected"] / max(f["imu_samples"], 1)),
            "ukf_mocap_rejected_fraction": float(
                f["mocap_rejected"] / max(f["mocap_updates"] + f["mocap_rejected"], 1)),
            "ukf_resets": int(f["resets"]),
            "ukf_degraded_fraction": fraction,
            "ukf_degraded_time": float(np.sum(dt[degraded])),
            "ukf_longest_degraded": float(longest),
            "estimate_degraded": bool(np.any(degraded)),
            "estimate_failed": bool(degraded.size and (degraded[-1] or fraction > 0.5
                                                       or longest > ESTIMATE_FAILED_AFTER))}


ESTIMATE_FAILED_AFTER = 1.0
"""A run whose estimate stays degraded longer than this (s) at a stretch counts as one
whose estimate failed."""


QP_FAILURE_WARNING = 0.5
"""Share of failed or inaccurate QPs above which a run's summary warns that the results
do not show the controller."""


def run_warnings(metrics: dict) -> list[str]:
    """One line per problem that makes a run's numbers suspect: the estimate failed or
    was degraded, most QPs failed, the robot crashed."""
    out = []
    if metrics.get("crashed"):
        out.append(f"the robot crashed at t = {metrics.get('crash_time')} s "
                   f"({metrics.get('crash_reason')})")
    if metrics.get("estimate_failed"):
        out.append(f"the state estimate failed: degraded for "
                   f"{100 * metrics['ukf_degraded_fraction']:.0f} % of the run (at most "
                   f"{metrics['ukf_longest_degraded']:.2f} s at a stretch), "
                   f"{metrics['ukf_resets']} re-initializations, "
                   f"{100 * metrics['ukf_mocap_rejected_fraction']:.1f} % of the motion-capture "
                   f"samples rejected")
    elif metrics.get("estimate_degraded"):
        out.append(f"the state estimate was degraded for {metrics['ukf_degraded_time']:.2f} s "
                   f"({metrics['ukf_resets']} re-initializations, "
                   f"{100 * metrics['ukf_imu_rejected_fraction']:.1f} % of the IMU and "
                   f"{100 * metrics['ukf_mocap_rejected_fraction']:.1f} % of the motion-capture "
                   f"samples rejected)")
    cut = metrics.get("steady_windows_cut") or []
    if cut:
        spans = ", ".join(f"{a:g}-{b:g} s" if b is not None else f"from {a:g} s"
                          for a, b in cut)
        out.append(f"steady window(s) {spans}: the end of the run leaves less than "
                   f"{MIN_STEADY_WINDOW:g} s of them, so their force is not measured")
    frac = metrics.get("qp_failed_or_inaccurate_fraction", 0.0)
    if frac > QP_FAILURE_WARNING:
        out.append(f"{100 * frac:.0f} % of the QPs failed or were inaccurate: the numbers "
                   f"do not show the controller's behaviour")
    return out
