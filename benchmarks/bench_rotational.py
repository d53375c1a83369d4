"""RTI step time of PAC and the tracking NMPC without and with the rotational impedance
(apc_drake.nmpc.models.rotational), in one process: 400 steps at hover with 0.1 N m held
(the first 50 dropped).  Run: python benchmarks/bench_rotational.py"""
import time
from pathlib import Path
import numpy as np
from apc_drake.config import load_scenario
from apc_drake.control.blocks import hold_torque, initial_memory
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.nmpc.ocp import OcpModel, hover_reference
from apc_drake.nmpc.rti import NmpcController
import dataclasses as dc

s = load_scenario(Path(__file__).resolve().parents[1] / "diagrams" / "torque_pulse.yaml")
off = dc.replace(s.impedance, rotational=dc.replace(s.impedance.rotational, enabled=False))
model = RobotModel.from_config(s.robot)
for name, imp, use in (("pac", off, True), ("pac_rotational", s.impedance, True),
                       ("tracking", off, False), ("tracking_rotational", s.impedance, False)):
    ocp = OcpModel(s.robot, s.nmpc, imp, use)
    ctl = NmpcController(ocp, 0.004)
    m = initial_memory(ctl)
    x = np.zeros(ocp.robot_size); x[0:3] = [0.4, 0, 1.0]; x[6] = 1; x[13:19] = model.hover_thrust
    if ocp.rotational: x[22:25] = 0.1
    refs = hover_reference(x[0:3], ocp.N + 1)
    times = []
    for k in range(400):
        t0 = time.perf_counter()
        _, m, _ = ctl.control(m, x, refs)
        m = hold_torque(ocp, m, x)
        times.append(time.perf_counter() - t0)
    t = 1e3 * np.array(times[50:])
    print(f"{name:20s} nx={ocp.nx:2d}  median {np.median(t):.3f} ms  p90 {np.percentile(t, 90):.3f} ms  status {m.status}")
