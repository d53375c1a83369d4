"""Controller blocks: PAC, the SoTA baseline (admittance filter + tracking NMPC)."""

from apc_drake.control.blocks import (ESTIMATED_STATE_SIZE, SOLVER_STATUS_FIELDS,
                                      NmpcSystem, make_admittance_filter, make_controller)

__all__ = ["ESTIMATED_STATE_SIZE", "SOLVER_STATUS_FIELDS", "NmpcSystem",
           "make_admittance_filter", "make_controller"]
