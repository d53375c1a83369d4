"""Every applied RTI step is the exact solution of its QP.

QPs are recorded from closed-loop runs (the free-flight pulse, the saturated cell
mbar = 0.1 m with zeta = 1.5, the wall impact with the sensors and with perfect
information) through ``RtiSolver.qp_observer`` and each solution is checked against an
independent computation: the active set of the applied solution is taken as a guess,
the equality-constrained least-squares problem on it is solved by a null-space method
(SVD, scipy), its KKT multipliers are found by non-negative least squares, and the
applied du_0 must agree with that verified exact solution to 1e-3 relative plus
1e-6 N/s.  A wrong active set shows up as a stationarity residual that NNLS cannot
remove, a wrong point on the right face as a du_0 mismatch.

Beyond cond(M) = 1e8 (the wall impact: up to 6e11) double precision cannot decide that
check, so those QPs are checked in 40-digit arithmetic (mpmath): the subproblem on the
applied active set solved by its normal equations, its multipliers, their signs.
"""

import mpmath
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from apc_drake.config import load_scenario
from apc_drake.control.blocks import nmpc_systems
from apc_drake.nmpc import qp as qp_module
from apc_drake.nmpc.qp import QpStatus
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
    # every step reported accurate is exact, and none is inaccurate (where long double
    # is plain double, the wall impact's hardest QPs stay "inaccurate", and are counted)
    assert result.metrics["qp_failures"] == 0
    assert result.metrics["qp_inaccurate"] == seen["inaccurate"]
    if qp_module.EXTENDED or not name.startswith("wall"):
        assert seen["inaccurate"] == 0
    else:
        assert seen["inaccurate"] <= 0.01 * seen["qps"]
    if name.startswith("wall"):
        # the point of these runs: QPs beyond double precision's reach were met
        assert seen["ill_conditioned"] >= 5, seen["ill_conditioned"]
    assert seen["qps"] >= result.metrics["controller_steps"] > 400
    if name != "free_flight_pulse":
        # the point of these runs: bounds are active on many steps
        assert seen["constrained"] > 20, seen["constrained"]


def _random_qp(rng, n_active_target):
    """A condensed-QP-shaped problem with an ill-conditioned M (singular values
    spanning 1e-3 .. 1e4) whose unconstrained minimizer violates some bounds."""
    n = N * NU
    U, _ = np.linalg.qr(rng.normal(size=(2 * n, n)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    M = U @ np.diag(np.logspace(-3, 4, n)) @ V.T
    c = rng.normal(size=2 * n) * 10.0
    x_free = np.linalg.lstsq(M, -c, rcond=None)[0]
    width = np.quantile(np.abs(x_free), 1.0 - n_active_target / n)
    lo_u, hi_u = -np.full(n, width), np.full(n, width)
    thrust = A_T @ x_free
    lo_t = np.minimum(thrust, 0.0) - 0.5
    hi_t = np.maximum(thrust, 0.0) * 0.8 + 0.5
    return M, c, lo_t, hi_t, lo_u, hi_u


@pytest.mark.parametrize("seed", range(6))
def test_condensed_qp_solver_is_exact_on_random_ill_conditioned_qps(seed):
    rng = np.random.default_rng(seed)
    solver = CondensedQpSolver(N, NU, H_INT)
    for n_active in (5, 20, 45):
        M, c, lo_t, hi_t, lo_u, hi_u = _random_qp(rng, n_active)
        sol = solver.solve(M, c, lo_t, hi_t, lo_u, hi_u)
        assert sol.status == QpStatus.OK_CONSTRAINED, sol.status
        active, _ = _check(dict(M=M, c=c, lo_t=lo_t, hi_t=hi_t, lo_u=lo_u, hi_u=hi_u,
                                du=sol.du))
        assert active
        # a second solve of the same QP, hot-started with the first one's working set,
        # gives the exact point again without OSQP
        again = solver.solve(M, c, lo_t, hi_t, lo_u, hi_u, sol.working)
        assert again.status == QpStatus.OK_CONSTRAINED and again.iterations == 0
        _check(dict(M=M, c=c, lo_t=lo_t, hi_t=hi_t, lo_u=lo_u, hi_u=hi_u, du=again.du))
    assert solver.stats["hot_start"] >= 3


def test_condensed_qp_solver_statuses():
    rng = np.random.default_rng(7)
    solver = CondensedQpSolver(N, NU, H_INT)
    M, c, lo_t, hi_t, lo_u, hi_u = _random_qp(rng, 10)
    # unconstrained: bounds far away
    big = np.full(N * NU, 1e9)
    sol = solver.solve(M, c, -big, big, -big, big)
    assert sol.status == QpStatus.OK_UNCONSTRAINED
    # cond(M) = 1e7 here: 1e-5 relative is 100 times tighter than the 1e-3 required
    np.testing.assert_allclose(sol.du, np.linalg.lstsq(M, -c, rcond=None)[0], rtol=1e-5)
    # infeasible: crossed bounds
    assert solver.solve(M, c, lo_t, hi_t, hi_u + 1.0, hi_u).status == QpStatus.INFEASIBLE
    # non-finite data
    bad = M.copy()
    bad[3, 4] = np.nan
    assert solver.solve(bad, c, lo_t, hi_t, lo_u, hi_u).status == QpStatus.NON_FINITE
    # singular Hessian (a zero column: that input does not enter the cost)
    sing = M.copy()
    sing[:, 7] = 0.0
    assert solver.solve(sing, c, lo_t, hi_t, lo_u, hi_u).status == QpStatus.NOT_CONVEX


WALL_QPS = ROOT / "tests" / "data" / "wall_impact_qps.npz"
"""Four QPs recorded (``RtiSolver.qp_observer``) in wall runs, with their conditioning:

* ``sensors``, ``perfect``: the shipped wall push's first impact, at cond(M) = 1.2e10
  (with the sensors) and 3.3e11 (perfect information), where the held impact force
  makes the prediction's pitch mode grow 1e7-fold over the horizon;
* ``box``: a grid cell (K = 25 N/m, Q_q = 5e2, rotor lag 30 ms, delay 10 ms) at
  cond(M) = 2e8 with 84 of its 90 variables' bounds active, where the first step after
  dropping a thrust-rate bound crossed the same rate's other bound (both active-set
  methods used to exempt the whole row from the ratio test; the step then ended
  "inaccurate" with an objective of 2e10 against 1.03e4);
* ``dependent``: another grid cell (SoTA, K = 25 N/m, Q_q = 5e2, tip relaxation time
  20 ms, an 83 N impact) at cond(M) = 5e6, where a row the step did not move (a.p of
  rounding size) blocked it: the compiled method, refusing the dependent row, stalled
  at its 1000-iteration cap, and the stable method made its working set dependent;

with each, ``*_optimum``: its exact solution, from :func:`multiprecision_solution` on
the active set of this solver's answer, where every multiplier came out positive (so it
is the optimum: the KKT conditions are sufficient for a convex QP)."""
WALL_QP_COND = {"sensors": 1e10, "perfect": 1e11, "box": 1e8, "dependent": 1e6}


@pytest.mark.parametrize("tag", list(WALL_QP_COND))
def test_wall_impact_qps_are_solved_exactly(tag, monkeypatch):
    data = np.load(WALL_QPS)
    q = {k: data[f"{tag}_{k}"] for k in ("M", "c", "lo_t", "hi_t", "lo_u", "hi_u")}
    optimum = data[f"{tag}_optimum"]
    s = np.linalg.svd(q["M"], compute_uv=False)
    assert s[0] > WALL_QP_COND[tag] * s[-1]
    if not qp_module.EXTENDED:
        pytest.skip("np.longdouble is plain double on this platform")
    solver = CondensedQpSolver(N, NU, H_INT)
    sol = solver.solve(q["M"], q["c"], q["lo_t"], q["hi_t"], q["lo_u"], q["hi_u"])
    assert sol.status == QpStatus.OK_CONSTRAINED, sol.status
    # the applied du_0 is the optimum's (measured: within 6e-12 relative, 3e-10 on
    # Drake 1.58 / Python 3.13, where rounding takes another path), and so is the rest
    np.testing.assert_allclose(sol.du[:NU], optimum[:NU], rtol=1e-8, atol=1e-9)
    assert np.linalg.norm(sol.du - optimum) <= 1e-7 * np.linalg.norm(optimum)
    # independently of the stored optimum: the 40-digit solution on the applied active
    # set has every multiplier of the right sign
    lo, hi = np.r_[q["lo_t"], q["lo_u"]], np.r_[q["hi_t"], q["hi_u"]]
    x, signed, relative = multiprecision_solution(q["M"], q["c"], lo, hi, sol.du)
    assert relative <= 1e-12
    assert signed.min() > 0.0, signed.min()
    if tag != "perfect":
        return
    # the perfect-information QP: double precision alone cannot decide it ...
    monkeypatch.setattr(qp_module, "EXTENDED", False)
    plain = CondensedQpSolver(N, NU, H_INT)
    fallback = plain.solve(q["M"], q["c"], q["lo_t"], q["hi_t"], q["lo_u"], q["hi_u"])
    assert fallback.status == QpStatus.INACCURATE
    # ... and then applies the best feasible point met, not OSQP's point made feasible
    # (whose objective was 1e8-1e9 times the optimum on these QPs)
    _active_rows(fallback.du, lo, hi)                  # feasible
    objective = lambda v: float(np.sum(np.square(q["M"] @ v + q["c"])))  # noqa: E731
    assert objective(fallback.du) <= 1.01 * objective(optimum)


def test_a_drop_whose_step_crosses_the_bound_is_taken_back(monkeypatch):
    """The stable active-set method, told by a (rounding-like) wrong multiplier sign to
    drop a bound that binds, sees the step cross that bound, takes the drop back and
    still ends at the verified optimum, never at an infeasible point."""
    rng = np.random.default_rng(3)
    solver = CondensedQpSolver(N, NU, H_INT)
    M, c, lo_t, hi_t, lo_u, hi_u = _random_qp(rng, 20)
    sol = solver.solve(M, c, lo_t, hi_t, lo_u, hi_u)
    assert sol.status == QpStatus.OK_CONSTRAINED
    working = dict(sol.working)
    lo, hi = np.r_[lo_t, lo_u], np.r_[hi_t, hi_u]
    x_ref, signed, _ = multiprecision_solution(M, c, lo, hi, sol.du)
    rows, sides, _ = _active_rows(sol.du, lo, hi)
    binding = int(rows[int(np.argmax(signed))])        # the most strongly binding bound
    assert binding in working
    verified_eqp = solver._verified_eqp
    lies = []

    def lying(work, check_feasible=True, **kwargs):
        du, worst, verdict = verified_eqp(work, check_feasible, **kwargs)
        if not lies and not check_feasible and binding in work:
            lies.append(binding)
            return du, binding, qp_module._WRONG_SIGN     # the sign rounding could give
        return du, worst, verdict

    monkeypatch.setattr(solver, "_verified_eqp", lying)
    du, final_working, _, ok = solver._stable_active_set(sol.du.copy(), working)
    assert lies and solver.stats["not_dropped"] == 1
    assert ok and final_working == working
    np.testing.assert_allclose(du, x_ref, rtol=1e-6, atol=1e-6)   # cond(M) = 1e7 here
