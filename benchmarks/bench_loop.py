"""Closed-loop cost per simulated second, split by block, for both controllers with and
without the sensors.

Runs as users run: one thread per process (set before NumPy starts, as the ``apc``
command does), the same warm-up, the real diagrams of ``build_closed_loop``.  Python
blocks are timed by wrapping their callbacks; the C++ part is split by simulating the
station alone (plant only, then with the sensor chain) and the closed loop with and
without its loggers.  Prints, per configuration, seconds of wall time per simulated
second for each block, the total and the real-time factor (median of ``--repeat``).

    python benchmarks/bench_loop.py [--seconds 5] [--repeat 3]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import collections  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from pydrake.common import RandomGenerator  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from apc_drake.config import load_scenario  # noqa: E402
from apc_drake.control.blocks import NmpcSystem  # noqa: E402
from apc_drake.hexarotor.plant import (FtSensorWrench, RotorActuators,  # noqa: E402
                                       ToolWrenchApplier)
from apc_drake.scenarios.build import build_closed_loop  # noqa: E402
from apc_drake.scenarios.contact import ToolContactForce  # noqa: E402
from apc_drake.scenarios.run import warm_up  # noqa: E402
from apc_drake.scenarios.sources import ReferenceSource  # noqa: E402
from apc_drake.scenarios.station import TrueState, make_hexarotor_station  # noqa: E402
from apc_drake.sensing.estimator import UkfEstimator  # noqa: E402
from apc_drake.sensing.ft import ForcePath  # noqa: E402
from apc_drake.sensing.mocap import MocapSampler  # noqa: E402

SCENARIO = "diagrams/free_flight_pulse.yaml"
TIMERS = collections.defaultdict(float)
_STACK = []          # [label, start] of the timed callbacks now running (innermost last)
PYTHON_BLOCKS = {     # label: the (class, callbacks) whose time it is charged
    "controller (NMPC update)": [(NmpcSystem, ["_update", "_calc_command", "_calc_prediction",
                                               "_calc_status", "_calc_chi"])],
    "UKF": [(UkfEstimator, ["_update", "_calc_estimate"])],
    "mocap sampler": [(MocapSampler, ["_update"])],
    "force path": [(ForcePath, ["_calc"])],
    "reference source": [(ReferenceSource, ["_calc"])],
    "true state / true force": [(TrueState, ["_calc"])],
    "rotor actuators": [(RotorActuators, ["_update"])],
    "tool wrench applier, FT readout": [(ToolWrenchApplier, ["_calc"]),
                                        (FtSensorWrench, ["_calc"])],
}
ToolContactForce_calc = ToolContactForce._calc


def _instrument():
    for label, parts in PYTHON_BLOCKS.items():
        for cls, name in ((cls, name) for cls, names in parts for name in names):
            original = getattr(cls, name)

            def timed(self, *args, _f=original, _label=label):
                return _exclusive(_label, _f, self, *args)
            setattr(cls, name, timed)

    def contact(self, *args):
        return _exclusive("true state / true force", ToolContactForce_calc, self, *args)
    ToolContactForce._calc = contact


def _exclusive(label, f, *args):
    """Run f, charging its time to ``label`` minus the time of timed callbacks it calls
    (a controller update evaluates the estimator's output: that time is the estimator's)."""
    now = time.perf_counter()
    if _STACK:
        parent = _STACK[-1]
        TIMERS[parent[0]] += now - parent[1]
    frame = [label, now]
    _STACK.append(frame)
    try:
        return f(*args)
    finally:
        end = time.perf_counter()
        TIMERS[label] += end - frame[1]
        _STACK.pop()
        if _STACK:
            _STACK[-1][1] = end


def _overrides(controller, estimation, seconds):
    return [f"{{controller: {controller}, estimation: {estimation}, simulation: "
            f"{{duration: {seconds}}}, external_force: {{start: {seconds / 5}, "
            f"end: {seconds}}}}}"]


def _simulate(diagram, seconds):
    simulator = Simulator(diagram)
    diagram.SetRandomContext(simulator.get_mutable_context(), RandomGenerator(1))
    simulator.Initialize()
    with threads.limited():
        t0 = time.perf_counter()
        simulator.AdvanceTo(seconds)
        return time.perf_counter() - t0


def _station_alone(estimation, seconds):
    """The station with its inputs fixed (hover thrusts held): plant, sensors, UKF."""
    scenario = load_scenario(SCENARIO, overrides=_overrides("none", estimation, seconds))
    station = make_hexarotor_station(scenario)
    simulator = Simulator(station)
    ctx = simulator.get_mutable_context()
    station.SetRandomContext(ctx, RandomGenerator(1))
    station.GetInputPort("thrust_rate_command").FixValue(ctx, np.zeros(6))
    station.GetInputPort("external_force").FixValue(ctx, np.zeros(3))
    simulator.Initialize()
    with threads.limited():
        t0 = time.perf_counter()
        simulator.AdvanceTo(seconds)
        return time.perf_counter() - t0


def measure(controller, estimation, seconds):
    """One configuration: {block: seconds of wall time per simulated second}."""
    scenario = load_scenario(SCENARIO, overrides=_overrides(controller, estimation, seconds))
    TIMERS.clear()
    plant_py = {}
    plant_only = _station_alone("perfect", seconds)
    plant_py["perfect"] = dict(TIMERS)
    TIMERS.clear()
    with_sensors = _station_alone("ukf", seconds) if estimation == "ukf" else None
    sensors_py = dict(TIMERS)
    TIMERS.clear()
    total = _simulate(build_closed_loop(scenario).diagram, seconds)
    TIMERS.clear()
    # the blocks' shares from the run without loggers, so that the callbacks only a
    # logger asks for (the controller's status and impedance-state ports) are the
    # loggers' cost, not counted twice
    unlogged = _simulate(build_closed_loop(scenario, log_signals=False).diagram, seconds)
    blocks = dict(TIMERS)
    TIMERS.clear()
    rows = {k: v / seconds for k, v in blocks.items()}
    py_plant = sum(plant_py["perfect"].values())
    rows["plant: MultibodyPlant + SAP + propellers (C++)"] = (plant_only - py_plant) / seconds
    if with_sensors is not None:
        cpp_sensors = (with_sensors - sum(sensors_py.values())) - (plant_only - py_plant)
        rows["IMU, FT sensor, Butterworth, mocap delay (C++)"] = cpp_sensors / seconds
    rows["loggers (signals, and the callbacks only they ask for)"] = max(
        total - unlogged, 0.0) / seconds
    rows["total"] = total / seconds
    # what no block accounts for: Drake's event dispatch and the crossings into Python
    rows["other (event dispatch, Python callbacks' framework cost)"] = max(
        rows["total"] - sum(v for k, v in rows.items() if k != "total"), 0.0)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    warm_up()
    _instrument()
    configs = [(c, e) for e in ("ukf", "perfect") for c in ("pac", "sota")]
    results = {cfg: collections.defaultdict(list) for cfg in configs}
    for _ in range(args.repeat):
        for cfg in configs:                 # interleaved, so machine noise hits all alike
            for k, v in measure(*cfg, args.seconds).items():
                results[cfg][k].append(v)
    print(f"Cost per simulated second (s), median of {args.repeat} runs of {args.seconds:g} s "
          f"(free-flight pulse), {threads.thread_count()} thread(s) per process")
    names = sorted({k for r in results.values() for k in r if k != "total"},
                   key=lambda k: (k.startswith("other"), k))
    header = "| block | " + " | ".join(f"{c.upper()} {'sensors' if e == 'ukf' else 'perfect'}"
                                       for c, e in configs) + " |"
    print(header)
    print("|---" * (len(configs) + 1) + "|")
    for name in names + ["total"]:
        cells = []
        for cfg in configs:
            v = results[cfg].get(name)
            cells.append(f"{np.median(v):.3f}" if v else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("| real-time factor | " + " | ".join(
        f"{1.0 / np.median(results[cfg]['total']):.2f}x" for cfg in configs) + " |")


if __name__ == "__main__":
    main()
