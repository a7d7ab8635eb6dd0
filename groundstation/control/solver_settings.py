"""Solver settings shared by both MPC configs: back-end, budget, RTI and QP options, IPOPT.

The full-state config (:class:`~groundstation.control.mpc.MpcConfig`) and the acceleration
config (:class:`~groundstation.control.accel_mpc.AccelMpcConfig`) extend
:class:`SolverSettings`, so the keys below are flat keys of ``configs/mpc/*.toml`` and the
back-ends receive one typed, frozen object. A key that is not a field is an error when the
file is loaded (it names the file and the key), and every back-end reads its fields
directly: a default lives here, once.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from quadcommon.config import STRICT

__all__ = ["SolverSettings"]

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
PositiveInt = Annotated[int, Field(ge=1)]


@dataclass(config=STRICT)
class SolverSettings:
    """How each MPC step is solved. Defaults are the full-state MPC's; the acceleration
    config overrides ``backend``, ``budget_s`` and ``qp_backup_solver``."""

    backend: Literal["ipopt", "rti"] = "ipopt"
    """Solver back-end (a key of ``groundstation.control.mpc_core.BACKENDS``): ``ipopt``, the
    reference NLP solver with exact Hessians, or ``rti``, the real-time iteration on compiled
    stage functions (``groundstation.control.rti``)."""
    budget_s: PositiveFloat = 2.0
    """Wall-clock budget per step, s, checked by us before and after the solve; an overrun
    triggers the fallback ladder (``groundstation.control.fallback``)."""
    rti_iterations: PositiveInt = 1
    """QPs per step of the RTI back-end (1: the real-time iteration; more: SQP)."""
    rti_step_damping: Annotated[float, Field(gt=0, le=1)] = 1.0
    """Step length α of each RTI step, dimensionless (1: the plain RTI). α < 1 keeps the
    fixed points (KKT points of eq. 4) and makes iterating to convergence from a cold start
    robust when the inputs are cheap and the model is nonlinear."""
    rti_step_tol: NonNegFloat = 0.0
    """The RTI stops iterating early once max |Δu| of a QP falls below this, in the input's
    units (N, N·m or m/s²; 0: always all ``rti_iterations``)."""
    rti_hessian: Literal["gauss_newton", "lagrangian"] = "gauss_newton"
    """QP Hessian of the RTI back-end. ``gauss_newton``: the cost's (exact, constant) plus the
    input constraint's curvature. ``lagrangian`` adds the dynamics' curvature, the exact
    ``∇²_{x,u}(λᵀF)`` of each interval's RK4 map with the costates λ at the linearization
    point (evaluated at a step's first QP and kept for its later ones), projected per stage
    onto the positive semidefinite matrices when the QP would not be convex (daqp with numpy
    condensing only). Gauss–Newton alone can be locally divergent when the network is curved
    and the inputs are cheap."""
    rti_hessian_stages: PositiveInt | None = None
    """With ``rti_hessian = "lagrangian"``: how many stages' blocks of the Hessian each step
    evaluates afresh, in turn over the horizon; the others are the previous step's, shifted
    with the warm start. Every fresh block is projected onto the positive semidefinite
    matrices, so the kept ones need no second look. None: all stages every step, projected
    only when the QP would not be convex. The fixed points do not move (only the curvature
    is older), and the Hessian's backward sweep costs K/N of the full one."""
    rti_jacobians: Literal["every_qp", "first_qp"] = "every_qp"
    """Later QPs of a step (``rti_iterations`` > 1): re-linearize at the new point
    (``every_qp``), or keep the first QP's Jacobians A, B and evaluate only the dynamics and
    the adjoint ``λᵀ∂F/∂(x, u)`` there, λ the previous QP's multipliers, which correct the
    QP's gradient (``first_qp``: adjoint-based SQP; with ``rti_hessian = "lagrangian"``). Its
    fixed points are still KKT points of eq. (4); a later QP costs one reverse sweep through
    the dynamics instead of their Jacobians."""
    rti_condensing: Literal["auto", "numpy", "compiled"] = "auto"
    """Condensing of the daqp path: compiled C (faster for the 6-state model) or numpy
    (faster for the 13-state one); ``auto`` picks by state size, as measured."""
    rti_unconstrained_first: bool = True
    """daqp path: first solve the QP without its inequality constraints (a compiled Riccati
    recursion) and keep that solution when it satisfies them all, which makes it the QP's
    exact optimum (the QP is strictly convex); condense and call daqp only otherwise."""
    qp_solver: Literal["hpipm", "osqp", "qrqp", "daqp"] = "daqp"
    """QP solver of the RTI back-end, a CasADi ``conic`` plugin: daqp gets the condensed
    (dense) QP, the others the sparse multiple-shooting QP."""
    qp_backup_solver: Literal["hpipm", "osqp", "qrqp", "none"] = "hpipm"
    """QP solver retried in the same step when ``qp_solver`` fails (daqp's dual active set can
    return a non-finite solution on an ill-conditioned condensed QP, e.g. right after an
    online model update, where the sparse interior-point hpipm solves it); ``none``: no
    retry, the step fails over to the fallback ladder."""
    codegen: bool = True
    """Compile the RTI's stage and structure functions to C with gcc (cached on disk,
    ``groundstation.codegen``); False: CasADi's virtual machine."""
    codegen_flags: tuple[str, ...] = ("-O1",)
    """Compiler flags of the generated code, e.g. ``["-O3", "-march=native"]`` (part of the
    cache key)."""
    ipopt_max_iter: PositiveInt = 200
    """IPOPT back-end: most iterations per step."""
    ipopt_tol: PositiveFloat = 1e-8
    """IPOPT back-end: its convergence tolerance (``tol``, on the scaled KKT error)."""
    ipopt_hessian: Literal["exact", "limited-memory"] = "exact"
    """IPOPT back-end: exact Hessian (the reference) or L-BFGS (``limited-memory``)."""
    ipopt_print_level: Annotated[int, Field(ge=0, le=12)] = 0
    """IPOPT back-end: its console output level, 0 (silent) to 12."""

    @model_validator(mode="after")
    def _check_solver(self) -> SolverSettings:
        if self.rti_hessian == "lagrangian" and (
            self.qp_solver != "daqp" or self.rti_condensing == "compiled"
        ):
            raise ValueError(
                "rti_hessian = 'lagrangian' needs qp_solver = 'daqp' and numpy condensing"
                f" (got qp_solver = '{self.qp_solver}', rti_condensing = '{self.rti_condensing}')"
            )
        if self.rti_hessian_stages is not None and self.rti_hessian != "lagrangian":
            raise ValueError("rti_hessian_stages needs rti_hessian = 'lagrangian'")
        if self.rti_jacobians == "first_qp" and self.rti_hessian != "lagrangian":
            raise ValueError("rti_jacobians = 'first_qp' needs rti_hessian = 'lagrangian'")
        return self

    def check_horizon(self, horizon_steps: int) -> None:
        """Raise ``ValueError`` if a setting does not fit a horizon of ``horizon_steps``."""
        if self.rti_hessian_stages is not None and self.rti_hessian_stages > horizon_steps:
            raise ValueError(
                f"rti_hessian_stages = {self.rti_hessian_stages} is more than the"
                f" {horizon_steps} stages of the horizon"
            )
