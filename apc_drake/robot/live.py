"""``apc live``: the closed loop at real time in Meshcat, pushed by hand.

The scenario's closed loop (station + controller + reference + ideal impedance), with
the external force coming from the browser instead of the scenario's pulse:

* sliders ``force x / y / z (N)`` set a held force on the tool tip (W);
* keys push for :data:`KEY_PUSH` s with :data:`KEY_FORCE` N: arrow left/right along
  -x/+x, arrow down/up along -y/+y (also as buttons); a gamepad's left stick, when one
  is connected, adds up to :data:`MAX_FORCE` N along x and y;
* sliders ``apparent mass``, ``damping`` and ``stiffness`` change the running PAC
  controller's impedance (all three axes; :func:`set_impedance`);
* buttons ``Reset`` (start again from the initial state) and ``Stop``.

The scene adds to Drake's visualizer: the force arrow at the tool tip (red, 5 cm per N),
the impedance reference ``p_r + delta`` the controller tracks (green sphere) and the
tool's trace (blue line); the camera opens framed on the robot and the wall
(:func:`apc_drake.scenarios.view.frame_camera`).  The run can be written as a results
folder (``--out``, as ``apc run``; the metrics' ideal impedance is the scenario's, so
with the sliders moved e_p measures the change too) and as a Meshcat recording
(``--record``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.geometry import Cylinder, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from apc_drake import io as aio
from apc_drake import threads
from apc_drake.analysis.metrics import compute_metrics, contact_metrics, run_warnings
from apc_drake.analysis.signals import Signal
from apc_drake.config import ConfigError, ImpedanceConfig, Scenario, scenario_warnings
from apc_drake.control.blocks import (TIMING_FIELDS, make_admittance_filter, make_controller,
                                      nmpc_systems)
from apc_drake.nmpc.ocp import REF, OcpModel
from apc_drake.nmpc.rti import NmpcController
from apc_drake.scenarios.build import reference_source
from apc_drake.scenarios.run import (RunMonitor, RunResult, _columns, check_scenario,
                                     warm_up, write_results)
from apc_drake.scenarios.station import apply_station_mismatch, make_hexarotor_station
from apc_drake.scenarios.view import frame_camera

MAX_FORCE = 6.0
"""Slider range (N) per axis: a little above the robot's ~5.4 N push capacity."""
KEY_FORCE = 3.0
KEY_PUSH = 1.0
INPUT_RATE = 50.0
"""Hz at which :class:`LiveInput` reads the browser."""
CHUNK = 0.02
"""Simulated seconds between two scene updates and control reads."""
FORCE_SLIDERS = ("force x (N)", "force y (N)", "force z (N)")
IMPEDANCE_SLIDERS = ("apparent mass (kg)", "damping (N s/m)", "stiffness (N/m)")
KEYS = (("push -x", "ArrowLeft", (-1, 0, 0)), ("push +x", "ArrowRight", (1, 0, 0)),
        ("push -y", "ArrowDown", (0, -1, 0)), ("push +y", "ArrowUp", (0, 1, 0)))
ARROW_SCALE = 0.05
"""Force arrow length per newton (m/N)."""


class LiveInput(LeafSystem):
    """The force of the browser's sliders, keys and gamepad.

    .. pydrake_system::

        name: LiveInput
        output_ports:
        - external_force

    A periodic discrete update at :data:`INPUT_RATE` reads the ``force`` sliders, the key
    buttons' click counts and the gamepad into the discrete state ``[force (3), key push
    (3), push ends at (1), clicks (4)]``; ``external_force`` (3, N, on the tool tip, W) is
    the sum, each axis within +-:data:`MAX_FORCE`."""

    def __init__(self, meshcat: Meshcat):
        super().__init__()
        self._meshcat = meshcat
        self._s = self.DeclareDiscreteState(np.zeros(11))
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / INPUT_RATE, 0.0, self._update)
        self.DeclareVectorOutputPort("external_force", 3, self._calc,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._s)})

    def _update(self, context, state):
        mc, t = self._meshcat, context.get_time()
        s = np.array(context.get_discrete_state(self._s).get_value())
        f = np.array([mc.GetSliderValue(name) for name in FORCE_SLIDERS])
        pad = mc.GetGamepad()
        if pad.index is not None and len(pad.axes) >= 2:
            f[0:2] += MAX_FORCE * np.array([pad.axes[0], -pad.axes[1]])
        for i, (name, _, direction) in enumerate(KEYS):
            clicks = mc.GetButtonClicks(name)
            if clicks > s[7 + i]:
                s[3:6], s[6] = KEY_FORCE * np.asarray(direction, float), t + KEY_PUSH
            s[7 + i] = clicks
        if t >= s[6]:
            s[3:6] = 0.0
        s[0:3] = f
        state.get_mutable_vector(self._s).SetFromVector(s)

    def _calc(self, context, output):
        s = context.get_discrete_state(self._s).get_value()
        output.SetFromVector(np.clip(s[0:3] + s[3:6], -MAX_FORCE, MAX_FORCE))


def set_impedance(controller, scenario: Scenario, impedance: ImpedanceConfig) -> None:
    """Give the running PAC block ``controller`` the impedance ``impedance``: its
    prediction model and RTI are rebuilt (:class:`OcpModel`, :class:`NmpcController`)
    and swapped in between two updates; its memory in the Context (warm start, chi) is
    kept, so the motion continues from where it is."""
    (system,) = nmpc_systems(controller)
    if not system.ocp.use_impedance:
        raise ConfigError("controller: the live impedance sliders need the pac controller "
                          "(SoTA's admittance filter is a fixed LinearSystem)", "controller")
    ocp = OcpModel(scenario.robot, scenario.nmpc, impedance, use_impedance=True)
    system.ocp = ocp
    system.controller = NmpcController(ocp, system.period)


def _add_controls(meshcat: Meshcat, scenario: Scenario) -> None:
    meshcat.DeleteAddedControls()
    for name in FORCE_SLIDERS:
        meshcat.AddSlider(name, -MAX_FORCE, MAX_FORCE, 0.1, 0.0)
    for name, key, _ in KEYS:
        meshcat.AddButton(name, key)
    if scenario.controller == "pac":
        imp = scenario.impedance
        meshcat.AddSlider(IMPEDANCE_SLIDERS[0], 0.3, 30.0, 0.1, float(imp.mass[0]))
        meshcat.AddSlider(IMPEDANCE_SLIDERS[1], 1.0, 100.0, 0.1, float(imp.damping[0]))
        meshcat.AddSlider(IMPEDANCE_SLIDERS[2], 1.0, 100.0, 0.1, float(imp.stiffness[0]))
    meshcat.AddButton("Reset")
    meshcat.AddButton("Stop")


def _check_live(scenario: Scenario) -> Scenario:
    check_scenario(scenario)
    imp = scenario.impedance
    if not imp.mass:
        raise ConfigError("impedance.mass: apc live needs the impedance as mass, damping, "
                          "stiffness (its sliders set those)", "impedance.mass")
    from apc_drake.robot.station import check_interface_models

    check_interface_models(scenario, "apc live")
    return scenario


class _Scene:
    """The live additions to the Meshcat scene."""

    def __init__(self, meshcat: Meshcat, recording: bool):
        self.mc, self.recording = meshcat, recording
        meshcat.SetObject("live/force", Cylinder(0.012, 1.0), Rgba(0.9, 0.1, 0.1, 1.0))
        meshcat.SetObject("live/impedance_reference", Sphere(0.03), Rgba(0.1, 0.8, 0.2, 0.8))
        self.trace = []

    def update(self, t, p_WE, force, target):
        kw = {"time_in_recording": t} if self.recording else {}
        f = np.asarray(force, float)
        n = float(np.linalg.norm(f))
        length = max(ARROW_SCALE * n, 1e-4)
        axis = f / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
        R = RotationMatrix.MakeFromOneVector(axis, 2)
        # the arrow ends at the tip: it pushes the tool
        X = RigidTransform(R, np.asarray(p_WE) - 0.5 * length * axis)
        self.mc.SetTransform("live/force", X, **kw)
        self.mc.SetProperty("live/force", "scale", [1.0, 1.0, length], **kw)
        self.mc.SetTransform("live/impedance_reference", RigidTransform(np.asarray(target)),
                             **kw)
        self.trace.append(np.asarray(p_WE, float))
        if len(self.trace) % 10 == 0:
            pts = np.array(self.trace[-3000:]).T
            self.mc.SetLine("live/trace", pts, 2.0, Rgba(0.1, 0.3, 0.9, 1.0))


def run_live(scenario: Scenario, meshcat: Meshcat | None = None, out_dir=None, record=None,
             duration: float | None = None, progress: bool = True, port: int | None = None,
             realtime_rate: float = 1.0, on_step=None, force=(0.0, 0.0, 0.0)) -> RunResult:
    """Run ``scenario``'s closed loop live in ``meshcat`` (a new one on ``port`` when
    None) until Stop, ``duration`` simulated seconds or a crash.  ``on_step(t, meshcat)``
    is called between two chunks of :data:`CHUNK` s (a test drives the sliders from
    there); ``realtime_rate`` 0 runs as fast as possible; ``force`` (N) is the force
    sliders' starting value."""
    _check_live(scenario)
    if record is not None:
        aio.check_output_file(record)
    if out_dir is not None:
        aio.check_folder_target(out_dir, aio.ResultsFolder.kind)
    warm_up()
    if meshcat is None:
        meshcat = Meshcat(port) if port is not None else Meshcat()
    if progress:
        print(f"Meshcat: open {meshcat.web_url()} in a browser", file=sys.stderr, flush=True)
    _add_controls(meshcat, scenario)
    for name, value in zip(FORCE_SLIDERS, force):
        meshcat.SetSliderValue(name, float(value))
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_hexarotor_station(scenario, meshcat))
    live = builder.AddNamedSystem("live_input", LiveInput(meshcat))
    builder.Connect(live.get_output_port(), station.GetInputPort("external_force"))
    reference = builder.AddNamedSystem("reference", reference_source(scenario))
    ideal = builder.AddNamedSystem("ideal_impedance", make_admittance_filter(
        scenario.impedance, period=scenario.simulation.plant.time_step))
    builder.Connect(station.GetOutputPort("true_force"), ideal.get_input_port())
    controller = builder.AddNamedSystem("controller", make_controller(
        scenario.controller, scenario.robot, scenario.nmpc, scenario.impedance))
    for a, b in (("estimated_state", "estimated_state"), ("thrust", "thrust"),
                 ("measured_force", "contact_force")):
        builder.Connect(station.GetOutputPort(a), controller.GetInputPort(b))
    builder.Connect(reference.get_output_port(), controller.GetInputPort("reference"))
    builder.Connect(controller.GetOutputPort("thrust_rate_command"),
                    station.GetInputPort("thrust_rate_command"))
    plant = station.GetSubsystemByName("plant")
    monitor = builder.AddNamedSystem("run_monitor", RunMonitor(
        scenario, plant.GetBodyByName("body").index(), False))
    builder.Connect(station.GetOutputPort("plant_state"), monitor.GetInputPort("plant_state"))
    if scenario.wall.enabled:
        builder.Connect(station.GetOutputPort("contact_results"),
                        monitor.GetInputPort("contact_results"))
    loggers = {}
    period, log_period = 1.0 / scenario.nmpc.rate, scenario.simulation.publish_period
    for name, port_, p in (("state", station.GetOutputPort("true_state"), log_period),
                           ("thrust", station.GetOutputPort("thrust"), log_period),
                           ("force", station.GetOutputPort("true_force"), log_period),
                           ("reference", reference.get_output_port(), log_period),
                           ("ideal_impedance", ideal.get_output_port(), log_period),
                           ("command", controller.GetOutputPort("thrust_rate_command"), period),
                           ("impedance_state", controller.GetOutputPort("impedance_state"),
                            period),
                           ("solver_status", controller.GetOutputPort("solver_status"), period)):
        logger = LogVectorOutput(port_, builder, p)
        logger.set_name(f"log_{name}")
        loggers[name] = logger
    diagram = builder.Build()
    diagram.set_name(f"live_{scenario.name}")

    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(realtime_rate)
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(scenario.random_seed))
    apply_station_mismatch(station, context, scenario)
    initial = context.Clone()
    nmpc = nmpc_systems(controller)[0]
    nmpc.clear_timing_log()
    frame_camera(meshcat, scenario)
    scene = _Scene(meshcat, record is not None)
    if record is not None:
        meshcat.StartRecording(frames_per_second=30.0, set_visualizations_while_recording=True)
    sctx = station.GetMyContextFromRoot(context)
    cctx = controller.GetMyContextFromRoot(context)
    rctx = reference.GetMyContextFromRoot(context)
    lctx = live.GetMyContextFromRoot(context)
    impedance = scenario.impedance
    clicks = {"Reset": 0, "Stop": 0}
    t_wall0 = time.perf_counter()
    end = duration if duration is not None else np.inf
    stop_reason = "duration"
    with threads.limited():
        simulator.Initialize()
        if progress:
            print("[live] running", file=sys.stderr, flush=True)
        while True:
            t = context.get_time()
            if t >= end - 1e-9:
                break
            simulator.AdvanceTo(min(t + CHUNK, end))
            t = context.get_time()
            if monitor.crash_reason is not None:
                stop_reason = f"crashed: {monitor.crash_reason}"
                break
            p_WE = station.GetOutputPort("true_state").Eval(sctx)[0:3]
            chi = controller.GetOutputPort("impedance_state").Eval(cctx)
            p_r = reference.get_output_port().Eval(rctx)[REF.p]
            scene.update(t, p_WE, live.get_output_port().Eval(lctx), p_r + chi[0:3])
            if on_step is not None:
                on_step(t, meshcat)
            if scenario.controller == "pac":
                m, d, k = (meshcat.GetSliderValue(n) for n in IMPEDANCE_SLIDERS)
                if not np.allclose((m, d, k), (impedance.mass[0], impedance.damping[0],
                                               impedance.stiffness[0]), rtol=1e-9, atol=0):
                    impedance = ImpedanceConfig(mass=[m] * 3, damping=[d] * 3,
                                                stiffness=[k] * 3)
                    set_impedance(controller, scenario, impedance)
                    if progress:
                        print(f"[live] t = {t:.2f} s: impedance M {m:g}, D {d:g}, K {k:g}",
                              file=sys.stderr, flush=True)
            if meshcat.GetButtonClicks("Stop") > clicks["Stop"]:
                stop_reason = "Stop"
                break
            if meshcat.GetButtonClicks("Reset") > clicks["Reset"]:
                clicks["Reset"] = meshcat.GetButtonClicks("Reset")
                context.SetTimeStateAndParametersFrom(initial)
                for logger in loggers.values():
                    logger.FindMutableLog(context).Clear()
                nmpc.clear_timing_log()
                scene.trace.clear()
                simulator.Initialize()
                if progress:
                    print("[live] reset", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t_wall0
    if record is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
        aio.write_owned_file(record, meshcat.StaticHtml())
    sim_time = context.get_time()
    signals = {}
    N = scenario.nmpc.num_intervals
    for name, logger in loggers.items():
        log = logger.FindLog(context)
        data = log.data().T.copy()
        signals[name] = Signal(log.sample_times().copy(), data, _columns(name, data.shape[1], N))
    timings = nmpc.timing_log()
    signals["solve_times"] = Signal(timings[:, 0], timings[:, 1:], list(TIMING_FIELDS[1:]))
    metrics = compute_metrics(scenario, signals, wall, sim_time)
    if scenario.wall.enabled:
        metrics.update(contact_metrics(scenario, signals))
    metrics.update(crashed=monitor.crash_reason is not None, crash_time=monitor.crash_time,
                   crash_reason=monitor.crash_reason, live_stop=stop_reason,
                   live_final_impedance={"mass": impedance.mass[0],
                                         "damping": impedance.damping[0],
                                         "stiffness": impedance.stiffness[0]})
    metrics["warnings"] = scenario_warnings(scenario) + run_warnings(metrics)
    result = RunResult(scenario, signals, metrics, None, monitor.crash_reason)
    if out_dir is not None:
        folder = aio.ResultsFolder(out_dir)
        with folder as tmp:
            write_results(result, tmp, plots=True)
            folder.commit({"scenario": scenario.name, "controller": scenario.controller,
                           "crashed": metrics["crashed"], "live": True})
        result.out_dir = Path(out_dir)
    if progress:
        print(f"[live] stopped ({stop_reason}) at t = {sim_time:.2f} s", file=sys.stderr,
              flush=True)
    return result
