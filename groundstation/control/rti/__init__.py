"""Real-time-iteration back-end: Gauss–Newton SQP on compiled stage functions.

Each step linearizes the multiple-shooting problem of
:class:`~groundstation.control.ocp.OcpDefinition` at the warm start (the shifted previous
solution) and solves one QP (or ``rti_iterations``), in absolute variables
``z = [u_0, x_1, u_1, …, x_N]`` (x_0 is the measurement, not a variable)::

    min  Σ ‖x_k − x_r,k‖²_Q + ‖u_k − u_r,k‖²_R + ‖x_N − x_r,N‖²_P  (+ ½ Σ Δu_kᵀ ∇²(λᵀh) Δu_k)
    s.t. x_{k+1} = A_k x_k + B_k u_k + F(x̄_k, ū_k) − A_k x̄_k − B_k ū_k
         h_lb ≤ h(ū_k) + J_k (u_k − ū_k) ≤ h_ub,   u_lb ≤ u_k ≤ u_ub

The cost is linear least squares, so its Gauss–Newton Hessian is exact and constant; the
dynamics and any nonlinear input constraint are linearized, and a curved constraint adds its
share of the Lagrangian Hessian with the multipliers of the previous QP (condensed path).

``rti_hessian = "lagrangian"`` (``configs/mpc/full_sqp.toml``) adds the dynamics' share too,
``½ Σ Δw_kᵀ ∇²(λ_{k+1}ᵀF)(x̄_k, ū_k) Δw_k`` (:func:`lagrangian_hessian`), with the costates
λ at the linearization point, which makes each QP a Newton step. Gauss–Newton drops this
curvature, and with the trained KNODE-32 and σ̂ the real-time iteration is then locally
divergent (Newton converges quadratically, tested). When the QP would not be convex, every
stage's block is projected onto the positive semidefinite matrices (:func:`project_psd`).
The Hessian is evaluated at a step's first QP and kept for its later ones; that QP's
linearization also returns the RK4 stage points and Jacobians that the Hessian's backward
sweep needs (:func:`lagrangian_backward`), so the forward pass through the network is not
repeated.

Two options make an SQP step cheaper without moving its fixed points (``full_sqp`` uses
both). ``rti_hessian_stages = K`` evaluates only K stages' Hessian blocks per step, in turn
over the horizon, and shifts the others from the previous step as the warm start is
shifted. ``rti_jacobians = "first_qp"`` keeps the first QP's Jacobians for the step's later
QPs and corrects their gradient by the adjoint ``(J − J̃)ᵀλ`` with the previous QP's
multipliers λ (adjoint-based SQP, as in Wirsching, Bock and Diehl's real-time iterations
with inexact Jacobians): a later QP then costs the dynamics and one reverse sweep through
them instead of their Jacobians. A fixed point of these iterations satisfies the KKT
conditions of eq. (4), so iterated to convergence this back-end reaches IPOPT's solution
(``tests/test_rti.py``). With ``rti_iterations = 1`` (the default) it is the real-time
iteration: one QP per step. The returned ``x_traj`` is the QP's prediction with the
linearized dynamics (it is also the next warm start); full steps by default,
``rti_step_damping`` < 1 for robust multi-iteration use. Before any QP starts the budget is
checked (our own check, between QPs), so a multi-iteration step never starts a QP after its
deadline.

Speed: the stage function ``(x_next, A, B) = F_lin(x, u, p)`` is code-generated once,
compiled with gcc and cached on disk (``groundstation.codegen``), and mapped over
the horizon; θ and σ̂ are its inputs, so online learning and L1 never recompile. For models
with a network its Jacobians are chained through the RK4 stages by hand
(:func:`rk4_linearization`), for the others CasADi differentiates the expanded map.

QP solvers (``qp_solver``; timings in ``docs/performance.md``):

- ``daqp`` (default): the states are condensed out and the dense N·nu-variable QP goes to
  the dual active-set solver daqp (:class:`~.condensed_qp.CondensedQp`). Condensing runs in
  numpy for the 13-state model and as compiled C for the 6-state one (``rti_condensing``),
  whichever measured faster.
- ``hpipm``, ``osqp``, ``qrqp``: the sparse multiple-shooting QP
  (:class:`~.sparse_qp.SparseQp`).

Modules: :mod:`.backend` (the driver, :class:`RtiBackend`), :mod:`.linearization` (stage
Jacobians and the Lagrangian Hessian), :mod:`.sparse_qp`, :mod:`.condensed_qp`,
:mod:`.riccati` and :mod:`.condensing` (code generation of the condensed path's compiled
structure functions), :mod:`.structure`, :mod:`.qp_solvers`, :mod:`.blocks`.
"""

from groundstation.control.rti.backend import RtiBackend
from groundstation.control.rti.condensed_qp import project_psd
from groundstation.control.rti.linearization import (
    ad_linearization,
    lagrangian_backward,
    lagrangian_hessian,
    rk4_linearization,
)
from groundstation.control.rti.qp_solvers import CONDENSED_SOLVERS, qp_solver_options

__all__ = [
    "CONDENSED_SOLVERS",
    "RtiBackend",
    "ad_linearization",
    "lagrangian_backward",
    "lagrangian_hessian",
    "project_psd",
    "qp_solver_options",
    "rk4_linearization",
]
