"""``apc controller``: the estimator and the controller block as their own process on
the robot interface.

The controller diagram is what sits on the robot's computer: the UKF (IMU + motion
capture), the force path (tool weight, deadband; the Butterworth low-pass is the FT
sensor's, on the station side) and the controller
block (PAC or SoTA) with its reference, exactly the blocks of the in-process closed loop
(:func:`make_controller_diagram`).  Its inputs are set from the LCM messages.

**Clock.** The controller's clock is the stations's, read from the messages' stamps: a
message stamped t carries what an in-process block updating at t would read (see
:class:`apc_drake.robot.station.StationPublisher`), so the diagram is advanced to just
before t, the message's value is set on its input, and when the tick is closed (the
``APC_ROTOR_STATE`` message stamped t) at a control step the diagram is advanced past
t: the estimator and the NMPC update at t with every input of t, and the command is
published stamped t with sequence number ``round(t * nmpc.rate)``.  With no delay in
transport and solve this reproduces the in-process run; what the two-process run adds
is the transport and the solve time, during which the station holds the previous
command.

**Policy** (:class:`apc_drake.robot.interface.InterfacePolicy`):

* a malformed message is refused and counted; a message stamped no later than the
  previous one of its channel (out of order, duplicated) is refused and counted;
* a gap in a channel's sequence (or, for FT, in its stamps) counts the samples missing;
  the input holds its last value (*hold*);
* a message arriving ``late_after`` s (wall-clock) later than the fastest of its channel
  in the last second counts as late, and is used;
* when it has fallen behind (the newest waiting control instant more than
  ``catch_up_after`` ahead of its clock) it catches up: the older messages only set their
  inputs (counted as skipped), the clock jumps to the newest instant without the updates
  in between, and the command for that instant is computed from the newest data;
* at a control step, a channel silent for longer than its ``sensor_timeouts`` entry
  (station time) makes the controller send the *safe command* (zero thrust rates: every
  rotor holds its thrust) instead of the NMPC's; so does a bus silent for
  ``silence_timeout`` s (wall-clock), every control period, stamped with the station
  time extrapolated from the last message (sequence numbers only increase, so after such
  a silence NMPC commands resume once the station's stamps pass the last safe command's);
* after ``exit_timeout`` s (wall-clock) without any message the controller stops (exit
  status 3); it stops normally when the station reports the end of its run.
"""

from __future__ import annotations

import collections
import contextlib
import math
import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from apc_drake import io as aio
from apc_drake import threads
from apc_drake.analysis.signals import Signal, save_signals
from apc_drake.config import GRAVITY, Scenario, dump_scenario
from apc_drake.control.blocks import (SOLVER_STATUS_FIELDS, TIMING_FIELDS, make_controller,
                                      nmpc_systems)
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.robot import interface as itf
from apc_drake.robot import messages as msg
from apc_drake.robot.station import check_station_scenario, pace
from apc_drake.scenarios.build import reference_source
from apc_drake.scenarios.run import STATE_COLUMNS, warm_up
from apc_drake.sensing.estimator import (ESTIMATOR_STATUS_FIELDS, UkfEstimator,
                                         initial_nominal_state)
from apc_drake.sensing.ft import ForcePath

EPS = 1e-6
"""Time (s) by which the diagram is advanced short of, or past, a stamp (the stamps are
whole microseconds, the event times multiples of the plant step)."""
LATE_WINDOW = 1.0
"""Wall-clock seconds over which the fastest arrival of a channel is taken (lateness)."""
EXIT_SILENT = 3
"""Exit status when the station went silent (or never came)."""
COUNTS = ("received", "malformed", "out_of_order", "missing", "late", "skipped")


def make_controller_diagram(scenario: Scenario):
    """UKF + force path (tool weight, deadband) + controller block + reference, with the
    sensor inputs exported: ``imu_measurement`` (6), ``mocap_sample`` (9),
    ``filtered_wrench`` (6, the FT reading after the sensor's low-pass), ``thrust`` (6); outputs ``thrust_rate_command``, ``impedance_state``,
    ``solver_status``, ``estimated_state``, ``estimator_status``, ``measured_force``,
    ``body_estimate``.  Returns (diagram, controller block)."""
    sim, se, robot = scenario.simulation, scenario.sensors, scenario.robot
    builder = DiagramBuilder()
    ukf = builder.AddNamedSystem("ukf", UkfEstimator(
        se.ukf, se.imu, se.mocap, initial_nominal_state(sim.initial_position,
                                                        sim.initial_yaw_deg),
        robot.tool_offset))
    force_path = builder.AddNamedSystem("force_path", ForcePath(se.ft))
    controller = builder.AddNamedSystem("controller", make_controller(
        scenario.controller, robot, scenario.nmpc, scenario.impedance))
    reference = builder.AddNamedSystem("reference", reference_source(scenario))
    builder.ExportInput(ukf.GetInputPort("imu_measurement"), "imu_measurement")
    builder.ExportInput(ukf.GetInputPort("mocap_sample"), "mocap_sample")
    builder.ExportInput(force_path.GetInputPort("filtered_wrench"), "filtered_wrench")
    builder.ExportInput(controller.GetInputPort("thrust"), "thrust")
    builder.Connect(ukf.GetOutputPort("estimated_state"),
                    force_path.GetInputPort("estimated_state"))
    builder.Connect(ukf.GetOutputPort("estimated_state"),
                    controller.GetInputPort("estimated_state"))
    builder.Connect(force_path.GetOutputPort("measured_force"), controller.GetInputPort("contact_force"))
    builder.Connect(reference.get_output_port(), controller.GetInputPort("reference"))
    for port in ("thrust_rate_command", "impedance_state", "solver_status"):
        builder.ExportOutput(controller.GetOutputPort(port), port)
    builder.ExportOutput(ukf.GetOutputPort("estimated_state"), "estimated_state")
    builder.ExportOutput(ukf.GetOutputPort("estimator_status"), "estimator_status")
    builder.ExportOutput(ukf.GetOutputPort("body_state"), "body_estimate")
    builder.ExportOutput(force_path.GetOutputPort("measured_force"), "measured_force")
    diagram = builder.Build()
    diagram.set_name(f"controller_process_{scenario.name}")
    return diagram, controller


class ControllerProcess:
    """The controller end of the interface (see the module docstring); :meth:`run`."""

    def __init__(self, scenario: Scenario, bus: itf.Bus,
                 policy: itf.InterfacePolicy = itf.POLICY, progress: bool = True):
        self.scenario, self.bus, self.policy, self.progress = scenario, bus, policy, progress
        builder = DiagramBuilder()
        loop, controller = make_controller_diagram(scenario)
        loop = builder.AddNamedSystem("controller_process", loop)
        for name in ("imu_measurement", "mocap_sample", "filtered_wrench", "thrust"):
            builder.ExportInput(loop.GetInputPort(name), name)
        self.loggers = {}
        period = scenario.simulation.publish_period
        for name in ("estimated_state", "estimator_status", "measured_force", "body_estimate",
                     "impedance_state", "solver_status", "thrust_rate_command"):
            logger = LogVectorOutput(loop.GetOutputPort(name), builder, period)
            logger.set_name(f"log_{name}")
            self.loggers[name] = logger
        self.command_port = builder.ExportOutput(loop.GetOutputPort("thrust_rate_command"),
                                                 "thrust_rate_command")
        self.impedance_port = builder.ExportOutput(loop.GetOutputPort("impedance_state"),
                                                   "impedance_state")
        self.status_port = builder.ExportOutput(loop.GetOutputPort("solver_status"),
                                                "solver_status")
        self.diagram = builder.Build()
        self.command_port = self.diagram.get_output_port(self.command_port)
        self.impedance_port = self.diagram.get_output_port(self.impedance_port)
        self.status_port = self.diagram.get_output_port(self.status_port)
        self.nmpc = nmpc_systems(controller)[0]
        self.nmpc.clear_timing_log()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.inputs = {itf.IMU_CHANNEL: self.diagram.GetInputPort("imu_measurement"),
                       itf.MOCAP_CHANNEL: self.diagram.GetInputPort("mocap_sample"),
                       itf.FT_CHANNEL: self.diagram.GetInputPort("filtered_wrench"),
                       itf.ROTOR_STATE_CHANNEL: self.diagram.GetInputPort("thrust")}
        # before the first message: hover at rest (the estimator's own starting reading)
        model = RobotModel.from_config(scenario.robot)
        self.inputs[itf.IMU_CHANNEL].FixValue(self.context, [0, 0, 0, 0, 0, GRAVITY])
        self.inputs[itf.MOCAP_CHANNEL].FixValue(self.context, np.zeros(9))
        self.inputs[itf.FT_CHANNEL].FixValue(self.context, np.zeros(6))
        self.inputs[itf.ROTOR_STATE_CHANNEL].FixValue(self.context, model.hover_thrust)
        self.rate = float(scenario.nmpc.rate)
        self.pace = pace(scenario)
        se = scenario.sensors
        self.periods = {itf.IMU_CHANNEL: 1.0 / se.imu.rate, itf.MOCAP_CHANNEL: 1.0 / se.mocap.rate,
                        itf.FT_CHANNEL: 1.0 / scenario.nmpc.rate,
                        itf.ROTOR_STATE_CHANNEL: 1.0 / scenario.nmpc.rate}
        self.counts = {ch: dict.fromkeys(COUNTS, 0) for ch in itf.SENSOR_CHANNELS}
        self.last_stamp = dict.fromkeys(itf.SENSOR_CHANNELS, -1)
        self.last_seq = dict.fromkeys(itf.SENSOR_CHANNELS, None)
        self.lags = {ch: [] for ch in itf.SENSOR_CHANNELS}
        self._window = {ch: collections.deque() for ch in itf.SENSOR_CHANNELS}
        self.station_malformed = 0
        self.jumps = 0
        self._jump_pending = False
        self.commands = []            # (t, seq, safe)
        self.safe_reasons = {}
        self.last_command_seq = -1
        self.station_state = None
        self.exit_reason = None
        self._queue = []
        for ch in itf.SENSOR_CHANNELS + (itf.STATION_STATUS_CHANNEL,):
            bus.subscribe(ch, self._on_message)

    # -- messages
    def _on_message(self, channel, data, t_wall):
        self._queue.append((channel, data, t_wall))

    def _decode(self, channel, data):
        if channel == itf.FT_CHANNEL:
            stamp, values = msg.decode_ft(data)
            return stamp, None, values
        kind = {itf.IMU_CHANNEL: msg.IMU, itf.MOCAP_CHANNEL: msg.MOCAP,
                itf.ROTOR_STATE_CHANNEL: msg.ROTOR_STATE}[channel]
        return kind.decode(data)

    def _handle(self, channel, data, t_wall, jump_before: float = -math.inf) -> None:
        """One message; with its stamp before ``jump_before`` (s) it only sets its input
        (the catch-up of the module docstring)."""
        if channel == itf.STATION_STATUS_CHANNEL:
            try:
                _, _, v = msg.STATION_STATUS.decode(data)
            except msg.MessageError:
                self.station_malformed += 1
                return
            names = {v: k for k, v in msg.STATION_STATES.items()}
            self.station_state = names.get(float(v[0]), "unknown")
            return
        c = self.counts[channel]
        c["received"] += 1
        try:
            stamp, seq, values = self._decode(channel, data)
        except msg.MessageError:
            c["malformed"] += 1
            return
        if stamp <= self.last_stamp[channel]:
            c["out_of_order"] += 1
            return
        t = msg.seconds(stamp)
        if self.last_stamp[channel] >= 0:
            if seq is not None and channel != itf.MOCAP_CHANNEL:
                c["missing"] += max(seq - self.last_seq[channel] - 1, 0)
            else:      # FT (no sequence) and mocap (sequence = time taken): from the stamps
                gap = (t - msg.seconds(self.last_stamp[channel])) / self.periods[channel]
                c["missing"] += max(int(round(gap)) - 1, 0)
        self.last_stamp[channel], self.last_seq[channel] = stamp, seq
        # delay: wall-clock arrival minus the stamp's wall time, over the fastest arrival of
        # the channel in the last LATE_WINDOW s (a sliding minimum: a station that runs
        # slower than its pace delays every message alike, which is not lateness)
        lag = t_wall - t / self.pace
        window = self._window[channel]
        while window and window[-1][1] >= lag:
            window.pop()
        window.append((t_wall, lag))
        while window[0][0] < t_wall - LATE_WINDOW:
            window.popleft()
        delay = lag - window[0][1]
        self.lags[channel].append(delay)
        if delay > self.policy.late_after:
            c["late"] += 1
        if t < jump_before - EPS:
            c["skipped"] += 1
            self.inputs[channel].FixValue(self.context, values)
            return
        if t - EPS > self.context.get_time():
            if self._jump_pending:
                # catch up: the clock jumps, the updates in between are not made (the
                # estimator then predicts over the gap, the NMPC starts from its memory)
                self.context.SetTime(t - EPS)
                self.simulator.Initialize()
                self._jump_pending = False
                self.jumps += 1
            else:
                self.simulator.AdvanceTo(t - EPS)
        self.inputs[channel].FixValue(self.context, values)
        if channel == itf.ROTOR_STATE_CHANNEL:
            k = round(t * self.rate)
            if abs(t * self.rate - k) < 1e-6:
                self._control_step(t, k)

    def _catch_up(self, queue) -> float:
        """The stamp (s) before which the waiting messages are only set, not stepped
        through: the newest waiting control instant when it is more than
        ``policy.catch_up_after`` ahead of the clock, else -inf."""
        newest = -math.inf
        for channel, data, _ in queue:
            if channel == itf.ROTOR_STATE_CHANNEL and len(data) == msg.ROTOR_STATE.nbytes:
                newest = max(newest, msg.seconds(msg.HEADER.unpack_from(data)[1]))
        if newest - self.context.get_time() > self.policy.catch_up_after:
            self._jump_pending = True
            return newest
        return -math.inf

    def _control_step(self, t: float, k: int) -> None:
        self.simulator.AdvanceTo(t + EPS)        # the estimator and the NMPC update at t
        stale = [ch for ch, timeout in self.policy.sensor_timeouts
                 if t - max(msg.seconds(self.last_stamp[ch]), 0.0) > timeout]
        if stale:
            for ch in stale:
                self.safe_reasons[ch] = self.safe_reasons.get(ch, 0) + 1
            self._publish_command(t, k, safe=True)
        else:
            self._publish_command(t, k, safe=False)

    def _publish_command(self, t: float, seq: int, safe: bool) -> None:
        if seq <= self.last_command_seq:
            return
        if safe:
            values = np.zeros(msg.ROTOR_COMMAND.size)
        else:
            ctx = self.context
            timing = self.nmpc._timings[-1][1:] if self.nmpc._timings else (0.0,) * 4
            values = np.r_[self.command_port.Eval(ctx), self.impedance_port.Eval(ctx),
                           self.status_port.Eval(ctx), timing]
        self.bus.publish(itf.COMMAND_CHANNEL, msg.ROTOR_COMMAND.encode(msg.utime(t), seq,
                                                                       values))
        self.last_command_seq = seq
        self.commands.append((t, seq, float(safe)))

    def _publish_status(self, state: str) -> None:
        total = {k: sum(c[k] for c in self.counts.values()) for k in COUNTS}
        safe = sum(1 for c in self.commands if c[2])
        self.bus.publish(itf.CONTROLLER_STATUS_CHANNEL, msg.CONTROLLER_STATUS.encode(
            msg.utime(self.context.get_time()), len(self.commands),
            [msg.CONTROLLER_STATES[state], total["malformed"], total["out_of_order"],
             total["missing"], total["late"], safe, len(self.commands)]))

    # -- the loop
    def run(self) -> str:
        """Serve until the station ends, goes silent or never comes; the reason."""
        p = self.policy
        self.simulator.Initialize()
        t_start = time.perf_counter()
        last_message = None
        next_status = 0.0
        next_safe = 0.0
        if self.progress:
            print(f"[controller] ready on {self.bus.url}", file=sys.stderr, flush=True)
        state = "ready"
        try:
            while True:
                self.bus.poll(0.002)
                now = time.perf_counter()
                queue, self._queue = self._queue, []
                jump_before = self._catch_up(queue)
                for channel, data, t_wall in queue:
                    if channel != itf.STATION_STATUS_CHANNEL:
                        last_message = t_wall
                        state = "running"
                    self._handle(channel, data, t_wall, jump_before)
                if self.station_state in ("ended", "interrupted"):
                    self.exit_reason = f"the station's run {self.station_state}"
                    return self.exit_reason
                if last_message is None:
                    if now - t_start > p.start_timeout:
                        self.exit_reason = (f"no station on {self.bus.url} within "
                                            f"{p.start_timeout:g} s")
                        return self.exit_reason
                else:
                    silent = now - last_message
                    if silent > p.exit_timeout:
                        self.exit_reason = (f"no message from the station for "
                                            f"{p.exit_timeout:g} s")
                        return self.exit_reason
                    if silent > p.silence_timeout and now >= next_safe:
                        state = "safe"
                        last_t = max(msg.seconds(s) for s in self.last_stamp.values())
                        t_est = last_t + silent * self.pace
                        self.safe_reasons["silence"] = self.safe_reasons.get("silence", 0) + 1
                        self._publish_command(t_est, int(math.floor(t_est * self.rate)),
                                              safe=True)
                        next_safe = now + 1.0 / self.rate
                if now >= next_status:
                    self._publish_status(state)
                    next_status = now + p.status_period
        finally:
            self._publish_status("stopped")

    # -- results
    def signals(self) -> dict:
        xyz = ("x", "y", "z")
        columns = {"estimated_state": STATE_COLUMNS,
                   "estimator_status": list(ESTIMATOR_STATUS_FIELDS),
                   "measured_force": [f"f_{a}" for a in xyz],
                   "body_estimate": (["p_x", "p_y", "p_z", "v_x", "v_y", "v_z", "q_w", "q_x",
                                      "q_y", "q_z"] + [f"b_g_{a}" for a in xyz]
                                     + [f"b_a_{a}" for a in xyz]),
                   "impedance_state": ([f"delta_{a}" for a in xyz]
                                       + [f"delta_dot_{a}" for a in xyz]),
                   "solver_status": list(SOLVER_STATUS_FIELDS),
                   "thrust_rate_command": [f"gamma_dot_{i + 1}" for i in range(6)]}
        out = {}
        for name, logger in self.loggers.items():
            log = logger.FindLog(self.context)
            out[name] = Signal(log.sample_times().copy(), log.data().T.copy(), columns[name])
        timings = self.nmpc.timing_log()
        out["solve_times"] = Signal(timings[:, 0], timings[:, 1:], list(TIMING_FIELDS[1:]))
        c = np.array(self.commands, float).reshape(-1, 3)
        out["sent_commands"] = Signal(c[:, 0], c[:, 1:], ["seq", "safe"])
        return out

    def metrics(self) -> dict:
        """Message counts per channel, sensor message delays (ms, wall-clock, over the
        fastest message of the channel in the last :data:`LATE_WINDOW` s), commands sent,
        safe commands and why, catch-up jumps."""
        m = {"exit_reason": self.exit_reason, "controller_time": self.context.get_time(),
             "catch_up_jumps": self.jumps,
             "commands_sent": len(self.commands),
             "safe_commands": int(sum(1 for c in self.commands if c[2])),
             "safe_command_reasons": dict(self.safe_reasons),
             "station_status_malformed": self.station_malformed, "channels": {}}
        for ch in itf.SENSOR_CHANNELS:
            delay = 1e3 * np.array(self.lags[ch])
            entry = dict(self.counts[ch])
            if delay.size:
                entry.update(delay_ms_median=float(np.median(delay)),
                             delay_ms_p99=float(np.percentile(delay, 99)),
                             delay_ms_max=float(delay.max()))
            m["channels"][ch] = entry
        for k in ("malformed", "out_of_order", "missing", "late", "skipped"):
            m[f"messages_{k}"] = int(sum(e[k] for e in m["channels"].values()))
        total = self.nmpc.timing_log()[:, 4]
        m["solve_ms_median"] = float(np.median(total)) if total.size else float("nan")
        m["solve_ms_p99"] = float(np.percentile(total, 99)) if total.size else float("nan")
        return m


def run_controller(scenario: Scenario, url: str = itf.DEFAULT_URL, out_dir=None,
                   progress: bool = True, policy: itf.InterfacePolicy = itf.POLICY):
    """Run the controller process of ``scenario`` on the bus ``url`` until the station's
    run ends (or it goes silent); write its results folder to ``out_dir``.  Returns
    (metrics, exit status: 0, or :data:`EXIT_SILENT`)."""
    check_station_scenario(scenario)
    itf.check_url(url)
    warm_up()
    with contextlib.ExitStack() as stack:
        folder = None
        if out_dir is not None:
            folder = aio.ResultsFolder(out_dir)
            tmp = stack.enter_context(folder)
        bus = itf.Bus(url)
        stack.callback(bus.close)
        process = ControllerProcess(scenario, bus, policy, progress)
        with threads.limited():
            reason = process.run()
        metrics = process.metrics()
        status = 0 if reason.startswith("the station's run") else EXIT_SILENT
        metrics["exit_status"] = status
        if progress:
            print(f"[controller] stopped: {reason}; commands sent {metrics['commands_sent']}"
                  f" (safe {metrics['safe_commands']}); messages missing "
                  f"{metrics['messages_missing']}, late {metrics['messages_late']}, out of "
                  f"order {metrics['messages_out_of_order']}, malformed "
                  f"{metrics['messages_malformed']}", file=sys.stderr, flush=True)
        if folder is not None:
            aio.write_text(tmp / "scenario.yaml", dump_scenario(scenario))
            save_signals(tmp / "signals.npz", process.signals())
            aio.write_json(tmp / "metrics.json", metrics)
            folder.commit({"scenario": scenario.name, "controller": scenario.controller,
                           "role": "controller process", "robot_interface": url})
    return metrics, status
