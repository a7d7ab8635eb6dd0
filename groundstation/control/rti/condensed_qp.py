"""Real-time-iteration back-end: Gauss–Newton SQP on compiled stage functions.

Each step linearizes the multiple-shooting problem of
:class:`~groundstation.control.mpc.OcpDefinition` at the warm start (the shifted previous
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
divergent (``bench/rti_convergence.py``; Newton converges quadratically, tested). When the
QP would not be convex, every stage's block is projected onto the positive semidefinite
matrices (:meth:`_CondensedQp._project_lagrangian`). The Hessian is evaluated at a step's
first QP and kept for its later ones; that QP's linearization also returns the RK4 stage
points and Jacobians that the Hessian's backward sweep needs (:func:`lagrangian_backward`),
so the forward pass through the network is not repeated.

Two options make an SQP step cheaper without moving its fixed points (``full_sqp`` uses
both). ``rti_hessian_stages = K`` evaluates only K stages' Hessian blocks per step, in turn
over the horizon, and shifts the others from the previous step as the warm start is shifted
(:meth:`_CondensedQp._refresh_lagrangian`). ``rti_jacobians = "first_qp"`` keeps the first
QP's Jacobians for the step's later QPs and corrects their gradient by the adjoint
``(J − J̃)ᵀλ`` with the previous QP's multipliers λ (adjoint-based SQP, as in Wirsching, Bock
and Diehl's real-time iterations with inexact Jacobians): a later QP then costs the dynamics
and one reverse sweep through them instead of their Jacobians.
A fixed point of these iterations satisfies the KKT conditions of eq. (4), so iterated to
convergence this back-end reaches IPOPT's solution (``tests/test_rti.py``). With
``rti_iterations = 1`` (the default) it is the real-time iteration: one QP per step. The
returned ``x_traj`` is the QP's prediction with the linearized dynamics (it is also the next
warm start); full steps by default, ``rti_step_damping`` < 1 for robust multi-iteration use.
Before any QP starts the budget is checked (our own check, between QPs), so a multi-iteration
step never starts a QP after its deadline.

Speed: the stage function ``(x_next, A, B) = F_lin(x, u, p)`` is code-generated once,
compiled with gcc and cached on disk (``groundstation.codegen``), and mapped over
the horizon; θ and σ̂ are its inputs, so online learning and L1 never recompile. For models
with a network its Jacobians are chained through the RK4 stages by hand
(:func:`rk4_linearization`), for the others CasADi differentiates the expanded map.

QP solvers (``qp_solver``), measured with ``bench/solver_fixed.py`` (full-state KNODE-32,
N = 20, per step: daqp 1.6 ms, hpipm 2.3, osqp 3.0, qrqp 4.1):

- ``daqp`` (default): the states are condensed out and the dense 80-variable QP goes to
  the dual active-set solver daqp. Condensing runs in numpy for the 13-state model and as
  compiled C for the 6-state one (``rti_condensing``), whichever measured faster.
- ``hpipm``, ``osqp``, ``qrqp``: the sparse multiple-shooting QP, assembled by one CasADi
  MX function; hpipm gets the OCP stage structure (``N``, ``nx``, ``nu``, ``ng``). CasADi's
  hpipm pays a large per-iteration overhead here (about 0.1 ms), hence not the default.
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from groundstation.codegen import compile_functions
from groundstation.control.fallback import shift_rows
from groundstation.control.mpc import BackendResult, OcpDefinition

__all__ = ["CONDENSED_SOLVERS", "RtiBackend", "qp_solver_options", "rk4_linearization"]

#: Models whose one-interval map has at least this many CasADi instructions get their stage
#: Jacobians by the chain rule through RK4 (:func:`rk4_linearization`), smaller ones by AD of
#: the expanded map. ``python bench/stage_jacobians.py`` (20 stages, -O3 -march=native unless
#: noted): nominal (417 instructions) AD 0.007 ms against 0.063 ms by the chain rule, whose
#: dense 13 × 13 products do not exploit the sparse nominal Jacobian; KNODE-32 (9544) chain
#: rule 0.37 ms (7 s to compile) against AD's 0.40 ms (72 s); 56 units (16144) 0.66 ms (17 s)
#: against AD's 1.54 ms at -O1 (AD at -O3 took 198 s to compile).
CHAIN_RULE_MIN_INSTRUCTIONS = 5000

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


def _ad_linearization(ocp: OcpDefinition) -> ca.Function:
    """``(x_next, A, B) = F_lin(x, u, p)`` by AD of ``ocp.dynamics`` (any discretization)."""
    x = ca.SX.sym("x", ocp.nx)
    u = ca.SX.sym("u", ocp.nu)
    p = ca.SX.sym("p", ocp.n_params)
    xn = ocp.dynamics(x, u, p)
    return ca.Function(
        f"{ocp.name}_lin",
        [x, u, p],
        # Dense outputs, so they can be written straight into numpy buffers.
        [xn, ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, u))],
        ["x", "u", "p"],
        ["x_next", "A", "B"],
    )


def rk4_linearization(ocp: OcpDefinition, with_nodes: bool = False) -> ca.Function:
    """``(x_next, A, B) = F_lin(x, u, p)`` of ``ocp.rk4_substeps`` RK4 steps of ``ocp.xdot``.

    The Jacobians are chained through the RK4 stages by hand: each stage evaluates the
    continuous Jacobian ``[f_x, f_u]`` (one SX function) at its point, and the chain
    ``dk_i = f_x(z_i) dz_i (+ f_u)`` with ``dz_i = dx + c_i h dk_{i-1}`` is dense MX algebra in
    the state space. Same numbers as AD of the expanded RK4 expression (to rounding, tested),
    but the network appears once in the code instead of four times inside one expanded
    Jacobian, and f_x is formed before it is chained (13 × 13 products instead of pushing
    17 directions through the hidden layer). Pays for large networks only; see
    :data:`CHAIN_RULE_MIN_INSTRUCTIONS`. Measured on the 56-unit online model, 20 stages:
    1.5 → 0.93 ms at the same flags (-O1 + SLP), and -O3 compiles in 17 s instead of 198 s.

    ``with_nodes``: a fourth output ``nodes``, what the backward sweep of the Lagrangian
    Hessian (:func:`lagrangian_backward`) needs from this forward pass, so that an SQP step
    does not repeat it: per RK4 stage, its point ``z_i``, ``Z_i = ∂z_i/∂(x, u)`` and
    ``f_x(z_i)``, as ``nx`` rows of :func:`_node_width` columns per stage.
    """
    nx, nu, n_p = ocp.nx, ocp.nu, ocp.n_params
    xs, us, ps = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", n_p)
    f = ocp.xdot(xs, us, ps)
    f_jac = ca.Function(
        f"{ocp.name}_xdot_jac",
        [xs, us, ps],
        [f, ca.jacobian(f, xs), ca.jacobian(f, us)],  # kept sparse: fewer products
    )
    x, u, p = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("p", n_p)
    h = ocp.dt_s / ocp.rk4_substeps
    xk, A, B = x, None, ca.MX.zeros(nx, nu)  # A = None: the identity, not multiplied out
    nodes = []

    def stage(z, dz_x, dz_u):
        fz, f_x, f_u = f_jac(z, u, p)
        if with_nodes:
            Zx = ca.MX.eye(nx) if dz_x is None else dz_x
            nodes.append(ca.densify(ca.horzcat(z, Zx, dz_u, f_x)))
        dk_x = f_x if dz_x is None else ca.mtimes(f_x, dz_x)
        return fz, dk_x, ca.mtimes(f_x, dz_u) + f_u

    def plus(a, c):  # a + c, with a = None the identity
        return ca.MX.eye(nx) + c if a is None else a + c

    for _ in range(ocp.rk4_substeps):
        k1, a1, b1 = stage(xk, A, B)
        k2, a2, b2 = stage(xk + h / 2 * k1, plus(A, h / 2 * a1), B + h / 2 * b1)
        k3, a3, b3 = stage(xk + h / 2 * k2, plus(A, h / 2 * a2), B + h / 2 * b2)
        k4, a4, b4 = stage(xk + h * k3, plus(A, h * a3), B + h * b3)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        A = plus(A, h / 6 * (a1 + 2 * a2 + 2 * a3 + a4))
        B = B + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    outputs = [xk, ca.densify(A), ca.densify(B)]  # dense, written straight into numpy buffers
    names = ["x_next", "A", "B"]
    if with_nodes:
        outputs.append(ca.horzcat(*nodes))
        names.append("nodes")
    return ca.Function(
        f"{ocp.name}_lin_nodes" if with_nodes else f"{ocp.name}_lin",
        [x, u, p],
        outputs,
        ["x", "u", "p"],
        names,
    )


def _node_width(ocp: OcpDefinition) -> int:
    """Columns per RK4 stage in ``rk4_linearization(with_nodes=True)``'s ``nodes``:
    ``z`` (1), ``Z = ∂z/∂(x, u)`` (nx + nu), ``f_x(z)`` (nx)."""
    return 1 + 2 * ocp.nx + ocp.nu


def lagrangian_backward(ocp: OcpDefinition) -> ca.Function:
    """``L = lag_back(nodes, u, p, lam)``: ``∇²_{(x,u)} λᵀF`` of one interval from the nodes
    of its forward pass (:func:`rk4_linearization` with ``with_nodes``); see
    :func:`lagrangian_hessian`. Needs ``ocp.xdot``."""
    nx, nu = ocp.nx, ocp.nu
    nw, width = nx + nu, _node_width(ocp)
    zs, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
    p, mus = ca.SX.sym("p", ocp.n_params), ca.SX.sym("mu", nx)
    f_hess = ca.Function(
        f"{ocp.name}_xdot_hess",
        [zs, u, p, mus],
        [ca.hessian(ca.dot(mus, ocp.xdot(zs, u, p)), ca.vertcat(zs, u))[0]],
    )
    n_stages = 4 * ocp.rk4_substeps
    nodes = ca.MX.sym("nodes", nx, n_stages * width)
    um, pm, lamm = ca.MX.sym("u", nu), ca.MX.sym("p", ocp.n_params), ca.MX.sym("lam", nx)
    h = ocp.dt_s / ocp.rk4_substeps
    sel_u = ca.horzcat(ca.MX.zeros(nu, nx), ca.MX.eye(nu))
    L = ca.MX.zeros(nw, nw)
    xbar = lamm  # adjoint of the substep's end state
    for substep in reversed(range(ocp.rk4_substeps)):
        kbar = [h / 6 * xbar, h / 3 * xbar, h / 3 * xbar, h / 6 * xbar]
        xbar_prev = xbar
        for i in (3, 2, 1, 0):
            c0 = (4 * substep + i) * width
            z = nodes[:, c0]
            Z = nodes[:, c0 + 1 : c0 + 1 + nw]
            f_z = nodes[:, c0 + 1 + nw : c0 + width]
            mu = kbar[i]  # adjoint of k_i
            zbar = ca.mtimes(f_z.T, mu)
            if i > 0:
                kbar[i - 1] = kbar[i - 1] + (h if i == 3 else h / 2) * zbar
            xbar_prev = xbar_prev + zbar
            J = ca.vertcat(Z, sel_u)
            L = L + ca.mtimes([J.T, f_hess(z, um, pm, mu), J])
        xbar = xbar_prev
    L = 0.5 * (L + L.T)
    return ca.Function(
        f"{ocp.name}_lag_back",
        [nodes, um, pm, lamm],
        [ca.densify(L)],
        ["nodes", "u", "p", "lam"],
        ["L"],
    )


def lagrangian_hessian(ocp: OcpDefinition) -> ca.Function:
    """``L = lag_hess(x, u, p, lam)``: the dynamics' share of the Lagrangian Hessian of one
    interval, ``∇²_{(x,u)} λᵀF(x, u, p)`` (nx + nu square, dense), λ the costate of the
    interval's end.

    With ``ocp.xdot`` it is chained through the RK4 stages, as :func:`rk4_linearization`
    chains the Jacobians: the only nonlinear nodes are the stage evaluations
    ``k_i = f(z_i, u)`` (the rest is affine), so ``∇²(λᵀF) = Σ_i J_iᵀ ∇²(μ_iᵀ f)(z_i, u) J_i``
    with ``J_i = ∂(z_i, u)/∂(x, u)`` the stage points' Jacobians and ``μ_i`` the adjoints of
    ``k_i`` (one backward sweep, :func:`lagrangian_backward`, on the forward pass's nodes).
    The same numbers as AD of the expanded map (tested), at a fraction of its code. Without
    ``xdot``: AD of ``ocp.dynamics``.
    """
    nx, nu = ocp.nx, ocp.nu
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    p, lam = ca.SX.sym("p", ocp.n_params), ca.SX.sym("lam", nx)
    if ocp.xdot is None:
        L = ca.hessian(ca.dot(lam, ocp.dynamics(x, u, p)), ca.vertcat(x, u))[0]
        return ca.Function(
            f"{ocp.name}_lag_hess", [x, u, p, lam], [ca.densify(L)], ["x", "u", "p", "lam"], ["L"]
        )
    xm, um = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    pm, lamm = ca.MX.sym("p", ocp.n_params), ca.MX.sym("lam", nx)
    nodes = rk4_linearization(ocp, with_nodes=True)(xm, um, pm)[3]
    L = lagrangian_backward(ocp)(nodes, um, pm, lamm)
    return ca.Function(
        f"{ocp.name}_lag_hess", [xm, um, pm, lamm], [L], ["x", "u", "p", "lam"], ["L"]
    )


class RtiBackend:
    """RTI on compiled stage functions, Gauss–Newton or with the Lagrangian Hessian (SQP);
    see the module docstring."""

    def __init__(self, ocp: OcpDefinition, config: Any) -> None:
        self.ocp = ocp
        self.iterations = int(config.rti_iterations)
        self.step_tol = float(config.rti_step_tol)
        self.damping = float(config.rti_step_damping)
        self.hessian = getattr(config, "rti_hessian", "gauss_newton")
        n, nx, nu = ocp.horizon_steps, ocp.nx, ocp.nu

        # --- stage linearization, compiled once and cached on disk ---------------------------
        big = ocp.dynamics.n_instructions() >= CHAIN_RULE_MIN_INSTRUCTIONS
        lin = rk4_linearization(ocp) if ocp.xdot is not None and big else _ad_linearization(ocp)
        lin_map = lin.map(f"{ocp.name}_lin_map", "serial", n, [2], [])
        hlin_map = None
        if ocp.constraint is not None:
            u = ca.SX.sym("u", nu)
            hu = ocp.constraint(u)
            lam = ca.SX.sym("lam", ocp.nh)
            # The constraint's share of the Lagrangian Hessian, ∇²(λᵀh): Gauss–Newton covers
            # the cost only, and without this term SQP zig-zags along a curved constraint
            # such as the acceleration ball ‖a‖² ≤ a_max².
            hlin = ca.Function(
                f"{ocp.name}_hlin",
                [u, lam],
                [
                    hu,
                    ca.densify(ca.jacobian(hu, u)),
                    ca.densify(ca.hessian(ca.dot(lam, hu), u)[0]),
                ],
                ["u", "lam"],
                ["h", "J", "H_lag"],
            )
            hlin_map = hlin.map(f"{ocp.name}_hlin_map", "serial", n, [], [])
        n_fresh = getattr(config, "rti_hessian_stages", None)
        jacobians = getattr(config, "rti_jacobians", "every_qp")
        # Later QPs that keep the first QP's Jacobians evaluate the dynamics and the adjoint
        # λᵀ∂F/∂(x, u) (one reverse sweep), for the gradient correction.
        adj_map = None
        if jacobians == "first_qp":
            xs, us, ps = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", ocp.n_params)
            lams = ca.SX.sym("lam", nx)
            xn = ocp.dynamics(xs, us, ps)
            adj = ca.Function(
                f"{ocp.name}_adj",
                [xs, us, ps, lams],
                [xn, ca.gradient(ca.dot(lams, xn), ca.vertcat(xs, us))],
                ["x", "u", "p", "lam"],
                ["x_next", "g"],
            )
            adj_map = adj.map(f"{ocp.name}_adj_map", "serial", n, [2], [])
        lag_map = lin_nodes_map = lag_part_map = None
        if self.hessian == "lagrangian" and ocp.xdot is not None:
            # The step's first QP linearizes with the nodes that the Hessian's backward sweep
            # reads, so the forward pass through the network is not repeated.
            lin_nodes = rk4_linearization(ocp, with_nodes=True)
            lin_nodes_map = lin_nodes.map(f"{ocp.name}_lin_nodes_map", "serial", n, [2], [])
            lag_map = lagrangian_backward(ocp).map(f"{ocp.name}_lag_back_map", "serial", n, [2], [])
        elif self.hessian == "lagrangian":
            lag_map = lagrangian_hessian(ocp).map(f"{ocp.name}_lag_hess_map", "serial", n, [2], [])
        if lag_map is not None and n_fresh is not None and n_fresh < n:
            # The same sweep over the n_fresh stages a step evaluates afresh.
            single = (
                lagrangian_backward(ocp) if lin_nodes_map is not None else lagrangian_hessian(ocp)
            )
            lag_part_map = single.map(f"{ocp.name}_lag_part{n_fresh}", "serial", n_fresh, [2], [])

        def compile_all(functions: list[ca.Function], prefix: str) -> dict[str, ca.Function]:
            return compile_functions(
                prefix, functions, enabled=bool(config.codegen), flags=tuple(config.codegen_flags)
            )

        # Two libraries: the stage functions (they hold the model, so a new network layout
        # or nominal mass recompiles them) and, for the condensed path, the structure
        # functions (Riccati, condensing), which depend only on N, nx, nu, weights, bounds.
        mapped = (lin_map, hlin_map, lag_map, lin_nodes_map, lag_part_map, adj_map)
        stage = compile_all([f for f in mapped if f is not None], ocp.name)
        self.stage_functions = stage
        lin_map, hlin_map, lag_map, lin_nodes_map, lag_part_map, adj_map = (
            None if f is None else stage[f.name()] for f in mapped
        )
        if config.qp_solver in CONDENSED_SOLVERS:
            mode = config.rti_condensing
            if mode == "auto":  # measured: see _CondensedQp._numpy_condense
                mode = "compiled" if nx <= 6 and lag_map is None else "numpy"
            self.qp = _CondensedQp(
                ocp,
                config.qp_solver,
                lin_map,
                hlin_map,
                lambda fns: compile_all(fns, _structure_tag(ocp)),
                mode,
                unconstrained_first=bool(getattr(config, "rti_unconstrained_first", True)),
                lag_map=lag_map,
                lin_nodes_map=lin_nodes_map,
                lag_part_map=lag_part_map,
                adj_map=adj_map,
            )
        elif lag_map is not None:
            raise ValueError("rti_hessian = 'lagrangian' needs qp_solver = 'daqp'")
        else:
            self.qp = _SparseQp(ocp, config.qp_solver, lin_map, hlin_map)
        # A second QP solver for the same linearisation, tried when the first one fails.
        backup = getattr(config, "qp_backup_solver", "none")
        self.backup_qp = None
        self.n_backup_used = 0
        half_range = 0.5 * (ocp.u_ub - ocp.u_lb)
        self._u_scale = np.where(np.isfinite(half_range), half_range, 1.0)
        self._u0_iterates: list[np.ndarray] = []  # the last step's u_0 before and after each QP
        if backup != "none" and backup != config.qp_solver:
            self.backup_qp = _SparseQp(ocp, backup, lin_map, hlin_map)

    @property
    def last_u0_steps(self) -> list[float]:
        """Per QP of the last step: its change of the first input, max over the inputs of
        ``|Δu_0|`` / half range (how far the step was from converged). Derived on demand, so
        the control step only keeps references."""
        pairs = itertools.pairwise(self._u0_iterates)
        return [float(np.max(np.abs(b - a) / self._u_scale)) for a, b in pairs]

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        params: np.ndarray,
        x_guess: np.ndarray,
        u_guess: np.ndarray,
        deadline: float,
        clock: Callable[[], float],
        *,
        shift_stages: float | None = None,
    ) -> BackendResult:
        Xb, Ub = x_guess.T.copy(), np.clip(u_guess, self.ocp.u_lb, self.ocp.u_ub).T
        Xb[:, 0] = x0
        Xr, Ur = x_ref.T, u_ref.T
        done = 0
        status = "completed"  # all configured iterations done (the normal RTI case)
        self._u0_iterates = [Ub[:, 0]]
        for _ in range(self.iterations):
            # Our own deadline check: never start another QP once the budget is spent.
            if done and clock() >= deadline:
                status = "deadline"
                break
            # The Lagrangian Hessian is evaluated at the first iteration only and kept for the
            # later ones (measured: better tracking and faster than re-evaluating it).
            Xn, Un, ok, qp_status = self.qp.iterate(
                Xb, Ub, x0, Xr, Ur, params, first=done == 0, shift_stages=shift_stages
            )
            if not ok and self.backup_qp is not None:
                Xn, Un, ok, backup_status = self.backup_qp.iterate(Xb, Ub, x0, Xr, Ur, params)
                self.n_backup_used += 1
                qp_status = f"{qp_status}; backup: {backup_status}"
            done += 1
            step = float(np.max(np.abs(Un - Ub)))
            if self.damping < 1.0:
                Xn = Xb + self.damping * (Xn - Xb)
                Un = Ub + self.damping * (Un - Ub)
            Xb, Ub = Xn, Un
            self._u0_iterates.append(Ub[:, 0])  # a view: each QP returns new arrays
            if not ok:
                return BackendResult(Xb.T, Ub.T, False, f"qp failed: {qp_status}", done)
            if step <= self.step_tol:
                status = "converged"
                break
        return BackendResult(Xb.T.copy(), Ub.T.copy(), True, status, done)


class _SparseQp:
    """The multiple-shooting QP, handed whole to a sparse solver (hpipm, osqp, qrqp).

    Assembly is one MX function; the QP is called apart so its status can be read.
    """

    def __init__(self, ocp: OcpDefinition, solver: str, lin_map, hlin_map) -> None:
        """``lin_map``, ``hlin_map``: the (compiled) stage functions mapped over the horizon."""
        n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
        # --- one QP iteration as an MX function ----------------------------------------------
        # x_0 is the measurement, not a QP variable: z = [u_0, x_1, u_1, …, x_N] (nx_0 = 0 in
        # HPIPM's terms; an IPM handles a fixed variable x_0 = x(k) poorly).
        Xb = ca.MX.sym("Xb", nx, n + 1)
        Ub = ca.MX.sym("Ub", nu, n)
        x0 = ca.MX.sym("x0", nx)
        Xr = ca.MX.sym("Xr", nx, n + 1)
        Ur = ca.MX.sym("Ur", nu, n)
        P = ca.MX.sym("P", ocp.n_params)
        X_lin = ca.horzcat(x0, Xb[:, 1:n])  # stage 0 is linearized at the measured state
        Fk, Ak, Bk = lin_map(X_lin, Ub, P)
        if hlin_map is not None:
            Hk, Jk, _ = hlin_map(Ub, ca.MX.zeros(nh, n))
        eye = ca.MX.eye(nx)
        stride = nx + nu
        n_z = stride * n
        rows, lba, uba = [], [], []
        for k in range(n):
            A = Ak[:, k * nx : (k + 1) * nx]
            B = Bk[:, k * nu : (k + 1) * nu]
            c = Fk[:, k] - ca.mtimes(B, Ub[:, k])
            if k == 0:
                start, blocks = 0, [-B, eye]
            else:
                c = c - ca.mtimes(A, X_lin[:, k])
                start, blocks = k * stride - nx, [-A, -B, eye]
            end = (k + 1) * stride
            rows.append(_place(blocks, nx, start, end, n_z))
            lba.append(c)
            uba.append(c)
            if hlin_map is not None:
                J = Jk[:, k * nu : (k + 1) * nu]
                shift = Hk[:, k] - ca.mtimes(J, Ub[:, k])
                rows.append(_place([J], nh, k * stride, k * stride + nu, n_z))
                lba.append(ocp.h_lb - shift)
                uba.append(ocp.h_ub - shift)
        A_qp = ca.vertcat(*rows)
        weights = np.concatenate(
            [ocp.r_diag, np.tile(np.r_[ocp.q_diag, ocp.r_diag], n - 1), ocp.p_diag]
        )
        H = ca.DM(ca.Sparsity.diag(n_z), 2.0 * weights)
        g = -2.0 * weights * _stagewise(Xr, Ur, n)
        inf_x = np.full(nx, np.inf)
        lbz = np.concatenate([ocp.u_lb, *([-inf_x, ocp.u_lb] * (n - 1)), -inf_x])
        ubz = np.concatenate([ocp.u_ub, *([inf_x, ocp.u_ub] * (n - 1)), inf_x])

        opts = qp_solver_options(solver, n, nx, nu, nh)
        self._qp = ca.conic(
            f"{ocp.name}_qp", solver, {"h": H.sparsity(), "a": A_qp.sparsity()}, opts
        )
        self._assemble = ca.Function(
            f"{ocp.name}_rti_assemble",
            [Xb, Ub, x0, Xr, Ur, P],
            [g, A_qp, ca.vertcat(*lba), ca.vertcat(*uba), _stagewise(Xb, Ub, n)],
            ["Xb", "Ub", "x_init", "Xr", "Ur", "P"],
            ["g", "a", "lba", "uba", "z0"],
        )
        self._H = H
        self._lbz, self._ubz = ca.DM(lbz), ca.DM(ubz)
        z = ca.MX.sym("z", n_z)
        self._unstack = ca.Function(
            f"{ocp.name}_rti_unstack", [z, x0], list(_unstack(z, x0, nx, nu, n))
        )

    def iterate(self, Xb, Ub, x0, Xr, Ur, params, first=True, shift_stages=None):  # Gauss–Newton
        g, a, lba, uba, z0 = self._assemble(Xb, Ub, x0, Xr, Ur, params)
        sol = self._qp(h=self._H, g=g, a=a, lba=lba, uba=uba, lbx=self._lbz, ubx=self._ubz, x0=z0)
        stats = self._qp.stats()
        Xn, Un = self._unstack(sol["x"], x0)
        return (
            np.asarray(Xn),
            np.asarray(Un),
            bool(stats.get("success", True)),
            str(stats.get("return_status", "")),
        )


class _CondensedQp:
    """States eliminated (full condensing), then a dense QP in the N·nu inputs (daqp).

    With ``X = Γ U + s`` from the linearized dynamics (``s`` the free response)::

        H = 2 (Γᵀ W Γ + R̄),   g = 2 (Γᵀ W (s − X_r) − R̄ U_r)

    Γ comes from a forward recursion and ``Γᵀ W Γ``, ``Γᵀ W e`` from a backward one
    (``V_i = W_i Γ_i + A_iᵀ V_{i+1}``, ``H_j = B_jᵀ V_{j+1}``), O(N² nx² nu) in all. For
    N = 20, nx = 13, nu = 4 the dense QP has 80 variables. Inputs are scaled to O(1) by their
    half range (moments are ~1e-3 N·m) so the QP is well conditioned.

    Each iteration evaluates the compiled stage functions (dynamics, Jacobians, constraint
    linearization) into numpy buffers, then, with ``rti_unconstrained_first``, solves the QP
    without its inequalities by a compiled Riccati recursion (:func:`_riccati_function`,
    O(N nx³)). If that solution satisfies every inequality it *is* the QP's optimum (the QP
    is strictly convex, all multipliers zero) and nothing else runs; otherwise the QP is
    condensed (compiled C for the 6-state model, numpy for the 13-state one:
    ``rti_condensing``) and solved by daqp. Compiled functions and the QP are evaluated
    through CasADi function buffers, which read and write numpy arrays in place. CasADi
    reports no solver status through a buffer, so daqp's success is decided here by checking
    the QP's KKT conditions (:meth:`_kkt_ok`), independently of the solver.
    """

    def __init__(
        self,
        ocp: OcpDefinition,
        solver: str,
        lin_map,
        hlin_map,
        compile_structure,
        mode: str = "compiled",
        unconstrained_first: bool = True,
        lag_map=None,
        lin_nodes_map=None,
        lag_part_map=None,
        adj_map=None,
    ) -> None:
        """``lin_map``, ``hlin_map``, ``lag_map``: the (compiled) stage functions mapped over
        the horizon (``lag_map``: None for Gauss–Newton; :func:`lagrangian_backward` with
        ``lin_nodes_map``, the linearization that also returns its nodes, else
        :func:`lagrangian_hessian`); ``compile_structure(functions)`` compiles the Riccati and
        condensing functions. ``lag_part_map``: ``lag_map``'s function mapped over the K
        stages a step evaluates afresh (``rti_hessian_stages``; None: all every step).
        ``adj_map``: the dynamics and the adjoint ``λᵀ∂F/∂(x, u)``, for later QPs that keep
        the first QP's Jacobians (``rti_jacobians = "first_qp"``, see :meth:`iterate`;
        None: every QP re-linearizes)."""
        n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
        if lag_map is not None and mode != "numpy":
            raise ValueError("rti_hessian = 'lagrangian' needs numpy condensing")
        self.mode = mode
        self.ocp, self.n, self.nx, self.nu, self.nh = ocp, n, nx, nu, nh
        half_range = 0.5 * (ocp.u_ub - ocp.u_lb)
        self.scale = np.tile(np.where(np.isfinite(half_range), half_range, 1.0), n)
        functions = []
        lagrangian = lag_map is not None
        riccati = _riccati_function(ocp, lagrangian) if unconstrained_first else None
        if riccati is not None:
            functions.append(riccati)
        # Later QPs with the first QP's Jacobians (and Hessian) reuse its Riccati gains.
        riccati_vec = None
        if riccati is not None and lagrangian and adj_map is not None:
            riccati_vec = _riccati_function(ocp, lagrangian, reuse_gains=True)
            functions.append(riccati_vec)
        if mode == "compiled":
            condense, predict = _condensing_functions(ocp, self.scale)
            functions += [condense, predict]
        compiled = compile_structure(functions) if functions else {}
        if mode == "compiled":
            condense, predict = compiled[condense.name()], compiled[predict.name()]
            a_sp = condense.sparsity_out(condense.index_out("a"))
        else:
            a_sp = ca.diagcat(*([ca.Sparsity.dense(nh, nu)] * n)) if nh else ca.Sparsity(0, n * nu)
        nz = n * nu
        self._qp = ca.conic(
            f"{ocp.name}_qp_dense",
            solver,
            {"h": ca.Sparsity.dense(nz, nz), "a": a_sp},
            qp_solver_options(solver, n, nx, nu, nh),
        )
        self.n_unconstrained = 0
        """Iterations answered by the unconstrained optimum (no QP solver call)."""
        self.n_qp = 0
        """Iterations that condensed the QP and called the solver."""
        self.n_projected = 0
        """Iterations whose Lagrangian Hessian was projected to keep the QP convex."""
        self.n_adjoint = 0
        """Later QPs that kept the first QP's Jacobians (``rti_jacobians = "first_qp"``)."""
        # Buffers. CasADi is column-major, so a (rows, cols) CasADi matrix is a C-order numpy
        # array of shape (cols, rows).
        self.X_lin, self.U_lin = np.zeros((n, nx)), np.zeros((n, nu))
        self.params = np.zeros(ocp.n_params)
        self.Xr, self.Ur = np.zeros((n + 1, nx)), np.zeros((n, nu))
        self.F, self.A = np.zeros((n, nx)), np.zeros((n * nx, nx))
        self.B = np.zeros((n * nu, nx))
        self.H, self.g = np.zeros((nz, nz)), np.zeros(nz)
        self.s = np.zeros(n * nx)
        self.a_nz = np.zeros(a_sp.nnz())
        self.lba, self.uba = np.zeros(n * nh), np.zeros(n * nh)
        self.lbz = np.tile(ocp.u_lb, n) / self.scale
        self.ubz = np.tile(ocp.u_ub, n) / self.scale
        self.z0, self.z = np.zeros(nz), np.zeros(nz)
        self.lam_a, self.lam_x, self.cost = np.zeros(n * nh), np.zeros(nz), np.zeros(1)
        self.lam_h = np.zeros(n * nh)  # multipliers of h from the last QP, for ∇²(λᵀh)
        self.X_pred = np.zeros((n, nx))
        self.U_free, self.viol = np.zeros((n, nu)), np.zeros(1)
        self._lin = _bind(
            lin_map,
            {"x": self.X_lin, "u": self.U_lin, "p": self.params},
            {"x_next": self.F, "A": self.A, "B": self.B},
        )
        # What the Riccati recursion and the compiled condensing read.
        data = {"F": self.F, "A": self.A, "B": self.B, "Xl": self.X_lin, "Ul": self.U_lin}
        data |= {"Xr": self.Xr, "Ur": self.Ur}
        self._hlin = None
        if nh:
            self.Hk, self.Jk = np.zeros((n, nh)), np.zeros((n * nu, nh))
            self.H_lag = np.zeros((n * nu, nu))
            self._hlin = _bind(
                hlin_map,
                {"u": self.U_lin, "lam": self.lam_h},
                {"h": self.Hk, "J": self.Jk, "H_lag": self.H_lag},
            )
            data |= {"Hk": self.Hk, "Jk": self.Jk, "Hlag": self.H_lag}
        self._lag = self._lin_nodes = None
        nw = nx + nu
        if lagrangian:
            self.lam = np.zeros((n, nx))  # lam[k]: costate of x_{k+1}
            self.L = np.zeros((n * nw, nw))  # rows k·nw…: L_k (symmetric)
            self.Quu = np.zeros((n * nu, nu))
            lag_in = {"u": self.U_lin, "p": self.params, "lam": self.lam}
            if lin_nodes_map is None:
                lag_in["x"] = self.X_lin
            else:
                self.nodes = np.zeros(lin_nodes_map.nnz_out(lin_nodes_map.index_out("nodes")))
                lag_in["nodes"] = self.nodes
                self._lin_nodes = _bind(
                    lin_nodes_map,
                    {"x": self.X_lin, "u": self.U_lin, "p": self.params},
                    {"x_next": self.F, "A": self.A, "B": self.B, "nodes": self.nodes},
                )
            self._lag = _bind(lag_map, lag_in, {"L": self.L})
            self._lag_part = None
            if lag_part_map is not None:
                # Gathered inputs of the stages refreshed this step, and their blocks.
                k = lag_part_map.size2_out(0) // nw  # L is nw × (nw · k)
                self.n_fresh, self._fresh_turn = k, 0
                self._part_in = {
                    name: np.zeros((k, arr.size // n))
                    for name, arr in lag_in.items()
                    if name != "p"
                }
                self.L_part = np.zeros((k, nw, nw))
                self._lag_part = _bind(
                    lag_part_map,
                    {"p": self.params} | self._part_in,
                    {"L": self.L_part},
                )
                self._part_src = {
                    name: arr.reshape(n, -1) for name, arr in lag_in.items() if name != "p"
                }
                self._kept = False  # whether L holds a last step's blocks to shift
        # Gradient correction of the QP, per stage (x, u): zero unless later QPs keep the
        # first QP's Jacobians (adjoint-based SQP, see iterate).
        self.G_corr = np.zeros((n, nx + nu))
        self._adj = None
        if adj_map is not None:
            self.lam_qp = np.zeros((n, nx))  # the last QP's multipliers: lam_qp[k] = λ_{k+1}
            self.Gv = np.zeros((n, nx + nu))
            self._lam_ok = False
            self._adj = _bind(
                adj_map,
                {"x": self.X_lin, "u": self.U_lin, "p": self.params, "lam": self.lam_qp},
                {"x_next": self.F, "g": self.Gv},
            )
        self._riccati = None
        if riccati is not None:
            out = {"U": self.U_free, "X": self.X_pred, "viol": self.viol}
            ric_data = data
            if lagrangian:
                ric_data = data | {"L": self.L, "G": self.G_corr}
                # lam_qp: the multipliers the next (adjoint) QP reads; scratch otherwise.
                lam = self.lam_qp if adj_map is not None else np.zeros((n, nx))
                gains = {"K": np.zeros((n, nx, nu)), "S": np.zeros((n, nx, nx))}
                gains["Minv"] = np.zeros((n, nu, nu))
                out |= {"Quu": self.Quu, "lam": lam} | gains
            self._riccati = _bind(compiled[riccati.name()], ric_data, out)
            self._riccati_vec = None
            if riccati_vec is not None:
                vec_out = {"U": self.U_free, "X": self.X_pred, "viol": self.viol}
                vec_out["lam"] = self.lam_qp
                self._riccati_vec = _bind(compiled[riccati_vec.name()], ric_data | gains, vec_out)
        if mode == "compiled":
            self.G = np.zeros(condense.nnz_out(condense.index_out("G")))
            outputs = {"H": self.H, "g": self.g, "G": self.G, "s": self.s, "a": self.a_nz}
            outputs |= {"lba": self.lba, "uba": self.uba}
            self._condense = _bind(condense, data, outputs)
            self._predict = _bind(
                predict, {"z": self.z, "G": self.G, "s": self.s}, {"X": self.X_pred}
            )
        else:
            self.G3 = np.zeros((n, nx, nz))
            self._condense = self._numpy_condense
            self._predict = self._numpy_predict
        qp_in = {"h": self.H, "g": self.g, "a": self.a_nz, "lba": self.lba, "uba": self.uba}
        qp_in |= {"lbx": self.lbz, "ubx": self.ubz, "x0": self.z0}
        qp_out = {"x": self.z, "cost": self.cost, "lam_a": self.lam_a, "lam_x": self.lam_x}
        self._solve_qp = _bind(self._qp, qp_in, qp_out)

    def iterate(self, Xb, Ub, x0, Xr, Ur, params, first=True, shift_stages=None):
        """One QP at the linearization point (Xb, Ub). ``first``: the step's first QP, which
        evaluates the Lagrangian Hessian there (the later ones keep it). ``shift_stages``:
        how far this step's warm start was shifted from the last step's plan (None: not that
        plan), for the kept Hessian.

        With an ``adj_map``, a later QP keeps the first QP's Jacobians Ã, B̃ and evaluates
        only the dynamics F and the adjoint ``J_kᵀλ_{k+1}`` at its point, λ the multipliers
        of the previous QP; the QP's gradient gets ``G_k = (J_k − J̃_k)ᵀ λ_{k+1}``, so that at
        a fixed point (Δw = 0, the same λ) its stationarity is the exact ``∇cost + Jᵀλ = 0``
        (adjoint-based SQP). Without a valid λ (the first QP failed), it re-linearizes.
        """
        n = self.n
        self.X_lin[0] = x0
        self.X_lin[1:] = Xb[:, 1:n].T
        self.U_lin[:] = Ub.T
        self.params[:] = params
        self.Xr[:] = Xr.T
        self.Ur[:] = Ur.T
        hessian = self._lag is not None and first
        adjoint = self._adj is not None and not first and self._lam_ok
        if hessian and self._lin_nodes is not None:
            self._lin_nodes()
        elif adjoint:
            self._adj()  # A and B stay the first QP's
            self._correct_gradient()
            self.n_adjoint += 1
        else:
            self._lin()
        if self._adj is not None and not adjoint:
            self.G_corr[:] = 0.0
        if self._hlin is not None:
            self._hlin()
        projected = False
        if hessian:
            self._costates(Xb[:, n])
            if self._lag_part is None:
                self._lag()
            else:
                self._refresh_lagrangian(shift_stages)
                projected = True  # every block is positive semidefinite already
        if self._riccati is not None:
            if adjoint and self._riccati_vec is not None:
                # A, B and L are the first QP's: so are its gains, which were convex.
                self._riccati_vec()
                projected = True
            else:
                self._riccati()
            if (
                self._lag is not None
                and not projected
                and not _positive_definite(self.Quu.reshape(n, -1, self.nu))
            ):
                # Q_uu of every stage is positive definite iff the condensed QP is convex.
                self._project_lagrangian()
                projected = True
                self._riccati()
            # viol is the largest constraint violation (≤ 0: all satisfied); the sum is a
            # cheap test that no NaN or inf slipped through (C's fmax drops a NaN).
            if self.viol[0] <= 0.0 and np.isfinite(self.U_free.sum() + self.X_pred.sum()):
                self.n_unconstrained += 1
                self.lam_h[:] = 0.0
                if self._adj is not None:
                    self._lam_ok = True  # the Riccati recursion wrote them to lam_qp
                return np.column_stack([x0, self.X_pred.T]), self.U_free.T.copy(), True, "ok"
        self.n_qp += 1
        self._condense()
        if self._lag is not None and not projected and not _positive_definite(self.H[None]):
            self._project_lagrangian()
            self._condense()
        np.clip(self.U_lin.ravel() / self.scale, self.lbz, self.ubz, out=self.z0)
        self.z[:] = np.nan
        self._solve_qp()
        ok, why = self._kkt_ok()
        if ok and self.nh:
            self.lam_h[:] = np.maximum(self.lam_a, 0.0)  # keep the Hessian term PSD
        self._predict()
        U = (self.z * self.scale).reshape(n, self.nu)
        self._qp_multipliers(U, ok)
        return np.column_stack([x0, self.X_pred.T]), U.T, ok, why

    def _correct_gradient(self) -> None:
        """``G_k = J_kᵀλ_{k+1} − [Ã_k B̃_k]ᵀλ_{k+1}``: the adjoint at this QP's point (from
        ``adj_map``) minus what the kept Jacobians make of the same λ."""
        n, nx, nu = self.n, self.nx, self.nu
        At = self.A.reshape(n, nx, nx)  # At[k] = A_kᵀ (CasADi is column-major)
        Bt = self.B.reshape(n, nu, nx)  # Bt[k] = B_kᵀ
        self.G_corr[:, :nx] = self.Gv[:, :nx] - np.einsum("kij,kj->ki", At, self.lam_qp)
        self.G_corr[:, nx:] = self.Gv[:, nx:] - np.einsum("kij,kj->ki", Bt, self.lam_qp)

    def _qp_multipliers(self, U: np.ndarray, ok: bool) -> None:
        """The multipliers of the QP's dynamics at its solution (``U`` (n, nu), ``X_pred``),
        from its stationarity in each x_k (no state constraints): ``λ_N = 2P(x_N − x_r,N)``,
        ``λ_k = 2Q(x_k − x_r,k) + (L_k Δw_k)_x + G_k,x + Ã_kᵀλ_{k+1}``. Only with ``adj_map``."""
        if self._adj is None:
            return
        self._lam_ok = ok and bool(np.isfinite(U).all())
        if not self._lam_ok:
            return
        n, nx = self.n, self.nx
        X, lam = self.X_pred, self.lam_qp  # X[k] = x_{k+1}; lam[k] = λ_{k+1}
        c = 2.0 * self.ocp.q_diag * (X[:-1] - self.Xr[1:n]) + self.G_corr[1:, :nx]
        if self._lag is not None:
            L3 = self.L.reshape(n, nx + self.nu, nx + self.nu)
            dx, du = X[:-1] - self.X_lin[1:], U[1:] - self.U_lin[1:]
            c += np.einsum("kij,kj->ki", L3[1:, :nx, :nx], dx)
            c += np.einsum("kij,kj->ki", L3[1:, :nx, nx:], du)
        At = self.A.reshape(n, nx, nx)
        lam[n - 1] = 2.0 * self.ocp.p_diag * (X[n - 1] - self.Xr[n])
        for k in range(n - 1, 0, -1):
            lam[k - 1] = c[k - 1] + At[k] @ lam[k]

    def _costates(self, x_last: np.ndarray) -> None:
        """Costates at the linearization point, the multipliers of the dynamics there:
        ``λ_N = 2P(x̄_N − x_r,N)``, ``λ_k = 2Q(x̄_k − x_r,k) + A_kᵀλ_{k+1}`` (stationarity in
        x_k; no state constraints), stored as ``lam[k] = λ_{k+1}``."""
        n, lam = self.n, self.lam
        At = self.A.reshape(n, self.nx, self.nx)  # At[k] = A_kᵀ (CasADi is column-major)
        lam[n - 1] = 2.0 * self.ocp.p_diag * (x_last - self.Xr[n])
        q2 = 2.0 * self.ocp.q_diag
        for k in range(n - 2, -1, -1):
            lam[k] = q2 * (self.X_lin[k + 1] - self.Xr[k + 1]) + At[k + 1] @ lam[k + 1]

    def _refresh_lagrangian(self, shift_stages: float | None) -> None:
        """The Hessian's blocks for this step with ``n_fresh`` of them evaluated afresh: the
        last step's blocks shifted as the warm start was (linear interpolation, the last
        held), then the next ``n_fresh`` stages in turn over the horizon evaluated and
        projected onto the positive semidefinite matrices. Without a last step to shift
        from (``shift_stages`` None, or the first step), every stage is evaluated."""
        n, nw = self.n, self.nx + self.nu
        L3 = self.L.reshape(n, nw, nw)
        # L is left as the last step used it: later QPs and the Riccati only read it.
        if shift_stages is None or not self._kept:
            self._lag()
            _project_psd(L3)
            self._kept = True
            self.n_projected += 1
            return
        L3[:] = shift_rows(L3, shift_stages)
        idx = (self._fresh_turn + np.arange(self.n_fresh)) % n
        self._fresh_turn = (self._fresh_turn + self.n_fresh) % n
        for name, part in self._part_in.items():
            np.take(self._part_src[name], idx, axis=0, out=part)
        self._lag_part()
        _project_psd(self.L_part)
        L3[idx] = self.L_part
        self.n_projected += 1

    def _project_lagrangian(self) -> None:
        """Each stage's L_k onto the positive semidefinite matrices (eigenvalues clipped at
        0): the QP is then convex, and its fixed points do not move (only curvature
        changes). Used only when the exact QP would not be convex, which keeps Newton's fast
        convergence near a solution, where the condensed Hessian is positive definite."""
        nw = self.nx + self.nu
        _project_psd(self.L.reshape(self.n, nw, nw))
        self.n_projected += 1

    def _numpy_condense(self) -> None:
        """The same condensing as :func:`_condensing_functions`, in numpy.

        Faster than the compiled version for the 13-state model: CasADi's generated matrix
        products are generic sparse loops, while these per-stage products stay small enough
        that OpenBLAS runs them on one thread (a threaded GEMM cost 10x more on the shared
        2-core machine). Only the columns that can be non-zero are multiplied.
        """
        n, nx, nu, nh = self.n, self.nx, self.nu, self.nh
        A3 = self.A.reshape(n, nx, nx).transpose(0, 2, 1)  # A3[k] = ∂x_{k+1}/∂x_k
        B3 = self.B.reshape(n, nu, nx).transpose(0, 2, 1)
        c = self.F - np.einsum("kij,kj->ki", B3, self.U_lin)
        c[1:] -= np.einsum("kij,kj->ki", A3[1:], self.X_lin[1:])
        G, s = self.G3, self.s.reshape(n, nx)
        G[0, :, :nu] = B3[0]
        s[0] = c[0]
        for k in range(1, n):
            m = k * nu
            G[k, :, :m] = A3[k] @ G[k - 1, :, :m]
            G[k, :, m : m + nu] = B3[k]
            s[k] = A3[k] @ s[k - 1] + c[k]
        w = np.vstack([np.tile(self.ocp.q_diag, (n - 1, 1)), self.ocp.p_diag])
        e = s - self.Xr[1:]
        # Backward: V_j = W_j Γ_j + A_jᵀ V_{j+1} (only its first j·nu columns are needed).
        H = self.H
        H[:] = 0.0
        g = np.empty(n * nu)
        V = w[n - 1][:, None] * G[n - 1]
        v = w[n - 1] * e[n - 1]
        for j in range(n - 1, -1, -1):
            m = (j + 1) * nu
            H[j * nu : m, :m] = B3[j].T @ V[:, :m]
            g[j * nu : m] = B3[j].T @ v
            if j >= 1:
                V = w[j - 1][:, None] * G[j - 1, :, : j * nu] + A3[j].T @ V[:, : j * nu]
                v = w[j - 1] * e[j - 1] + A3[j].T @ v
        H[:] = np.tril(H) + np.tril(H, -1).T
        if nh:
            L3 = self.H_lag.reshape(n, nu, nu)  # symmetric: ∇²(λᵀh) at stage k
            for k in range(n):
                # ½ Δuᵀ L Δu with Δu = u − ū: ½ L on the (half) Hessian, −½ L ū on g.
                H[k * nu : (k + 1) * nu, k * nu : (k + 1) * nu] += 0.5 * L3[k]
            g -= 0.5 * np.einsum("kij,kj->ki", L3, self.U_lin).ravel()
        if self._lag is not None:
            self._add_lagrangian(H, g)
        r = np.tile(self.ocp.r_diag, n)
        H[np.diag_indices_from(H)] += r
        g -= r * self.Ur.ravel()
        sig = self.scale
        H *= 2.0 * sig[:, None] * sig[None, :]
        self.g[:] = 2.0 * sig * g
        if nh:
            J3 = self.Jk.reshape(n, nu, nh)  # J3[k] = (∂h/∂u at stage k)ᵀ
            shift = self.Hk - np.einsum("kji,kj->ki", J3, self.U_lin)
            self.a_nz[:] = (J3 * sig.reshape(n, nu)[:, :, None]).ravel()
            self.lba[:] = (self.ocp.h_lb[None, :] - shift).ravel()
            self.uba[:] = (self.ocp.h_ub[None, :] - shift).ravel()

    def _add_lagrangian(self, H: np.ndarray, g: np.ndarray) -> None:
        """``½ Δw_kᵀ L_k Δw_k`` per stage, ``Δw_k = (x_k − x̄_k, u_k − ū_k)`` with
        ``x_k = Γ_{k−1} U + s_{k−1}``: ``½ S_kᵀ L_k S_k`` on the (half) Hessian and
        ``½ S_kᵀ L_k d_k`` on g, with ``S_k = [Γ_{k−1}; E_k]`` and ``d_k`` the affine part."""
        n, nx, nu = self.n, self.nx, self.nu
        L3 = self.L.reshape(n, nx + nu, nx + nu)
        s = self.s.reshape(n, nx)
        for k in range(n):
            Lxx, Lxu, Luu = L3[k, :nx, :nx], L3[k, :nx, nx:], L3[k, nx:, nx:]
            c = slice(k * nu, (k + 1) * nu)
            d_u = -self.U_lin[k]
            H[c, c] += 0.5 * Luu
            g[c] += 0.5 * self.G_corr[k, nx:]  # the gradient correction Gᵀ Δw (zero unless adjoint)
            if k == 0:  # x_0 is the measurement, not a variable
                g[c] += 0.5 * (Luu @ d_u)
                continue
            m = k * nu
            Gk = self.G3[k - 1, :, :m]
            d_x = s[k - 1] - self.X_lin[k]
            cross = 0.5 * (Gk.T @ Lxu)
            H[:m, :m] += 0.5 * (Gk.T @ Lxx @ Gk)
            H[:m, c] += cross
            H[c, :m] += cross.T
            g[:m] += 0.5 * (Gk.T @ (Lxx @ d_x + Lxu @ d_u + self.G_corr[k, :nx]))
            g[c] += 0.5 * (Lxu.T @ d_x + Luu @ d_u)

    def _numpy_predict(self) -> None:
        n, nu = self.n, self.nu
        U = self.z * self.scale
        s = self.s.reshape(n, self.nx)
        for k in range(n):
            m = (k + 1) * nu
            self.X_pred[k] = self.G3[k, :, :m] @ U[:m] + s[k]

    def _kkt_ok(self, tol: float = 1e-6) -> tuple[bool, str]:
        """Stationarity ``H z + g + Aᵀλ_a + λ_x = 0`` and feasibility, relative to the data."""
        z = self.z
        if not np.isfinite(z).all():
            return False, "non-finite QP solution"
        Hz = self.H @ z
        grad = Hz + self.g + self.lam_x
        viol = max(np.max(self.lbz - z), np.max(z - self.ubz), 0.0)
        if self.nh:
            n, nu, nh = self.n, self.nu, self.nh
            J3 = self.a_nz.reshape(n, nu, nh)  # J3[k] = (scaled ∂h/∂u at stage k)ᵀ
            az = np.einsum("kji,kj->ki", J3, z.reshape(n, nu)).ravel()
            grad += np.einsum("kji,ki->kj", J3, self.lam_a.reshape(n, nh)).ravel()
            finite = np.isfinite(self.lba)
            viol = max(viol, np.max(np.where(finite, self.lba - az, 0.0)))
            finite = np.isfinite(self.uba)
            viol = max(viol, np.max(np.where(finite, az - self.uba, 0.0)))
        scale = 1.0 + np.max(np.abs(self.g)) + np.max(np.abs(Hz))
        stat = float(np.max(np.abs(grad))) / scale
        if stat > tol or viol > tol * (1.0 + np.max(np.abs(z))):
            return False, f"KKT check failed (stationarity {stat:.1e}, infeasibility {viol:.1e})"
        return True, "ok"


def _project_psd(blocks: np.ndarray) -> None:
    """Each symmetric matrix of the stack ``blocks`` (k, m, m), in place, onto the positive
    semidefinite matrices (eigenvalues clipped at 0)."""
    ev, V = np.linalg.eigh(blocks)
    np.matmul(V * np.maximum(ev, 0.0)[:, None, :], V.transpose(0, 2, 1), out=blocks)


def _positive_definite(blocks: np.ndarray) -> bool:
    """Whether every matrix of the stack ``blocks`` (k, m, m) is positive definite."""
    try:
        np.linalg.cholesky(blocks)
    except np.linalg.LinAlgError:
        return False
    return True


def _bind(fn: ca.Function, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]):
    """A zero-argument evaluator of ``fn`` reading ``inputs`` and writing ``outputs`` in place."""
    buf, evaluate = fn.buffer()
    for name, arr in inputs.items():
        i = fn.index_in(name)
        if arr.size != fn.nnz_in(i):
            raise ValueError(f"{fn.name()}: input {name} needs {fn.nnz_in(i)} numbers")
        buf.set_arg(i, memoryview(arr))
    for name, arr in outputs.items():
        i = fn.index_out(name)
        if arr.size != fn.nnz_out(i):
            raise ValueError(f"{fn.name()}: output {name} needs {fn.nnz_out(i)} numbers")
        buf.set_res(i, memoryview(arr))
    # Keep the arrays alive as long as the evaluator.
    evaluate.keep = (buf, inputs, outputs)
    return evaluate


def _structure_tag(ocp: OcpDefinition) -> str:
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


def _stage_data_symbols(ocp: OcpDefinition):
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


def _riccati_function(
    ocp: OcpDefinition, lagrangian: bool = False, reuse_gains: bool = False
) -> ca.Function:
    """``riccati(F, A, B, Xl, Ul, Xr, Ur[, Hk, Jk, Hlag][, L, G]) -> (U, X, viol[, Quu, lam,
    K, S, Minv])``: the optimum of the linearized QP without its inequalities, by a backward
    Riccati recursion and a forward rollout, and the largest violation of the inequalities
    there (≤ 0: all hold).

    Value function ``V_k(x) = xᵀ S_k x + 2 s_kᵀ x``, from ``S_N = P``, ``s_N = −P x_r,N``.
    With ``x_{k+1} = A x + B u + c``, ``c = F − A x̄ − B ū`` and the input cost
    ``uᵀ R̃ u − 2 r̃ᵀ u`` (``R̃ = R + ½ L``, ``r̃ = R u_r + ½ L ū``, ``L = ∇²(λᵀh)``)::

        w = S c + s,  Q_uu = R̃ + Bᵀ S B,  Q_ux = Bᵀ S A,  q_u = Bᵀ w − r̃
        u = K x + k,  K = −Q_uu⁻¹ Q_ux,  k = −Q_uu⁻¹ q_u
        S ← Q + Aᵀ S A + Q_uxᵀ K,  s ← Aᵀ w − Q x_r + Q_uxᵀ k

    With ``lagrangian``, the dynamics' curvature ``½ Δwᵀ L_k Δw`` (``Δw = (x − x̄, u − ū)``,
    ``L_k`` the input ``L``) and a gradient term ``G_kᵀ Δw`` join the stage cost:
    ``Q̃ = Q + ½L_xx``, ``R̃ += ½L_uu``, ``Q_ux += ½L_xuᵀ``, ``q̃ = Q x_r + ½(L_xx x̄ + L_xu ū
    − G_x)``, ``r̃ += ½(L_ux x̄ − G_u)``. It also returns each stage's ``Q_uu`` (all positive
    definite iff the condensed QP is convex), the multipliers of the dynamics at the solution,
    ``lam`` (column k: ``λ_{k+1} = ∇V_{k+1}(x_{k+1}) = 2(S_{k+1} x_{k+1} + s_{k+1})``), and
    what a QP with the same A, B and L can reuse: ``K``, ``S`` (column block k: S_{k+1}) and
    ``Minv = −Q_uu⁻¹``. ``reuse_gains``: the function that takes those three as inputs and
    runs only the vector recursion (s, k) and the rollout, O(N nx²) instead of O(N nx³).
    """
    n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
    nw = nx + nu
    sym = _stage_data_symbols(ocp)
    if lagrangian:
        sym["L"] = ca.MX.sym("L", nw, nw * n)
        sym["G"] = ca.MX.sym("G", nw, n)
    if reuse_gains:
        if not lagrangian:
            raise ValueError("reuse_gains needs lagrangian")
        sym["K"] = ca.MX.sym("K", nu, nx * n)
        sym["S"] = ca.MX.sym("S", nx, nx * n)
        sym["Minv"] = ca.MX.sym("Minv", nu, nu * n)
    F, A, B, Xl, Ul, Xr, Ur = (sym[k] for k in ("F", "A", "B", "Xl", "Ul", "Xr", "Ur"))
    Q, R, P = (ca.DM(np.diag(d)) for d in (ocp.q_diag, ocp.r_diag, ocp.p_diag))
    # Q_uu is small (nu × nu) and positive definite: solved symbolically, inlined. With
    # lagrangian the right-hand side also has the identity, for Minv.
    M = ca.SX.sym("M", nu, nu)
    rhs = ca.SX.sym("rhs", nu, nx + 1 + (nu if lagrangian else 0))
    small_solve = ca.Function(
        f"{_structure_tag(ocp)}_small_solve{rhs.size2()}", [M, rhs], [ca.solve(M, rhs)]
    )
    As = [A[:, k * nx : (k + 1) * nx] for k in range(n)]
    Bs = [B[:, k * nu : (k + 1) * nu] for k in range(n)]
    cs = [F[:, k] - ca.mtimes(As[k], Xl[:, k]) - ca.mtimes(Bs[k], Ul[:, k]) for k in range(n)]
    S, s = ca.MX(P), -ca.mtimes(P, Xr[:, n])
    gains, Quus, values, minvs = [None] * n, [None] * n, [None] * n, [None] * n
    for k in range(n - 1, -1, -1):
        Rt, rt = ca.MX(R), ca.mtimes(R, Ur[:, k])
        Qt, qt = ca.MX(Q), ca.mtimes(Q, Xr[:, k])
        if nh:
            L = sym["Hlag"][:, k * nu : (k + 1) * nu]
            Rt, rt = Rt + 0.5 * L, rt + 0.5 * ca.mtimes(L, Ul[:, k])
        Nt = None
        if lagrangian:
            Lk = sym["L"][:, k * nw : (k + 1) * nw]
            Lxx, Lxu, Luu = Lk[:nx, :nx], Lk[:nx, nx:], Lk[nx:, nx:]
            Rt = Rt + 0.5 * Luu
            rt = rt + 0.5 * (ca.mtimes(Lxu.T, Xl[:, k]) + ca.mtimes(Luu, Ul[:, k]))
            Qt = Qt + 0.5 * Lxx
            qt = qt + 0.5 * (ca.mtimes(Lxx, Xl[:, k]) + ca.mtimes(Lxu, Ul[:, k]))
            Nt = 0.5 * Lxu.T
            # The gradient term Gᵀ Δw (adjoint-based SQP; zero otherwise).
            qt = qt - 0.5 * sym["G"][:nx, k]
            rt = rt - 0.5 * sym["G"][nx:, k]
        if reuse_gains:
            S = sym["S"][:, k * nx : (k + 1) * nx]  # S_{k+1}, from the QP that made the gains
        values[k] = (S, s)
        w = ca.mtimes(S, cs[k]) + s
        SB = ca.mtimes(S, Bs[k])
        Qux = ca.mtimes(SB.T, As[k])
        if Nt is not None:
            Qux = Qux + Nt
        qu = ca.mtimes(Bs[k].T, w) - rt
        if reuse_gains:
            K = sym["K"][:, k * nx : (k + 1) * nx]
            kff = ca.mtimes(sym["Minv"][:, k * nu : (k + 1) * nu], qu)
        else:
            Quu = Rt + ca.mtimes(Bs[k].T, SB)
            Quus[k] = Quu
            parts = [Qux, qu] + ([ca.MX.eye(nu)] if lagrangian else [])
            sol = small_solve(Quu, ca.horzcat(*parts))
            K, kff = -sol[:, :nx], -sol[:, nx]
            minvs[k] = -sol[:, nx + 1 :] if lagrangian else None
        gains[k] = (K, kff)
        if k > 0:
            if not reuse_gains:
                S = Qt + ca.mtimes([As[k].T, S, As[k]]) + ca.mtimes(Qux.T, K)
                S = 0.5 * (S + S.T)
            s = ca.mtimes(As[k].T, w) - qt + ca.mtimes(Qux.T, kff)
    x = Xl[:, 0]
    us, xs = [], []
    for k in range(n):
        K, kff = gains[k]
        u = ca.mtimes(K, x) + kff
        x = ca.mtimes(As[k], x) + ca.mtimes(Bs[k], u) + cs[k]
        us.append(u)
        xs.append(x)
    U, X = ca.horzcat(*us), ca.horzcat(*xs)
    # Violations of the finite bounds only (an infinite bound can not be violated).
    viol = [ca.MX(-1.0)]
    for i in range(nu):
        if np.isfinite(ocp.u_lb[i]):
            viol.append(ocp.u_lb[i] - U[i, :].T)
        if np.isfinite(ocp.u_ub[i]):
            viol.append(U[i, :].T - ocp.u_ub[i])
    if nh:
        Hk, Jk = sym["Hk"], sym["Jk"]
        h_lin = ca.horzcat(
            *[
                Hk[:, k] + ca.mtimes(Jk[:, k * nu : (k + 1) * nu], us[k] - Ul[:, k])
                for k in range(n)
            ]
        )
        for i in range(nh):
            if np.isfinite(ocp.h_lb[i]):
                viol.append(ocp.h_lb[i] - h_lin[i, :].T)
            if np.isfinite(ocp.h_ub[i]):
                viol.append(h_lin[i, :].T - ocp.h_ub[i])
    outputs, names = [U, X, ca.mmax(ca.vertcat(*viol))], ["U", "X", "viol"]
    if lagrangian:
        lam = [2.0 * (ca.mtimes(values[k][0], xs[k]) + values[k][1]) for k in range(n)]
        outputs, names = [*outputs, ca.horzcat(*lam)], [*names, "lam"]
    if lagrangian and not reuse_gains:
        reuse = [ca.horzcat(*Quus), ca.horzcat(*(g[0] for g in gains))]
        reuse += [ca.horzcat(*(v[0] for v in values)), ca.horzcat(*minvs)]
        outputs, names = [*outputs, *reuse], [*names, "Quu", "K", "S", "Minv"]
    suffix = ("_lag" if lagrangian else "") + ("_vec" if reuse_gains else "")
    return ca.Function(
        f"{_structure_tag(ocp)}_riccati{suffix}", list(sym.values()), outputs, list(sym), names
    )


def _condensing_functions(ocp: OcpDefinition, scale: np.ndarray):
    """``condense(F, A, B, Xl, Ul, Xr, Ur[, Hk, Jk, Hlag]) -> (H, g, G, s, a, lba, uba)`` and
    ``predict(z, G, s) -> X``, in scaled inputs ``z = U / scale`` (see :class:`_CondensedQp`)."""
    n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
    nz = n * nu
    sym = _stage_data_symbols(ocp)
    F, A, B, Xl, Ul, Xr, Ur = (sym[k] for k in ("F", "A", "B", "Xl", "Ul", "Xr", "Ur"))
    As = [A[:, k * nx : (k + 1) * nx] for k in range(n)]
    Bs = [B[:, k * nu : (k + 1) * nu] for k in range(n)]
    W = [ca.DM(ca.Sparsity.diag(nx), ocp.q_diag)] * (n - 1) + [
        ca.DM(ca.Sparsity.diag(nx), ocp.p_diag)
    ]
    # Forward: x_{k+1} = G[k] U + s[k]; G[k] has structural zeros right of stage k.
    G, s = [], []
    for k in range(n):
        c = F[:, k] - ca.mtimes(Bs[k], Ul[:, k])
        placed = _place([Bs[k]], nx, k * nu, (k + 1) * nu, nz)
        if k == 0:
            G.append(placed)
            s.append(c)
        else:
            c = c - ca.mtimes(As[k], Xl[:, k])
            G.append(ca.mtimes(As[k], G[-1]) + placed)
            s.append(ca.mtimes(As[k], s[-1]) + c)
    # Backward: V = Σ_{i>j} Φᵀ W Γ, v = Σ_{i>j} Φᵀ W e;  H_j = B_jᵀ V_{j+1}, g_j = B_jᵀ v_{j+1}.
    V = ca.mtimes(W[n - 1], G[n - 1])
    v = ca.mtimes(W[n - 1], s[n - 1] - Xr[:, n])
    H_rows, g_rows = [None] * n, [None] * n
    for j in range(n - 1, -1, -1):
        H_rows[j] = ca.mtimes(Bs[j].T, V)
        g_rows[j] = ca.mtimes(Bs[j].T, v)
        if j >= 1:
            V = ca.mtimes(W[j - 1], G[j - 1]) + ca.mtimes(As[j].T, V)
            v = ca.mtimes(W[j - 1], s[j - 1] - Xr[:, j]) + ca.mtimes(As[j].T, v)
    r = np.tile(ocp.r_diag, n)
    Hc = ca.vertcat(*H_rows)
    Hc = 0.5 * (Hc + Hc.T) + ca.DM(ca.Sparsity.diag(nz), r)
    gc = ca.vertcat(*g_rows) - r * ca.vec(Ur)
    if nh:
        # ½ Δuᵀ L Δu with Δu = u − ū: ½ L on the (half) Hessian, −½ L ū on g.
        Hk, Jk, Hlag = sym["Hk"], sym["Jk"], sym["Hlag"]
        Ls = [Hlag[:, k * nu : (k + 1) * nu] for k in range(n)]
        Hc = Hc + 0.5 * ca.diagcat(*Ls)
        gc = gc - 0.5 * ca.vertcat(*[ca.mtimes(Ls[k], Ul[:, k]) for k in range(n)])
    S = ca.DM(ca.Sparsity.diag(nz), scale)
    H_out = ca.densify(2.0 * ca.mtimes(ca.mtimes(S, Hc), S))
    g_out = 2.0 * scale * gc
    outputs = [H_out, g_out, ca.vertcat(*G), ca.vertcat(*s)]
    if nh:
        blocks, lba, uba = [], [], []
        for k in range(n):
            J = Jk[:, k * nu : (k + 1) * nu]
            shift = Hk[:, k] - ca.mtimes(J, Ul[:, k])
            blocks.append(ca.mtimes(J, ca.diag(ca.DM(scale[k * nu : (k + 1) * nu]))))
            lba.append(ocp.h_lb - shift)
            uba.append(ocp.h_ub - shift)
        outputs += [ca.diagcat(*blocks), ca.vertcat(*lba), ca.vertcat(*uba)]
    else:
        outputs += [ca.MX(0, nz), ca.MX(0, 1), ca.MX(0, 1)]
    condense = ca.Function(
        f"{_structure_tag(ocp)}_condense",
        list(sym.values()),
        outputs,
        list(sym.keys()),
        ["H", "g", "G", "s", "a", "lba", "uba"],
    )
    z = ca.MX.sym("z", nz)
    Gs = ca.MX.sym("G", condense.sparsity_out(2))
    ss = ca.MX.sym("s", n * nx)
    X = ca.reshape(ca.mtimes(Gs, scale * z) + ss, nx, n)
    name = f"{_structure_tag(ocp)}_predict"
    predict = ca.Function(name, [z, Gs, ss], [X], ["z", "G", "s"], ["X"])
    return condense, predict


def _place(blocks, n_rows: int, start: int, end: int, n_cols: int):
    """A block row: zeros, ``blocks`` side by side over columns [start, end), zeros."""
    parts = [ca.MX(n_rows, start)] if start else []
    parts += blocks
    if n_cols > end:
        parts.append(ca.MX(n_rows, n_cols - end))
    return ca.horzcat(*parts)


def _stagewise(X, U, n: int):
    """``[u_0, x_1, u_1, …, x_N]`` from the columns of X (nx, N+1) and U (nu, N)."""
    parts = [U[:, 0]]
    for k in range(1, n):
        parts += [X[:, k], U[:, k]]
    parts.append(X[:, n])
    return ca.vertcat(*parts)


def _unstack(z, x0, nx: int, nu: int, n: int):
    stride = nx + nu
    xs, us = [x0], [z[0:nu]]
    for k in range(1, n + 1):
        xs.append(z[k * stride - nx : k * stride])
        if k < n:
            us.append(z[k * stride : k * stride + nu])
    return ca.horzcat(*xs), ca.horzcat(*us)
