"""The QP solvers the RTI back-end can call (CasADi ``conic`` plugins) and their options."""

from __future__ import annotations

from typing import Any

__all__ = ["CONDENSED_SOLVERS", "qp_solver_options"]

#: QP solvers that get the condensed (dense) problem; the others get the sparse one.
CONDENSED_SOLVERS = ("daqp",)


def qp_solver_options(name: str, n_stages: int, nx: int, nu: int, ng: int) -> dict[str, Any]:
    """Options for each supported CasADi ``conic`` plugin (quiet, tuned for warm starts)."""
    if name == "hpipm":
        return {
            "N": n_stages,
            "nx": [0] + [nx] * n_stages,
            "nu": [nu] * n_stages + [0],
            "ng": [ng] * n_stages + [0],
            "hpipm.iter_max": 50,
            "hpipm.res_g_max": 1e-7,
            "hpipm.res_b_max": 1e-7,
            "hpipm.res_d_max": 1e-7,
            "hpipm.res_m_max": 1e-7,
            "hpipm.warm_start": 0,
            "hpipm.mode": "balance",
            "error_on_fail": False,
        }
    if name == "osqp":
        return {
            "osqp.verbose": False,
            "osqp.eps_abs": 1e-8,
            "osqp.eps_rel": 1e-8,
            "osqp.max_iter": 20000,
            "osqp.polish": True,
            "warm_start_primal": True,
            "error_on_fail": False,
        }
    if name == "qrqp":
        return {"print_iter": False, "print_header": False, "error_on_fail": False}
    if name == "daqp":
        return {"error_on_fail": False}
    raise ValueError(f"unknown QP solver '{name}'; choose hpipm, osqp, qrqp or daqp")
