"""Real-time-iteration back-end (being split into modules of one concept each)."""

from groundstation.control.rti.condensed_qp import (  # noqa: F401
    CHAIN_RULE_MIN_INSTRUCTIONS,
    CONDENSED_SOLVERS,
    RtiBackend,
    _ad_linearization,
    _project_psd,
    lagrangian_hessian,
    qp_solver_options,
    rk4_linearization,
)
