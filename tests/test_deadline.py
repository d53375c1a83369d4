"""A deadline for every control step: the budget, the over-deadline count, the deadline
fallback (the shifted previous solution made feasible) and the solve time fed back as
control delay.  Wall-clock decisions are tested with an injected clock or budget, never
by timing the machine."""

import dataclasses as dc
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from apc_drake.config import ConfigError, NmpcConfig, RobotConfig, Scenario, load_scenario, validate
from apc_drake.hexarotor.allocation import RobotModel, hover_thrusts
from apc_drake.hexarotor.model import X
from apc_drake.nmpc.ocp import OcpModel, hover_reference
from apc_drake.nmpc import active_set
from apc_drake.nmpc.qp import MultipleShootingQpSolver, QpStatus
from apc_drake.nmpc.rti import (STATUS_DEADLINE_FALLBACK, STATUS_OK, NmpcController,
                                feasible_shift, shift)
from apc_drake.control.blocks import nmpc_systems
from apc_drake.scenarios.build import build_closed_loop
from apc_drake.scenarios.run import run

ROBOT = RobotConfig()
MODEL = RobotModel.from_config(ROBOT)
P_HOVER = np.array([0.4, 0.0, 1.0])
DIAGRAMS = Path(__file__).resolve().parents[1] / "diagrams"


class FakeClock:
    """A wall clock that advances by ``dt`` at every reading: each control step (two
    readings) then takes exactly ``dt``."""

    def __init__(self, dt: float):
        self.dt, self.t = float(dt), 0.0

    def __call__(self):
        self.t += self.dt
        return self.t


def hover_state(offset=(0.0, 0.0, 0.0), force=(0.0, 0.0, 0.0)):
    x = np.zeros(X.size)
    x[X.p] = P_HOVER + np.asarray(offset)
    x[X.q] = [1.0, 0.0, 0.0, 0.0]
    x[X.gamma] = hover_thrusts(ROBOT)
    x[X.f] = force
    return x


def controller(use_impedance=True, **nmpc):
    ocp = OcpModel(ROBOT, NmpcConfig(**nmpc), use_impedance=use_impedance)
    return NmpcController(ocp, 1.0 / ocp.nmpc.rate)


# ----------------------------------------------------------------------------- config
@pytest.mark.parametrize("budget", [0.0, -0.004, float("nan"), float("inf")])
def test_a_non_positive_budget_is_a_clear_error(budget):
    s = Scenario(controller="pac", nmpc=NmpcConfig(step_budget=budget))
    with pytest.raises(ConfigError, match=r"nmpc\.step_budget: must be finite") as e:
        validate(s)
    assert e.value.path == "nmpc.step_budget"


def test_budget_from_yaml_and_its_default():
    s = load_scenario(DIAGRAMS / "hover.yaml", overrides=["{nmpc: {step_budget: 0.002}}"])
    assert s.nmpc.step_budget == 0.002
    assert controller(step_budget=0.002).budget == 0.002
    assert controller().budget == pytest.approx(1.0 / 250.0)      # the control period


# ----------------------------------------------------------------------------- deadline
@pytest.mark.parametrize("step_time, over", [(0.003, False), (0.005, True)])
def test_a_step_is_over_its_deadline_exactly_when_it_takes_longer(step_time, over):
    ctl = controller(deadline_fallback=True)           # budget: the 4 ms period
    ctl.clock = FakeClock(step_time)
    m = ctl.initial_memory()
    refs = hover_reference(P_HOVER, ctl.ocp.N + 1)
    for _ in range(3):
        _, m, info = ctl.control(m, hover_state((0.02, 0.0, 0.0)), refs)
        assert info.over_budget is over and info.t_step == pytest.approx(step_time)
    assert m.deadline_fallbacks == (3 if over else 0)
    assert m.status == (STATUS_DEADLINE_FALLBACK if over else STATUS_OK)


def test_without_the_fallback_an_overrun_is_only_reported():
    ctl, ref_ctl = controller(), controller()
    ctl.clock = FakeClock(0.05)
    refs = hover_reference(P_HOVER, ctl.ocp.N + 1)
    m = m_ref = ctl.initial_memory()
    for _ in range(3):
        u, m, info = ctl.control(m, hover_state((0.02, 0.0, 0.0)), refs)
        u_ref, m_ref, _ = ref_ctl.control(m_ref, hover_state((0.02, 0.0, 0.0)), refs)
        assert info.over_budget and m.status == STATUS_OK
        np.testing.assert_array_equal(u, u_ref)
    assert m.deadline_fallbacks == 0


@pytest.mark.parametrize("use_impedance", [True, False], ids=["pac", "tracking"])
def test_the_deadline_fallback_is_the_shifted_previous_solution_made_feasible(use_impedance):
    """A step over its deadline applies the previous solution shifted by one period,
    clipped to the bounds and rolled out from the measured state: it satisfies the
    dynamics from x0 and every bound, and is not the late QP result."""
    on_time = controller(use_impedance)
    late = controller(use_impedance, deadline_fallback=True, step_budget=1e-3)
    late.clock = FakeClock(0.002)
    ocp = on_time.ocp
    refs = hover_reference(P_HOVER, ocp.N + 1)
    m = on_time.initial_memory()
    for _ in range(3):
        _, m, _ = on_time.control(m, hover_state((0.05, 0.0, 0.0), (-2.0, 0.0, 0.0)), refs)
    # the previous solution pushes the thrusts up as hard as allowed, and the rotors are
    # near their maximum: shifted as it is, it would leave the thrust bounds
    U = np.full_like(m.U, ROBOT.thrust_rate_limits[1])
    m = dc.replace(m, U=U)
    x = hover_state((0.06, 0.0, 0.0), (-2.0, 0.0, 0.0))
    x[X.gamma] = MODEL.thrust_max - np.linspace(0.2, 1.2, 6)
    u_late, m_late, _ = late.control(m, x, refs)
    u_qp, m_qp, _ = on_time.control(m, x, refs)
    assert m_late.status == STATUS_DEADLINE_FALLBACK and m_late.deadline_fallbacks == 1
    assert m_late.steps == m_qp.steps and m_late.failures == m_qp.failures == 0
    np.testing.assert_array_equal(m_late.chi, m_qp.chi)       # eq. 6e advances as always
    assert not np.allclose(u_late, u_qp)                       # the late result is discarded
    Xf, Uf = m_late.X, m_late.U
    # starts at the measured state (with chi_0 for PAC)
    np.testing.assert_allclose(Xf[0, :X.size], x, atol=1e-15)
    if use_impedance:
        np.testing.assert_array_equal(Xf[0, ocp.chi], m_qp.chi)
    # satisfies the prediction model, node by node
    np.testing.assert_allclose(Xf[1:], ocp.step(Xf[:-1], Uf), rtol=0, atol=1e-12)
    # and every bound (eq. 6f, 6g)
    lo, hi = ocp.rate_bounds(Xf[:-1, X.gamma])
    assert np.all(Uf >= lo - 1e-12) and np.all(Uf <= hi + 1e-12)
    assert np.all(Xf[:, X.gamma] >= MODEL.thrust_min - 1e-12)
    assert np.all(Xf[:, X.gamma] <= MODEL.thrust_max + 1e-12)
    # where the shifted solution is feasible it is kept; node 0 is clipped to the bound
    _, Ush = shift(ocp, m.X, m.U, on_time.period)
    np.testing.assert_allclose(Uf[0], (MODEL.thrust_max - x[X.gamma]) / ocp.h, rtol=1e-12)
    assert np.all(Uf <= Ush + 1e-12)
    free = np.all((Xf[:-1, X.gamma] + ocp.h * Ush <= MODEL.thrust_max)
                  & (Xf[:-1, X.gamma] + ocp.h * Ush >= MODEL.thrust_min), axis=1)
    np.testing.assert_array_equal(Uf[free], Ush[free])
    np.testing.assert_array_equal(u_late, np.clip(Uf[0], *ocp.rate_bounds(Xf[0, X.gamma])))


def test_the_first_step_over_its_deadline_holds_the_thrusts():
    ctl = controller(deadline_fallback=True, step_budget=1e-6)
    ctl.clock = FakeClock(1e-3)
    u, m, _ = ctl.control(ctl.initial_memory(), hover_state((0.05, 0.0, 0.0)),
                          hover_reference(P_HOVER, ctl.ocp.N + 1))
    np.testing.assert_array_equal(u, np.zeros(6))
    assert m.X is None and m.status == STATUS_DEADLINE_FALLBACK and m.steps == 1


def test_feasible_shift_of_a_feasible_solution_is_the_shift_from_its_own_start():
    ctl = controller()
    ocp = ctl.ocp
    refs = hover_reference(P_HOVER, ocp.N + 1)
    m = ctl.initial_memory()
    for _ in range(2):
        _, m, _ = ctl.control(m, hover_state((0.03, 0.0, 0.0)), refs)
    Xsh, Ush = shift(ocp, m.X, m.U, ctl.period)
    Xf, Uf = feasible_shift(ocp, m.X, m.U, ctl.period, Xsh[0])
    np.testing.assert_array_equal(Uf, Ush)
    # the shift interpolates between nodes, the roll-out integrates: close, not equal
    np.testing.assert_allclose(Xf, Xsh, atol=2e-3)


# ----------------------------------------------------------------------------- closed loop
def test_an_injected_budget_counts_every_step_and_applies_the_fallback():
    base = ["{simulation: {duration: 0.1}}"]
    s = load_scenario(DIAGRAMS / "free_flight_pulse.yaml", overrides=base + [
        "{nmpc: {step_budget: 1.0e-9, deadline_fallback: true}}"])
    r = run(s, progress=False)
    steps = r.metrics["controller_steps"]
    assert steps == 25
    assert r.metrics["steps_over_period"] == steps == r.metrics["deadline_fallbacks"]
    status = r.signals["solver_status"]
    assert np.all(status.col("status")[1:] == STATUS_DEADLINE_FALLBACK)
    # never a solution to shift, so zero rates, except where a constrained QP stopped at
    # its deadline (the real clock passes a 1 ns budget at once) gave its feasible point
    stopped = status.col("qp_status") == int(QpStatus.DEADLINE)
    t_first = status.t[np.argmax(stopped)] if stopped.any() else np.inf
    command = r.signals["command"]
    assert (command.t < t_first).any()
    assert np.all(command.data[command.t < t_first] == 0.0)
    relaxed = load_scenario(DIAGRAMS / "free_flight_pulse.yaml", overrides=base + [
        "{nmpc: {step_budget: 100.0, deadline_fallback: true}}"])
    r2 = run(relaxed, progress=False)
    assert r2.metrics["steps_over_period"] == 0 == r2.metrics["deadline_fallbacks"]
    assert r2.metrics["solve_ms_max"] >= r2.metrics["solve_ms_p99"] >= r2.metrics["solve_ms_median"] > 0
    assert np.any(r2.signals["command"].data != 0.0)
    assert 1.0 <= r2.metrics["qp_cond_max"] < 1e12


def _plant_commands(scenario, clock_dt=None, until=0.05):
    """The thrust-rate command the station receives at every plant step."""
    loop = build_closed_loop(scenario, log_signals=False)
    if clock_dt is not None:
        for system in nmpc_systems(loop.controller):
            system.controller.clock = FakeClock(clock_dt)
    sim = Simulator(loop.diagram)
    ctx = sim.get_mutable_context()
    station_ctx = loop.station.GetMyContextFromRoot(ctx)
    port = loop.station.GetInputPort("thrust_rate_command")
    thrusts, seen = [], []
    sim.Initialize()
    for k in range(1, int(round(until / 1e-3)) + 1):
        sim.AdvanceTo(k * 1e-3)
        seen.append(port.Eval(station_ctx).copy())
        thrusts.append(loop.station.GetOutputPort("thrust").Eval(station_ctx).copy())
    return np.array(seen), np.array(thrusts)


@pytest.mark.parametrize("controller_kind", ["pac", "sota"])
def test_solve_time_as_delay_is_what_the_plant_sees(controller_kind):
    """Each step taking 3 ms (injected clock) with ``solve_time_as_delay``: the plant gets
    every command 3 ms after its update, exactly as with a fixed 3 ms control delay,
    and not as without the option."""
    text = ("{controller: %s, simulation: {duration: 0.05}, reference: {waypoints: "
            "[[0, 0.4, 0, 1], [0.2, 0.45, 0, 1.02]]}}" % controller_kind)
    s = load_scenario(DIAGRAMS / "hover.yaml", overrides=[text])
    delayed = dc.replace(s, nmpc=dc.replace(s.nmpc, solve_time_as_delay=True))
    fixed = dc.replace(s, simulation=dc.replace(s.simulation, control_delay=0.003))
    seen_delayed, thrust_delayed = _plant_commands(delayed, clock_dt=0.003)
    seen_now, thrust_now = _plant_commands(s, clock_dt=0.003)
    _, thrust_fixed = _plant_commands(fixed)
    assert np.abs(seen_now).max() > 0.1                       # the controller acts
    # 1 and 2 ms after the first update (t = 0) the plant still holds the thrusts, at
    # 3 ms it gets that update's command, which it got at once without the option
    np.testing.assert_array_equal(seen_delayed[0], np.zeros(6))
    np.testing.assert_array_equal(seen_delayed[1], np.zeros(6))
    assert np.any(seen_now[0] != 0.0)
    np.testing.assert_array_equal(seen_delayed[2], seen_now[0])
    assert not np.allclose(thrust_delayed, thrust_now)
    np.testing.assert_allclose(thrust_delayed, thrust_fixed, rtol=0, atol=1e-9)


def _stage_hessian_cond(q, rho):
    """The largest 1-norm condition number of the stage Hessians rho I + B' P B of the
    unconstrained QP ``q`` (an observer record), by a Riccati recursion in NumPy."""
    A, B, Cw = q["A"], q["B"], q["Cw"]
    P = Cw[-1].T @ Cw[-1]
    worst = 1.0
    for k in range(A.shape[0] - 1, -1, -1):
        R = rho * np.eye(B.shape[2]) + B[k].T @ P @ B[k]
        S = B[k].T @ P @ A[k]
        P = Cw[k].T @ Cw[k] + A[k].T @ P @ A[k] - S.T @ np.linalg.solve(R, S)
        P = 0.5 * (P + P.T)
        worst = max(worst, np.linalg.cond(R, 1))
    return worst


def test_qp_cond_is_the_conditioning_of_the_stage_hessians():
    """``qp_cond`` against NumPy's 1-norm condition numbers of the stage Hessians of a
    free-flight step (unconstrained), and on the recorded wall-impact QPs, whose
    condensed least-squares matrix is conditioned beyond 1e10: the QP actually solved
    stays well conditioned."""
    from pathlib import Path

    from apc_drake.nmpc.qp import MultipleShootingQpSolver

    ctl = controller()
    captured = {}
    ctl.solver.qp_observer = lambda qp: captured.update(qp)
    _, m, _ = ctl.control(ctl.initial_memory(), hover_state((0.02, 0.0, 0.0)),
                          hover_reference(P_HOVER, ctl.ocp.N + 1))
    assert captured["path"] == "unconstrained"
    exact = _stage_hessian_cond(captured, ctl.ocp.nmpc.input_weight)
    assert m.qp_cond == pytest.approx(exact, rel=1e-6)
    data = np.load(Path(__file__).parent / "data" / "wall_impact_qps.npz")
    ocp = ctl.ocp
    solver = MultipleShootingQpSolver(ocp.N, ocp.nx, ocp.nu, ocp.h, 13, float(data["rho"]))
    keys = ("A", "B", "gap", "e0", "Cw", "rw", "U", "lo_t", "hi_t", "lo_u", "hi_u")
    for name in ("sensors", "perfect"):
        sol = solver.solve(*(data[f"{name}_{k}"] for k in keys))
        assert np.linalg.cond(data[f"{name}_M"]) > 1e10
        assert 1.0 <= sol.cond < 1e7, (name, sol.cond)


def test_a_qp_past_its_deadline_stops_with_a_point_within_every_bound():
    """The interior-point stage and the active-set method check the clock
    (``time.monotonic``) before each iteration: a deadline already past stops both at
    once with a feasible point, status DEADLINE; without a deadline the same QP is
    solved exactly (through the interior-point stage: no hot start)."""
    import time
    from apc_drake.nmpc.qp import QpStatus
    data = np.load(Path(__file__).parent / "data" / "wall_impact_qps.npz")
    keys = ("A", "B", "gap", "e0", "Cw", "rw", "U", "lo_t", "hi_t", "lo_u", "hi_u")
    q = [data[f"longest_{k}"] for k in keys]
    solver = MultipleShootingQpSolver(15, 28, 6, 0.1, 13, float(data["rho"]),
                                      exogenous=range(19, 28))
    late = solver.solve(*q, deadline=time.monotonic() - 1.0)
    assert late.status == QpStatus.DEADLINE and late.iterations == 0
    exact = solver.solve(*q)
    assert exact.status == QpStatus.OK_CONSTRAINED and exact.path == "interior"
    lo, hi = np.r_[q[7], q[9]], np.r_[q[8], q[10]]
    for sol in (late, exact):
        rows = np.empty(180)
        active_set.a_times(sol.du, 15, 6, 0.1, rows)
        assert (rows >= lo - 1e-8).all() and (rows <= hi + 1e-8).all()
    assert np.abs(late.du - exact.du).max() > 1e-3       # stopped early: not the optimum
    assert solver.stats["deadline"] == 1


def test_with_the_fallback_a_step_whose_qp_is_stopped_applies_its_point():
    """A budget too short for any active-set iteration: every constrained step's QP is
    stopped at its deadline and the step applies the stopped QP's point (counted), while
    unconstrained steps (no active-set iteration) end over the budget and apply the
    shifted previous solution."""
    ctl = controller(deadline_fallback=True, step_budget=1e-9)
    m = ctl.initial_memory()
    refs = hover_reference(P_HOVER, ctl.ocp.N + 1)
    qp_statuses = []
    for offset in (0.0, 0.0, 0.6, 0.6, 0.6):
        _, m, info = ctl.control(m, hover_state((offset, 0.0, 0.0)), refs)
        assert m.status == STATUS_DEADLINE_FALLBACK and info.over_budget
        qp_statuses.append(m.qp_status)
    # unconstrained steps have no active-set iteration to stop: over their (1 ns) budget
    # they apply the shifted previous solution (no QP status); the constrained ones stop
    assert qp_statuses == [-1] * 2 + [int(QpStatus.DEADLINE)] * 3
    assert m.deadline_fallbacks == 5 and m.inaccurate == 0 and m.failures == 0
    # the stopped QP's point was applied (within the rate bounds) and its working set is
    # the next step's hot start
    assert m.working and m.qp_status == int(QpStatus.DEADLINE)
    lo, hi = ctl.ocp.rate_bounds(m.X[0:1, X.gamma])
    assert np.all(m.command >= lo[0] - 1e-9) and np.all(m.command <= hi[0] + 1e-9)


@pytest.mark.parametrize("reserve", [-1e-4, float("nan"), float("inf")])
def test_a_bad_deadline_reserve_is_a_clear_error(reserve):
    s = Scenario(controller="pac", nmpc=NmpcConfig(deadline_reserve=reserve))
    with pytest.raises(ConfigError, match=r"nmpc\.deadline_reserve: must be finite") as e:
        validate(s)
    assert e.value.path == "nmpc.deadline_reserve"


@pytest.mark.parametrize("budget, reserve", [(None, 0.0006), (0.002, 0.0005), (0.003, 0.0)])
def test_the_qp_deadline_keeps_the_reserve_for_the_work_after_it(budget, reserve):
    """With the fallback, the QP is given the step's start plus the budget less the
    reserve (on the monotonic clock the QP kernels read); without it, no deadline."""
    import time

    for fallback in (True, False):
        ctl = controller(deadline_fallback=fallback, step_budget=budget,
                         deadline_reserve=reserve)
        seen = []
        step = ctl.solver.step

        def spy(*args, **kw):
            seen.append((args[-1] if len(args) == 6 else kw.get("deadline", np.inf),
                         time.monotonic()))
            return step(*args, **kw)

        ctl.solver.step = spy
        refs = hover_reference(P_HOVER, ctl.ocp.N + 1)
        t_before = time.monotonic()
        ctl.control(ctl.initial_memory(), hover_state((0.02, 0.0, 0.0)), refs)
        (deadline, t_call), = seen
        if not fallback:
            assert deadline == np.inf
            continue
        allowed = (budget or 1.0 / 250.0) - reserve
        # set at the step's start: after t_before, before the QP is called
        assert t_before + allowed <= deadline <= t_call + allowed
