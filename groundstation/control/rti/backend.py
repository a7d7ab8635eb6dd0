"""The RTI back-end's driver: one QP (or ``rti_iterations``) per step, within the budget."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from groundstation.codegen import cache_dir, compile_functions, effective_flags, find_compiler
from groundstation.control.ocp import BackendResult, OcpDefinition, cached_per_ocp
from groundstation.control.rti.condensed_qp import CondensedQp
from groundstation.control.rti.linearization import (
    lagrangian_backward,
    lagrangian_hessian,
    rk4_linearization,
    stage_linearization,
)
from groundstation.control.rti.qp_solvers import CONDENSED_SOLVERS
from groundstation.control.rti.sparse_qp import SparseQp
from groundstation.control.rti.structure import structure_tag
from groundstation.control.solver_settings import SolverSettings

__all__ = ["RtiBackend"]


class RtiBackend:
    """RTI on compiled stage functions, Gauss–Newton or with the Lagrangian Hessian (SQP);
    see the docstring of :mod:`groundstation.control.rti`."""

    def __init__(self, ocp: OcpDefinition, settings: SolverSettings) -> None:
        self.ocp = ocp
        self.iterations = int(settings.rti_iterations)
        self.step_tol = float(settings.rti_step_tol)
        self.damping = float(settings.rti_step_damping)
        self.hessian = settings.rti_hessian
        nx = ocp.nx

        # Built once per OCP and settings in a process; the buffers below are this back-end's.
        context = _compile_context(settings)
        fns = _stage_functions(ocp, settings, *context)
        self.stage_functions = fns.compiled
        lin_map, hlin_map, lag_map = fns.lin_map, fns.hlin_map, fns.lag_map
        lin_nodes_map, lag_part_map, adj_map = fns.lin_nodes_map, fns.lag_part_map, fns.adj_map

        def compile_all(functions: list[ca.Function], prefix: str) -> dict[str, ca.Function]:
            enabled, flags = bool(settings.codegen), tuple(settings.codegen_flags)
            return compile_functions(prefix, functions, enabled=enabled, flags=flags)

        if settings.qp_solver in CONDENSED_SOLVERS:
            mode = settings.rti_condensing
            if mode == "auto":  # measured: see CondensedQp._numpy_condense
                mode = "compiled" if nx <= 6 and lag_map is None else "numpy"
            self.qp = CondensedQp(
                ocp,
                settings.qp_solver,
                lin_map,
                hlin_map,
                lambda fns: compile_all(fns, structure_tag(ocp)),
                mode,
                unconstrained_first=bool(settings.rti_unconstrained_first),
                lag_map=lag_map,
                lin_nodes_map=lin_nodes_map,
                lag_part_map=lag_part_map,
                adj_map=adj_map,
            )
        elif lag_map is not None:
            raise ValueError("rti_hessian = 'lagrangian' needs qp_solver = 'daqp'")
        else:
            self.qp = SparseQp(ocp, settings.qp_solver, lin_map, hlin_map)
        # A second QP solver for the same linearisation, tried when the first one fails.
        backup = settings.qp_backup_solver
        self.backup_qp = None
        self.n_backup_used = 0
        half_range = 0.5 * (ocp.u_ub - ocp.u_lb)
        self._u_scale = np.where(np.isfinite(half_range), half_range, 1.0)
        self._u0_iterates: list[np.ndarray] = []  # the last step's u_0 before and after each QP
        if backup != "none" and backup != settings.qp_solver:
            self.backup_qp = _backup_qp(ocp, settings, *context)

    @property
    def qp_solver_calls(self) -> int | None:
        """QPs handed to the condensed path's QP solver since construction (its unconstrained
        shortcut does not count); None on the sparse path, which counts none."""
        return self.qp.n_qp if isinstance(self.qp, CondensedQp) else None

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


@dataclass(frozen=True)
class _StageFunctions:
    """The compiled stage functions of one OCP, mapped over its horizon (None: not used)."""

    compiled: dict[str, ca.Function]
    lin_map: ca.Function
    hlin_map: ca.Function | None
    lag_map: ca.Function | None
    lin_nodes_map: ca.Function | None
    lag_part_map: ca.Function | None
    adj_map: ca.Function | None


def _compile_context(settings: SolverSettings) -> tuple:
    """What decides which library the stage functions load: compiler, flags, cache."""
    codegen = bool(settings.codegen)
    compiler = find_compiler() if codegen else None
    flags = effective_flags(tuple(settings.codegen_flags)) if codegen else ()
    return compiler, flags, str(cache_dir()) if codegen else None


@cached_per_ocp()
def _stage_functions(ocp: OcpDefinition, settings: SolverSettings, *context) -> _StageFunctions:
    """Build, compile (cached on disk) and load the stage functions for ``settings``; once
    per OCP, settings and compile context in a process (``cached_per_ocp``)."""
    n, nx, nu = ocp.horizon_steps, ocp.nx, ocp.nu
    hessian = settings.rti_hessian
    lin = stage_linearization(ocp)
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
    n_fresh = settings.rti_hessian_stages
    jacobians = settings.rti_jacobians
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
    if hessian == "lagrangian" and ocp.xdot is not None:
        # The step's first QP linearizes with the nodes that the Hessian's backward sweep
        # reads, so the forward pass through the network is not repeated.
        lin_nodes = rk4_linearization(ocp, with_nodes=True)
        lin_nodes_map = lin_nodes.map(f"{ocp.name}_lin_nodes_map", "serial", n, [2], [])
        lag_map = lagrangian_backward(ocp).map(f"{ocp.name}_lag_back_map", "serial", n, [2], [])
    elif hessian == "lagrangian":
        lag_map = lagrangian_hessian(ocp).map(f"{ocp.name}_lag_hess_map", "serial", n, [2], [])
    if lag_map is not None and n_fresh is not None and n_fresh < n:
        # The same sweep over the n_fresh stages a step evaluates afresh.
        single = lagrangian_backward(ocp) if lin_nodes_map is not None else lagrangian_hessian(ocp)
        lag_part_map = single.map(f"{ocp.name}_lag_part{n_fresh}", "serial", n_fresh, [2], [])

    # Two libraries: the stage functions (they hold the model, so a new network layout
    # or nominal mass recompiles them) and, for the condensed path, the structure
    # functions (Riccati, condensing), which depend only on N, nx, nu, weights, bounds.
    mapped = (lin_map, hlin_map, lag_map, lin_nodes_map, lag_part_map, adj_map)
    compiled = compile_functions(
        ocp.name,
        [f for f in mapped if f is not None],
        enabled=bool(settings.codegen),
        flags=tuple(settings.codegen_flags),
    )
    return _StageFunctions(compiled, *(None if f is None else compiled[f.name()] for f in mapped))


@cached_per_ocp()
def _backup_qp(ocp: OcpDefinition, settings: SolverSettings, *context) -> SparseQp:
    """The sparse back-up QP of ``settings`` on the stage functions: it keeps no state
    between its calls, so the back-ends of one OCP in a process share it."""
    fns = _stage_functions(ocp, settings, *context)
    return SparseQp(ocp, settings.qp_backup_solver, fns.lin_map, fns.hlin_map)
