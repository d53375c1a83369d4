"""What Drake's systems framework costs the closed loop per step, apart from the blocks'
own work: the simulator's steps and the diagram's systems, the cost of one more system of
each kind, the steps the motion capture adds off the plant's 1 ms grid, and the
plant's output ports computed from its state instead of sampled at its step.

Runs as ``apc`` runs (one thread per process, the same warm-up) on the free-flight pulse
with PAC and the sensors.  Every variant is built in this one process and simulated in
turn, in 1 s chunks (the order reversed every round), so that machine noise hits all of
them alike; prints each variant's simulator steps per simulated second, its median and
fastest chunk (s of wall time per simulated second) and, for the added systems, the cost
of one system from each.

With ``--witness``, then: what the Simulator's witness-function query costs a Python
block.  After every step with an unrestricted update (a discrete MultibodyPlant's step is
one) the Simulator asks every system for its witness functions; for a Python block
pydrake looks for a Python override by name.  A discrete plant with ten Python blocks is
timed in child processes (twice each, in turn) with the blocks as they are, with an
override that returns ``[]``, and with the name bound to pydrake's C++
``GetWitnessFunctions`` (pybind11 then caches the block as not overriding; with Drake 1.58
this crashes, which the table reports).

    python benchmarks/bench_framework.py [--added 20] [--rounds 6] [--witness] [--only-witness]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import collections  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from pydrake.common import RandomGenerator  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem  # noqa: E402
from pydrake.systems.primitives import (ConstantVectorSource, LogVectorOutput,  # noqa: E402
                                        PassThrough)

from apc_drake.config import load_scenario  # noqa: E402
from apc_drake.scenarios.build import add_closed_loop  # noqa: E402
from apc_drake.scenarios.run import warm_up  # noqa: E402

SCENARIO = "diagrams/free_flight_pulse.yaml"
BASE = "{controller: pac, estimation: ukf, simulation: {duration: 1000}, " \
       "external_force: {start: 1, end: 1000}}"


class _PythonBlock(LeafSystem):
    """The smallest Python block: one output computed from nothing."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort("y", 3, self._calc)

    def _calc(self, context, output):
        output.SetFromVector(np.zeros(3))


def _build(extra: str, count: int, override: str = "{}"):
    """The closed loop with ``count`` systems of kind ``extra`` added; returns the
    simulator (advanced past its start) and the number of systems added (the
    pass-throughs and loggers read one added constant source, counted with them)."""
    builder = DiagramBuilder()
    add_closed_loop(builder, load_scenario(SCENARIO, overrides=[BASE, override]))
    added = count
    if count and extra in ("pass-through", "logger"):
        source = builder.AddSystem(ConstantVectorSource(np.zeros(3)))
        added += 1
    for _ in range(count):
        if extra == "pass-through":         # a C++ system on a constant input
            block = builder.AddSystem(PassThrough(3))
            builder.Connect(source.get_output_port(), block.get_input_port())
        elif extra == "python":
            builder.AddSystem(_PythonBlock())
        elif extra == "logger":              # a 100 Hz logger of a constant
            LogVectorOutput(source.get_output_port(), builder, 0.01)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    diagram.SetRandomContext(simulator.get_mutable_context(), RandomGenerator(1))
    simulator.Initialize()
    simulator.AdvanceTo(0.5)
    return simulator, added


def _leaves(system) -> collections.Counter:
    """Leaf systems by kind: Python blocks (pydrake.LeafSystem subclasses written in
    Python) and C++ ones."""
    counts = collections.Counter()
    if isinstance(system, Diagram):
        for child in system.GetSystems():
            counts += _leaves(child)
    else:
        # a pydrake class is a bound C++ system (pydrake's own Python systems are not
        # in this loop)
        counts["python" if type(system).__module__.split(".")[0] != "pydrake" else "C++"] += 1
        if type(system).__name__ == "VectorLogSink":
            counts["of which loggers"] += 1
    return counts


WITNESS_CHILD = r"""
import sys, time
import numpy as np
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

class Base(LeafSystem):
    pass

if sys.argv[1] == "override":
    Base.DoGetWitnessFunctions = lambda self, context: []
elif sys.argv[1] == "cached":
    Base.DoGetWitnessFunctions = LeafSystem.GetWitnessFunctions

class Block(Base):
    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort("y", 1, lambda context, out: out.SetFromVector([1.0]))

builder = DiagramBuilder()
plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
plant.AddRigidBody("ball", SpatialInertia.SolidSphereWithMass(1.0, 0.1))
plant.Finalize()
for _ in range(10):
    builder.AddSystem(Block())
simulator = Simulator(builder.Build())
simulator.AdvanceTo(0.1)
times = []
for _ in range(7):
    start = time.perf_counter()
    simulator.AdvanceTo(simulator.get_context().get_time() + 2.0)
    times.append((time.perf_counter() - start) / 2000)
print(np.median(times))
"""
WITNESS_VARIANTS = {"as they are": "none", "override returning []": "override",
                    "bound to the C++ GetWitnessFunctions": "cached"}


def _witness_child(mode: str) -> str:
    """One child run: its time per step (us), or what went wrong."""
    try:
        child = subprocess.run([sys.executable, "-c", WITNESS_CHILD, mode],
                               capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return "timed out (300 s)"
    if child.returncode < 0:
        return f"crashed (signal {-child.returncode})"
    if child.returncode > 0:
        last = (child.stderr.strip().splitlines() or ["no message"])[-1]
        return f"failed (exit {child.returncode}: {last[:80]})"
    try:
        return f"{1e6 * float(child.stdout.strip().splitlines()[-1]):.1f}"
    except (ValueError, IndexError):
        return f"unreadable output {child.stdout.strip()[:40]!r}"


def witness_table(repeats: int = 2) -> None:
    """Print the ten-block plant's time per step for each variant (see the docstring)."""
    results = {name: [] for name in WITNESS_VARIANTS}
    for _ in range(repeats):
        for name, mode in WITNESS_VARIANTS.items():
            results[name].append(_witness_child(mode))
    import importlib.metadata

    print(f"\nA discrete plant with 10 Python blocks, us per step, {repeats} runs each "
          f"(Python {sys.version.split()[0]}, Drake {importlib.metadata.version('drake')}):")
    print("| the blocks' witness query | us per step |")
    print("|---|---|")
    for name, cells in results.items():
        print(f"| {name} | {', '.join(cells)} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--added", type=int, default=20,
                        help="systems of each kind added to the loop (default 20)")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--witness", action="store_true",
                        help="also time the witness-function query (child processes)")
    parser.add_argument("--only-witness", action="store_true",
                        help="time only the witness-function query")
    args = parser.parse_args()
    if args.added < 1 or args.rounds < 1:
        parser.error("--added and --rounds must be at least 1")
    if args.only_witness:
        witness_table()
        return
    warm_up()
    variants = {
        "the loop as built": _build("", 0),
        f"+{args.added} C++ pass-throughs": _build("pass-through", args.added),
        f"+{args.added} Python blocks": _build("python", args.added),
        f"+{args.added} loggers at 100 Hz": _build("logger", args.added),
        "motion capture at 125 Hz (on the 1 ms grid)": _build(
            "", 0, "{sensors: {mocap: {rate: 125}}}"),
        "motion capture at 200 Hz (on the 1 ms grid)": _build(
            "", 0, "{sensors: {mocap: {rate: 200}}}"),
        "the plant's output ports not sampled": _build(
            "", 0, "{simulation: {plant: {use_sampled_output_ports: false}}}"),
    }
    added = {name: n for name, (_, n) in variants.items()}
    variants = {name: simulator for name, (simulator, _) in variants.items()}
    base = variants["the loop as built"]
    start_steps = {name: (sim.get_num_steps_taken(), sim.get_context().get_time())
                   for name, sim in variants.items()}
    times = {name: [] for name in variants}
    names = list(variants)
    with threads.limited():
        for r in range(args.rounds):
            for name in (names if r % 2 == 0 else names[::-1]):
                simulator = variants[name]
                t = simulator.get_context().get_time()
                start = time.perf_counter()
                simulator.AdvanceTo(t + 1.0)
                times[name].append(time.perf_counter() - start)
    steps = {name: (sim.get_num_steps_taken() - start_steps[name][0])
             / (sim.get_context().get_time() - start_steps[name][1])
             for name, sim in variants.items()}
    leaves = _leaves(base.get_system())
    print(f"free-flight pulse, PAC, sensors; {threads.thread_count()} thread(s); "
          f"{args.rounds} chunks of 1 s per variant")
    if args.rounds < 3 or args.added < 10:
        print("(fewer than 3 rounds or 10 added systems: the machine's noise dominates "
              "the per-system figures)")
    print(f"simulator steps per simulated second: {steps['the loop as built']:.0f}; "
          f"leaf systems: "
          f"{leaves['C++'] + leaves['python']} ({leaves['C++']} C++, of them "
          f"{leaves['of which loggers']} loggers; {leaves['python']} Python)")
    ref = times["the loop as built"]
    print("| variant | steps per simulated s | median | fastest | per added system, from "
          "the median / fastest (ms per simulated s) |")
    print("|---|---|---|---|---|")
    for name in names:
        ts = times[name]
        n = added[name]
        per = (f"{1e3 * (np.median(ts) - np.median(ref)) / n:+.2f} / "
               f"{1e3 * (min(ts) - min(ref)) / n:+.2f}" if n else "")
        print(f"| {name} | {steps[name]:.0f} | {np.median(ts):.4f} | {min(ts):.4f} | "
              f"{per} |")
    if args.witness:
        witness_table()


if __name__ == "__main__":
    main()
