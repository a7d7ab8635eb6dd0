"""Names and inputs of the structure functions: the compiled Riccati recursion and condensing.

They depend on the OCP's sizes, weights and bounds, not on its model, so OCPs that differ
only in the model share one compiled library.
"""

from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np

from groundstation.control.ocp import OcpDefinition

__all__ = ["stage_data_symbols", "structure_tag"]


def structure_tag(ocp: OcpDefinition) -> str:
    """Name of the structure functions: they depend on the OCP's sizes, weights and bounds,
    not on its model, so OCPs that differ only in the model share one compiled library. The
    digest keeps the C symbols of different structures distinct within one process."""
    h = hashlib.sha256(repr((ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh)).encode())
    for a in (ocp.q_diag, ocp.r_diag, ocp.p_diag, ocp.u_lb, ocp.u_ub):
        h.update(np.asarray(a, dtype=float).tobytes())
    if ocp.nh:
        h.update(np.asarray(ocp.h_lb, dtype=float).tobytes())
        h.update(np.asarray(ocp.h_ub, dtype=float).tobytes())
    return f"rti_{ocp.nx}x{ocp.nu}x{ocp.nh}_n{ocp.horizon_steps}_{h.hexdigest()[:10]}"


def stage_data_symbols(ocp: OcpDefinition):
    """MX inputs of the structure functions: the stage linearization (outputs of the
    compiled stage functions) and the linearization point and references, as columns."""
    n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
    sym = {
        "F": ca.MX.sym("F", nx, n),
        "A": ca.MX.sym("A", nx, nx * n),
        "B": ca.MX.sym("B", nx, nu * n),
        "Xl": ca.MX.sym("Xl", nx, n),
        "Ul": ca.MX.sym("Ul", nu, n),
        "Xr": ca.MX.sym("Xr", nx, n + 1),
        "Ur": ca.MX.sym("Ur", nu, n),
    }
    if nh:
        sym |= {
            "Hk": ca.MX.sym("Hk", nh, n),
            "Jk": ca.MX.sym("Jk", nh, nu * n),
            "Hlag": ca.MX.sym("Hlag", nu, nu * n),
        }
    return sym
