"""``apc station``: the simulated robot as its own process, speaking the robot interface.

The station is what a real robot would be: the plant, the wall and the sensors (IMU,
motion capture, FT sensor), paced at real time.  It publishes the sensors and the rotor
thrusts on LCM (:class:`StationPublisher`) and takes the rotor commands from LCM through
:class:`CommandGuard`, which refuses and counts every command that is malformed,
non-finite, out of range, stale or replayed, and switches to a failsafe when commands
stop.  The estimator and the controller run in the controller process
(:mod:`apc_drake.robot.controller`).

::

  external force ──► plant + sensors ──► StationPublisher ──► APC_IMU, APC_MOCAP, APC_FT,
                        ▲  (robot station)                    APC_ROTOR_STATE, APC_STATION_STATUS
                        │
  APC_ROTOR_COMMAND ──► CommandGuard ──thrust_rate_command──┘

The results folder holds the signals and metrics of an ``apc run`` folder (the
controller's impedance state, solver status and solve times come with its commands)
plus the interface's own: ``command_latency`` and ``command_guard`` signals and the
``interface_*`` metrics.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from pathlib import Path

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from apc_drake import io as aio
from apc_drake import threads
from apc_drake.analysis.metrics import compute_metrics, contact_metrics, run_warnings
from apc_drake.analysis.signals import Signal
from apc_drake.config import ConfigError, Scenario, scenario_warnings, uses_estimation
from apc_drake.control.blocks import SOLVER_STATUS_FIELDS, TIMING_FIELDS, make_admittance_filter
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.plant import apply_mismatch
from apc_drake.robot import interface as itf
from apc_drake.robot import messages as msg
from apc_drake.scenarios.build import reference_source
from apc_drake.scenarios.run import (RunMonitor, RunResult, STATE_COLUMNS, check_scenario,
                                     write_results)
from apc_drake.scenarios.sources import make_force_source
from apc_drake.scenarios.station import add_sensors, add_station_plant

GUARD_FIELDS = ("accepted", "malformed", "non_finite", "out_of_range", "stale", "future",
                "replayed", "after_failsafe", "failsafe", "failsafe_time", "last_seq",
                "last_stamp", "last_accept_time")
"""``command_guard`` state after the command: running counts of accepted commands and of
refused ones by reason, the failsafe flag and the time it took over (-1 before), and the
last accepted command's sequence number, stamp (s) and arrival time (s)."""
REFUSAL_REASONS = ("malformed", "non_finite", "out_of_range", "stale", "future", "replayed",
                   "after_failsafe")
_G = {name: i for i, name in enumerate(GUARD_FIELDS)}


def check_station_scenario(scenario: Scenario) -> Scenario:
    """The checks of ``apc run`` plus what the robot interface needs: sensors
    (``estimation: ukf``) and a controller."""
    check_scenario(scenario)
    if not uses_estimation(scenario):
        raise ConfigError("estimation: the robot interface carries sensor readings, so "
                          "apc station and apc controller need estimation: ukf, got "
                          f"{scenario.estimation!r}", "estimation")
    if scenario.controller == "none":
        raise ConfigError("controller: apc station and apc controller need a controller "
                          "(pac or sota), got 'none'", "controller")
    check_interface_models(scenario, "apc station and apc controller")
    return scenario


def check_interface_models(scenario: Scenario, who: str) -> None:
    """The robot interface and ``apc live`` carry the paper's signals (no tool torque, no
    surface estimate): refuse a scenario whose controller would need them."""
    if scenario.impedance.rotational.enabled:
        raise ConfigError(f"impedance.rotational.enabled: {who} do not carry the tool torque "
                          "yet; run the rotational impedance with apc run",
                          "impedance.rotational.enabled")
    if scenario.nmpc.force_model == "environment":
        raise ConfigError(f"nmpc.force_model: {who} do not run the surface estimator the "
                          "environment force model reads; use constant or decaying, or apc run",
                          "nmpc.force_model")


def make_robot_station(scenario: Scenario, meshcat=None):
    """The robot side of the interface: plant, propellers, actuators, wall and sensors
    as one Diagram (the hexarotor station of :mod:`apc_drake.scenarios.station` without
    the estimator and the force path, which run in the controller process).

    Inputs ``thrust_rate_command`` (6, N/s) and ``external_force`` (3, N, at E, in W);
    outputs ``imu_measurement`` (6), ``imu_bias`` (6), ``mocap_sample`` (9),
    ``ft_wrench`` (6, [torque; force] in E), ``filtered_wrench`` (6, the same through the
    FT sensor's Butterworth low-pass at ``sensors.ft.rate``: the sensor's own filter, as on
    FT sensors that filter on board), ``thrust`` (6, N), ``true_state`` (13),
    ``true_force`` (3), ``plant_state``, ``contact_results``, ``query_object``."""
    from pydrake.visualization import ApplyVisualizationConfig

    builder = DiagramBuilder()
    hx, true_state, true_force, _ = add_station_plant(builder, scenario)
    plant = hx.plant
    imu, mocap, ft, butter = add_sensors(builder, hx, scenario.sensors)
    builder.ExportOutput(butter.get_output_port(), "filtered_wrench")
    builder.ExportOutput(imu.GetOutputPort("measurement"), "imu_measurement")
    builder.ExportOutput(imu.GetOutputPort("bias"), "imu_bias")
    builder.ExportOutput(mocap.GetOutputPort("sample"), "mocap_sample")
    builder.ExportOutput(ft.GetOutputPort("wrench"), "ft_wrench")
    builder.ExportOutput(hx.actuators.get_output_port(), "thrust")
    builder.ExportOutput(true_state.get_output_port(), "true_state")
    builder.ExportOutput(true_force.get_output_port(), "true_force")
    builder.ExportOutput(plant.get_state_output_port(), "plant_state")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")
    builder.ExportOutput(hx.scene_graph.get_query_output_port(), "query_object")
    if meshcat is not None:
        ApplyVisualizationConfig(scenario.visualization, builder, meshcat=meshcat)
    diagram = builder.Build()
    diagram.set_name("robot_station")
    return diagram


class StationPublisher(LeafSystem):
    """Publishes the station's sensors and rotor thrusts on the robot interface.

    .. pydrake_system::

        name: StationPublisher
        input_ports:
        - imu_measurement
        - mocap_sample
        - filtered_wrench
        - thrust

    One periodic publish event at the plant step.  A publish event at time t sees the
    values the station's own update events at t will read (Drake handles publishes at the
    end of a step, before the next step's updates), so each message stamped t carries
    exactly what an in-process estimator or controller updating at t would read.  Per
    tick, in this order: ``APC_IMU`` (when t is an IMU sample time), ``APC_MOCAP`` (when
    a new pose sample is there; none inside a dropout), then at the control steps
    (``nmpc.rate``) ``APC_FT`` (the low-passed wrench) and ``APC_ROTOR_STATE``, last: it
    closes the control step, so a controller knows that every message stamped t has been
    sent.  Sequence numbers are the sample indices.
    """

    def __init__(self, scenario: Scenario, bus: itf.Bus):
        super().__init__()
        se = scenario.sensors
        self._bus = bus
        self._dt = float(scenario.simulation.plant.time_step)
        self._imu_rate, self._control_rate = float(se.imu.rate), float(scenario.nmpc.rate)
        self._ports = (self.DeclareVectorInputPort("imu_measurement", 6),
                       self.DeclareVectorInputPort("mocap_sample", 9),
                       self.DeclareVectorInputPort("filtered_wrench", 6),
                       self.DeclareVectorInputPort("thrust", 6))
        self.DeclarePeriodicPublishEvent(self._dt, 0.0, self._publish)
        self._last_mocap = -math.inf
        self.published = 0

    def start(self) -> None:
        self._last_mocap = -math.inf
        self.published = 0

    @staticmethod
    def _due(t: float, rate: float) -> int | None:
        k = round(t * rate)
        return k if abs(t * rate - k) < 1e-6 else None

    def _publish(self, context):
        t = context.get_time()
        stamp = msg.utime(t)
        bus = self._bus
        k = self._due(t, self._imu_rate)
        if k is not None:
            bus.publish(itf.IMU_CHANNEL, msg.IMU.encode(stamp, k, self._ports[0].Eval(context)))
            self.published += 1
        sample = self._ports[1].Eval(context)
        if sample[0] > 0.5 and sample[1] > self._last_mocap:
            self._last_mocap = float(sample[1])
            bus.publish(itf.MOCAP_CHANNEL, msg.MOCAP.encode(stamp, msg.utime(sample[1]),
                                                            sample))
            self.published += 1
        k = self._due(t, self._control_rate)
        if k is not None:
            bus.publish(itf.FT_CHANNEL, msg.encode_ft(stamp, self._ports[2].Eval(context)))
            bus.publish(itf.ROTOR_STATE_CHANNEL, msg.ROTOR_STATE.encode(
                stamp, k, self._ports[3].Eval(context)))
            self.published += 2


class CommandGuard(LeafSystem):
    """The rotor commands from LCM, checked; the failsafe when they stop.

    .. pydrake_system::

        name: CommandGuard
        input_ports:
        - thrust
        output_ports:
        - thrust_rate_command
        - command_guard

    A periodic discrete update at the plant step takes every ``APC_ROTOR_COMMAND``
    message waiting on the bus (it handles the station's LCM subscriptions), in arrival
    order.  A message is refused
    and counted (never applied) when it is

    * ``malformed``: wrong length or fingerprint;
    * ``non_finite``: any NaN or infinity in it;
    * ``out_of_range``: a thrust rate beyond the robot's bounds
      (:meth:`RobotModel.thrust_rate_bounds` over the thrust range) by more than
      ``policy.range_margin``;
    * ``replayed``: a sequence number not above the last accepted one;
    * ``stale``: stamped more than ``policy.command_max_age`` before station time;
    * ``future``: stamped more than ``policy.command_future_tolerance`` after it;
    * ``after_failsafe``: valid, but the failsafe has taken over.

    The last accepted command is held.  When no command has been accepted for
    ``policy.command_timeout`` s (from the start of the run, too) the failsafe takes
    over for the rest of the run: thrust rates ``(gamma_hover - gamma) / tau`` within the
    rate bounds, which bring every rotor back to its hover thrust.  ``thrust_rate_command``
    (6, N/s) is the discrete state, so a command accepted at t acts from the next plant
    step; its latency (station time it acts minus its stamp) is recorded outside the
    Context (:attr:`latencies`), with the telemetry the command carries
    (:attr:`telemetry`).  ``command_guard`` (:data:`GUARD_FIELDS`)."""

    def __init__(self, scenario: Scenario, bus: itf.Bus, policy: itf.InterfacePolicy):
        super().__init__()
        self.policy = policy
        self._dt = float(scenario.simulation.plant.time_step)
        model = RobotModel.from_config(scenario.robot)
        self._model = model
        lo, hi = model.thrust_rate_bounds(np.array([model.thrust_min, model.thrust_max]))
        self._rate_lo = float(np.min(lo)) * (1 + policy.range_margin)
        self._rate_hi = float(np.max(hi)) * (1 + policy.range_margin)
        self._hover = np.asarray(model.hover_thrust, float)
        self._thrust = self.DeclareVectorInputPort("thrust", 6)
        self._command = self.DeclareDiscreteState(np.zeros(6))
        g0 = np.zeros(len(GUARD_FIELDS))
        g0[_G["failsafe_time"]] = -1.0
        g0[_G["last_seq"]] = -1.0
        g0[_G["last_stamp"]] = -1.0
        self._guard = self.DeclareDiscreteState(g0)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._update)
        self.DeclareStateOutputPort("thrust_rate_command", self._command)
        self.DeclareStateOutputPort("command_guard", self._guard)
        self._queue = []
        self._bus = bus
        bus.subscribe(itf.COMMAND_CHANNEL, self._on_message)
        self.latencies = []        # (t_applied, latency s, seq)
        self.telemetry = []        # (t_applied, impedance_state, solver_status, timing)

    def start(self) -> None:
        self._queue.clear()
        self.latencies.clear()
        self.telemetry.clear()

    def has_messages(self) -> bool:
        return bool(self._queue)

    def _on_message(self, channel, data, t_wall):
        self._queue.append(data)

    def rate_bounds(self) -> tuple[float, float]:
        """The accepted thrust-rate range (N/s), margin included."""
        return self._rate_lo, self._rate_hi

    def _check(self, data, t, g):
        """The refusal reason of one message, or (None, (stamp, seq, values))."""
        try:
            stamp, seq, v = msg.ROTOR_COMMAND.decode(data)
        except msg.MessageError:
            return "malformed", None
        if not np.all(np.isfinite(v)):
            return "non_finite", None
        rates = v[0:6]
        if np.any(rates < self._rate_lo) or np.any(rates > self._rate_hi):
            return "out_of_range", None
        if seq <= g[_G["last_seq"]]:
            return "replayed", None
        ts = msg.seconds(stamp)
        if ts < t - self.policy.command_max_age:
            return "stale", None
        if ts > t + self.policy.command_future_tolerance:
            return "future", None
        if g[_G["failsafe"]] > 0.5:
            return "after_failsafe", None
        return None, (ts, seq, v)

    def _update(self, context, state):
        t = context.get_time()
        g = np.array(context.get_discrete_state(self._guard).get_value())
        command = np.array(context.get_discrete_state(self._command).get_value())
        self._bus.poll(0.0)            # every message waiting on the bus, to the handlers
        queue, self._queue = self._queue, []
        for data in queue:
            reason, ok = self._check(data, t, g)
            if reason is not None:
                g[_G[reason]] += 1
                continue
            ts, seq, v = ok
            command = v[0:6]
            g[_G["accepted"]] += 1
            g[_G["last_seq"]], g[_G["last_stamp"]], g[_G["last_accept_time"]] = seq, ts, t
            self.latencies.append((t + self._dt, t + self._dt - ts, float(seq)))
            self.telemetry.append(np.r_[t + self._dt, v[6:]])
        if g[_G["failsafe"]] < 0.5 and t - g[_G["last_accept_time"]] > self.policy.command_timeout:
            g[_G["failsafe"]], g[_G["failsafe_time"]] = 1.0, t
        if g[_G["failsafe"]] > 0.5:
            thrust = self._thrust.Eval(context)
            lo, hi = self._model.thrust_rate_bounds(thrust)
            command = np.clip((self._hover - thrust) / self.policy.failsafe_time_constant,
                              lo, hi)
        state.get_mutable_vector(self._command).SetFromVector(command)
        state.get_mutable_vector(self._guard).SetFromVector(g)


class StatusPublisher(LeafSystem):
    """``APC_STATION_STATUS`` ("running") every ``policy.status_period`` s of station
    time, from the guard's counts."""

    def __init__(self, scenario: Scenario, bus: itf.Bus, policy: itf.InterfacePolicy):
        super().__init__()
        self._bus = bus
        self._duration = float(scenario.simulation.duration)
        self._guard = self.DeclareVectorInputPort("command_guard", len(GUARD_FIELDS))
        self.DeclarePeriodicPublishEvent(policy.status_period, 0.0, self._publish)

    def _publish(self, context):
        g = self._guard.Eval(context)
        publish_status(self._bus, "running", context.get_time(), self._duration, g)


def publish_status(bus, state: str, t: float, duration: float, g=None, seq: int = 0) -> None:
    g = np.zeros(len(GUARD_FIELDS)) if g is None else g
    refused = sum(g[_G[r]] for r in REFUSAL_REASONS)
    bus.publish(itf.STATION_STATUS_CHANNEL, msg.STATION_STATUS.encode(
        msg.utime(t), seq, [msg.STATION_STATES[state], t, duration, g[_G["accepted"]],
                            refused, g[_G["failsafe"]]]))


def _wait_for_controller(bus: itf.Bus, scenario: Scenario, policy, progress: bool) -> dict:
    """Publish "waiting" until a controller says it is ready; its last status."""
    seen = {}

    def on_status(channel, data, t_wall):
        try:
            _, _, v = msg.CONTROLLER_STATUS.decode(data)
        except msg.MessageError:
            return
        seen["status"] = v

    bus.subscribe(itf.CONTROLLER_STATUS_CHANNEL, on_status)
    if progress:
        print(f"[station] waiting for a controller on {bus.url}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    while "status" not in seen:
        if time.perf_counter() - t0 > policy.start_timeout:
            raise TimeoutError(f"no controller answered on {bus.url} within "
                               f"{policy.start_timeout:g} s (start apc controller with the "
                               "same scenario and --lcm URL)")
        publish_status(bus, "waiting", 0.0, scenario.simulation.duration)
        bus.poll(policy.status_period)
    return seen


def pace(scenario: Scenario) -> float:
    """The station's real-time rate: ``simulator.target_realtime_rate`` when set (> 0),
    else 1 (real time).  A rate below 1 slows the whole interface down (every stamp and
    station-time limit with it) for a machine that cannot run the controller at real
    time."""
    rate = float(scenario.simulator.target_realtime_rate)
    return rate if rate > 0 else 1.0


def _wait_for_first_command(bus: itf.Bus, guard: CommandGuard, policy) -> None:
    """Hold the clock at 0 until the controller's first command is there (its first
    solves are its slowest), up to ``policy.start_timeout`` s."""
    t0 = time.perf_counter()
    while not guard.has_messages():
        if time.perf_counter() - t0 > policy.start_timeout:
            raise TimeoutError(f"the controller on {bus.url} sent no command within "
                               f"{policy.start_timeout:g} s")
        bus.poll(policy.status_period)


def run_station(scenario: Scenario, url: str = itf.DEFAULT_URL, out_dir=None,
                progress: bool = True, plots: bool = True,
                policy: itf.InterfacePolicy = itf.POLICY) -> RunResult:
    """Run the station of ``scenario`` at real time on the LCM bus ``url`` until
    ``simulation.duration`` (or a crash), and write its results folder to ``out_dir``.

    Waits (up to ``policy.start_timeout`` s) for a controller's status message before
    the clock starts; publishes "ended" (or "interrupted" on Ctrl-C / SIGTERM, which is
    then re-raised) when it stops."""
    check_station_scenario(scenario)
    itf.check_url(url)
    with contextlib.ExitStack() as stack:
        folder = None
        if out_dir is not None:
            folder = aio.ResultsFolder(out_dir)
            tmp = stack.enter_context(folder)
        bus = itf.Bus(url)
        stack.callback(bus.close)
        result = _simulate_station(scenario, bus, progress, policy)
        if folder is not None:
            write_results(result, tmp, plots=plots)
            folder.commit({"scenario": scenario.name, "controller": scenario.controller,
                           "crashed": result.metrics["crashed"], "robot_interface": url})
            result.out_dir = Path(out_dir)
    return result


def _simulate_station(scenario: Scenario, bus: itf.Bus, progress: bool, policy) -> RunResult:
    sim = scenario.simulation
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_robot_station(scenario))
    force = builder.AddNamedSystem("external_force", make_force_source(scenario.external_force))
    builder.Connect(force.get_output_port(), station.GetInputPort("external_force"))
    reference = builder.AddNamedSystem("reference", reference_source(scenario))
    ideal = builder.AddNamedSystem("ideal_impedance", make_admittance_filter(
        scenario.impedance, period=sim.plant.time_step))
    builder.Connect(station.GetOutputPort("true_force"), ideal.get_input_port())
    guard = builder.AddNamedSystem("command_guard", CommandGuard(scenario, bus, policy))
    builder.Connect(station.GetOutputPort("thrust"), guard.GetInputPort("thrust"))
    builder.Connect(guard.GetOutputPort("thrust_rate_command"),
                    station.GetInputPort("thrust_rate_command"))
    publisher = builder.AddNamedSystem("sensor_publisher", StationPublisher(scenario, bus))
    for name in ("imu_measurement", "mocap_sample", "filtered_wrench", "thrust"):
        builder.Connect(station.GetOutputPort(name), publisher.GetInputPort(name))
    status = builder.AddNamedSystem("status_publisher", StatusPublisher(scenario, bus, policy))
    builder.Connect(guard.GetOutputPort("command_guard"), status.get_input_port())
    plant = station.GetSubsystemByName("plant")
    monitor = builder.AddNamedSystem("run_monitor", RunMonitor(
        scenario, plant.GetBodyByName("body").index(), progress))
    builder.Connect(station.GetOutputPort("plant_state"), monitor.GetInputPort("plant_state"))
    if scenario.wall.enabled:
        builder.Connect(station.GetOutputPort("contact_results"),
                        monitor.GetInputPort("contact_results"))
    loggers = {}

    def log(name, port, period):
        logger = LogVectorOutput(port, builder, period)
        logger.set_name(f"log_{name}")
        loggers[name] = logger

    log_period = sim.publish_period
    log("state", station.GetOutputPort("true_state"), log_period)
    log("thrust", station.GetOutputPort("thrust"), log_period)
    log("force", station.GetOutputPort("true_force"), log_period)
    log("reference", reference.get_output_port(), log_period)
    log("ideal_impedance", ideal.get_output_port(), log_period)
    log("plant_state", station.GetOutputPort("plant_state"), log_period)
    log("imu_bias", station.GetOutputPort("imu_bias"), log_period)
    log("command", guard.GetOutputPort("thrust_rate_command"), 1.0 / scenario.nmpc.rate)
    log("command_guard", guard.GetOutputPort("command_guard"), log_period)
    diagram = builder.Build()
    diagram.set_name(f"robot_station_{scenario.name}")

    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(pace(scenario))
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(scenario.random_seed))
    apply_mismatch(plant, plant.GetMyMutableContextFromRoot(context), scenario.mismatch)

    controller_status = _wait_for_controller(bus, scenario, policy, progress)
    if progress:
        print(f"[station] controller ready; running {sim.duration:g} s at "
              f"x{pace(scenario):g} real time",
              file=sys.stderr, flush=True)
    guard.start()
    publisher.start()
    t_wall0 = time.perf_counter()
    monitor.start(t_wall0)
    ended = "interrupted"
    try:
        with threads.limited():
            simulator.Initialize()          # publishes the messages stamped 0
            _wait_for_first_command(bus, guard, policy)
            simulator.ResetStatistics()     # real-time pacing counts from here
            monitor.start(time.perf_counter())
            simulator.AdvanceTo(sim.duration)
        ended = "ended"
    finally:
        g = guard.GetOutputPort("command_guard").Eval(guard.GetMyContextFromRoot(context))
        for i in range(5):              # UDP: say it more than once
            publish_status(bus, ended, context.get_time(), sim.duration, g, seq=i)
            time.sleep(0.01)
    wall = time.perf_counter() - t_wall0
    bus.poll(0.0)
    sim_time = context.get_time()
    signals = {}
    columns = _station_columns(scenario)
    for name, logger in loggers.items():
        data_log = logger.FindLog(context)
        data = data_log.data().T.copy()
        signals[name] = Signal(data_log.sample_times().copy(), data, columns[name])
    signals.update(_command_signals(guard))
    metrics = compute_metrics(scenario, signals, wall, sim_time)
    if scenario.wall.enabled:
        metrics.update(contact_metrics(scenario, signals))
    metrics["crashed"] = monitor.crash_reason is not None
    metrics["crash_time"] = monitor.crash_time
    metrics["crash_reason"] = monitor.crash_reason
    metrics.update(interface_metrics(scenario, signals, g, sim_time, publisher.published))
    if "status" in controller_status:
        metrics["controller_status_at_start"] = controller_status["status"].tolist()
    metrics["warnings"] = scenario_warnings(scenario) + run_warnings(metrics)
    if progress:
        m = metrics
        print(f"[station] done: {sim_time:.2f} s in {wall:.1f} s; commands accepted "
              f"{m['interface_commands_accepted']}, refused {m['interface_commands_refused']}, "
              f"missing {m['interface_commands_missing']}; latency median "
              f"{m['interface_latency_ms_median']:.2f} ms", file=sys.stderr, flush=True)
    return RunResult(scenario, signals, metrics, None, monitor.crash_reason)


def _station_columns(scenario: Scenario) -> dict:
    xyz = ("x", "y", "z")
    N = scenario.nmpc.num_intervals
    from apc_drake.nmpc.ocp import REF

    return {"state": STATE_COLUMNS,
            "thrust": [f"gamma_{i + 1}" for i in range(6)],
            "command": [f"gamma_dot_{i + 1}" for i in range(6)],
            "force": [f"f_{a}" for a in xyz],
            "reference": [f"k{k}_{i}" for k in range(N + 1) for i in range(REF.size)],
            "ideal_impedance": ([f"delta_{a}" for a in xyz] + [f"delta_dot_{a}" for a in xyz]
                                + [f"delta_ddot_{a}" for a in xyz]),
            "plant_state": ["q_w", "q_x", "q_y", "q_z", "p_x", "p_y", "p_z", "w_x", "w_y",
                            "w_z", "v_x", "v_y", "v_z"],
            "imu_bias": [f"b_g_{a}" for a in xyz] + [f"b_a_{a}" for a in xyz],
            "command_guard": list(GUARD_FIELDS)}


def _command_signals(guard: CommandGuard) -> dict:
    """The accepted commands' latency and telemetry as signals (``command_latency``,
    and, as an ``apc run`` folder has them, ``impedance_state``, ``solver_status`` and
    ``solve_times``)."""
    xyz = ("x", "y", "z")
    lat = np.array(guard.latencies, float).reshape(-1, 3)
    ns, nt = len(SOLVER_STATUS_FIELDS), len(TIMING_FIELDS) - 1
    tel = np.array(guard.telemetry, float).reshape(-1, 1 + 6 + ns + nt)
    t = tel[:, 0]
    out = {"command_latency": Signal(lat[:, 0], np.column_stack([1e3 * lat[:, 1], lat[:, 2]]),
                                     ["latency_ms", "seq"])}
    if not t.size:
        return out           # no command ever accepted: no controller telemetry
    return out | {
        "impedance_state": Signal(t, tel[:, 1:7], [f"delta_{a}" for a in xyz]
                                  + [f"delta_dot_{a}" for a in xyz]),
        "solver_status": Signal(t, tel[:, 7:7 + ns], list(SOLVER_STATUS_FIELDS)),
        "solve_times": Signal(t, tel[:, 7 + ns:], list(TIMING_FIELDS[1:])),
    }


def interface_metrics(scenario: Scenario, signals: dict, g, sim_time: float,
                      published: int) -> dict:
    """The robot interface's metrics: commands accepted, refused (by reason) and
    missing (control steps of the run with no accepted command: it never came, came
    too late, or was refused), the failsafe, and the command latency (ms)."""
    rate = scenario.nmpc.rate
    lat = signals["command_latency"].col("latency_ms")
    expected = int(math.floor(sim_time * rate + 1e-9)) + 1
    accepted = int(g[_G["accepted"]])
    m = {"interface_commands_expected": expected,
         "interface_commands_accepted": accepted,
         "interface_commands_missing": max(expected - accepted, 0),
         "interface_commands_refused": int(sum(g[_G[r]] for r in REFUSAL_REASONS)),
         "interface_failsafe": bool(g[_G["failsafe"]] > 0.5),
         "interface_failsafe_time": (float(g[_G["failsafe_time"]])
                                     if g[_G["failsafe"]] > 0.5 else None),
         "interface_last_command_time": float(g[_G["last_accept_time"]]),
         "interface_messages_published": int(published),
         "interface_latency_ms_median": float(np.median(lat)) if lat.size else float("nan"),
         "interface_latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
         "interface_latency_ms_max": float(np.max(lat)) if lat.size else float("nan"),
         "interface_commands_late": int(np.sum(lat > 1e3 * (2.0 / rate)))}
    for r in REFUSAL_REASONS:
        m[f"interface_refused_{r}"] = int(g[_G[r]])
    return m
