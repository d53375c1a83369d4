"""Metrics of a run, computed from its logged signals.

Signals are a dict ``name -> Signal`` (see :mod:`apc_drake.scenarios.run`).  Definitions
(paper eq. 9-10, along world x):

* ``e_p = (p_x - p_r,x) - delta_x`` and ``e_v = (v_x - v_r,x) - delta_dot_x``: the robot's
  deviation from its unmodified reference, minus the *ideal* impedance response to the
  same true force (a continuous LinearSystem driven by the true force).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np

from apc_drake.config import Scenario
from apc_drake.control.blocks import SOLVER_STATUS_FIELDS
from apc_drake.nmpc.ocp import REF


@dc.dataclass
class Signal:
    """A logged signal: sample times (n,), data (n, k) and column names (k)."""

    t: np.ndarray
    data: np.ndarray
    columns: list

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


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


def solve_time_table(signals: dict) -> dict:
    """min / median / p90 / p99 / max of each timing field of ``solver_status`` (ms)."""
    if "solver_status" not in signals:
        return {}
    s = signals["solver_status"]
    table = {}
    for name in ("linearize_ms", "condense_ms", "qp_ms", "total_ms", "qp_iterations"):
        v = s.col(name)[1:]  # the first sample precedes the first solve
        if v.size == 0:
            continue
        table[name] = {"min": float(np.min(v)), "median": float(np.median(v)),
                       "p90": float(np.percentile(v, 90)), "p99": float(np.percentile(v, 99)),
                       "max": float(np.max(v))}
    return table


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
    r = scenario.robot
    thrust = signals["thrust"].data
    at_limit = np.any((thrust <= r.thrust_min + 1e-3) | (thrust >= r.thrust_max - 1e-3), axis=1)
    m["thrust_saturated_fraction"] = float(np.mean(at_limit))
    if "solver_status" in signals:
        s = signals["solver_status"]
        total = s.col("total_ms")[1:]
        m["solve_ms_median"] = float(np.median(total)) if total.size else float("nan")
        m["solve_ms_p99"] = float(np.percentile(total, 99)) if total.size else float("nan")
        m["qp_failures"] = int(s.col("failures")[-1])
        m["controller_steps"] = int(total.size)
        cmd = signals["command"]
        n = min(len(cmd.t), len(s.t))
        # thrusts at the controller samples, for the (possibly thrust-dependent) rate bounds
        thrust_at = np.array([np.interp(cmd.t[:n], signals["thrust"].t, thrust[:, i])
                              for i in range(6)]).T
        lo, hi = r.thrust_rate_bounds(thrust_at)
        at_rate = np.any((cmd.data[:n] <= lo + 1e-3) | (cmd.data[:n] >= hi - 1e-3), axis=1)
        m["rate_saturated_fraction"] = float(np.mean(at_rate))
    else:
        m.update(solve_ms_median=float("nan"), solve_ms_p99=float("nan"), qp_failures=0,
                 rate_saturated_fraction=0.0)
    st = signals["state"]
    m["tracking_error_max"] = float(np.max(np.linalg.norm(
        st.data[:, 0:3] - signals["reference"].data[:len(st.t), REF.p], axis=1)))
    return m


