"""Sensing: Butterworth against scipy, deadband, the UKF alone and in closed loop."""

import numpy as np
import pytest
import scipy.signal
from pydrake.systems.analysis import Simulator

from apc_drake.hexarotor.rotation import quat_exp, quat_log, quat_multiply, quat_to_rotation
from apc_drake.config import FtConfig, ImuConfig, MocapConfig, UkfConfig, load_scenario
from apc_drake.sensing.estimator import UkfEstimator
from apc_drake.sensing.ft import ForcePath, butterworth_state_space, deadband, make_butterworth
from apc_drake.sensing.ukf import Ukf, local, retract
from apc_drake.scenarios.run import run
from conftest import ROOT
from ukf_reference import ReferenceUkf, estimate, imu_step

FREE_FLIGHT = ROOT / "diagrams" / "free_flight_pulse.yaml"


def test_butterworth_frequency_response_matches_design():
    ft = FtConfig()
    A, B, C, D = butterworth_state_space(ft)
    b, a = scipy.signal.butter(2, 10.0, fs=ft.rate)
    freqs = np.array([0.5, 5.0, 10.0, 20.0, 100.0])
    z = np.exp(2j * np.pi * freqs / ft.rate)
    H_ss = np.array([(C @ np.linalg.solve(zi * np.eye(2) - A, B) + D)[0, 0] for zi in z])
    _, H_tf = scipy.signal.freqz(b, a, worN=freqs, fs=ft.rate)
    np.testing.assert_allclose(H_ss, H_tf, rtol=1e-9)
    gain_db = 20 * np.log10(np.abs(H_ss))
    assert abs(gain_db[2] + 3.0103) < 0.1      # -3 dB at the 10 Hz cut-off
    assert abs(gain_db[0]) < 0.01 and gain_db[4] < -25.0


def test_butterworth_block_step_matches_lfilter_sample_for_sample():
    ft = FtConfig()
    system = make_butterworth(ft, channels=3)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    u = np.array([1.0, -2.0, 0.5])
    system.get_input_port().FixValue(context, u)
    out = []
    for k in range(300):
        if k:
            simulator.AdvanceTo(k / ft.rate)  # output at sample k (update k not yet applied)
        out.append(system.get_output_port().Eval(context).copy())
    out = np.array(out)
    b, a = scipy.signal.butter(2, 10.0, fs=ft.rate)
    for i in range(3):
        expected = scipy.signal.lfilter(b, a, np.full(300, u[i]))
        np.testing.assert_allclose(out[:, i], expected, atol=1e-12)


def _deadband_curve(mode):
    xs = np.linspace(-1.0, 1.0, 2001)
    return xs, deadband(xs, 0.2, mode)


def test_hard_deadband_zero_inside_and_unbiased_outside():
    xs, ys = _deadband_curve("hard")
    assert np.all(ys[np.abs(xs) <= 0.2] == 0.0)
    outside = np.abs(xs) > 0.2 + 1e-12
    np.testing.assert_array_equal(ys[outside], xs[outside])


def test_shifted_deadband_zero_inside_and_continuous_outside():
    xs, ys = _deadband_curve("shifted")
    assert np.all(ys[np.abs(xs) <= 0.2] == 0.0)
    np.testing.assert_allclose(ys[xs > 0.2], xs[xs > 0.2] - 0.2, atol=1e-12)
    np.testing.assert_allclose(ys[xs < -0.2], xs[xs < -0.2] + 0.2, atol=1e-12)
    assert np.max(np.abs(np.diff(ys))) <= np.max(np.diff(xs)) + 1e-12   # no jumps
    with pytest.raises(ValueError, match="mode"):
        deadband(0.3, 0.2, "soft")


def test_manifold_operations(rng):
    phi = rng.normal(size=(10, 3))
    np.testing.assert_allclose(quat_log(quat_exp(phi * 0.5)), phi * 0.5, atol=1e-12)
    x = np.zeros(16)
    x[6:10] = quat_exp(rng.normal(size=3))
    d = rng.normal(size=(5, 15)) * 0.1
    np.testing.assert_allclose(local(x, retract(x, d)), d, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(retract(x, d)[:, 6:10], axis=1), 1.0)


def _simulate_ukf(rng, seconds=6.0, dropout=None, nan_at=None):
    """A standalone UKF on a synthetic rotating, accelerating trajectory."""
    imu, mocap, ukf = ImuConfig(), MocapConfig(), UkfConfig()
    dt = 1.0 / imu.rate
    truth = np.zeros(16)
    truth[6] = 1.0
    truth[10:13] = rng.normal(0, imu.gyro_bias_initial, 3)
    truth[13:16] = rng.normal(0, imu.accel_bias_initial, 3)
    f = Ukf(ukf, imu, mocap, np.r_[truth[:10], np.zeros(6)])
    errs, covs, times = [], [], []
    nan_mocap_pending = nan_at is not None
    steps = int(seconds * imu.rate)
    mocap_every = max(1, int(round(imu.rate / mocap.rate)))   # 500 / 150 -> every 3rd
    for k in range(steps):
        t = k * dt
        w = np.array([0.3 * np.sin(t), 0.2 * np.cos(0.7 * t), 0.1])
        a_W = np.array([0.5 * np.sin(0.5 * t), 0.3 * np.cos(0.3 * t), 0.0])
        R = quat_to_rotation(truth[6:10])
        f_B = R.T @ (a_W - np.array([0, 0, -9.81]))
        gyro = w + truth[10:13] + imu.gyro_noise_density * np.sqrt(imu.rate) * rng.normal(size=3)
        acc = f_B + truth[13:16] + imu.accel_noise_density * np.sqrt(imu.rate) * rng.normal(size=3)
        if nan_at is not None and abs(t - nan_at) < dt / 2:
            gyro = gyro * np.nan
        f.predict([(dt, gyro, acc)])
        # exact truth propagation with the noiseless signals
        nxt = imu_step(truth[None], w + truth[10:13], f_B + truth[13:16], dt)[0]
        truth = nxt
        in_drop = dropout is not None and dropout[0] <= t < dropout[1]
        if k % mocap_every == 0 and not in_drop:
            p_m = truth[0:3] + mocap.position_noise * rng.normal(size=3)
            q_m = quat_multiply(truth[6:10], quat_exp(np.deg2rad(mocap.attitude_noise)
                                                      * rng.normal(size=3)))
            if nan_mocap_pending and t >= nan_at:
                p_m = p_m * np.nan
                nan_mocap_pending = False
            f.update_mocap(p_m, q_m)
        errs.append(local(f.x, truth))
        covs.append(f.P.copy())
        times.append(t + dt)
    return np.array(times), np.array(errs), np.array(covs), f, truth


def test_ukf_consistent_and_biases_converge(rng):
    from scipy.stats import chi2

    t, err, P, f, truth = _simulate_ukf(rng)
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(P, err[..., None])[..., 0])
    sel = t > 1.0
    lo, hi = chi2.ppf([0.025, 0.975], 15)
    inside = np.mean((nees[sel] >= lo) & (nees[sel] <= hi))
    assert inside > 0.8, inside
    pos_rms = np.sqrt(np.mean(np.sum(err[sel, 0:3] ** 2, axis=1)))
    att_rms = np.rad2deg(np.sqrt(np.mean(np.sum(err[sel, 6:9] ** 2, axis=1))))
    assert pos_rms < 0.5e-3 * np.sqrt(3) / 2   # well below the mocap noise (norm)
    assert att_rms < 0.2 / 2
    # biases: the estimate error at the end is a small fraction of the initial bias
    assert np.linalg.norm(err[-1, 9:12]) < 0.3 * np.linalg.norm(truth[10:13])
    assert np.linalg.norm(err[-1, 12:15]) < 0.3 * np.linalg.norm(truth[13:16])


def test_ukf_dropout_degrades_smoothly_and_recovers(rng):
    t, err, P, f, _ = _simulate_ukf(rng, seconds=5.0, dropout=(2.0, 2.5))
    pos = np.linalg.norm(err[:, 0:3], axis=1)
    std = np.sqrt(P[:, 0, 0])
    during = (t >= 2.0) & (t < 2.5)
    before = (t >= 1.5) & (t < 2.0)
    assert std[during][-1] > 3 * std[before].mean()      # the covariance grows
    assert np.all(np.isfinite(err))
    assert np.max(pos[during]) < 0.05                    # degrades, does not diverge
    recovered = (t >= 3.5)
    assert np.sqrt(np.mean(pos[recovered] ** 2)) < 2 * np.sqrt(np.mean(pos[before] ** 2))


def test_ukf_rejects_nan_samples(rng):
    t, err, P, f, _ = _simulate_ukf(rng, seconds=2.0, nan_at=1.0)
    assert f.stats.imu_rejected == 1 and f.stats.mocap_rejected >= 1
    assert np.all(np.isfinite(err)) and np.all(np.isfinite(P))


@pytest.mark.slow
@pytest.mark.parametrize("pulse", [False, True], ids=["hover", "pulse"])
def test_closed_loop_estimation_consistency(pulse):
    overrides = ["{estimation: ukf, simulation: {duration: 6.0}, "
                 f"external_force: {{enabled: {str(pulse).lower()}, start: 2.0, end: 4.5}}}}"]
    result = run(load_scenario(FREE_FLIGHT, overrides=overrides), progress=False, plots=False)
    m = result.metrics
    assert m["ukf_nees_in_95"] > 0.8, m
    assert m["ukf_position_rms"] < 0.5e-3
    assert m["ukf_attitude_rms_deg"] < 0.1
    assert m["qp_failures"] == 0
    status = result.signals["estimator_status"].data[-1]
    assert status[1] == 0 and status[3] == 0   # nothing rejected
    if pulse:
        # the filtered FT reading: the 4 N pulse, unbiased by the (hard) deadband
        mf = result.signals["measured_force"]
        sel = (mf.t > 3.0) & (mf.t < 4.4)
        np.testing.assert_allclose(mf.data[sel, 0], -4.0, atol=0.1)


@pytest.mark.slow
def test_mocap_dropout_and_sensor_nan_in_closed_loop():
    """A 0.5 s motion-capture dropout in hover, then 0.1 s of NaN IMU samples exactly at
    the onset of the 4 N pulse: the estimate stays within millimetres, PAC still follows
    its impedance, and the run reports the degradation without calling it a failure."""
    overrides = ["{estimation: ukf, simulation: {duration: 4.0}, "
                 "external_force: {start: 2.5, end: 4.0}, "
                 "sensors: {mocap: {dropouts: [[1.0, 1.5]], latency: 0.01}, "
                 "imu: {faults: [[2.5, 2.6]]}}}"]
    result = run(load_scenario(FREE_FLIGHT, overrides=overrides), progress=False, plots=False)
    m = result.metrics
    assert not m["crashed"]
    status = dict(zip(result.signals["estimator_status"].columns,
                      result.signals["estimator_status"].data[-1]))
    assert status["imu_rejected"] == 50 and status["resets"] == 0, status
    # measured 2.0 mm (66 mm with the outage inflation and re-initialization off)
    assert m["ukf_position_rms"] < 4e-3, m["ukf_position_rms"]
    # the pulse moves the tool about 0.2 m; PAC follows its impedance to millimetres
    assert m["e_p_rms_window"] < 0.01, m["e_p_rms_window"]
    assert m["estimate_degraded"] and not m["estimate_failed"]
    assert 0.45 <= m["ukf_degraded_time"] <= 0.75, m["ukf_degraded_time"]
    assert any("degraded" in w for w in m["warnings"]), m["warnings"]


def test_drake_blocks_reject_nan_and_say_so():
    imu, mocap, ukf = ImuConfig(), MocapConfig(), UkfConfig()
    x0 = np.zeros(16)
    x0[2], x0[6] = 1.0, 1.0
    block = UkfEstimator(ukf, imu, mocap, x0, o_BE=[0.4, 0.0, 0.0])
    simulator = Simulator(block)
    ctx = simulator.get_mutable_context()
    block.GetInputPort("imu_measurement").FixValue(ctx, [0, 0, 0, 0, 0, 9.81])
    block.GetInputPort("mocap_sample").FixValue(ctx, [1.0, 0.001, np.nan, 0, 1, 1, 0, 0, 0])
    simulator.AdvanceTo(0.0021)           # ticks at 0 and 2 ms
    block.GetInputPort("imu_measurement").FixValue(ctx, [np.nan, 0, 0, 0, 0, 9.81])
    simulator.AdvanceTo(0.0041)           # the tick at 4 ms sees a non-finite sample
    status = dict(zip(("imu_samples", "imu_rejected", "mocap_updates", "mocap_rejected"),
                      block.GetOutputPort("estimator_status").Eval(ctx)))
    assert status["imu_rejected"] == 1 and status["mocap_rejected"] == 1
    assert status["imu_samples"] == 2 and status["mocap_updates"] == 0
    est = block.GetOutputPort("estimated_state").Eval(ctx)
    assert np.all(np.isfinite(est))
    np.testing.assert_allclose(est[0:3], [0.4, 0.0, 1.0], atol=1e-3)   # tool tip at E

    path = ForcePath(FtConfig())
    c = path.CreateDefaultContext()
    level = np.r_[np.zeros(6), 1, 0, 0, 0, np.zeros(3)]
    path.GetInputPort("estimated_state").FixValue(c, level)
    # the body holds the tip up (its weight) and the wall pushes it back with 3 N along -x
    m_g = FtConfig().tool_mass * 9.81
    path.GetInputPort("filtered_wrench").FixValue(c, [0, 0, 0, 3.0, 0, m_g])
    np.testing.assert_allclose(path.GetOutputPort("measured_force").Eval(c), [-3.0, 0.0, 0.0], atol=1e-12)
    path.GetInputPort("filtered_wrench").FixValue(c, [0, 0, 0, np.nan, 0, 0.2])
    np.testing.assert_array_equal(path.GetOutputPort("measured_force").Eval(c), 0.0)


def test_compiled_ukf_equals_the_numpy_reference(rng):
    """The numba kernels of the filter against the NumPy reference (tests/ukf_reference.py),
    sample for sample."""
    from apc_drake.sensing import ukf_kernels
    from apc_drake.config import GRAVITY

    assert ukf_kernels.GRAVITY == GRAVITY
    x0 = np.zeros(16)
    x0[2], x0[6] = 1.0, 1.0
    a = Ukf(UkfConfig(), ImuConfig(), MocapConfig(), x0)
    b = ReferenceUkf(UkfConfig(), ImuConfig(), MocapConfig(), x0)
    for k in range(300):
        gyro = rng.normal(size=3) * 0.2
        accel = np.array([0.0, 0.0, GRAVITY]) + rng.normal(size=3) * 0.3
        a.predict([(0.002, gyro, accel)])
        b.predict([(0.002, gyro, accel)])
        if k % 3 == 0:
            p = a.x[0:3] + rng.normal(size=3) * 5e-4
            q = quat_multiply(a.x[6:10], quat_exp(rng.normal(size=3) * 3e-3))
            if k == 150:
                p = p + 1.0                       # an outlier: both gates reject it
            assert a.update_mocap(p, q) == b.update_mocap(p, q)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, atol=1e-15)
    assert a.stats == b.stats and a.stats.mocap_rejected == 1


def test_compiled_estimate_output_matches_numpy_reference():
    """estimated_state (compiled propagation + tool transform) against the NumPy
    imu_step and tool_state of tests/ukf_reference.py, between two ticks with a tilted, rotating, biased filter state."""
    imu, mocap, ukf = ImuConfig(), MocapConfig(), UkfConfig()
    x0 = np.zeros(16)
    x0[0:3] = [0.1, -0.2, 1.0]
    x0[3:6] = [0.3, 0.1, -0.2]
    q = np.array([0.97, 0.1, -0.15, 0.12])
    x0[6:10] = q / np.linalg.norm(q)
    x0[10:13] = [0.01, -0.02, 0.005]
    x0[13:16] = [0.05, 0.0, -0.03]
    block = UkfEstimator(ukf, imu, mocap, x0, o_BE=[0.4, 0.05, -0.02])
    simulator = Simulator(block)
    ctx = simulator.get_mutable_context()
    block.GetInputPort("imu_measurement").FixValue(ctx, [0.3, -0.2, 0.5, 0.4, -0.3, 9.9])
    block.GetInputPort("mocap_sample").FixValue(ctx, np.zeros(9))
    simulator.AdvanceTo(0.0031)          # 1.1 ms after the tick at 2 ms
    est = block.GetOutputPort("estimated_state").Eval(ctx)
    np.testing.assert_allclose(est, estimate(block, ctx), rtol=1e-12, atol=1e-12)
    # the output is propagated past the last tick (1.1 ms at 0.3 m/s: 0.3 mm), so the
    # comparison covers the propagation, not only the tool transform
    s = block.GetMyContextFromRoot(ctx).get_discrete_state(0).get_value()
    from apc_drake.hexarotor.tool import tool_state
    static = tool_state(s[0:3], s[3:6], s[6:10], s[243:246] - s[10:13], block.o_BE)
    assert np.abs(est[0:3] - static[0:3]).max() > 1e-4


def _drive_estimator(ukf: UkfConfig, seconds=1.5, t0=0.5, outage=0.1, accel=1.5, jump=None):
    """The estimator block on a known trajectory: hover, then from ``t0`` a constant
    acceleration ``accel`` along x; its IMU reads NaN for ``outage`` s from ``t0`` (the
    held hover sample misses the acceleration); exact mocap samples at 150 Hz, shifted
    by ``jump`` (m, along y) from ``t0`` on if given.  Returns (block, context, errors
    (n,) of the fused position, the degraded flag (n,))."""
    imu, mocap = ImuConfig(), MocapConfig()
    x0 = np.zeros(16)
    x0[2], x0[6] = 1.0, 1.0
    block = UkfEstimator(ukf, imu, mocap, x0, o_BE=[0.4, 0.0, 0.0])
    simulator = Simulator(block)
    ctx = simulator.get_mutable_context()
    g = 9.81
    errors, degraded = [], []
    fields = ("imu_samples", "imu_rejected", "mocap_updates", "mocap_rejected",
              "consecutive_rejections", "resets", "degraded")

    def truth(t):
        s = max(t - t0, 0.0)
        return np.array([0.5 * accel * s * s, 0.0, 1.0])

    for k in range(int(seconds * imu.rate)):
        t = k / imu.rate
        a = accel if t >= t0 else 0.0
        sample = [0, 0, 0, a, 0, g] if not (t0 <= t < t0 + outage) else [np.nan] * 6
        block.GetInputPort("imu_measurement").FixValue(ctx, sample)
        t_m = np.floor(t * mocap.rate) / mocap.rate
        p = truth(t_m) + (np.array([0.0, jump, 0.0]) if jump and t_m >= t0 else 0.0)
        block.GetInputPort("mocap_sample").FixValue(ctx, np.r_[1.0, t_m, p, 1, 0, 0, 0])
        simulator.AdvanceTo(t + 0.5 / imu.rate)
        body = block.GetOutputPort("body_state").Eval(ctx)
        t_est = block.GetOutputPort("estimate_time").Eval(ctx)[0]
        errors.append(np.linalg.norm(body[0:3] - truth(t_est)
                                     - (np.array([0.0, jump, 0.0]) if jump and t_est >= t0
                                        else 0.0)))
        degraded.append(block.GetOutputPort("estimator_status").Eval(ctx)[6])
    status = dict(zip(fields, block.GetOutputPort("estimator_status").Eval(ctx)))
    return status, np.array(errors), np.array(degraded)


def test_estimator_rides_out_an_imu_outage_during_a_manoeuvre():
    """0.1 s of NaN IMU samples as an acceleration starts: the inflated process noise
    keeps the gate open, the motion capture corrects the estimate, nothing is rejected;
    without the inflation (and without re-initialization) the gate locks the filter out
    and the estimate runs away: the failure the health logic exists for."""
    status, err, degraded = _drive_estimator(UkfConfig())
    assert status["imu_rejected"] == 50 and status["mocap_rejected"] == 0, status
    assert status["resets"] == 0 and np.max(err) < 0.01 and err[-1] < 1e-3, np.max(err)
    assert np.sum(degraded) == 50 and degraded[-1] == 0     # exactly the outage

    off = dict(imu_outage_accel_density=0.0, imu_outage_gyro_density=0.0)
    status, err, degraded = _drive_estimator(UkfConfig(**off, max_consecutive_rejections=0))
    assert status["mocap_rejected"] > 100 and err[-1] > 0.05, (status, err[-1])
    assert degraded[-1] == 1

    # the second line of defence alone: re-initialization after 10 rejections in a row
    status, err, degraded = _drive_estimator(UkfConfig(**off))
    assert status["resets"] >= 1 and err[-1] < 2e-3, (status, err[-1])
    assert degraded[-1] == 0


def test_estimator_reinitializes_after_a_jump_of_the_mocap_frame():
    """The motion capture jumps by 0.3 m (a re-calibrated frame): every sample fails the
    gate, after ``max_consecutive_rejections`` of them the pose is taken from the next
    one and the filter tracks the new frame."""
    status, err, _ = _drive_estimator(UkfConfig(), accel=0.0, outage=0.0, jump=0.3)
    assert status["resets"] == 1 and status["mocap_rejected"] == 10, status
    assert err[-1] < 1e-3, err[-1]
    status, err, _ = _drive_estimator(UkfConfig(max_consecutive_rejections=0), accel=0.0,
                                      outage=0.0, jump=0.3)
    assert status["resets"] == 0 and err[-1] > 0.25


def test_ft_latency_delivers_each_sample_whole_periods_late():
    """sensors.ft.latency: the reading with 5 ms of latency is the one without, 5 ms
    earlier (noise off), and zero before the first sample arrives."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import Sine

    from apc_drake.config import FtConfig
    from apc_drake.sensing.ft import make_ft_sensor

    def readings(latency):
        ft = FtConfig(force_noise=0.0, torque_noise=0.0, latency=latency)
        builder = DiagramBuilder()
        source = builder.AddSystem(Sine(np.full(6, 2.0), np.full(6, 7.0), np.arange(6.0)))
        sensor = builder.AddSystem(make_ft_sensor(ft))
        builder.Connect(source.get_output_port(0), sensor.get_input_port())
        simulator = Simulator(builder.Build())
        ctx = simulator.get_mutable_context()
        out = []
        for t in np.arange(0.0, 0.1, 0.001) + 0.0005:
            simulator.AdvanceTo(t)
            out.append(sensor.get_output_port().Eval(sensor.GetMyContextFromRoot(ctx)).copy())
        return np.array(out)

    now, late = readings(0.0), readings(0.005)
    np.testing.assert_allclose(late[5:], now[:-5], atol=1e-12)
    np.testing.assert_array_equal(late[:5], 0.0)
    assert np.ptp(now[:, 3]) > 1.0                  # the signal does move
