"""No compilation inside the control loop: after ``warm_up()`` a run adds no signature to
any compiled kernel (numba's dispatchers), whatever the controller, the sensors or the
active bounds."""

import json

import numba
import pytest

from apc_drake.config import load_scenario
from apc_drake.nmpc import active_set, codegen, condensing
from apc_drake.scenarios.run import run, warm_up
from apc_drake.sensing import ukf_kernels
from conftest import ROOT


def _signatures() -> dict:
    out = {}
    for module in (condensing, active_set, ukf_kernels, *codegen.loaded_modules()):
        for name, obj in vars(module).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                out[f"{module.__name__}.{name}"] = set(map(str, obj.signatures))
    return out


CASES = [
    ("free_flight_pulse.yaml", "{simulation: {duration: 0.5}, external_force: {start: 0.1, "
                               "end: 0.5}}"),
    ("free_flight_pulse.yaml", "{controller: sota, estimation: perfect, simulation: "
                               "{duration: 0.5}, external_force: {start: 0.1, end: 0.5}}"),
    # the saturated cell: constrained QPs, hot starts and the active-set refinement
    ("free_flight_pulse.yaml", "{estimation: perfect, simulation: {duration: 0.8}, "
                               "external_force: {start: 0.1, end: 0.8}, impedance: {mass: [], "
                               "damping: [], stiffness: [], apparent_mass: 0.28, "
                               "damping_ratio: 1.5}}"),
    ("wall_push.yaml", "{simulation: {duration: 1.6}}"),
]


def test_a_run_compiles_nothing_after_warm_up():
    warm_up()
    before = _signatures()
    assert sum(len(v) for v in before.values()) >= 8      # the kernels are there
    for path, override in CASES:
        result = run(load_scenario(ROOT / "diagrams" / path, overrides=[override]),
                     progress=False, plots=False)
        assert result.metrics["qp_failures"] == 0
    after = _signatures()
    new = {k: sorted(after[k] - before.get(k, set())) for k in after
           if after[k] - before.get(k, set())}
    assert not new, new


def test_the_check_sees_a_new_signature():
    """The test above can fail: calling a kernel with a new argument type adds one."""
    warm_up()
    before = _signatures()
    import numpy as np
    out = np.empty(16)
    x = np.zeros(16)
    x[6] = 1.0
    ukf_kernels.imu_step(x, np.zeros(3), np.zeros(3), 1, out)   # an int dt: a new signature
    after = _signatures()
    assert after["apc_drake.sensing.ukf_kernels.imu_step"] != before[
        "apc_drake.sensing.ukf_kernels.imu_step"]


def test_each_kernel_is_compiled_once_in_a_run():
    """At most one numba signature per kernel of the condensing, the UKF and the generated
    model after a run's warm-up (in a fresh process): a second signature compiles the kernel,
    and the generated functions it calls, once more (seconds each on a first run)."""
    import json
    import subprocess
    import sys

    code = """
import json, numba
from apc_drake import threads
threads.configure_environment()
from apc_drake.nmpc import codegen, condensing
from apc_drake.scenarios.run import warm_up
from apc_drake.sensing import ukf_kernels
warm_up(controllers=("pac",))
counts = {}
for module in (condensing, ukf_kernels, *codegen.loaded_modules()):
    for name, obj in vars(module).items():
        if isinstance(obj, numba.core.registry.CPUDispatcher):
            counts[module.__name__.split("_")[-1] + "." + name] = len(obj.signatures)
print(json.dumps(counts))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=1200)
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(counts) >= 20
    # (0: a kernel only called by others, which were loaded from numba's cache whole)
    assert {k: v for k, v in counts.items() if v > 1} == {}


PROBE = '''
from numba import njit


@njit(cache=True)
def twice(x):
    return 2.0 * x


def warm_up():
    twice(1.0)
'''


def test_a_cold_cache_compiles_in_a_helper_process(tmp_path, monkeypatch):
    """threads.start_warm_ups: a module whose numba cache is cold is warmed up in a
    helper process, and this process then loads its kernels from the cache."""
    import os

    from apc_drake import threads

    (tmp_path / "apc_warm_up_probe.py").write_text(PROBE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(tmp_path)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    import apc_warm_up_probe as probe

    assert threads.cache_is_cold(probe)
    threads.start_warm_ups(("apc_warm_up_probe",))
    assert "apc_warm_up_probe" in threads._helpers
    threads.join_warm_ups(timeout=300)
    assert threads._helpers["apc_warm_up_probe"].returncode == 0
    threads.stop_warm_ups()
    assert not threads._helpers
    assert not threads.cache_is_cold(probe)
    probe.warm_up()
    assert sum(probe.twice.stats.cache_hits.values()) == 1
    assert not probe.twice.stats.cache_misses
    threads.start_warm_ups(("apc_warm_up_probe",))       # warm: no helper
    assert not threads._helpers


COUNT_COMPILES = """
import json, sys
from numba.core import event
from apc_drake import threads
threads.configure_environment()
compiled = []
class Listener(event.Listener):
    def on_start(self, ev):
        d = ev.data.get("dispatcher")
        compiled.append(getattr(d, "__qualname__", "?") + " " + getattr(d, "__module__", "?"))
    def on_end(self, ev):
        pass
event.register("numba:compile", Listener())
# the listener sees a compile (a new kernel, before the runs)
from numba import njit
njit(lambda v: 2.0 * v)(1.0)
probe = len(compiled)
del compiled[:]
from apc_drake.cli import main
for controller in ("pac", "sota"):
    code = main(["run", sys.argv[1], "--quiet", "--out", sys.argv[2] + "/" + controller,
                 "--set", "{controller: %s, simulation: {duration: 0.3}}" % controller])
    assert code == 0, code
print(json.dumps({"runs": compiled, "probe": probe}))
"""


@pytest.mark.slow
def test_apc_compile_leaves_nothing_for_the_first_run_to_compile(tmp_path):
    """``apc compile SCENARIO`` in empty caches (the README's set-up order), then a run
    of that scenario with each controller compiles no numba kernel: the generated
    prediction model (here the rotational impedance's) and every kernel come from the
    caches."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, APC_DRAKE_CACHE=str(tmp_path / "apc"),
               NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    scenario = str(ROOT / "diagrams" / "torque_pulse.yaml")
    done = subprocess.run([sys.executable, "-m", "apc_drake.cli", "compile", scenario],
                          env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr
    assert "compiled in" in done.stdout and "apc compile: torque_pulse" in done.stderr
    out = subprocess.run([sys.executable, "-c", COUNT_COMPILES, scenario, str(tmp_path)],
                         env=env, capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    assert counts["runs"] == []
    assert counts["probe"] >= 1


def test_apc_compile_names_a_bad_field(capsys):
    from apc_drake.cli import main

    assert main(["compile", "--set", "{nmpc: {horizon: 1.0}}"]) == 2   # --set, no scenario
    assert "--set needs a SCENARIO" in capsys.readouterr().err

    code = main(["compile", str(ROOT / "diagrams" / "hover.yaml"), "--set",
                 "{nmpc: {horizn: 1.0}}"])
    assert code == 2
    assert "nmpc.horizn" in capsys.readouterr().err
