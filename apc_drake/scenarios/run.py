"""``run(scenario)``: build the closed loop, simulate, write the results folder.

The one entry point that the CLI, the tests and the benchmarks call.  A results folder
holds: ``scenario.yaml`` (the resolved scenario), ``signals.npz`` (every logged signal
as ``<name>_t``, ``<name>`` and ``<name>_columns``), ``metrics.json``,
``solve_times.md`` and the plots (PNG).  Every file is written atomically.
"""

from __future__ import annotations

import contextlib
import dataclasses as dc
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.common.value import Value
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem

from apc_drake import io as aio
from apc_drake import threads
from apc_drake.provenance import provenance
from apc_drake.analysis.metrics import (compute_metrics, contact_metrics, estimation_metrics,
                                        run_warnings, solve_time_table, surface_metrics)
from apc_drake.analysis.plots import plot_run
from apc_drake.analysis.signals import (Signal, load_signals, save_signals,  # noqa: F401
                                        signals_bytes)
from apc_drake.config import (ConfigError, ImpedanceConfig, ImuConfig, MocapConfig, NmpcConfig,
                              RobotConfig, Scenario, UkfConfig, dump_scenario, scenario_warnings,
                              validate, wall_face_x)
from apc_drake.control.blocks import SOLVER_STATUS_FIELDS, TIMING_FIELDS, nmpc_systems
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.plant import check_robot_model
from apc_drake.nmpc import condensing, qp as qp_module
from apc_drake.nmpc.ocp import OcpModel, hover_reference
from apc_drake.nmpc.rti import NmpcController, feasible_shift
from apc_drake.scenarios.build import add_closed_loop
from apc_drake.scenarios.station import apply_station_mismatch
from apc_drake.scenarios.view import frame_camera
from apc_drake.sensing import ukf_kernels
from apc_drake.sensing.estimator import ESTIMATOR_STATUS_FIELDS, initial_nominal_state
from apc_drake.sensing.ukf import Ukf

STATE_COLUMNS = ["p_WE_x", "p_WE_y", "p_WE_z", "v_WE_x", "v_WE_y", "v_WE_z",
                 "q_w", "q_x", "q_y", "q_z", "w_x", "w_y", "w_z"]


def _columns(name: str, width: int, N: int) -> list:
    xyz = ("x", "y", "z")
    if name in ("state", "estimated_state"):
        return STATE_COLUMNS
    if name in ("thrust", "command"):
        return [f"{'gamma' if name == 'thrust' else 'gamma_dot'}_{i + 1}" for i in range(6)]
    if name in ("force", "measured_force"):
        return [f"f_{a}" for a in xyz]
    if name == "impedance_state":
        return [f"delta_{a}" for a in xyz] + [f"delta_dot_{a}" for a in xyz]
    if name in ("torque", "measured_torque"):
        return [f"tau_{a}" for a in xyz]
    if name == "rotational_impedance_state":
        return [f"theta_{a}" for a in xyz] + [f"theta_dot_{a}" for a in xyz]
    if name == "ideal_rotational_impedance":
        return ([f"theta_{a}" for a in xyz] + [f"theta_dot_{a}" for a in xyz]
                + [f"theta_ddot_{a}" for a in xyz])
    if name == "ideal_impedance":
        return ([f"delta_{a}" for a in xyz] + [f"delta_dot_{a}" for a in xyz]
                + [f"delta_ddot_{a}" for a in xyz])
    if name == "solver_status":
        return list(SOLVER_STATUS_FIELDS)
    if name == "estimator_status":
        return list(ESTIMATOR_STATUS_FIELDS)
    if name == "plant_state":
        return ["q_w", "q_x", "q_y", "q_z", "p_x", "p_y", "p_z", "w_x", "w_y", "w_z",
                "v_x", "v_y", "v_z"]
    if name == "body_estimate":
        return (["p_x", "p_y", "p_z", "v_x", "v_y", "v_z", "q_w", "q_x", "q_y", "q_z"]
                + [f"b_g_{a}" for a in xyz] + [f"b_a_{a}" for a in xyz])
    if name == "estimate_time":
        return ["t_estimate"]
    if name == "imu_bias":
        return [f"b_g_{a}" for a in xyz] + [f"b_a_{a}" for a in xyz]
    if name == "covariance":
        return [f"P_{i}_{j}" for i in range(15) for j in range(15)]
    if name == "surface_estimate":
        from apc_drake.sensing.surface import SURFACE_FIELDS

        return list(SURFACE_FIELDS)
    per_node = width // (N + 1)
    return [f"k{k}_{i}" for k in range(N + 1) for i in range(per_node)]


@dc.dataclass
class RunResult:
    """What :func:`run` returns."""

    scenario: Scenario
    signals: dict
    metrics: dict
    out_dir: Path | None
    crashed: str | None = None


def check_scenario(scenario: Scenario) -> Scenario:
    """Every check that can be made before simulating: the config rules
    (:func:`apc_drake.config.validate`), the robot's physics (the thrust limits must
    hover it), the SDFormat model against the robot section
    (:func:`apc_drake.hexarotor.plant.check_robot_model`) and, with a wall, that the
    robot starts in front of it.  Raises :class:`apc_drake.config.ConfigError` naming
    the field."""
    validate(scenario)
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            model = RobotModel.from_config(scenario.robot)
    except (OverflowError, FloatingPointError, ZeroDivisionError,
            np.linalg.LinAlgError) as exc:
        raise ConfigError(f"robot: the thrusts, torques and allocation derived from these "
                          f"values are not finite numbers ({exc}); check the robot "
                          f"section's magnitudes", "robot") from None
    derived = np.r_[model.thrust_min, model.thrust_max, np.ravel(model.hover_thrust)]
    if not np.all(np.isfinite(derived)):
        raise ConfigError("robot: the thrust limits derived from these values are not finite "
                          "numbers; check robot.thrust_coefficient and robot.rotor_speed_*",
                          "robot")
    model.check_hover()
    mm = scenario.mismatch
    if mm.mass_scale != 1.0 or mm.thrust_scale != 1.0:
        # the simulated robot: heavier or lighter, its rotors stronger or weaker
        true_robot = dc.replace(scenario.robot, mass=scenario.robot.mass * mm.mass_scale
                                / mm.thrust_scale)
        try:
            RobotModel.from_config(true_robot).check_hover()
        except ConfigError as exc:
            raise ConfigError(f"mismatch: the simulated robot (mass x {mm.mass_scale:g}, "
                              f"thrust x {mm.thrust_scale:g}) cannot hover: {exc}",
                              "mismatch") from None
    check_robot_model(scenario.robot, scenario.simulation.robot_model)
    if scenario.wall.enabled:
        sim = scenario.simulation
        face = wall_face_x(scenario.wall, sim.initial_position[2])
        reach = max(float(np.linalg.norm(scenario.robot.tool_offset)), AIRFRAME_RADIUS)
        x0 = sim.initial_position[0]
        if x0 - reach <= face + WALL_THICKNESS and face <= x0 + reach:
            raise ConfigError(
                f"wall.face_x: the robot starts in or against the wall: it reaches "
                f"x = {x0 - reach:.4g} to {x0 + reach:.4g} m (body origin +- {reach:.3g} m, "
                f"tool or airframe) and the wall spans {face:g} to "
                f"{face + WALL_THICKNESS:g} m; move the wall or simulation.initial_position",
                "wall.face_x")
    return scenario


WALL_THICKNESS = 0.1
"""Thickness of the wall slab in ``models/wall.sdf`` (m)."""
AIRFRAME_RADIUS = 0.22
"""Horizontal reach of the airframe's collision geometry from the body origin (m): the
hub box of ``models/hexarotor.sdf`` (0.3 x 0.3 m, half-diagonal 0.212 m) with a margin."""


def warm_up(nmpc: NmpcConfig | None = None, controllers=("pac", "sota"),
            impedance: ImpedanceConfig | None = None) -> None:
    """Compile (or load from numba's cache) every compiled kernel before a run, for every
    signature the loop uses: the kernels' own warm-ups, then a few steps of the NMPCs of
    ``controllers`` (their prediction models generated for the weights of ``nmpc``;
    unconstrained and constrained QPs) and of the UKF through the same code paths as a
    run (``tests/test_compile.py`` checks that a run compiles nothing after this).
    ``impedance`` (default: the package's) decides PAC's generated model as well (the
    rotational impedance adds its states).

    On a first run (numba's cache cold) the QP solver compiles in a helper process
    (:func:`apc_drake.threads.start_warm_ups`, started here unless ``apc run`` already
    started it) while this one compiles the rest, then loads it from the cache."""
    threads.start_warm_ups()
    try:
        condensing.warm_up()
        ukf_kernels.warm_up()
        _warm_up_models(nmpc, controllers, impedance)
        threads.join_warm_ups()
    finally:
        threads.stop_warm_ups()
    qp_module.warm_up()
    _warm_up_loop(nmpc, controllers)


def _warm_up_models(nmpc, controllers, impedance=None):
    robot = RobotConfig()
    nmpc = dc.replace(nmpc or NmpcConfig(), deadline_fallback=False, solve_time_as_delay=False,
                      step_budget=None)
    for use_impedance in sorted({kind == "pac" for kind in controllers}, reverse=True):
        OcpModel(robot, nmpc, impedance or ImpedanceConfig(), use_impedance).model.warm_up()


def compile_kernels(scenarios, progress: bool = True) -> float:
    """Compile (or find in the caches) every kernel that runs of ``scenarios`` (a list
    of :class:`Scenario`; empty: the package's defaults) use, for both controllers: the
    generated prediction models (cached in ``APC_DRAKE_CACHE``) and numba's kernels
    (its on-disk cache), so that a later ``apc run`` of them starts simulating within
    seconds.  What ``apc compile`` runs; returns the seconds it took."""
    t0 = time.perf_counter()
    threads.start_warm_ups()         # the QP solver in a helper process, if its cache is cold
    for scenario in scenarios or [None]:
        name = "the defaults" if scenario is None else scenario.name
        if progress:
            print(f"apc compile: the kernels of {name}...", file=sys.stderr, flush=True)
        t1 = time.perf_counter()
        if scenario is None:
            warm_up(None, ("pac", "sota"))
        else:
            warm_up(scenario.nmpc, ("pac", "sota"), scenario.impedance)
        if progress:
            print(f"apc compile: {name} in {time.perf_counter() - t1:.0f} s", file=sys.stderr,
                  flush=True)
    return time.perf_counter() - t0


def _warm_up_loop(nmpc, controllers):
    robot = RobotConfig()
    model = RobotModel.from_config(robot)
    # the generated prediction models of these weights (their residual rows)
    nmpc = dc.replace(nmpc or NmpcConfig(), deadline_fallback=False, solve_time_as_delay=False,
                      step_budget=None)
    for use_impedance in sorted({kind == "pac" for kind in controllers}, reverse=True):
        ocp = OcpModel(robot, nmpc, ImpedanceConfig(), use_impedance)
        ocp.model.warm_up()
        controller = NmpcController(ocp, 1.0 / nmpc.rate)
        memory = controller.initial_memory()
        x = np.zeros(22)
        x[0:3] = [0.4, 0.0, 1.0]
        x[6] = 1.0
        x[13:19] = model.hover_thrust
        refs = hover_reference(x[0:3], ocp.N + 1)
        for offset in (0.0, 0.0, 0.5, 0.5):      # unconstrained, then rate bounds active
            x[0] = 0.4 + offset
            _, memory, _ = controller.control(memory, x, refs)
        x0 = np.concatenate((x, np.zeros(ocp.nx - 22)))
        feasible_shift(ocp, memory.X, memory.U, controller.period, x0)  # deadline fallback
    ukf = Ukf(UkfConfig(), ImuConfig(), MocapConfig(), initial_nominal_state([0, 0, 1], 0.0))
    ukf.predict([(0.002, np.zeros(3), np.array([0.0, 0.0, 9.81]))])
    ukf.update_mocap(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    propagated = np.empty(16)
    ukf_kernels.imu_step(np.array(ukf.x), np.zeros(3), np.zeros(3), 0.001, propagated)


COS_MAX_TILT = np.cos(np.deg2rad(60.0))
CRASH_CHECK_PERIOD = 0.005
"""Seconds between two crash checks of the run monitor."""


def _crash_reason(plant_state: np.ndarray, floor: float) -> str | None:
    """Why the robot counts as crashed, from the plant state [q_WB, p_WB, ...], or None."""
    if not math.isfinite(float(plant_state @ plant_state)):   # any NaN or inf (or huge)
        return "non-finite state"
    q = plant_state[0:4]
    qq = float(q @ q)
    cos_tilt = 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2) / qq   # body z against world z
    if cos_tilt < COS_MAX_TILT:
        return "tilt beyond 60 deg"
    if plant_state[6] < floor:
        return f"body altitude below {floor:g} m"
    return None


class RunMonitor(LeafSystem):
    """Ends a run when the robot crashes, and prints progress: periodic publish events
    (every :data:`CRASH_CHECK_PERIOD` s, and at every 10 % of the duration), so the
    Simulator calls into Python 200 times per simulated second instead of at every step.

    .. pydrake_system::

        name: RunMonitor
        input_ports:
        - plant_state
        - contact_results (only read with a wall)

    A crash (tilt beyond 60 deg, the body below 0.05 m, a non-finite state, or the
    airframe touching the wall) returns ``EventStatus.ReachedTermination``; the reason and
    time are kept in :attr:`crash_reason` and :attr:`crash_time`."""

    def __init__(self, scenario: Scenario, body_index, progress: bool):
        super().__init__()
        self._label = f"[{scenario.name}/{scenario.controller}]"
        self._duration = scenario.simulation.duration
        self._wall = scenario.wall.enabled
        self._body_index = body_index
        self._state = self.DeclareVectorInputPort("plant_state", 13)
        self._contacts = self.DeclareAbstractInputPort("contact_results",
                                                       Value(ContactResults()))
        self.DeclarePeriodicPublishEvent(CRASH_CHECK_PERIOD, 0.0, self._check)
        if progress:
            self.DeclarePeriodicPublishEvent(0.1 * self._duration, 0.1 * self._duration,
                                             self._report)
        self.crash_reason = None
        self.crash_time = None
        self._t_wall0 = time.perf_counter()

    def start(self, t_wall0: float) -> None:
        """Reset before a simulation that starts at wall-clock time ``t_wall0``."""
        self.crash_reason = self.crash_time = None
        self._t_wall0 = t_wall0

    def _check(self, context):
        reason = _crash_reason(self._state.Eval(context), floor=0.05)
        if reason is None and self._wall:
            results = self._contacts.Eval(context)
            for i in range(results.num_point_pair_contacts()):
                info = results.point_pair_contact_info(i)
                if self._body_index in (info.bodyA_index(), info.bodyB_index()):
                    reason = "the airframe touched the wall"
                    break
        if reason is None:
            return EventStatus.Succeeded()
        self.crash_reason, self.crash_time = reason, context.get_time()
        return EventStatus.ReachedTermination(self, f"crashed: {reason}")

    def _report(self, context):
        t = context.get_time()
        elapsed = time.perf_counter() - self._t_wall0
        print(f"{self._label} t = {t:6.2f} / {self._duration:g} s  wall {elapsed:6.1f} s  "
              f"(x{t / max(elapsed, 1e-9):.2f} real time)", file=sys.stderr, flush=True)
        return EventStatus.Succeeded()


def run(scenario: Scenario, out_dir: str | Path | None = None, progress: bool = True,
        plots: bool = True, meshcat=None, record: str | Path | None = None) -> RunResult:
    """Simulate ``scenario``; with ``out_dir`` write the results folder there.

    Progress goes to stderr (one line per 10 % of simulated time).  A
    :class:`RunMonitor` in the diagram ends the run early when the robot crashes (tilt beyond 60 deg, the body
    below 0.05 m, a non-finite state, or the airframe itself touching the wall);
    ``metrics["crashed"]``, ``crash_time`` and ``crash_reason`` then say so.

    ``meshcat`` (a ``pydrake.geometry.Meshcat``) shows the run live; ``record`` saves a
    self-contained Meshcat recording (``StaticHtml``) to that HTML file.

    Everything that can fail before the simulation is checked first: the scenario
    (:func:`check_scenario`), that ``out_dir`` and ``record`` can be written, and the
    folder's lock (:class:`apc_drake.io.ResultsFolder`: a second run into the same
    folder is refused).  The folder is written as a whole: a temporary sibling is filled,
    marked complete and swapped in, so ``out_dir`` holds either the previous run or this
    one, never a mix, also when the run is interrupted.
    """
    check_scenario(scenario)
    if record is not None:
        aio.check_output_file(record)
    with contextlib.ExitStack() as stack:
        folder = None
        if out_dir is not None:
            folder = aio.ResultsFolder(out_dir)
            tmp = stack.enter_context(folder)
        result = _simulate(scenario, progress, meshcat, record)
        if folder is not None:
            write_results(result, tmp, plots=plots)
            folder.commit({"scenario": scenario.name, "controller": scenario.controller,
                           "crashed": result.metrics["crashed"]})
            result.out_dir = Path(out_dir)
    return result


def run_to_files(scenario: Scenario, plots: bool = True) -> tuple[dict, dict]:
    """Simulate ``scenario`` and return (metrics, ``{file name: bytes}`` of its results
    folder): what a Dask worker sends back so that the client, which may be on another
    machine, writes the folder (:func:`store_files`)."""
    import tempfile

    check_scenario(scenario)
    result = _simulate(scenario, False, None, None)
    with tempfile.TemporaryDirectory(prefix="apc-run-") as tmp:
        write_results(result, Path(tmp), plots=plots)
        files = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}
    return result.metrics, files


def run_record(scenario: Scenario, keep_signals: bool = False) -> tuple[dict, dict]:
    """Simulate ``scenario`` for a study: (metrics as they read back from JSON, files)
    with the files ``scenario.yaml`` (resolved), ``metrics.json`` and, with
    ``keep_signals``, the compressed ``signals.npz``; no plots."""
    check_scenario(scenario)
    result = _simulate(scenario, False, None, None)
    files = {"scenario.yaml": dump_scenario(scenario).encode(),
             "metrics.json": aio.json_text(result.metrics).encode(),
             "provenance.json": aio.json_text(provenance()).encode()}
    if keep_signals:
        files["signals.npz"] = signals_bytes(result.signals)
    return json.loads(files["metrics.json"]), files


def stored_metrics(folder, scenario_yaml: str) -> dict | None:
    """The metrics of a complete results folder whose resolved scenario is the text
    ``scenario_yaml`` (what a resumed study need not run again); None otherwise."""
    folder = Path(folder)
    try:
        if aio.is_complete(folder) and (folder / "scenario.yaml").read_text() == scenario_yaml:
            return json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        pass
    return None


def store_files(target, files: dict, manifest: dict | None = None, lock: bool = True) -> Path:
    """Write ``files`` (name -> bytes) as the whole results folder ``target``
    (:class:`apc_drake.io.ResultsFolder`: old folder or new, never a mix)."""
    folder = aio.ResultsFolder(target, lock=lock)
    with folder as tmp:
        for name, data in files.items():
            aio.write_bytes(tmp / name, data)
        folder.commit(manifest)
    return Path(target)


def _simulate(scenario: Scenario, progress: bool, meshcat, record) -> RunResult:
    """Build, simulate and measure ``scenario`` (no results folder)."""
    t_compile = time.perf_counter()
    if progress and any(threads.cache_is_cold(m) for m in (condensing, qp_module, ukf_kernels)):
        print(f"[{scenario.name}] compiling the model kernels (the first run only: about "
              f"a minute on 2 cores, then cached)...", file=sys.stderr, flush=True)
    warm_up(scenario.nmpc, () if scenario.controller == "none" else (scenario.controller,),
            scenario.impedance)
    if progress and time.perf_counter() - t_compile > 1.0:
        print(f"[{scenario.name}] compiled the model kernels in "
              f"{time.perf_counter() - t_compile:.0f} s (cached for later runs)",
              file=sys.stderr, flush=True)
    if record is not None and meshcat is None:
        meshcat = Meshcat()
    if meshcat is not None:
        frame_camera(meshcat, scenario)         # framed on the robot and the wall
    builder = DiagramBuilder()
    loop = add_closed_loop(builder, scenario, meshcat=meshcat)
    duration = scenario.simulation.duration
    monitor = builder.AddNamedSystem("run_monitor", RunMonitor(
        scenario, loop.plant.GetBodyByName("body").index(), progress))
    builder.Connect(loop.station.GetOutputPort("plant_state"),
                    monitor.GetInputPort("plant_state"))
    if scenario.wall.enabled:
        builder.Connect(loop.station.GetOutputPort("contact_results"),
                        monitor.GetInputPort("contact_results"))
    diagram = builder.Build()
    diagram.set_name(f"closed_loop_{scenario.name}")
    loop = dc.replace(loop, diagram=diagram)
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator, simulator)
    if meshcat is not None and record is None and scenario.simulator.target_realtime_rate == 0:
        simulator.set_target_realtime_rate(1.0)      # a live view plays in real time
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(scenario.random_seed))
    apply_station_mismatch(loop.station, context, scenario)
    controllers = nmpc_systems(loop.controller) if loop.controller is not None else []
    for system in controllers:
        system.clear_timing_log()
    t_wall0 = time.perf_counter()
    monitor.start(t_wall0)
    if record is not None:
        meshcat.StartRecording(frames_per_second=30.0, set_visualizations_while_recording=False)
    with threads.limited():
        simulator.Initialize()
        simulator.AdvanceTo(duration)
    if record is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
        aio.write_owned_file(record, meshcat.StaticHtml())
    wall = time.perf_counter() - t_wall0
    sim_time = context.get_time()

    N = scenario.nmpc.num_intervals
    signals = {}
    for name, logger in loop.loggers.items():
        log = logger.FindLog(context)
        data = log.data().T.copy()
        signals[name] = Signal(log.sample_times().copy(), data,
                               _columns(name, data.shape[1], N))
    if controllers:
        timings = controllers[0].timing_log()
        signals["solve_times"] = Signal(timings[:, 0], timings[:, 1:], list(TIMING_FIELDS[1:]))
    metrics = compute_metrics(scenario, signals, wall, sim_time)
    if scenario.wall.enabled:
        metrics.update(contact_metrics(scenario, signals))
        if "surface_estimate" in signals:
            metrics.update(surface_metrics(scenario, signals))
    if "body_estimate" in signals:
        metrics.update(estimation_metrics(signals))
    metrics["crashed"] = monitor.crash_reason is not None
    metrics["crash_time"] = monitor.crash_time
    metrics["crash_reason"] = monitor.crash_reason
    metrics["warnings"] = scenario_warnings(scenario) + run_warnings(metrics)
    result = RunResult(scenario, signals, metrics, None, monitor.crash_reason)
    if progress:
        print(f"[{scenario.name}/{scenario.controller}] done: {sim_time:.2f} s simulated in "
              f"{wall:.1f} s (x{metrics['realtime_factor']:.2f} real time)",
              file=sys.stderr, flush=True)
    return result


def format_solve_times(table: dict) -> str:
    if not table:
        return "No controller in this run.\n"
    lines = ["| quantity | min | median | p90 | p99 | max |", "|---|---|---|---|---|---|"]
    for name, row in table.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[k]:.3f}" for k in
                                                   ("min", "median", "p90", "p99", "max")) + " |")
    return "\n".join(lines) + "\n"


def write_results(result: RunResult, out: Path, plots: bool = True) -> None:
    """The files of a results folder, written into ``out`` (run() passes the temporary
    folder it then swaps in)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    aio.write_text(out / "scenario.yaml", dump_scenario(result.scenario))
    save_signals(out / "signals.npz", result.signals)
    aio.write_json(out / "metrics.json", result.metrics)
    aio.write_json(out / "provenance.json", provenance())
    aio.write_text(out / "solve_times.md", format_solve_times(solve_time_table(result.signals)))
    if plots:
        plot_run(result.scenario, result.signals, out)
