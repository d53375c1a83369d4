"""Controller blocks: PAC, the SoTA baseline (admittance filter + tracking NMPC)."""

from apc_drake.control.blocks import (CONTROLLER_FACTORIES, SOLVER_STATUS_FIELDS, NmpcSystem,
                                      make_admittance_filter, make_controller,
                                      make_pac_controller, make_sota_controller, nmpc_systems)

__all__ = ["CONTROLLER_FACTORIES", "SOLVER_STATUS_FIELDS", "NmpcSystem",
           "make_admittance_filter", "make_controller", "make_pac_controller",
           "make_sota_controller", "nmpc_systems"]
