"""The contact-surface estimator against surfaces of known normal, position, stiffness
and damping: a hand-written Kelvin-Voigt surface driven by a prescribed tool motion in a
Drake diagram, then the closed-loop wall push."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from apc_drake.config import ConfigError, SurfaceEstimatorConfig, load_scenario
from apc_drake.sensing.surface import SURFACE_FIELDS, SurfaceEstimator, predicted_force
from conftest import ROOT

COL = {name: i for i, name in enumerate(SURFACE_FIELDS)}


class KelvinVoigtSurface(LeafSystem):
    """A tool moving as ``p(t) = p0 + n (s + delta(t))`` with
    ``delta(t) = depth(t) + amplitude sin(2 pi f t)`` against the plane ``n.p = s``
    (stiffness k, damping d): outputs the tool state (13) and the force on the tool
    ``-n max(0, k delta + d ddelta/dt)`` plus Gaussian noise (seeded per sample)."""

    def __init__(self, n, s, k, d, depth, amplitude, frequency, noise, p0=(0.0, 0.0, 1.0),
                 start=0.0):
        super().__init__()
        self.n = np.asarray(n, float) / np.linalg.norm(n)
        self.s, self.k, self.d = s, k, d
        self.depth, self.amplitude, self.frequency = depth, amplitude, frequency
        self.noise, self.start = noise, start
        # p0 has no component along n: the tool slides nowhere, it only presses
        p0 = np.asarray(p0, float)
        self.p0 = p0 - (self.n @ p0) * self.n
        self.DeclareVectorOutputPort("tool_state", 13, self._state)
        self.DeclareVectorOutputPort("force", 3, self._force)

    def delta(self, t):
        w = 2 * np.pi * self.frequency
        on = t >= self.start
        depth = self.depth(t) if callable(self.depth) else self.depth
        return (depth + on * self.amplitude * np.sin(w * t),
                on * self.amplitude * w * np.cos(w * t))

    def _state(self, context, output):
        t = context.get_time()
        delta, rate = self.delta(t)
        x = np.zeros(13)
        x[0:3] = self.p0 + self.n * (self.s + delta)
        x[3:6] = self.n * rate
        x[6] = 1.0
        output.SetFromVector(x)

    def _force(self, context, output):
        t = context.get_time()
        delta, rate = self.delta(t)
        phi = max(0.0, self.k * delta + self.d * rate) if delta > 0 else 0.0
        rng = np.random.default_rng(int(round(t * 1e6)))
        output.SetFromVector(-self.n * phi + rng.normal(0.0, self.noise, 3))


def _run(surface, config, duration, point=(0.0, 0.0, 0.0)):
    builder = DiagramBuilder()
    src = builder.AddSystem(surface)
    est = builder.AddSystem(SurfaceEstimator(config, np.asarray(point, float)))
    builder.Connect(src.GetOutputPort("tool_state"), est.GetInputPort("estimated_state"))
    builder.Connect(src.GetOutputPort("force"), est.GetInputPort("contact_force"))
    log = LogVectorOutput(est.GetOutputPort("surface"), builder, 1.0 / config.rate)
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.AdvanceTo(duration)
    data = log.FindLog(sim.get_context())
    return data.sample_times(), data.data().T


def _surface_point_error(row, n, s):
    return float(np.asarray(n) / np.linalg.norm(n) @ row[COL["point_x"]:COL["point_z"] + 1]) - s


def _converged_after(t, ok):
    """The first time after which ``ok`` holds to the end."""
    bad = np.nonzero(~ok)[0]
    return t[0] if bad.size == 0 else (t[bad[-1] + 1] if bad[-1] + 1 < len(t) else np.inf)


@pytest.mark.parametrize("case", [
    # stiffness, damping, surface offset (prior: 0), normal, FT noise
    dict(k=1.5e4, d=60.0, s=0.02, n=(1.0, 0.0, 0.0), noise=0.05),       # 2 cm off
    dict(k=4.0e4, d=120.0, s=-0.01, n=(1.0, 0.0, 0.0), noise=0.05),     # stiffer
    dict(k=5.0e3, d=20.0, s=0.0, n=(1.0, 0.0, 0.0), noise=0.05),        # softer
    dict(k=2.0e4, d=80.0, s=0.0, n=(np.cos(np.radians(10)), 0.0,
                                    np.sin(np.radians(10))), noise=0.05),  # tilted 10 deg
], ids=["2cm_off", "stiffer", "softer", "tilted_10deg"])
def test_the_estimate_converges_to_a_known_surface(case):
    config = SurfaceEstimatorConfig(enabled=True)
    k, d, s, n = case["k"], case["d"], case["s"], case["n"]
    # an 8 N static push plus a 1 Hz, +-5 N oscillation of the contact force
    depth = 8.0 / k
    amplitude = 5.0 / np.hypot(k, d * 2 * np.pi)
    surface = KelvinVoigtSurface(n, s, k, d, depth, amplitude, 1.0, case["noise"])
    t, z = _run(surface, config, 6.0)
    err_s = np.array([_surface_point_error(r, n, s) for r in z])
    err_k = np.abs(z[:, COL["k"]] - k) / k
    err_d = np.abs(z[:, COL["d"]] - d) / d
    n_hat = z[:, 0:3]
    err_n = np.degrees(np.arccos(np.clip(n_hat @ (np.asarray(n) / np.linalg.norm(n)), -1, 1)))
    ok = (np.abs(err_s) < 2e-4) & (err_k < 0.05) & (err_d < 0.2) & (err_n < 0.25)
    t_conv = _converged_after(t, ok)
    print(f"\n{case}: converged after {t_conv:.2f} s; final errors: offset "
          f"{1e6 * err_s[-1]:.1f} um, k {100 * err_k[-1]:.2f} %, d {100 * err_d[-1]:.2f} %, "
          f"normal {err_n[-1]:.3f} deg; std_offset {1e6 * z[-1, COL['std_offset']]:.1f} um")
    assert t_conv < 2.0, t_conv
    # the stated uncertainty covers the error
    assert abs(err_s[-1]) < 4 * z[-1, COL["std_offset"]] + 2e-5
    assert z[-1, COL["updates"]] > 100


def test_the_excitation_check_refuses_a_tool_at_rest():
    """A tool resting still in contact: the first sample anchors the fit, every later one
    repeats the same regressor and is refused; the estimate keeps its prior stiffness."""
    config = SurfaceEstimatorConfig(enabled=True)
    surface = KelvinVoigtSurface((1, 0, 0), 0.0, 1.0e4, 50.0, 1e-3, 0.0, 1.0, 0.0)
    t, z = _run(surface, config, 2.0)
    assert z[-1, COL["updates"]] == 1
    assert z[-1, COL["refused"]] >= 0.99 * len(t) - 3
    assert z[-1, COL["k"]] == pytest.approx(z[1, COL["k"]])
    # the same with motion: updates, and the stiffness found
    surface = KelvinVoigtSurface((1, 0, 0), 0.0, 1.0e4, 50.0, 1e-3, 5e-4, 1.0, 0.0)
    t, z = _run(surface, config, 2.0)
    assert z[-1, COL["updates"]] > 10
    assert z[-1, COL["k"]] == pytest.approx(1.0e4, rel=0.02)


def test_no_update_out_of_contact_and_a_predicted_contact_before_it_happens():
    config = SurfaceEstimatorConfig(enabled=True)
    # out of contact for 1 s, then pressing with motion
    surface = KelvinVoigtSurface((1, 0, 0), 0.01, 2.0e4, 80.0,
                                 lambda t: -5e-3 if t < 1.0 else 2.5e-4, 1e-4, 2.0, 0.05,
                                 start=1.0)
    t, z = _run(surface, config, 3.0)
    before = t < 1.0
    assert np.all(z[before, COL["updates"]] == 0) and np.all(z[before, COL["in_contact"]] == 0)
    final = z[-1]
    assert final[COL["point_x"]] == pytest.approx(0.01, abs=2e-4)
    # the model: no force short of the surface, a force as soon as it is reached
    assert np.all(predicted_force(final, [0.009, 0.0, 1.0], [0.1, 0, 0]) == 0.0)
    tip = np.array([0.0105, 0.0, 1.0])
    f = predicted_force(final, tip, np.zeros(3))
    n_hat = final[0:3]
    depth = n_hat @ (tip - final[COL["point_x"]:COL["point_z"] + 1])
    np.testing.assert_allclose(f, -n_hat * final[COL["k"]] * depth, rtol=1e-12)
    assert f[0] < -5.0


def test_non_finite_inputs_are_refused_and_the_config_is_checked():
    from apc_drake.sensing.surface import update

    config = SurfaceEstimatorConfig(enabled=True)
    est = SurfaceEstimator(config)
    z0 = est._initial()
    z = update(z0, np.full(3, np.nan), np.zeros(3), np.array([-5.0, 0, 0]), config,
               np.zeros(3), 0.004, est.P0)
    assert z[17] == 1 and np.array_equal(z[:16], z0[:16])
    for snippet, field in (("{surface_estimator: {normal: [0, 0, 0]}}",
                            "surface_estimator.normal"),
                           ("{surface_estimator: {forgetting_factor: 1.5}}",
                            "surface_estimator.forgetting_factor"),
                           ("{surface_estimator: {stiffness: 1.0e-300}}",
                            "surface_estimator.stiffness")):
        with pytest.raises(ConfigError, match=field):
            load_scenario(overrides=[snippet])


@pytest.mark.slow
@pytest.mark.parametrize("estimation", ["ukf"])       # "perfect" too, by hand (docs/results.md)
def test_on_the_wall_push_it_finds_the_wall(estimation, tmp_path):
    """The shipped wall push with the estimator on (logged only): the estimated surface
    point is the wall face (the tool tip's sphere touches it), the normal is +x_W, and
    the stiffness is the tip's (models/hexarotor.sdf: 2e4 N/m nominal)."""
    from apc_drake.scenarios.run import run

    s = load_scenario(ROOT / "diagrams" / "wall_push.yaml", overrides=[
        f"{{estimation: {estimation}, surface_estimator: {{enabled: true, point: [0.43, 0.0,"
        " 1.0]}, simulation: {duration: 5.0}}"])            # the prior 2 cm short
    result = run(s, progress=False)
    z = result.signals["surface_estimate"].data
    final = z[-1]
    print(f"\n{estimation}: point_x {final[COL['point_x']]:.5f} m, k {final[COL['k']]:.0f} N/m,"
          f" d {final[COL['d']]:.1f} N s/m, normal {np.round(final[0:3], 4)}, "
          f"{final[COL['updates']]:.0f} updates, {final[COL['refused']]:.0f} refused")
    assert final[COL["point_x"]] == pytest.approx(s.wall.face_x, abs=2e-3)
    assert final[0] > 0.995
    assert 5e3 < final[COL["k"]] < 6e4


def test_surface_metrics_against_the_true_wall():
    """The run metric of the estimate: offset error along the true (tilted) normal and
    the normal's angle, from a surface_estimate signal built by hand."""
    from apc_drake.analysis.metrics import surface_metrics
    from apc_drake.analysis.signals import Signal
    from apc_drake.config import Scenario, WallConfig, wall_normal

    s = Scenario(wall=WallConfig(enabled=True, face_x=0.5, tilt_deg=10.0))
    n = wall_normal(s.wall)
    t = np.array([0.0, 1.0, 2.0])
    rows = np.zeros((3, len(SURFACE_FIELDS)))
    rows[:, 0:3] = [1.0, 0.0, 0.0]                         # a vertical estimate
    pivot = np.array([0.5, 0.0, 1.0])
    for i, off in enumerate([0.01, 0.002, 0.0005]):
        rows[i, 3:6] = pivot + np.array([0.0, 0.3, 0.0]) + off * n  # on the face, off by off
    rows[:, COL["k"]] = 2e4
    m = surface_metrics(s, {"surface_estimate": Signal(t, rows, list(SURFACE_FIELDS))})
    assert m["surface_offset_error"] == pytest.approx(0.0005)
    assert m["surface_normal_error_deg"] == pytest.approx(10.0)
    assert m["surface_within_1mm_from"] == 2.0


def _pressed_with_a_lagging_position(seed=0, lag=0.05, frequency=5.0, duration=4.0):
    """The condition of the wall Monte Carlo's collapsed estimates, by hand: a tool that
    approaches the surface (k 2e4 N/m at x = 0.45 m) in free flight, then presses on it
    with 3 +- 2 N at ``frequency``, its estimated position ``lag`` behind the truth (a
    quarter period: the position regressor carries none of the force's variation, the
    velocity all of it; in sample 7 of the Monte Carlo the estimated position's
    correlation with the measured force was 0.08) with the UKF's noise.  Returns the
    ``surface`` rows of every update and the estimator state at the end."""
    from apc_drake.sensing.surface import judge, surface_from_state, update

    config = SurfaceEstimatorConfig(enabled=True)
    noise = (2e-4, 2e-3)
    est = SurfaceEstimator(config, np.array([0.45, 0.0, 0.0]), state_noise=noise)
    z = est._initial()[:-2]
    rng = np.random.default_rng(seed)
    k, d, face, dt = 2.0e4, 80.0, 0.45, est.period

    def truth(t):
        if t < 0.5:
            return -0.01 + 0.02 * t, 0.02                   # free, 1 cm short, 2 cm/s
        w = 2 * np.pi * frequency
        return 3.0 / k + 2.0 / k * np.sin(w * t), 2.0 / k * w * np.cos(w * t)

    rows = []
    for i in range(int(round(duration / dt))):
        t = i * dt
        delta, rate = truth(t)
        phi = max(0.0, k * delta + d * rate) if delta > 0 else 0.0
        f = np.array([-phi, 0.0, 0.0]) + rng.normal(0.0, 0.05, 3)
        lagged, lagged_rate = truth(t - lag)
        p = np.array([face + lagged + rng.normal(0.0, noise[0]), 0.0, 1.0])
        v = np.array([lagged_rate + rng.normal(0.0, noise[1]), 0.0, 0.0])
        z = judge(update(z, p, v, f, config, est.point, dt, est.P0, noise), config, noise)
        rows.append(surface_from_state(z))
    return np.array(rows)


def test_without_the_bound_a_fit_blind_to_position_collapses_and_is_refused(monkeypatch):
    """The collapse: with the surface free to go anywhere (the bound switched off), the
    fit of a push whose estimated position carries none of the force slides along
    ``k (n.p - s) = const`` to a soft surface far on the tool's side (the Monte Carlo's
    runs: 1 N/m and metres to kilometres); the guard marks those updates not
    credible."""
    from apc_drake.sensing import surface as surface_module

    monkeypatch.setattr(surface_module, "bound_offset", lambda z, *args, **kwargs: z)
    z = _pressed_with_a_lagging_position()
    contact = np.arange(len(z)) * 0.004 >= 0.6
    offset = z[:, COL["point_x"]] - 0.45
    k = z[:, COL["k"]]
    print(f"\nunbounded: smallest k {k[contact].min():.1f} N/m, farthest surface "
          f"{1e3 * offset[contact].min():.0f} mm, not credible at "
          f"{z[-1, COL['not_credible']]:.0f} updates")
    assert k[contact].min() < 100.0                  # collapsed from the tip's 2e4 N/m
    assert offset[contact].min() < -0.1              # the surface 10 cm+ before the face
    far = contact & (offset < -0.01)
    assert far.sum() > 10 and np.all(z[far, COL["credible"]] == 0.0)
    assert z[-1, COL["not_credible"]] >= far.sum()
    assert z[-1, COL["bounded"]] == 0


def test_the_bound_keeps_that_fit_at_the_wall_and_credible():
    """The same push with the bound: the surface stays where the tool's motion puts it
    (within 1 mm of the face), the stiffness above 1e3 N/m, the estimate credible at
    every update from 0.1 s after the first contact (the first updates in contact, with
    the prior's covariance, may be refused: at most 5), the bound applied (counted)."""
    z = _pressed_with_a_lagging_position()
    contact = np.arange(len(z)) * 0.004 >= 0.6
    offset = z[:, COL["point_x"]] - 0.45
    print(f"\nbounded: offset {1e3 * offset[contact].min():.2f} to "
          f"{1e3 * offset[contact].max():.2f} mm, k {z[contact, COL['k']].min():.0f} N/m or "
          f"more, bounded at {z[-1, COL['bounded']]:.0f} updates")
    assert np.all(np.abs(offset[contact]) < 1e-3)
    assert z[contact, COL["k"]].min() > 1e3
    assert np.all(z[contact, COL["credible"]] == 1.0) and z[-1, COL["not_credible"]] <= 5
    assert z[-1, COL["bounded"]] > 0


def test_the_guard_refuses_each_sign_of_a_collapsed_estimate():
    """:func:`credible` on the estimate of the Monte Carlo's sample 7 at 1.9 s (k at the
    1 N/m floor, the surface 11 m before the face, std_offset 1.7e4 m), on each of its
    three signs alone, and on a good estimate."""
    from apc_drake.sensing.surface import credible

    config = SurfaceEstimatorConfig(enabled=True)
    good = np.zeros(len(SURFACE_FIELDS))
    good[0:3] = [1.0, 0.0, 0.0]
    good[3:6] = [0.4473, 0.0, 1.0]
    good[COL["k"]], good[COL["d"]], good[COL["std_offset"]] = 2.0e4, 80.0, 1.8e-4
    bound = 0.4473 - 1e-3                           # the tool free 1 mm short of the face
    assert credible(good, bound, config)
    collapsed = good.copy()
    collapsed[3], collapsed[COL["k"]], collapsed[COL["std_offset"]] = -10.78, 1.0, 1.74e4
    assert not credible(collapsed, bound, config)
    for field, value in (("k", 1.0), ("std_offset", 2 * config.position_std),
                         ("point_x", bound - 1e-4), ("point_x", np.nan)):
        bad = good.copy()
        bad[COL[field]] = value
        assert not credible(bad, bound, config), field


def test_the_bound_moves_the_surface_along_equal_static_force_and_caps_the_stiffness():
    """:func:`bound_offset` on hand-made states: a soft surface far on the tool's side is
    moved to the bound with the static force at the tool kept; a move that would need a
    stiffness beyond the prior's upper 3 std stops there; out of contact only the offset
    moves; a surface within the bound is left alone."""
    from apc_drake.sensing import surface as sm

    config = SurfaceEstimatorConfig(enabled=True)
    est = SurfaceEstimator(config, np.array([0.45, 0.0, 0.0]))
    z0 = est._initial()[:sm._SIZE]
    z0[sm._FREE] = [0.455, 0.0, 1.0]                     # last free 5 mm past the prior
    z0[sm._FREE_STEP] = 0.0
    p = np.array([0.4555, 0.0, 1.0])                     # in contact, 0.5 mm further
    bound = sm.offset_bound(z0, config, 0.0)
    assert bound == pytest.approx(0.455 - config.contact_force / config.stiffness)

    def state(k, s):
        z = z0.copy()
        z[sm._THETA] = [k, 80.0, -k * (s - 0.45)]        # anchor at the prior point
        return z

    def offset(z):
        k, _, c = z[sm._THETA]
        return z[sm._ANCHOR][0] - c / k

    z = sm.bound_offset(state(2.0, -1.0), p, config, 0.0, keep_force=True)   # 2.91 N
    assert offset(z) == pytest.approx(bound)
    assert z[sm._THETA][0] * (p[0] - offset(z)) == pytest.approx(2.0 * (p[0] + 1.0))
    assert z[sm._BOUNDED] == 1
    z = sm.bound_offset(state(2.0e3, -1.0), p, config, 0.0, keep_force=True)  # 2.9e3 N
    assert offset(z) == pytest.approx(bound)
    assert z[sm._THETA][0] == pytest.approx(config.stiffness + 3 * config.stiffness_std)
    z = sm.bound_offset(state(2.0, -1.0), p, config, 0.0, keep_force=False)
    assert offset(z) == pytest.approx(bound) and z[sm._THETA][0] == 2.0
    # before any contact the prior is moved there whole: its offset keeps the prior std
    assert z[sm._ANCHOR][0] == pytest.approx(bound)
    z = sm.bound_offset(state(config.stiffness, 0.43), p, config, 0.0, keep_force=False)
    assert offset(z) == pytest.approx(bound)
    assert sm.surface_from_state(z)[COL["std_offset"]] == pytest.approx(config.position_std)
    z = state(2.0e4, 0.4552)
    np.testing.assert_array_equal(sm.bound_offset(z, p, config, 0.0, keep_force=True), z)
