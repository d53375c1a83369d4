"""Every applied RTI step is the exact solution of its QP.

QPs are recorded from closed-loop runs (the free-flight pulse, the saturated cell
mbar = 0.1 m with zeta = 1.5, the wall impact with the sensors and with perfect
information) through ``RtiSolver.qp_observer`` and each solution is checked against an
independent computation: the active set of the applied solution is taken as a guess,
the equality-constrained least-squares problem on it is solved by a null-space method
(SVD, scipy), its KKT multipliers are found by non-negative least squares, and the
applied du_0 must agree with that verified exact solution to 1e-3 relative plus
1e-6 N/s.  A wrong active set shows up as a stationarity residual that NNLS cannot
remove, a wrong point on the right face as a du_0 mismatch.  The solver works on the
multiple-shooting form (:mod:`apc_drake.nmpc.qp`); the checks work on the condensed form
``||M du + c||^2`` of the same QP, a different formulation with its own linear algebra.

Beyond cond(M) = 1e8 (the wall impact: up to 6e11) double precision cannot decide that
check, so those QPs are checked in 40-digit arithmetic (mpmath): the subproblem on the
applied active set solved by its normal equations, its multipliers, their signs.
"""

import itertools

import mpmath
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from apc_drake.config import load_scenario
from apc_drake.control.blocks import nmpc_systems
from apc_drake.nmpc import active_set, condensing
from apc_drake.nmpc import qp as qp_module
from apc_drake.nmpc.qp import MultipleShootingQpSolver, QpStatus
from apc_drake.scenarios import build
from apc_drake.scenarios.run import run
from conftest import ROOT

N, NU, H_INT = 15, 6, 0.1
A_T = H_INT * np.kron(np.tril(np.ones((N, N))), np.eye(NU))
A_ALL = np.vstack([A_T, np.eye(N * NU)])


def independent_solution(M, c, lo, hi, du):
    """(exact solution on the active set of ``du``, its KKT residual, scale)."""
    Ax = A_ALL @ du
    tol = 1e-7 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    assert np.all(Ax >= lo - tol) and np.all(Ax <= hi + tol), "the solution violates a bound"
    upper = np.abs(Ax - hi) <= tol
    lower = np.abs(Ax - lo) <= tol
    rows = np.flatnonzero(upper | lower)
    if rows.size == 0:
        x = np.linalg.lstsq(M, -c, rcond=None)[0]
        return x, 0.0, 1.0
    side = np.where(upper[rows], 1.0, -1.0)
    Aa = A_ALL[rows]
    b = np.where(upper[rows], hi[rows], lo[rows])
    x_p = np.linalg.lstsq(Aa, b, rcond=None)[0]
    Z = scipy.linalg.null_space(Aa)
    y = np.linalg.lstsq(M @ Z, -(M @ x_p + c), rcond=None)[0]
    x = x_p + Z @ y
    grad = M.T @ (M @ x + c)               # H x + g
    # stationarity grad + sum_i side_i mu_i a_i = 0 with mu >= 0
    mu, residual = scipy.optimize.nnls((side[:, None] * Aa).T, -grad)
    scale = np.linalg.norm(M.T @ c) + np.linalg.norm(M.T @ (M @ x))
    return x, residual, scale


def _active_rows(du, lo, hi):
    Ax = A_ALL @ du
    tol = 1e-7 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    assert np.all(Ax >= lo - tol) and np.all(Ax <= hi + tol), "the solution violates a bound"
    upper = np.abs(Ax - hi) <= tol
    rows = np.flatnonzero(upper | (np.abs(Ax - lo) <= tol))
    return rows, np.where(upper[rows], 1.0, -1.0), np.where(upper[rows], hi[rows], lo[rows])


def multiprecision_solution(M, c, lo, hi, du, digits: int = 40):
    """(exact solution on the active set of ``du``, its multipliers times their sides,
    relative stationarity residual), computed in ``digits``-digit arithmetic: the
    subproblem ``min ||M (x_p + Z y) + c||`` over ``y`` by its normal equations (whose
    condition number, cond(M)^2 up to 1e24 here, 40 digits absorb), then the multipliers
    from ``A_a' lambda = -grad``.  ``x_p`` and the null-space basis ``Z`` are doubles."""
    rows, side, b = _active_rows(du, lo, hi)
    Aa = A_ALL[rows]
    x_p = np.linalg.lstsq(Aa, b, rcond=None)[0]
    Z = scipy.linalg.null_space(Aa)
    with mpmath.workdps(digits):
        mpf = np.vectorize(mpmath.mpf, otypes=[object])
        Mm, cm, Zm, Am = mpf(M), mpf(c), mpf(Z), mpf(Aa)
        B = Mm @ Zm
        f = Mm @ mpf(x_p) + cm
        y = mpmath.lu_solve(mpmath.matrix((B.T @ B).tolist()),
                            mpmath.matrix((-(B.T @ f)).tolist()))
        x = mpf(x_p) + Zm @ np.array(list(y), dtype=object)
        grad = Mm.T @ (Mm @ x + cm)                           # H x + g
        lam = mpmath.lu_solve(mpmath.matrix((Am @ Am.T).tolist()),
                              mpmath.matrix((-(Am @ grad)).tolist()))
        lam = np.array(list(lam), dtype=object)
        res = grad + Am.T @ lam
        relative = float(mpmath.sqrt(np.dot(res, res)) / mpmath.sqrt(np.dot(grad, grad)))
        return (np.array([float(v) for v in x]), np.array([float(v) for v in lam]) * side,
                relative)


def _check(q):
    """Check the applied solution of the recorded QP ``q`` (asserts); returns (whether a
    bound is active, whether cond(M) > 1e8 so that the 40-digit reference was used)."""
    lo = np.r_[q["lo_t"], q["lo_u"]]
    hi = np.r_[q["hi_t"], q["hi_u"]]
    s = np.linalg.svd(q["M"], compute_uv=False)
    ill_conditioned = bool(s[0] > 1e8 * s[-1])
    if ill_conditioned:
        x, signed, relative = multiprecision_solution(q["M"], q["c"], lo, hi, q["du"])
        assert relative <= 1e-12, f"stationarity residual {relative:.3g} relative"
        assert signed.min() >= -1e-9 * np.abs(signed).max(), \
            f"multiplier of the wrong sign: {signed.min():.3g} (largest {np.abs(signed).max():.3g})"
    else:
        x, residual, scale = independent_solution(q["M"], q["c"], lo, hi, q["du"])
        assert residual <= 1e-6 * scale, f"KKT residual {residual:.3g} (scale {scale:.3g})"
    err = np.linalg.norm(q["du"][:NU] - x[:NU])
    assert err <= 1e-3 * np.linalg.norm(x[:NU]) + 1e-6, (err, np.linalg.norm(x[:NU]))
    active = bool(np.any(np.abs(A_ALL @ q["du"] - hi) <= 1e-7)
                  or np.any(np.abs(A_ALL @ q["du"] - lo) <= 1e-7))
    return active, ill_conditioned


RUNS = {
    "free_flight_pulse": ("free_flight_pulse.yaml",
                          "{estimation: perfect, simulation: {duration: 2.0}, "
                          "external_force: {start: 0.5, end: 2.0}}"),
    "saturated_cell": ("free_flight_pulse.yaml",
                       "{estimation: perfect, simulation: {duration: 2.5}, "
                       "external_force: {start: 0.5, end: 2.5}, impedance: {mass: [], "
                       "damping: [], stiffness: [], apparent_mass: 0.28, damping_ratio: 1.5}}"),
    # the shipped wall scenario (sensor chain): the first contact and its impact
    "wall_impact": ("wall_push.yaml", "{simulation: {duration: 2.2}}"),
    # the same with perfect information: the raw impact force, the hardest QPs seen
    # (cond(M) up to 6e11)
    "wall_impact_perfect": ("wall_push.yaml",
                            "{simulation: {duration: 2.2}, estimation: perfect}"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(RUNS))
def test_every_applied_step_is_the_exact_qp_solution(name, monkeypatch):
    path, override = RUNS[name]
    scenario = load_scenario(ROOT / "diagrams" / path, overrides=[override])
    seen = {"qps": 0, "checked": 0, "constrained": 0, "errors": [], "inaccurate": 0,
            "ill_conditioned": 0}

    def observe(q):
        seen["qps"] += 1
        if q["status"] == QpStatus.INACCURATE:
            seen["inaccurate"] += 1       # reported as such; counted below
            return
        try:
            assert q["du"] is not None and QpStatus(q["status"]).ok, QpStatus(q["status"])
            # every constrained QP, and every 5th unconstrained one
            if q["status"] != QpStatus.OK_UNCONSTRAINED or seen["qps"] % 5 == 0:
                active, ill_conditioned = _check(q)
                seen["constrained"] += active
                seen["ill_conditioned"] += ill_conditioned
                seen["checked"] += 1
        except AssertionError as exc:   # collected: raising inside Drake's loop hides it
            seen["errors"].append((seen["qps"], str(exc)))

    make = build.make_controller

    def make_observed(*args, **kwargs):
        controller = make(*args, **kwargs)
        nmpc_systems(controller)[0].controller.solver.qp_observer = observe
        return controller

    monkeypatch.setattr(build, "make_controller", make_observed)
    result = run(scenario, progress=False, plots=False)
    assert not seen["errors"], seen["errors"][:5]
    # every step reported accurate is exact, and none is inaccurate
    assert result.metrics["qp_failures"] == 0
    assert result.metrics["qp_inaccurate"] == seen["inaccurate"] == 0
    if name.startswith("wall"):
        # the point of these runs: QPs whose condensed form is beyond double
        # precision's reach were met
        assert seen["ill_conditioned"] >= 5, seen["ill_conditioned"]
    assert seen["qps"] >= result.metrics["controller_steps"] > 400
    if name != "free_flight_pulse":
        # the point of these runs: bounds are active on many steps
        assert seen["constrained"] > 20, seen["constrained"]


NZ = 4
"""States besides the six thrusts in the random QPs below."""


def _random_lq(rng, growth=1.15, rho=1e-6):
    """A random QP of the multiple-shooting form (:mod:`apc_drake.nmpc.qp`): four states
    with an unstable mode (growing ``growth`` per interval) driven by six thrusts, which
    are integrated exactly from the inputs (states NZ .. NZ+5), as in the robot model."""
    nx = NZ + NU
    A = np.zeros((N, nx, nx))
    B = np.zeros((N, nx, NU))
    V = np.linalg.qr(rng.normal(size=(NZ, NZ)))[0]
    for k in range(N):
        lam = np.r_[growth, rng.uniform(0.5, 1.0, NZ - 1)]
        A[k, :NZ, :NZ] = V @ np.diag(lam) @ V.T + 0.01 * rng.normal(size=(NZ, NZ))
        A[k, :NZ, NZ:] = H_INT * rng.normal(size=(NZ, NU))
        A[k, NZ:, NZ:] = np.eye(NU)
        B[k, :NZ] = 0.5 * H_INT ** 2 * rng.normal(size=(NZ, NU))
        B[k, NZ:] = H_INT * np.eye(NU)
    gap = 0.01 * rng.normal(size=(N, nx))
    e0 = 0.1 * rng.normal(size=nx)
    m = 6
    Cw = rng.normal(size=(N + 1, m, nx)) * np.r_[30.0, 30.0, 10.0, 10.0, 1.0, 1.0][:, None]
    rw = rng.normal(size=(N + 1, m))
    U = rng.normal(size=(N, NU))
    return dict(A=A, B=B, gap=gap, e0=e0, Cw=Cw, rw=rw, U=U, rho=rho)


def _condensed(lq):
    """The condensed form (M, c) of ``lq``: ``||M du + c||^2`` is twice its cost, by the
    package's condensing kernel (the state deviations eliminated)."""
    A, B, Cw = lq["A"], lq["B"], lq["Cw"]
    nx, m, n = A.shape[1], Cw.shape[1], N * NU
    M = np.zeros(((N + 1) * m + n, n))
    M[(N + 1) * m:] = np.sqrt(lq["rho"]) * np.eye(n)
    c = np.zeros(M.shape[0])
    condensing.condense_into(A, B, lq["gap"], np.zeros((N + 1, nx)), lq["e0"], Cw, lq["rw"],
                             np.arange(m), np.ones(m), NU, np.empty((2, nx, n)),
                             np.empty((N + 1, nx)), M, c)
    c[(N + 1) * m:] = np.sqrt(lq["rho"]) * lq["U"].reshape(-1)
    return M, c


def _stage_form(lq):
    """The stage costs (Q, q) and the thrusts' free response ``cg`` of ``lq``, as the
    QP solver forms them for the compiled kernels."""
    nx = lq["A"].shape[1]
    Q, q = np.zeros((N + 1, nx, nx)), np.zeros((N + 1, nx))
    active_set.stage_costs(lq["Cw"], lq["rw"], Q, q)
    cg = np.zeros((N + 1, NU))
    active_set.free_thrust(lq["A"], lq["gap"], lq["e0"], NZ, NU, cg)
    return Q, q, cg


def _bounded_random_qp(seed, n_active=20):
    """A random unstable QP with about ``n_active`` bounds active at its optimum: its
    LQ data, condensed (M, c), bounds (lo_t, hi_t, lo_u, hi_u), stacked (lo, hi) and
    stage form (Q, q, cg)."""
    rng = np.random.default_rng(seed)
    lq = _random_lq(rng)
    M, c = _condensed(lq)
    bounds = _bounds(rng, M, c, n_active)
    lo, hi = np.r_[bounds[0], bounds[2]], np.r_[bounds[1], bounds[3]]
    return lq, M, c, bounds, lo, hi, _stage_form(lq)


def _bounds(rng, M, c, n_active_target):
    """Bounds that cut off the unconstrained minimizer in about ``n_active_target``
    places: (lo_t, hi_t, lo_u, hi_u)."""
    n = N * NU
    x_free = np.linalg.lstsq(M, -c, rcond=None)[0]
    width = np.quantile(np.abs(x_free), 1.0 - n_active_target / n)
    thrust = A_T @ x_free
    return (np.minimum(thrust, 0.0) - 0.5, np.maximum(thrust, 0.0) * 0.8 + 0.5,
            -np.full(n, width), np.full(n, width))


def _solver(lq, max_iterations=500, **options):
    nx = lq["A"].shape[1]
    return MultipleShootingQpSolver(N, nx, NU, H_INT, NZ, lq["rho"], max_iterations, **options)


def _solve(solver, lq, bounds, working=()):
    return solver.solve(lq["A"], lq["B"], lq["gap"], lq["e0"], lq["Cw"], lq["rw"], lq["U"],
                        *bounds, working)


@pytest.mark.parametrize("seed", range(6))
def test_qp_solver_is_exact_on_random_unstable_qps(seed):
    rng = np.random.default_rng(seed)
    lq = _random_lq(rng)
    M, c = _condensed(lq)
    solver = _solver(lq)
    for n_active in (5, 20, 45):
        bounds = _bounds(rng, M, c, n_active)
        sol = _solve(solver, lq, bounds)
        assert sol.status == QpStatus.OK_CONSTRAINED, sol.status
        q = dict(M=M, c=c, lo_t=bounds[0], hi_t=bounds[1], lo_u=bounds[2], hi_u=bounds[3],
                 du=sol.du)
        active, _ = _check(q)
        assert active
        # the same QP hot-started with the first solve's working set: the exact point
        # again, from one subproblem
        again = _solve(solver, lq, bounds, sol.working)
        assert again.status == QpStatus.OK_CONSTRAINED and again.path == "hot_start"
        assert again.iterations == 0
        _check(dict(q, du=again.du))
    assert solver.stats["hot_start"] == 3


def test_qp_solver_statuses():
    rng = np.random.default_rng(7)
    lq = _random_lq(rng)
    M, c = _condensed(lq)
    solver = _solver(lq)
    lo_t, hi_t, lo_u, hi_u = _bounds(rng, M, c, 10)
    big = np.full(N * NU, 1e9)
    sol = _solve(solver, lq, (-big, big, -big, big))
    assert sol.status == QpStatus.OK_UNCONSTRAINED and sol.path == "unconstrained"
    np.testing.assert_allclose(sol.du, np.linalg.lstsq(M, -c, rcond=None)[0], rtol=1e-6,
                               atol=1e-9)
    assert 1.0 <= sol.cond < np.inf
    assert _solve(solver, lq, (lo_t, hi_t, hi_u + 1.0, hi_u)).status == QpStatus.INFEASIBLE
    bad = dict(lq, A=lq["A"].copy())
    bad["A"][3, 1, 2] = np.nan
    assert _solve(solver, bad, (lo_t, hi_t, lo_u, hi_u)).status == QpStatus.NON_FINITE
    # no input cost and an input that moves nothing the cost sees: singular stage Hessian
    flat = dict(lq, rho=0.0, Cw=np.zeros_like(lq["Cw"]))
    assert _solve(_solver(flat), flat, (lo_t, hi_t, lo_u, hi_u)).status == QpStatus.NOT_CONVEX


def test_a_capped_active_set_method_is_finished_from_osqps_working_set():
    """With the iteration cap at 1 the active-set method cannot finish; OSQP on the
    sparse MathematicalProgram suggests the working set, and the result is the exact
    solution again (checked independently); with OSQP's answer spoiled too, the step is
    reported inaccurate and its point satisfies every bound."""
    rng = np.random.default_rng(5)
    lq = _random_lq(rng)
    M, c = _condensed(lq)
    bounds = _bounds(rng, M, c, 20)
    capped = _solver(lq, max_iterations=1, ipm_iterations=0)     # the active set alone
    sol = _solve(capped, lq, bounds)
    assert sol.status == QpStatus.OK_CONSTRAINED and sol.path == "osqp", (sol.status, sol.path)
    assert capped.stats["osqp"] == 1
    _check(dict(M=M, c=c, lo_t=bounds[0], hi_t=bounds[1], lo_u=bounds[2], hi_u=bounds[3],
                du=sol.du))
    capped._program = qp_module.SparseProgram(N, lq["A"].shape[1], NU, NZ, H_INT)
    capped._program.solve = lambda *args: ()             # OSQP suggests nothing
    spoiled = _solve(capped, lq, bounds)
    assert spoiled.status == QpStatus.INACCURATE
    _active_rows(spoiled.du, np.r_[bounds[0], bounds[2]], np.r_[bounds[1], bounds[3]])


def test_a_rate_and_a_thrust_bound_of_one_stage_are_one_equation_each():
    """The working-set subproblem with, for one rotor, both bounds of a stage held (and a
    chain of them), against an independent null-space solution of the condensed
    subproblem; its multipliers against least squares on the stationarity conditions."""
    rng = np.random.default_rng(11)
    lq = _random_lq(rng)
    M, c = _condensed(lq)
    n = N * NU
    x_free = np.linalg.lstsq(M, -c, rcond=None)[0]
    lo = np.r_[A_T @ x_free, x_free] - 1.0
    hi = np.r_[A_T @ x_free, x_free] + 1.0
    wside = np.zeros(2 * n, np.int64)
    i = 2
    for k in (6, 7, 8):                       # rates of stages 6-8 and thrust of node 9
        wside[n + k * NU + i] = 1
    wside[8 * NU + i] = -1
    wside[n + 3 * NU + 4] = -1                # and a lone rate, a lone thrust
    wside[10 * NU + 1] = 1
    nx = lq["A"].shape[1]
    Q, q, cg = _stage_form(lq)
    wk = active_set._workspace(N, nx, NU)
    kind, val, origin, final = wk[:4]
    assert active_set.stage_equations(wside, lo, hi, N, NU, H_INT, kind, val, origin, final)
    assert kind[5, i] == active_set.THRUST          # the thrust bound moved back 3 stages
    ok, _ = active_set._subproblem(lq["A"], lq["B"], lq["gap"], lq["e0"], Q, q, lq["U"],
                                   lq["rho"], H_INT, NZ, cg, wk)
    assert ok
    du, gu = wk[7].reshape(-1), wk[8].reshape(-1)
    rows = np.flatnonzero(wside)
    Aa = A_ALL[rows]
    b = np.where(wside[rows] > 0, hi[rows], lo[rows])
    x_p = np.linalg.lstsq(Aa, b, rcond=None)[0]
    Z = scipy.linalg.null_space(Aa)
    x = x_p + Z @ np.linalg.lstsq(M @ Z, -(M @ x_p + c), rcond=None)[0]
    np.testing.assert_allclose(du, x, rtol=1e-7, atol=1e-8)
    # the gradient (adjoint) is half that of ||M du + c||^2
    np.testing.assert_allclose(gu, M.T @ (M @ du + c), rtol=1e-6, atol=1e-6 * np.abs(gu).max())
    lam = np.zeros(2 * n)
    worst, scale = active_set.multipliers(wk[8], kind, origin, final, wside, N, NU, H_INT, lam)
    assert worst <= 1e-8 * scale
    reference = np.linalg.lstsq(Aa.T, -gu, rcond=None)[0]
    np.testing.assert_allclose(lam[rows], reference, rtol=1e-7, atol=1e-9 * scale)
    # a third row on the same stage equation is dependent
    wside[7 * NU + i] = 1
    assert not active_set.stage_equations(wside, lo, hi, N, NU, H_INT, kind, val, origin,
                                          final)


WALL_QPS = ROOT / "tests" / "data" / "wall_impact_qps.npz"
"""QPs recorded (``RtiSolver.qp_observer``) at the shipped wall push's first impact, in
their multiple-shooting form and condensed (``M``, ``c``):

* ``sensors``: with the sensor chain, the QP of largest cond(M);
* ``perfect``: with perfect information, the QP of largest cond(M);
* ``longest``: with perfect information, the QP that took the active-set method the
  most iterations (the working set of the step before is almost all wrong there);

with each, ``*_optimum``: its exact solution, from :func:`multiprecision_solution` on
the active set of this solver's answer, where every multiplier came out positive (so it
is the optimum: the KKT conditions are sufficient for a convex QP), and ``*_working``
the hot start the step had."""
WALL_QP_COND = {"sensors": 1e9, "perfect": 1e11, "longest": 1e8}
LQ_KEYS = ("A", "B", "gap", "e0", "Cw", "rw", "U", "lo_t", "hi_t", "lo_u", "hi_u")


@pytest.mark.parametrize("tag", list(WALL_QP_COND))
def test_wall_impact_qps_are_solved_exactly(tag):
    data = np.load(WALL_QPS)
    q = {k: data[f"{tag}_{k}"] for k in LQ_KEYS + ("M", "c")}
    optimum = data[f"{tag}_optimum"]
    s = np.linalg.svd(q["M"], compute_uv=False)
    assert s[0] > WALL_QP_COND[tag] * s[-1]          # beyond double precision's reach
    nx = q["A"].shape[1]
    # as the controller solves it (PAC's held force and impedance states, 19..27,
    # eliminated) and with every state kept
    solvers = [MultipleShootingQpSolver(N, nx, NU, H_INT, 13, float(data["rho"]),
                                        exogenous=exogenous)
               for exogenous in (range(19, 28), ())]
    working = tuple(map(tuple, data[f"{tag}_working"]))
    bounds = (q["lo_t"], q["hi_t"], q["lo_u"], q["hi_u"])
    for solver, hot in itertools.product(solvers, ((), working)):
        sol = solver.solve(*(q[k] for k in LQ_KEYS[:7]), *bounds, hot)
        assert sol.status == QpStatus.OK_CONSTRAINED, sol.status
        # the applied du_0 is the optimum's (measured: within ... relative), and so is
        # the rest
        np.testing.assert_allclose(sol.du[:NU], optimum[:NU], rtol=1e-6, atol=1e-8)
        assert np.linalg.norm(sol.du - optimum) <= 1e-6 * np.linalg.norm(optimum)
        assert sol.cond < 1e8                           # the stage Hessians
    # independently of the stored optimum: the 40-digit solution on the applied active
    # set has every multiplier of the right sign
    lo, hi = np.r_[q["lo_t"], q["lo_u"]], np.r_[q["hi_t"], q["hi_u"]]
    x, signed, relative = multiprecision_solution(q["M"], q["c"], lo, hi, sol.du)
    assert relative <= 1e-12
    assert signed.min() > 0.0, signed.min()
    np.testing.assert_allclose(sol.du[:NU], x[:NU], rtol=1e-6, atol=1e-8)


def test_a_hot_start_one_bound_short_of_the_optimum_finds_it_in_few_iterations():
    """From a hot start that is the optimum's working set less one bound (every third
    bound of each recorded wall QP in turn), the method reaches the stored optimum, and
    in few iterations: it starts where the hot start's bounds are tight and from those
    bounds alone (active_set.solve_step).  Measured: 474 iterations over the 64 starts;
    901 when every bound tight at the start went into the working set as well.  (The
    interior-point stage off: it is the active-set method's start that is tested.)"""
    data = np.load(WALL_QPS)
    total = starts = 0
    for tag in WALL_QP_COND:
        q = {k: data[f"{tag}_{k}"] for k in LQ_KEYS}
        optimum = data[f"{tag}_optimum"]
        solver = MultipleShootingQpSolver(N, q["A"].shape[1], NU, H_INT, 13,
                                          float(data["rho"]), exogenous=range(19, 28),
                                          ipm_iterations=0)
        args = [q[k] for k in LQ_KEYS]
        working = list(solver.solve(*args, tuple(map(tuple, data[f"{tag}_working"]))).working)
        for j in range(0, len(working), 3):
            sol = solver.solve(*args, tuple(working[:j] + working[j + 1:]))
            assert sol.status == QpStatus.OK_CONSTRAINED, sol.status
            np.testing.assert_allclose(sol.du[:NU], optimum[:NU], rtol=1e-6, atol=1e-8)
            total += sol.iterations
            starts += 1
    assert starts == 64
    assert total <= 650, total


@pytest.mark.parametrize("use_impedance, force_model, exogenous", [
    (True, "constant", range(19, 28)), (False, "constant", range(19, 22)),
    (True, "decaying", range(19, 28)), (True, "environment", range(19, 22))])
def test_the_states_the_inputs_never_reach_are_found_from_the_model(use_impedance, force_model,
                                                                    exogenous):
    """The eliminated states: no input enters them and nothing an input reaches does, in
    the generated Jacobians' structure and in a linearization's numbers (the force the
    ``environment`` model predicts follows the tool, so only its unused force state
    stays out of reach)."""
    from apc_drake.config import NmpcConfig, RobotConfig
    from apc_drake.nmpc.ocp import OcpModel
    ocp = OcpModel(RobotConfig(), NmpcConfig(force_model=force_model), None, use_impedance)
    si = ocp.exogenous_states()
    assert list(si) == list(exogenous)
    ci = np.setdiff1d(np.arange(ocp.nx), si)
    rng = np.random.default_rng(3)
    Xs = np.zeros((ocp.N, ocp.nx))
    Xs[:, 2] = 1.0
    Xs[:, 6] = 1.0
    Xs[:, 13:19] = 6.0
    Xs += 0.05 * rng.standard_normal(Xs.shape)
    _, A, B = ocp.step_and_jacobians(Xs, rng.standard_normal((ocp.N, NU)))
    assert not B[:, si, :].any()
    assert not A[:, si][:, :, ci].any()
    if force_model == "environment":
        return      # away from the surface its force (and so chi) does not move here
    # the controllable part is really reached: every one of its states from some input
    reach = np.abs(B[0][ci]).sum(axis=1) > 0
    for _ in range(ocp.nx):
        reach |= (np.abs(A[0][np.ix_(ci, ci)]) @ reach) > 0
    assert reach.all()


def test_eliminating_the_exogenous_states_keeps_the_solution():
    """The reduced QP and the full one give the same inputs (random data with PAC's
    structure), and eliminating a state an input reaches is refused."""
    data = np.load(WALL_QPS)
    q = {k: data[f"sensors_{k}"] for k in LQ_KEYS}
    rng = np.random.default_rng(5)
    q["e0"] = q["e0"] + 0.1 * rng.standard_normal(q["e0"].shape)
    full = MultipleShootingQpSolver(N, 28, NU, H_INT, 13, float(data["rho"]))
    reduced = MultipleShootingQpSolver(N, 28, NU, H_INT, 13, float(data["rho"]),
                                       exogenous=range(19, 28))
    inf = np.full(N * NU, np.inf)
    for bounds in ((q["lo_t"], q["hi_t"], q["lo_u"], q["hi_u"]), (-inf, inf, -inf, inf)):
        a = full.solve(*(q[k] for k in LQ_KEYS[:7]), *bounds)
        b = reduced.solve(*(q[k] for k in LQ_KEYS[:7]), *bounds)
        assert a.status == b.status and a.status.ok
        np.testing.assert_allclose(b.du, a.du, rtol=1e-7, atol=1e-7 * np.abs(a.du).max())
        assert b.cond == pytest.approx(a.cond, rel=1e-6)
    with pytest.raises(ValueError, match="thrusts"):
        MultipleShootingQpSolver(N, 28, NU, H_INT, 13, 1e-6, exogenous=[13, 20])
    with pytest.raises(ValueError, match="exogenous"):
        MultipleShootingQpSolver(N, 28, NU, H_INT, 13, 1e-6, exogenous=[28])


# ------------------------------------------------------------- the interior-point stage
def test_the_interior_point_method_converges_to_the_exact_solution():
    """Run to convergence (no early stop), the interior-point method's iterate is the
    exact solution (the active-set method's, itself checked independently) and the
    working set it suggests is that solution's, on random unstable QPs."""
    from apc_drake.nmpc import interior
    for seed in range(3):
        rng = np.random.default_rng(seed)
        lq = _random_lq(rng)
        M, c = _condensed(lq)
        exact_solver = _solver(lq, ipm_iterations=0)
        nx = lq["A"].shape[1]
        Q, q, _ = _stage_form(lq)
        for n_active in (5, 45):
            bounds = _bounds(rng, M, c, n_active)
            exact = _solve(exact_solver, lq, bounds)
            _check(dict(M=M, c=c, lo_t=bounds[0], hi_t=bounds[1], lo_u=bounds[2],
                        hi_u=bounds[3], du=exact.du))
            lo, hi = np.r_[bounds[0], bounds[2]], np.r_[bounds[1], bounds[3]]
            du, side = np.zeros(N * NU), np.zeros(2 * N * NU, np.int64)
            status, its = interior.solve(lq["A"], lq["B"], lq["gap"], lq["e0"], Q, q, lq["U"],
                                         lq["rho"], H_INT, NZ, lo, hi, np.zeros(N * NU), 40,
                                         1e-10, du, side, interior.workspace(N, nx, NU),
                                         np.inf)
            assert status == interior.IPM_CONVERGED and its < 40, (status, its)
            np.testing.assert_allclose(du, exact.du, rtol=0, atol=1e-6 * np.abs(exact.du).max())
            expected = np.zeros(2 * N * NU, np.int64)
            for row, s in exact.working:
                expected[row] = s
            np.testing.assert_array_equal(side, expected)


def test_a_deadline_foresees_the_first_iteration_of_either_method():
    """Both methods stop when one more iteration, as long as the longest so far, would
    end past the deadline; before their first iteration that is the estimate
    ``longest0`` (the timed unconstrained solve, in the QP).  A deadline 10 s away with
    an estimate of 20 s stops each at once, with no iteration; with no estimate each
    iterates.  (Decided by the estimate, not by timing the machine.)"""
    import time
    from apc_drake.nmpc import interior
    lq, _, _, _, lo, hi, (Q, q, cg) = _bounded_random_qp(3)
    nx = lq["A"].shape[1]
    args = (lq["A"], lq["B"], lq["gap"], lq["e0"], Q, q, lq["U"], lq["rho"], H_INT, NZ)
    n = N * NU
    x0, ok = active_set.feasible_point(np.zeros(n), lo, hi, N, NU, H_INT)
    assert ok
    for estimate, stops in ((20.0, True), (0.0, False)):
        deadline = time.monotonic() + 10.0
        du, side = np.zeros(n), np.zeros(2 * n, np.int64)
        status, its = interior.solve(*args, lo, hi, np.zeros(n), 40, 1e-10, du, side,
                                     interior.workspace(N, nx, NU), deadline, estimate)
        assert (status == interior.IPM_DEADLINE and its == 0) is stops, (status, its)
        assert stops or its > 0
        status, its, _, _ = active_set.solve(*args, cg, lo, hi, x0, np.zeros(2 * n, np.int64),
                                             500, 1e-8, 1e-9, 1e-6, du,
                                             active_set._workspace(N, nx, NU), deadline,
                                             estimate)
        assert (status == active_set.STATUS_DEADLINE and its == 0) is stops, (status, its)
        assert stops or its > 0
        if stops:
            np.testing.assert_array_equal(du, x0)     # the start it was given, unchanged


@pytest.mark.parametrize("with_deadline", [True, False])
def test_the_qp_hands_its_timed_unconstrained_solve_to_both_methods(monkeypatch,
                                                                    with_deadline):
    """``solve_step`` times its unconstrained solve when it has a deadline and gives that
    time, through ``_interior_guess`` and ``_from_start``, to the interior-point method
    and to the active-set method as their estimate of one iteration (``longest0``);
    without a deadline its own body reads no clock and gives 0.  Run as Python
    (``py_func``, down to those two) with a clock that advances 0.25 s per reading and
    spies on every hop; the two methods still run compiled.  The clock's two readings
    must enclose the unconstrained solve (``_subproblem``), and the QP (no hot start,
    bounds active) goes through both methods to the compiled function's solution, which
    is exact."""
    import time
    from apc_drake.nmpc import interior
    lq, M, c, (lo_t, hi_t, lo_u, hi_u), lo, hi, (Q, q, cg) = _bounded_random_qp(5)
    nx = lq["A"].shape[1]
    n = N * NU
    deadline = time.monotonic() + 1e3 if with_deadline else np.inf   # far: nothing stops

    def solve_step(function):
        du, side = np.zeros(n), np.zeros(2 * n, np.int64)
        status, path, _, _, _ = function(
            lq["A"], lq["B"], lq["gap"], lq["e0"], Q, q, lq["U"], lq["rho"], H_INT, NZ, cg,
            lo, hi, np.zeros(2 * n, np.int64), 500, 1e-8, 1e-9, 1e-6, du, side, deadline,
            active_set._workspace(N, nx, NU), 14, interior.workspace(N, nx, NU))
        assert status == active_set.STATUS_CONVERGED and path == active_set.PATH_INTERIOR, \
            (status, path)
        return du

    # compiled first, so that no kernel is compiled while the module's names are patched
    du_compiled = solve_step(active_set.solve_step)
    events = []

    def clock():
        events.append(("clock", None))
        return 100.0 + 0.25 * sum(name == "clock" for name, _ in events)

    def spy(name, real, estimate=True):
        def wrapper(*args):
            events.append((name, args[-1] if estimate else None))   # longest0: last
            return real(*args)
        return wrapper

    monkeypatch.setattr(active_set, "monotonic", clock)
    monkeypatch.setattr(active_set, "_subproblem",
                        spy("unconstrained", active_set._subproblem, estimate=False))
    monkeypatch.setattr(active_set, "_interior_guess",
                        spy("interior stage", active_set._interior_guess.py_func))
    monkeypatch.setattr(interior, "solve", spy("interior method", interior.solve))
    monkeypatch.setattr(active_set, "_from_start",
                        spy("active-set stage", active_set._from_start.py_func))
    monkeypatch.setattr(active_set, "solve", spy("active-set method", active_set.solve))
    du = solve_step(active_set.solve_step.py_func)
    names = [name for name, _ in events]
    if with_deadline:
        assert names[:3] == ["clock", "unconstrained", "clock"], names
    assert names.count("clock") == (2 if with_deadline else 0), names
    expected = 0.25 if with_deadline else 0.0
    hops = [(name, value) for name, value in events if value is not None]
    assert {name for name, _ in hops} == {"interior stage", "interior method",
                                          "active-set stage", "active-set method"}, events
    assert all(value == expected for _, value in hops), hops
    np.testing.assert_array_equal(du, du_compiled)
    _check(dict(M=M, c=c, lo_t=lo_t, hi_t=hi_t, lo_u=lo_u, hi_u=hi_u, du=du))


def test_without_a_hot_start_the_interior_point_stage_leaves_the_active_set_one_step():
    """A constrained QP with no hot start goes through the interior-point stage; the
    working set it suggests leaves the active-set method one iteration (its subproblem
    and the check of its multipliers) on each of 18 random unstable QPs, where from the
    unconstrained solution alone the method took 1177 iterations in all (measured); the
    solutions are exact (checked independently)."""
    on_total = off_total = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        lq = _random_lq(rng)
        M, c = _condensed(lq)
        on, off = _solver(lq), _solver(lq, ipm_iterations=0)
        for n_active in (5, 20, 45):
            bounds = _bounds(rng, M, c, n_active)
            sol, alone = _solve(on, lq, bounds), _solve(off, lq, bounds)
            assert sol.status == QpStatus.OK_CONSTRAINED and sol.path == "interior"
            assert alone.status == QpStatus.OK_CONSTRAINED and alone.path == "active_set"
            _check(dict(M=M, c=c, lo_t=bounds[0], hi_t=bounds[1], lo_u=bounds[2],
                        hi_u=bounds[3], du=sol.du))
            np.testing.assert_allclose(sol.du, alone.du, rtol=0,
                                       atol=1e-8 * np.abs(alone.du).max())
            assert sol.iterations == 1, (seed, n_active, sol.iterations)
            on_total += sol.iterations
            off_total += alone.iterations
    assert off_total >= 20 * on_total, (on_total, off_total)
    assert on.stats["interior"] == 3 and on.stats["active_set"] == 0
    assert 3 <= on.stats["interior_iterations"] <= 3 * qp_module.IPM_ITERATIONS


def test_the_scenario_defaults_are_the_solvers_defaults():
    """``nmpc.qp_interior_iterations`` and ``nmpc.qp_max_iter`` default to the QP
    solver's own defaults (config.py does not import the solver)."""
    from apc_drake.config import NmpcConfig
    assert NmpcConfig().qp_interior_iterations == qp_module.IPM_ITERATIONS
    assert NmpcConfig().qp_max_iter == qp_module.MAX_ITERATIONS


def test_the_wall_impact_qps_without_hot_start_take_few_active_set_iterations():
    """The recorded wall-impact QPs solved cold: 149, 88 and 80 active-set iterations
    from the unconstrained solution (measured), a few from the interior-point stage's
    working set, to the same optimum."""
    data = np.load(WALL_QPS)
    for tag in WALL_QP_COND:
        q = {k: data[f"{tag}_{k}"] for k in LQ_KEYS}
        optimum = data[f"{tag}_optimum"]
        args = [q[k] for k in LQ_KEYS]
        its = {}
        for ipm in (0, qp_module.IPM_ITERATIONS):
            solver = MultipleShootingQpSolver(N, q["A"].shape[1], NU, H_INT, 13,
                                              float(data["rho"]), exogenous=range(19, 28),
                                              ipm_iterations=ipm)
            sol = solver.solve(*args)
            assert sol.status == QpStatus.OK_CONSTRAINED, sol.status
            np.testing.assert_allclose(sol.du[:NU], optimum[:NU], rtol=1e-6, atol=1e-8)
            its[ipm] = sol.iterations
        assert its[0] >= 50 and its[qp_module.IPM_ITERATIONS] <= 6, its
