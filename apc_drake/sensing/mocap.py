"""Motion capture of the body pose: samples with noise and dropouts, then latency.

.. pydrake_system::

    name: mocap
    input_ports:
    - plant_state
    output_ports:
    - sample

``sample`` (9) = ``[valid, t_taken, p_WB (3), q_WB (4)]``: every ``1 / mocap.rate`` s the body
pose is taken with Gaussian position noise (``position_noise`` per axis) and a rotation
error ``exp(phi)``, ``phi ~ N(0, attitude_noise^2 I)`` applied on the body side; inside a
``dropouts`` window no sample is taken and the previous one is held (its ``t_taken``
tells that it is old).  With ``latency > 0`` a Drake ``DiscreteTimeDelay`` delivers each
sample that much later (resolved to the 1 ms delay clock).  ``valid`` is 0 before the
first sample arrives (all zeros, also in an empty delay line).  The noise comes from a
``RandomSource`` (Context random state).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import DiscreteTimeDelay, RandomSource

from apc_drake.config import MocapConfig
from apc_drake.hexarotor.rotation import quat_multiply_exp_one

DELAY_STEP = 1e-3
"""Clock of the latency delay line (s)."""
SAMPLE_SIZE = 9


class MocapSampler(LeafSystem):
    """Takes the noisy samples (see the module docstring); inputs ``plant_state`` (13,
    free-body MultibodyPlant state) and ``noise`` (6 standard normals), output
    ``sample`` (9)."""

    def __init__(self, mocap: MocapConfig):
        super().__init__()
        self.cfg = mocap
        self._dropouts = [tuple(w) for w in mocap.dropouts]
        self._position_noise = float(mocap.position_noise)
        self._attitude_noise = math.radians(mocap.attitude_noise)
        self._state_port = self.DeclareVectorInputPort("plant_state", 13)
        self._noise_port = self.DeclareVectorInputPort("noise", 6)
        init = np.zeros(SAMPLE_SIZE)
        self._sample = self.DeclareDiscreteState(init)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / mocap.rate, 0.0, self._update)
        self.DeclareStateOutputPort("sample", self._sample)

    def _update(self, context, state):
        t = context.get_time()
        if any(a <= t < b for a, b in self._dropouts):
            return
        x = self._state_port.Eval(context)
        n = self._noise_port.Eval(context)
        out = np.empty(SAMPLE_SIZE)
        out[0], out[1] = 1.0, t
        out[2:5] = x[4:7] + self._position_noise * n[0:3]
        q = x[0:4] / math.sqrt(float(x[0:4] @ x[0:4]))
        out[5:9] = quat_multiply_exp_one(q, self._attitude_noise * n[3:6])
        state.get_mutable_vector(self._sample).SetFromVector(out)


def latency_steps(mocap: MocapConfig) -> int:
    """Length of the latency delay line (1 ms steps)."""
    return int(round(mocap.latency / DELAY_STEP))


def make_mocap(mocap: MocapConfig) -> "Diagram":
    """The mocap block of the module docstring."""
    builder = DiagramBuilder()
    sampler = builder.AddNamedSystem("sampler", MocapSampler(mocap))
    noise = builder.AddNamedSystem("noise", RandomSource(RandomDistribution.kGaussian, 6,
                                                         1.0 / mocap.rate))
    builder.Connect(noise.get_output_port(), sampler.GetInputPort("noise"))
    builder.ExportInput(sampler.GetInputPort("plant_state"), "plant_state")
    steps = latency_steps(mocap)
    if steps > 0:
        delay = builder.AddNamedSystem("latency", DiscreteTimeDelay(DELAY_STEP, steps,
                                                                    SAMPLE_SIZE))
        builder.Connect(sampler.get_output_port(), delay.get_input_port())
        builder.ExportOutput(delay.get_output_port(), "sample")
    else:
        builder.ExportOutput(sampler.get_output_port(), "sample")
    diagram = builder.Build()
    diagram.set_name("mocap")
    return diagram
