"""No compilation inside the control loop: after ``warm_up()`` a run adds no signature to
any compiled kernel (numba's dispatchers), whatever the controller, the sensors or the
active bounds."""

import numba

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
