"""The true force on the tool tip, from the plant's contact results."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import Value
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import LeafSystem


class ToolContactForce(LeafSystem):
    """Sum of the contact forces on the tool tip body plus the applied external force.

    .. pydrake_system::

        name: ToolContactForce
        input_ports:
        - contact_results
        - external_force
        output_ports:
        - force

    ``force`` (3, N, W): the total environment force on the tool tip (f_c of the model).
    Reads the point-pair contact results of the tool body and, for hydroelastic contact,
    the contact surfaces that involve one of ``tool_geometries`` (the tip's collision
    GeometryIds): ``F_Ac_W`` acts on the body of the surface's geometry M.
    """

    def __init__(self, tool_body_index, tool_geometries=()):
        super().__init__()
        self._tool = tool_body_index
        self._geometries = frozenset(tool_geometries)
        self.DeclareAbstractInputPort("contact_results", Value(ContactResults()))
        self.DeclareVectorInputPort("external_force", 3)
        self.DeclareVectorOutputPort("force", 3, self._calc)

    def contact_force(self, results: ContactResults) -> np.ndarray:
        """Contact force on the tool tip (W) in one ContactResults."""
        f = np.zeros(3)
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            if info.bodyB_index() == self._tool:     # contact_force() acts on body B
                f += info.contact_force()
            elif info.bodyA_index() == self._tool:
                f -= info.contact_force()
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            if surface.id_M() in self._geometries:       # F_Ac_W acts on M's body
                f += info.F_Ac_W().translational()
            elif surface.id_N() in self._geometries:
                f -= info.F_Ac_W().translational()
        return f

    def _calc(self, context, output):
        results = self.get_input_port(0).Eval(context)
        output.SetFromVector(self.contact_force(results) + self.get_input_port(1).Eval(context))
