"""The robot interface (apc station / apc controller over LCM, docs/robot_interface.md).

Fast tests check the message layout, the station's command guard and the controller's
message policy inside one process (``memq://`` LCM); the slow ones start the two
processes on a ``udpm://...?ttl=0`` bus: the free-flight pulse against the in-process
run, a controller and a station killed mid-run, and injected bad commands.
"""

import hashlib
import json
import os
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from conftest import ROOT
from apc_drake.config import load_scenario
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.robot import interface as itf
from apc_drake.robot import messages as msg
from apc_drake.robot.station import GUARD_FIELDS, CommandGuard

PULSE = ROOT / "diagrams" / "free_flight_pulse.yaml"


# -- messages ---------------------------------------------------------------------------

def test_message_layout_is_the_documented_one():
    """Header = fingerprint (first 8 bytes of SHA-256 of the layout text), utime, seq,
    big-endian; then the float64 values.  Decoded by hand with struct."""
    values = np.arange(24, dtype=float) + 0.5
    data = msg.ROTOR_COMMAND.encode(1234567, 42, values)
    layout = ("apc_rotor_command:utime:int64,seq:int64,thrust_rate:float64[6],"
              "impedance_state:float64[6],solver_status:float64[7],timing_ms:float64[5]")
    assert msg.ROTOR_COMMAND.layout == layout
    fp = int.from_bytes(hashlib.sha256(layout.encode()).digest()[:8], "big", signed=True)
    head = struct.unpack(">qqq", data[:24])
    assert head == (fp, 1234567, 42)
    assert struct.unpack(">24d", data[24:]) == tuple(values)
    assert len(data) == 24 + 8 * 24
    stamp, seq, back = msg.ROTOR_COMMAND.decode(data)
    assert (stamp, seq) == (1234567, 42) and np.array_equal(back, values)


def test_malformed_messages_raise():
    good = msg.IMU.encode(10, 1, np.zeros(6))
    for bad in (good[:-1], good + b"\0", b"", msg.MOCAP.encode(10, 1, np.zeros(9)),
                bytes(len(good))):
        with pytest.raises(msg.MessageError):
            msg.IMU.decode(bad)
    ft = msg.encode_ft(2000, [1, 2, 3, 4, 5, 6])
    assert msg.decode_ft(ft)[0] == 2000
    assert np.array_equal(msg.decode_ft(ft)[1], [1, 2, 3, 4, 5, 6])
    with pytest.raises(msg.MessageError):
        msg.decode_ft(ft[:-2])
    with pytest.raises(msg.MessageError):
        msg.decode_ft(good)


def test_url_guard():
    assert itf.check_url(itf.DEFAULT_URL) == itf.DEFAULT_URL
    for url in ("udpm://239.241.129.92:20185?ttl=1", "udpm://239.241.129.92:20185",
                "tcpq://localhost:7700"):
        with pytest.raises(ValueError, match="--lcm"):
            itf.check_url(url)


# -- the command guard, in one process ---------------------------------------------------

def _guard_loop(policy=itf.POLICY):
    scenario = load_scenario(PULSE)
    bus = itf.Bus("memq://")
    builder = DiagramBuilder()
    guard = builder.AddSystem(CommandGuard(scenario, bus, policy))
    model = RobotModel.from_config(scenario.robot)
    thrust = builder.AddSystem(ConstantVectorSource(model.hover_thrust + 1.0))
    builder.Connect(thrust.get_output_port(), guard.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.Initialize()
    return simulator, guard, bus, model


def _command(stamp_s, seq, rates):
    return msg.ROTOR_COMMAND.encode(msg.utime(stamp_s), seq,
                                    np.r_[rates, np.zeros(msg.ROTOR_COMMAND.size - 6)])


def _guard_state(simulator, guard):
    ctx = guard.GetMyContextFromRoot(simulator.get_context())
    g = guard.GetOutputPort("command_guard").Eval(ctx)
    return dict(zip(GUARD_FIELDS, g)), guard.GetOutputPort("thrust_rate_command").Eval(ctx)


def test_guard_refuses_and_counts_each_bad_command():
    simulator, guard, bus, model = _guard_loop()
    good = np.linspace(-2.0, 3.0, 6)
    simulator.AdvanceTo(0.010)
    bus.publish(itf.COMMAND_CHANNEL, _command(0.010, 5, good))
    simulator.AdvanceTo(0.012)
    g, cmd = _guard_state(simulator, guard)
    assert g["accepted"] == 1 and np.array_equal(cmd, good)
    bad = [b"\x01\x02", _command(0.011, 6, good)[:-8],                     # malformed x2
           _command(0.012, 7, [np.nan, 0, 0, 0, 0, 0]),                     # non-finite
           _command(0.012, 8, [0, 0, 0, 0, 0, np.inf]),                     # non-finite
           _command(0.012, 9, [0, 0, 1e3, 0, 0, 0]),                        # out of range
           _command(0.012, 5, good),                                        # replayed
           _command(0.012, 4, good),                                        # replayed
           _command(0.012 - 0.5, 10, good),                                 # stale
           _command(0.012 + 0.5, 11, good)]                                 # future
    for data in bad:
        bus.publish(itf.COMMAND_CHANNEL, data)
    simulator.AdvanceTo(0.014)
    g, cmd = _guard_state(simulator, guard)
    assert (g["malformed"], g["non_finite"], g["out_of_range"], g["replayed"], g["stale"],
            g["future"]) == (2, 2, 1, 2, 1, 1)
    assert g["accepted"] == 1 and np.array_equal(cmd, good)     # never applied: held
    # the next genuine command is taken (the refused ones did not move the sequence)
    bus.publish(itf.COMMAND_CHANNEL, _command(0.014, 6, -good))
    simulator.AdvanceTo(0.016)
    g, cmd = _guard_state(simulator, guard)
    assert g["accepted"] == 2 and np.array_equal(cmd, -good) and g["last_seq"] == 6
    lat = np.array(guard.latencies)
    assert lat.shape == (2, 3)
    # latency = station time the command acts (the guard's update that took it, at its
    # stamp here, + one plant step) - stamp
    assert lat[:, 1] == pytest.approx([0.001, 0.001], abs=1e-9)


def test_guard_failsafe_after_the_timeout_brings_the_rotors_to_hover():
    policy = itf.InterfacePolicy(command_timeout=0.05)
    simulator, guard, bus, model = _guard_loop(policy)
    bus.publish(itf.COMMAND_CHANNEL, _command(0.0, 0, np.full(6, 1.0)))
    simulator.AdvanceTo(0.04)
    g, cmd = _guard_state(simulator, guard)
    assert g["failsafe"] == 0 and np.allclose(cmd, 1.0)
    simulator.AdvanceTo(0.06)
    g, cmd = _guard_state(simulator, guard)
    assert g["failsafe"] == 1 and g["failsafe_time"] == pytest.approx(0.051, abs=1e-9)
    # the thrust input is hover + 1 N: the failsafe rate is -1 N / tau, within the bounds
    lo, hi = model.thrust_rate_bounds(model.hover_thrust + 1.0)
    expected = np.clip(-1.0 / policy.failsafe_time_constant, lo, hi)
    assert np.allclose(cmd, expected)
    # latched: a valid command after it is refused
    bus.publish(itf.COMMAND_CHANNEL, _command(0.06, 1, np.zeros(6)))
    simulator.AdvanceTo(0.062)
    g, cmd = _guard_state(simulator, guard)
    assert g["after_failsafe"] == 1 and np.allclose(cmd, expected)


# -- the controller's message policy, in one process -------------------------------------

def test_controller_counts_out_of_order_missing_and_malformed_sensor_messages():
    from apc_drake.robot.controller import ControllerProcess
    from apc_drake.robot.station import check_station_scenario

    scenario = check_station_scenario(load_scenario(PULSE))
    bus = itf.Bus("memq://")
    process = ControllerProcess(scenario, bus, progress=False)
    process.simulator.Initialize()
    sent = []
    bus.subscribe(itf.COMMAND_CHANNEL, lambda ch, data, t: sent.append(data))
    model = RobotModel.from_config(scenario.robot)
    imu = np.array([0, 0, 0, 0, 0, 9.81])
    t0 = time.perf_counter()

    def feed(channel, data):
        process._handle(channel, data, t0)

    for k in range(0, 6):                       # 0 .. 10 ms; IMU sample 3 (6 ms) lost
        t = 0.002 * k
        if k != 3:
            feed(itf.IMU_CHANNEL, msg.IMU.encode(msg.utime(t), k, imu))
        if k % 2 == 0:
            feed(itf.FT_CHANNEL, msg.encode_ft(msg.utime(t), np.zeros(6)))
            feed(itf.ROTOR_STATE_CHANNEL, msg.ROTOR_STATE.encode(msg.utime(t), k // 2,
                                                                 model.hover_thrust))
    feed(itf.IMU_CHANNEL, msg.IMU.encode(msg.utime(0.004), 2, imu))      # out of order
    feed(itf.IMU_CHANNEL, b"garbage")                                     # malformed
    bus.poll(0.0)
    c = process.counts[itf.IMU_CHANNEL]
    assert (c["received"], c["missing"], c["out_of_order"], c["malformed"]) == (7, 1, 1, 1)
    assert process.counts[itf.ROTOR_STATE_CHANNEL]["missing"] == 0
    # a command per control step (0, 4, 8 ms), stamped with the step and numbered by it
    stamps = [msg.ROTOR_COMMAND.decode(d)[:2] for d in sent]
    assert stamps == [(0, 0), (4000, 1), (8000, 2)]
    # no motion-capture sample yet: still within its 0.5 s timeout, so NMPC commands
    assert all(c[2] == 0.0 for c in process.commands)
    # the clock: just short of the last stamp (10 ms), whose updates wait for its tick
    assert process.context.get_time() == pytest.approx(0.010 - 1e-6)


def test_controller_sends_the_safe_command_when_a_channel_times_out():
    from apc_drake.robot.controller import ControllerProcess
    from apc_drake.robot.station import check_station_scenario

    scenario = check_station_scenario(load_scenario(PULSE))
    bus = itf.Bus("memq://")
    process = ControllerProcess(scenario, bus, progress=False)
    process.simulator.Initialize()
    sent = []
    bus.subscribe(itf.COMMAND_CHANNEL, lambda ch, data, t: sent.append(data))
    model = RobotModel.from_config(scenario.robot)
    t0 = time.perf_counter()
    # rotor state and FT only: the IMU channel is silent, beyond its 0.05 s at t = 0.052
    for k in (0, 13):
        t = 0.004 * k
        process._handle(itf.FT_CHANNEL, msg.encode_ft(msg.utime(t), np.zeros(6)), t0)
        process._handle(itf.ROTOR_STATE_CHANNEL, msg.ROTOR_STATE.encode(
            msg.utime(t), k, model.hover_thrust), t0)
    bus.poll(0.0)
    values = [msg.ROTOR_COMMAND.decode(d)[2] for d in sent]
    assert len(values) == 2
    assert process.commands[0][2] == 0.0 and process.commands[1][2] == 1.0
    assert np.array_equal(values[1], np.zeros(msg.ROTOR_COMMAND.size))
    assert process.safe_reasons == {itf.IMU_CHANNEL: 1}


# -- the command line ----------------------------------------------------------------------

def _apc(*args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "apc_drake.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kw)


@pytest.mark.parametrize("args, text", [
    (("station", PULSE, "--set", "controller: none"), "controller: apc station"),
    (("controller", PULSE, "--set", "estimation: perfect"), "estimation: the robot"),
    (("station", PULSE, "--lcm", "udpm://239.241.129.92:20185?ttl=1"), "ttl=1 sends"),
    (("controller", PULSE, "--lcm", "udpm://239.241.129.92:20185"), "give ttl=0"),
])
def test_bad_input_is_one_line_and_exit_2(args, text):
    r = _apc(*args)
    assert r.returncode == 2, r.stderr
    assert text in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


# -- two processes -------------------------------------------------------------------------

def _url() -> str:
    return f"udpm://239.241.129.92:{21000 + os.getpid() % 4000}?ttl=0"


def _multicast_works() -> bool:
    """LCM's udpm needs a multicast route (Linux: usually there; else ``ip route add
    224.0.0.0/4 dev lo``): one message to ourselves."""
    try:
        bus = itf.Bus(_url())
    except ValueError:
        return False
    got = []
    bus.subscribe("APC_SELF_TEST", lambda ch, d, t: got.append(d))
    bus.publish("APC_SELF_TEST", b"x")
    bus.poll(1.0)
    bus.close()
    return got == [b"x"]


needs_multicast = pytest.mark.skipif(not _multicast_works(), reason="no multicast route on "
                                     "this machine for LCM's udpm (ip route add 224.0.0.0/4 "
                                     "dev lo)")


class Pair:
    """``apc station`` and ``apc controller`` as two processes on one bus, and a listener
    on that bus in the test process."""

    def __init__(self, tmp_path, overrides, url=None):
        self.url = url or _url()
        self.station_out, self.controller_out = tmp_path / "station", tmp_path / "controller"
        common = [PULSE, "--lcm", self.url, "--quiet"]
        for o in overrides:
            common += ["--set", o]
        cmd = [sys.executable, "-m", "apc_drake.cli"]
        self.bus = itf.Bus(self.url)
        self.station_time = 0.0
        self.commands = []
        self.bus.subscribe(itf.STATION_STATUS_CHANNEL, self._on_status)
        self.bus.subscribe(itf.COMMAND_CHANNEL, lambda ch, d, t: self.commands.append(d))
        self.station = subprocess.Popen(cmd + ["station", *map(str, common), "--out",
                                               str(self.station_out)], cwd=ROOT,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True)
        self.controller = subprocess.Popen(cmd + ["controller", *map(str, common), "--out",
                                                  str(self.controller_out)], cwd=ROOT,
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           text=True)

    def _on_status(self, ch, data, t):
        _, _, v = msg.STATION_STATUS.decode(data)
        if v[0] == msg.STATION_STATES["running"]:
            self.station_time = float(v[1])

    def wait_for_station_time(self, t, timeout=120.0):
        t0 = time.perf_counter()
        while self.station_time < t:
            assert time.perf_counter() - t0 < timeout, "the station did not get there"
            assert self.station.poll() is None, self.station.communicate()
            self.bus.poll(0.05)

    def finish(self, timeout=120.0):
        out = {}
        for name, p in (("station", self.station), ("controller", self.controller)):
            stdout, stderr = p.communicate(timeout=timeout)
            out[name] = (p.returncode, stdout, stderr)
        self.bus.close()
        return out

    def kill(self):
        for p in (self.station, self.controller):
            if p.poll() is None:
                p.kill()
                p.wait()


def _metrics(folder):
    return json.loads((folder / "metrics.json").read_text())


FAST = "{simulator: {target_realtime_rate: 0.4}}"
"""The station at 0.4 x real time: this 2-core machine, shared with other work, cannot
run station and controller at real time (measured: NMPC solve median 7.5 ms and p99 23 ms
under that load against 0.95 / 8.2 ms at x0.4; the station's stale refusals then take
over); every station-time limit scales with it."""


@pytest.mark.slow
@needs_multicast
def test_two_processes_fly_the_free_flight_pulse_like_the_in_process_run(tmp_path):
    from apc_drake.analysis.report import write_report
    from apc_drake.scenarios.run import run

    shorter = "{simulation: {duration: 6.0}, external_force: {start: 1.0, end: 4.5}}"
    inproc = run(load_scenario(PULSE, overrides=[shorter]), progress=False, plots=False)
    pair = Pair(tmp_path, [shorter, FAST])
    try:
        out = pair.finish()
    finally:
        pair.kill()
    assert out["station"][0] == 0, out["station"][2]
    assert out["controller"][0] == 0, out["controller"][2]
    st, ct = _metrics(pair.station_out), _metrics(pair.controller_out)
    a, b = inproc.metrics, st
    print(f"\nin-process: e_p_rms_window {1e3 * a['e_p_rms_window']:.3f} mm, e_v_rms_window "
          f"{1e3 * a['e_v_rms_window']:.3f} mm/s")
    print(f"two processes: e_p_rms_window {1e3 * b['e_p_rms_window']:.3f} mm, "
          f"e_v_rms_window {1e3 * b['e_v_rms_window']:.3f} mm/s")
    print(f"command latency (station time) median {b['interface_latency_ms_median']:.2f} ms, "
          f"p99 {b['interface_latency_ms_p99']:.2f}, max {b['interface_latency_ms_max']:.2f}; "
          f"late {b['interface_commands_late']}, missing {b['interface_commands_missing']} of "
          f"{b['interface_commands_expected']}, refused {b['interface_commands_refused']}")
    for ch, e in ct["channels"].items():
        print(f"  {ch}: received {e['received']}, missing {e['missing']}, late {e['late']}, "
              f"out of order {e['out_of_order']}; delay median {e['delay_ms_median']:.2f} "
              f"p99 {e['delay_ms_p99']:.2f} max {e['delay_ms_max']:.2f} ms (wall)")
    assert not a["crashed"] and not b["crashed"] and not b["interface_failsafe"]
    # the same flight: the 4 N pulse answered as the impedance says, within 30 % (or
    # 0.5 mm, 2 mm/s) of the in-process errors
    assert abs(b["e_p_rms_window"] - a["e_p_rms_window"]) <= max(0.3 * a["e_p_rms_window"],
                                                                 0.5e-3)
    assert abs(b["e_v_rms_window"] - a["e_v_rms_window"]) <= max(0.3 * a["e_v_rms_window"],
                                                                 2e-3)
    # and a reference-free check that it moved: the pulse pushed the tool ~0.35 m along -x
    sig = np.load(pair.station_out / "signals.npz")
    x = sig["state"][:, 0]
    assert x.min() < x[0] - 0.2
    # nearly every command came (on a loaded machine the controller may skip a few
    # catching up, or the station refuse a few as stale)
    assert b["interface_commands_accepted"] >= 0.9 * b["interface_commands_expected"]
    assert b["interface_refused_malformed"] == b["interface_refused_replayed"] == 0
    assert ct["messages_malformed"] == 0 and ct["exit_reason"] == "the station's run ended"
    # the station's folder is an apc run folder: the report reads it
    assert write_report(pair.station_out).is_file()


@pytest.mark.slow
@needs_multicast
def test_killing_the_controller_hands_the_station_to_its_failsafe(tmp_path):
    pair = Pair(tmp_path, ["{simulation: {duration: 4.0}, external_force: {enabled: false}}",
                           FAST])
    try:
        pair.wait_for_station_time(1.5)
        pair.controller.send_signal(signal.SIGKILL)
        out = pair.finish()
    finally:
        pair.kill()
    assert out["station"][0] == 0, out["station"][2]
    m = _metrics(pair.station_out)
    print(f"\nstation after the controller died: last command at "
          f"{m['interface_last_command_time']:.3f} s, failsafe at "
          f"{m['interface_failsafe_time']:.3f} s, commands missing "
          f"{m['interface_commands_missing']} of {m['interface_commands_expected']}")
    assert m["interface_failsafe"] and not m["crashed"]
    last, fs = m["interface_last_command_time"], m["interface_failsafe_time"]
    assert last >= 1.4          # killed once the station's status said 1.5 s
    assert fs - last == pytest.approx(itf.POLICY.command_timeout, abs=0.0015)
    # every control step after the last command is a missing command
    rate = 250.0
    assert m["interface_commands_missing"] >= int((4.0 - last) * rate) - 2
    # the failsafe is open loop (rotors back at their hover thrusts, no feedback): it
    # holds the robot up for a while, not for ever; here: within 0.2 m for 1 s, no
    # crash to the end of the run (2.3 s after it took over)
    sig = np.load(pair.station_out / "signals.npz")
    t, z = sig["state_t"], sig["state"][:, 2]
    window = (t >= fs) & (t <= fs + 1.0)
    assert np.abs(z[window] - 1.0).max() < 0.2
    model = RobotModel.from_config(load_scenario(PULSE).robot)
    assert np.allclose(sig["thrust"][-1], model.hover_thrust, atol=0.05)


@pytest.mark.slow
@needs_multicast
def test_killing_the_station_stops_the_controller_after_its_timeout(tmp_path):
    pair = Pair(tmp_path, ["{simulation: {duration: 20.0}, external_force: {enabled: false}}",
                           FAST])
    try:
        pair.wait_for_station_time(1.0)
        pair.station.send_signal(signal.SIGKILL)
        t_kill = time.perf_counter()
        pair.commands.clear()
        rc = pair.controller.wait(timeout=60)
        waited = time.perf_counter() - t_kill
        pair.bus.poll(0.0)
        safe = [msg.ROTOR_COMMAND.decode(d) for d in pair.commands]
        _, err = pair.controller.communicate()
    finally:
        pair.kill()
        pair.bus.close()
    m = _metrics(pair.controller_out)
    print(f"\ncontroller after the station died: exit {rc} after {waited:.2f} s, "
          f"{m['exit_reason']}; safe commands {m['safe_command_reasons']}")
    assert rc == 3
    assert "no message from the station for 2 s" in err
    assert m["exit_reason"] == "no message from the station for 2 s"
    assert waited >= itf.POLICY.exit_timeout
    # it sent the safe command (zero rates, increasing sequence) while it waited
    assert m["safe_command_reasons"].get("silence", 0) > 10
    zero = [v for _, _, v in safe if not np.any(v)]
    assert len(zero) > 10
    seqs = [s for _, s, _ in safe]
    assert seqs == sorted(set(seqs))


def _genuine(datas) -> list:
    """The controller's commands among what the listener heard (it hears its own
    injections too): decodable, numbered below the injections', each once."""
    out, seen = [], set()
    for d in datas:
        try:
            stamp, seq, v = msg.ROTOR_COMMAND.decode(d)
        except msg.MessageError:
            continue
        if seq < 10**6 and seq not in seen and np.all(np.isfinite(v)):
            seen.add(seq)
            out.append((stamp, seq, v))
    return out


@pytest.mark.slow
@needs_multicast
def test_injected_bad_commands_are_refused_and_counted_while_the_robot_flies(tmp_path):
    pair = Pair(tmp_path, ["{simulation: {duration: 5.0}, external_force: {enabled: false}}",
                           FAST])
    injected = {"malformed": 0, "non_finite": 0, "out_of_range": 0, "stale": 0,
                "future": 0, "replayed": 0}
    try:
        pair.wait_for_station_time(1.0)
        rng = np.random.default_rng(7)
        for round_ in range(20):
            pair.bus.poll(0.02)
            genuine = _genuine(pair.commands)[-5:]
            stamp, seq, v = genuine[-1]
            now = msg.seconds(stamp)
            far = seq + 10**6 + round_            # ahead of every genuine number
            bad = {
                "malformed": [rng.bytes(int(rng.integers(0, 300))),
                              msg.ROTOR_COMMAND.encode(stamp, far, v)[:-3],
                              msg.IMU.encode(stamp, far, np.zeros(6))],
                "non_finite": [msg.ROTOR_COMMAND.encode(stamp, far, np.r_[np.nan, v[1:]])],
                "out_of_range": [msg.ROTOR_COMMAND.encode(stamp, far,
                                                          np.r_[v[:5], 500.0, v[6:]])],
                "stale": [msg.ROTOR_COMMAND.encode(msg.utime(now - 1.0), far, v)],
                "future": [msg.ROTOR_COMMAND.encode(msg.utime(now + 1.0), far, v)],
                "replayed": [msg.ROTOR_COMMAND.encode(s, q, w) for s, q, w in genuine[:2]],
            }
            for kind, datas in bad.items():
                for data in datas:
                    pair.bus.publish(itf.COMMAND_CHANNEL, data)
                    injected[kind] += 1
        out = pair.finish()
    finally:
        pair.kill()
    assert out["station"][0] == 0, out["station"][2]
    m = _metrics(pair.station_out)
    refused = {k: m[f"interface_refused_{k}"] for k in injected}
    print(f"\ninjected {injected}\nrefused  {refused}\naccepted "
          f"{m['interface_commands_accepted']} of {m['interface_commands_expected']}")
    for kind in ("malformed", "non_finite", "out_of_range", "future", "replayed"):
        assert refused[kind] == injected[kind], kind
    # genuine commands can be stale too on a loaded machine: at least the injected ones
    assert refused["stale"] >= injected["stale"]
    assert m["interface_refused_after_failsafe"] == 0
    # the robot kept flying on the genuine commands
    assert not m["crashed"] and not m["interface_failsafe"]
    assert m["tracking_error_max"] < 0.02
    # (commands the controller skipped catching up on a loaded machine are missing too)
    assert m["interface_commands_accepted"] >= 0.8 * m["interface_commands_expected"]


@pytest.mark.slow
@needs_multicast
def test_sigterm_stops_either_process_cleanly(tmp_path):
    pair = Pair(tmp_path, ["{simulation: {duration: 30.0}, external_force: {enabled: false}}",
                           FAST])
    try:
        pair.wait_for_station_time(1.0)
        pair.controller.send_signal(signal.SIGTERM)
        _, c_err = pair.controller.communicate(timeout=60)
        pair.wait_for_station_time(1.5)       # the station flies on, on its failsafe
        pair.station.send_signal(signal.SIGTERM)
        _, s_err = pair.station.communicate(timeout=60)
    finally:
        pair.kill()
        pair.bus.close()
    for rc, err in ((pair.controller.returncode, c_err), (pair.station.returncode, s_err)):
        assert rc == 143, err
        assert "Traceback" not in err
        assert err.strip().splitlines()[-1].startswith("apc: interrupted")
    # interrupted runs leave no results folder (as apc run)
    assert not pair.station_out.exists() and not pair.controller_out.exists()


@pytest.mark.slow
@needs_multicast
def test_a_wall_push_station_folder_compares_with_an_in_process_run(tmp_path):
    """The station's folder is an ``apc run`` folder for ``apc compare`` too (a short wall
    push: into the wall between 1 s and 2 s, held to 4 s)."""
    from apc_drake.analysis.report import compare_report
    from apc_drake.scenarios.run import run

    wall = ROOT / "diagrams" / "wall_push.yaml"
    short = "{simulation: {duration: 4.0}}"
    inproc = tmp_path / "inproc"
    a = run(load_scenario(wall, overrides=[short]), out_dir=inproc, progress=False,
            plots=False).metrics
    url = _url()
    cmd = [sys.executable, "-m", "apc_drake.cli"]
    # x0.2 real time: in contact the QPs are constrained and slower (measured at x0.4 on
    # this shared machine: solve median 14 ms, p99 105 ms; the station's failsafe took over)
    slow = "{simulator: {target_realtime_rate: 0.2}}"
    common = [str(wall), "--lcm", url, "--quiet", "--set", short, "--set", slow]
    station = subprocess.Popen(cmd + ["station", *common, "--out", str(tmp_path / "station")],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    controller = subprocess.run(cmd + ["controller", *common, "--out",
                                       str(tmp_path / "controller")], cwd=ROOT,
                                capture_output=True, text=True, timeout=180)
    _, s_err = station.communicate(timeout=60)
    assert station.returncode == 0 and controller.returncode == 0, (s_err, controller.stderr)
    b = _metrics(tmp_path / "station")
    print(f"\nwall push 4 s: first contact in-process {a['first_contact_time']:.3f} s, two "
          f"processes {b['first_contact_time']:.3f} s; contact losses {a['contact_losses']} / "
          f"{b['contact_losses']}; peak force {a['peak_force']:.2f} / {b['peak_force']:.2f} N")
    print(f"station: failsafe {b['interface_failsafe']} (at {b['interface_failsafe_time']}), "
          f"{b['interface_commands_accepted']} of {b['interface_commands_expected']} commands")
    # what this test is about: the contact is the in-process run's, and apc compare reads
    # the folder.  (A stall of this loaded machine can hand the last moments of the run to
    # the failsafe: measured once, a 241 ms solve at 3.8 s then no command to 4.0 s; the
    # failsafe has its own tests above.)
    assert not b["crashed"]
    assert b["first_contact_time"] == pytest.approx(a["first_contact_time"], abs=0.1)
    assert b["peak_force"] == pytest.approx(a["peak_force"], rel=0.15)
    assert b["interface_commands_accepted"] >= 0.8 * b["interface_commands_expected"]
    page = compare_report([inproc, tmp_path / "station"], tmp_path / "compare")
    assert page.is_file() and "station" in page.read_text()


def test_controller_behind_jumps_to_the_newest_control_instant():
    """A backlog of 40 ms (beyond catch_up_after = 12 ms): the older messages only set
    their inputs, and one command goes out, for the newest instant."""
    from apc_drake.robot.controller import ControllerProcess
    from apc_drake.robot.station import check_station_scenario

    scenario = check_station_scenario(load_scenario(PULSE))
    bus = itf.Bus("memq://")
    process = ControllerProcess(scenario, bus, progress=False)
    process.simulator.Initialize()
    sent = []
    bus.subscribe(itf.COMMAND_CHANNEL, lambda ch, data, t: sent.append(data))
    model = RobotModel.from_config(scenario.robot)
    t0 = time.perf_counter()
    queue = []
    for k in range(0, 21):                      # 0 .. 40 ms
        t = 0.002 * k
        queue.append((itf.IMU_CHANNEL, msg.IMU.encode(msg.utime(t), k, [0, 0, 0, 0, 0, 9.81]),
                      t0))
        if k % 2 == 0:
            queue.append((itf.FT_CHANNEL, msg.encode_ft(msg.utime(t), np.zeros(6)), t0))
            queue.append((itf.ROTOR_STATE_CHANNEL, msg.ROTOR_STATE.encode(
                msg.utime(t), k // 2, model.hover_thrust), t0))
    jump_before = process._catch_up(queue)
    assert jump_before == pytest.approx(0.040)
    for channel, data, t_wall in queue:
        process._handle(channel, data, t_wall, jump_before)
    bus.poll(0.0)
    assert [msg.ROTOR_COMMAND.decode(d)[:2] for d in sent] == [(40000, 10)]
    assert process.jumps == 1
    assert process.counts[itf.IMU_CHANNEL]["skipped"] == 20
    assert process.counts[itf.ROTOR_STATE_CHANNEL]["skipped"] == 10
    assert process.context.get_time() == pytest.approx(0.040 + 1e-6)
    # one NMPC update only, at 40 ms
    assert process.nmpc.timing_log()[:, 0].tolist() == pytest.approx([0.040])


@pytest.mark.parametrize("snippet, field", [
    ("{impedance: {rotational: {enabled: true}}}", "impedance.rotational.enabled"),
    ("{nmpc: {force_model: environment}}", "nmpc.force_model")])
def test_the_interface_refuses_models_whose_signals_it_does_not_carry(snippet, field):
    """apc station / controller / live carry no tool torque and run no surface
    estimator: a scenario that needs them is a configuration error naming the field."""
    from apc_drake.config import ConfigError, load_scenario
    from apc_drake.robot.live import _check_live
    from apc_drake.robot.station import check_station_scenario

    s = load_scenario(ROOT / "diagrams" / "free_flight_pulse.yaml", overrides=[snippet])
    for check in (check_station_scenario, _check_live):
        with pytest.raises(ConfigError) as exc:
            check(s)
        assert exc.value.path == field
