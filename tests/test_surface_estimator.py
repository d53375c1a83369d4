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
