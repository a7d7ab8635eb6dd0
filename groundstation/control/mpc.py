"""The MPC of the paper's eq. (4): config, the problem shared by the back-ends, IPOPT, the class.

Problem (eq. 4), multiple shooting over ``N = horizon_steps`` intervals of ``dt_s``::

    min  Σ_{i<N} ‖x_i − x_r,i‖²_Q + ‖u_i − u_r,i‖²_R  +  ‖x_N − x_r,N‖²_P
    s.t. x_{i+1} = F(x_i, u_i; θ, d̂)   (RK4 of the model, ``rk4_substeps`` per interval)
         u_lb ≤ u_i ≤ u_ub,  h_lb ≤ h(u_i) ≤ h_ub,  x_0 = x(k)

Model (one definition, ``groundstation.models.nominal.quadrotor_xdot``):

- nominal: ``ẋ = f(x, u)`` (eq. 3);
- KNODE: ``ẋ = f(x, u) + d_θ(x, u)`` (eq. 5), θ a parameter (online learning never rebuilds);
- KNODE + L1 (the *Int* variant, eqs. 10–12): ``ẋ = f + d_θ + [0; f_σ; 0; m_σ]`` with
  ``[f_σ; m_σ] = G σ̂`` held constant over the horizon, a parameter ``d_hat`` (6).

Design choices:

- The cost is on ``u − u_ref``, with ``u_ref`` the feed-forward input from differential
  flatness, not on ``‖u‖²`` as in the authors' code (that biases the thrust below hover).
- Quaternion error is ``q − q_ref`` with each ``q_ref`` sign-aligned to the measured ``q``
  (then to its predecessor), which is correct to first order near the reference and keeps
  the cost a linear least-squares one, so the Gauss–Newton Hessian of the RTI back-end is
  exact and constant.
- ``rk4_substeps = 1`` by default: at dt = 0.05 s, one RK4 step differs from 4 substeps by
  0.15 mm in position after 1 s of a manoeuvre with 20 rad/s² angular accelerations, far
  below the tracking errors, while the stage Jacobian costs 4× less (the authors used 4).
- N = 20, dt = 0.05 s (1 s horizon), as in the authors' public KNODE-MPC code.
- Warm start: the previous plan shifted by the time since the previous call (linear
  interpolation of the nodes, so any control period works). Pass ``elapsed_s`` to
  :meth:`FullStateMpc.solve`, or set ``control_period_s``; otherwise ``dt_s`` is assumed.
  At a 0.02 s period a 0.05 s shift measurably worsens one-iteration RTI tracking.
- Built once: IPOPT's NLP and the RTI's compiled functions are made in the constructor;
  each step only sets parameters (x₀, references, θ, d̂) and the warm start.

Back-ends (registry :data:`BACKENDS`): ``"ipopt"`` (reference, exact Hessian by default) and
``"rti"`` (``groundstation.control.rti``, Gauss–Newton real-time iteration on compiled
stage functions, or with ``rti_hessian = "lagrangian"`` an SQP with the exact Lagrangian
Hessian: ``configs/mpc/full_sqp.toml``). Both solve the same :class:`OcpDefinition`, so
iterated to convergence they agree. Every step runs under
:class:`~groundstation.control.fallback.FallbackLadder`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass as plain_dataclass
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

import casadi as ca
import numpy as np
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from groundstation.control.fallback import FallbackDiagnostics, FallbackLadder, Plan, shift_plan
from groundstation.models.knode_layout import KnodeLayout, residual_casadi_function
from groundstation.models.nominal import CASADI, NominalParams, quadrotor_xdot
from quadcommon.config import STRICT, find_config, load_toml
from quadcommon.state import INPUT_DIM, STATE_DIM

__all__ = [
    "BACKENDS",
    "BackendResult",
    "FullStateMpc",
    "MpcConfig",
    "MpcCore",
    "MpcSolution",
    "OcpDefinition",
    "align_quaternions",
    "build_full_state_ocp",
    "load_mpc_config",
    "rk4_discretize",
]

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
PositiveInt = Annotated[int, Field(ge=1)]


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------
@dataclass(config=STRICT)
class MpcConfig:
    """Full-state MPC settings (``configs/mpc/full_*.toml``). Weights are diagonals."""

    horizon_steps: PositiveInt = 20
    """N, intervals in the horizon (authors' code: 20)."""
    dt_s: PositiveFloat = 0.05
    """Interval length, s (authors' code: 0.05)."""
    rk4_substeps: PositiveInt = 1
    """RK4 steps per interval (see the module docstring for why 1)."""
    backend: Literal["ipopt", "rti"] = "ipopt"
    """Solver back-end, a key of :data:`BACKENDS`."""
    q_diag: tuple[NonNegFloat, ...] = (
        *(20.0, 20.0, 30.0),  # position, 1/m²
        *(1.0, 1.0, 1.0),  # velocity, (s/m)²
        *(0.5, 0.5, 0.5, 0.5),  # quaternion components
        *(0.01, 0.01, 0.01),  # body rates, (s/rad)²
    )
    """Stage weight Q on x − x_ref (13)."""
    r_diag: tuple[PositiveFloat, ...] = (10.0, 2.0e4, 2.0e4, 2.0e4)
    """Stage weight R on u − u_ref (4): thrust 1/N², moments 1/(N·m)²."""
    p_diag: tuple[NonNegFloat, ...] = (
        *(40.0, 40.0, 60.0),
        *(2.0, 2.0, 2.0),
        *(1.0, 1.0, 1.0, 1.0),
        *(0.02, 0.02, 0.02),
    )
    """Terminal weight P on x_N − x_ref,N (13)."""
    thrust_min_N: NonNegFloat = 0.0
    """Lowest collective thrust, N (authors: 0)."""
    thrust_max_N: PositiveFloat = 0.575
    """Highest collective thrust, N (authors: 0.575 = 4 k_f ω_max²)."""
    moment_max_Nm: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (6e-3, 6e-3, 1.5e-3)
    """|τ| bound per body axis, N·m: about what the Crazyflie mixer can add at hover thrust."""
    rti_iterations: PositiveInt = 1
    """Gauss–Newton QP solves per step (RTI: 1)."""
    rti_step_damping: Annotated[float, Field(gt=0, le=1)] = 1.0
    """Step length α of each Gauss–Newton step (1: the plain RTI). α < 1 keeps the fixed
    points (KKT points of eq. 4) and makes iterating to convergence from a cold start robust
    when the moments are cheap and the model is nonlinear."""
    rti_hessian: Literal["gauss_newton", "lagrangian"] = "gauss_newton"
    """QP Hessian of the RTI back-end. ``gauss_newton``: the cost's (exact, constant) plus the
    input constraint's curvature. ``lagrangian`` adds the dynamics' curvature, the exact
    ``∇²_{x,u}(λᵀF)`` of each interval's RK4 map with the costates λ at the linearization
    point (evaluated at a step's first QP and kept for its later ones), projected
    per stage onto the positive semidefinite matrices when the QP would not be convex
    (daqp with numpy condensing only). Gauss–Newton alone can be locally divergent when the
    network is curved and the inputs are cheap (``bench/rti_convergence.py``)."""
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
    rti_step_tol: NonNegFloat = 0.0
    """RTI stops iterating early once max |Δu| falls below this (0: always all iterations)."""
    rti_condensing: Literal["auto", "numpy", "compiled"] = "auto"
    """Condensing of the daqp path: compiled C (faster for the 6-state model) or numpy
    (faster for the 13-state one); ``auto`` picks by state size, as measured."""
    rti_unconstrained_first: bool = True
    """daqp path: first solve the QP without its inequality constraints (a compiled Riccati
    recursion) and keep that solution when it satisfies them all, which makes it the QP's
    exact optimum (the QP is strictly convex); condense and call daqp only otherwise."""
    qp_solver: Literal["hpipm", "osqp", "qrqp", "daqp"] = "daqp"
    """QP solver of the RTI back-end (a CasADi ``conic`` plugin; daqp gets the condensed QP)."""
    qp_backup_solver: Literal["hpipm", "osqp", "qrqp", "none"] = "hpipm"
    """QP solver retried in the same step when ``qp_solver`` fails (daqp's dual active set can
    return a non-finite solution on an ill-conditioned condensed QP, e.g. right after an
    online model update, where the sparse interior-point hpipm solves it)."""
    budget_s: PositiveFloat = 2.0
    """Wall-clock budget per step, s; an overrun triggers the fallback ladder."""
    control_period_s: PositiveFloat | None = None
    """Time between solve calls, s, used to shift the warm start (None: dt_s)."""
    codegen: bool = True
    """Compile the RTI stage functions to C (cached); False: CasADi virtual machine."""
    codegen_flags: tuple[str, ...] = ("-O1",)
    """Compiler flags; -O1 compiles fast and -O3 gave no gain (notes/performance.md)."""
    ipopt_max_iter: PositiveInt = 200
    ipopt_tol: PositiveFloat = 1e-8
    ipopt_hessian: Literal["exact", "limited-memory"] = "exact"
    """IPOPT Hessian: exact (the reference) or L-BFGS."""
    ipopt_print_level: Annotated[int, Field(ge=0, le=12)] = 0

    @model_validator(mode="after")
    def _check(self) -> MpcConfig:
        for key, n in (("q_diag", STATE_DIM), ("r_diag", INPUT_DIM), ("p_diag", STATE_DIM)):
            got = len(getattr(self, key))
            if got != n:
                raise ValueError(f"{key} needs {n} numbers, got {got}")
        if self.thrust_min_N >= self.thrust_max_N:
            raise ValueError("thrust_min_N must be below thrust_max_N")
        if self.rti_hessian == "lagrangian" and (
            self.qp_solver != "daqp" or self.rti_condensing == "compiled"
        ):
            raise ValueError(
                "rti_hessian = 'lagrangian' needs qp_solver = 'daqp' and numpy condensing"
                f" (got qp_solver = '{self.qp_solver}', rti_condensing = '{self.rti_condensing}')"
            )
        if self.rti_hessian_stages is not None:
            if self.rti_hessian != "lagrangian":
                raise ValueError("rti_hessian_stages needs rti_hessian = 'lagrangian'")
            if self.rti_hessian_stages > self.horizon_steps:
                raise ValueError(
                    f"rti_hessian_stages = {self.rti_hessian_stages} is more than the"
                    f" {self.horizon_steps} stages of the horizon"
                )
        if self.rti_jacobians == "first_qp" and self.rti_hessian != "lagrangian":
            raise ValueError("rti_jacobians = 'first_qp' needs rti_hessian = 'lagrangian'")
        return self

    @property
    def period_s(self) -> float:
        return self.control_period_s if self.control_period_s is not None else self.dt_s


def load_mpc_config(name_or_path: str | Path) -> MpcConfig:
    """Load ``configs/mpc/<name>.toml`` (or a TOML file at a path) into :class:`MpcConfig`."""
    return load_toml(find_config(name_or_path, "mpc"), MpcConfig)


# ---------------------------------------------------------------------------------------------
# Problem definition shared by the back-ends
# ---------------------------------------------------------------------------------------------
@plain_dataclass(frozen=True)
class OcpDefinition:
    """One optimal-control problem of the form in the module docstring."""

    name: str
    """Identifier (also the prefix of compiled-code file names)."""
    horizon_steps: int
    dt_s: float
    dynamics: ca.Function
    """``F(x[nx], u[nu], p[np]) -> x_next[nx]`` (SX), one interval."""
    q_diag: np.ndarray
    r_diag: np.ndarray
    p_diag: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray
    constraint: ca.Function | None = None
    """Optional stage constraint ``h(u[nu]) -> [nh]`` with ``h_lb ≤ h ≤ h_ub`` (SX)."""
    h_lb: np.ndarray | None = None
    h_ub: np.ndarray | None = None
    xdot: ca.Function | None = None
    """Optional ``f(x, u, p) -> ẋ`` (SX) of which ``dynamics`` is ``rk4_substeps`` RK4 steps;
    given it, the RTI differentiates through the RK4 stages by the chain rule (smaller,
    faster compiled stage code; see ``groundstation.control.rti.rk4_linearization``)."""
    rk4_substeps: int = 1

    @cached_property
    def nx(self) -> int:
        return self.dynamics.size1_in(0)

    @cached_property
    def nu(self) -> int:
        return self.dynamics.size1_in(1)

    @cached_property
    def n_params(self) -> int:
        return self.dynamics.size1_in(2)

    @cached_property
    def nh(self) -> int:
        return 0 if self.constraint is None else self.constraint.size1_out(0)


def rk4_discretize(
    xdot: Callable[[Any, Any], Any], x: ca.SX, u: ca.SX, dt_s: float, substeps: int
) -> ca.SX:
    """``substeps`` classic RK4 steps of ``ẋ = xdot(x, u)`` over ``dt_s`` (u held)."""
    h = dt_s / substeps
    xk = x
    for _ in range(substeps):
        k1 = xdot(xk, u)
        k2 = xdot(xk + h / 2 * k1, u)
        k3 = xdot(xk + h / 2 * k2, u)
        k4 = xdot(xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xk


def build_full_state_ocp(
    config: MpcConfig, nominal: NominalParams, layout: KnodeLayout | None = None
) -> OcpDefinition:
    """Eq. (4) for the 13-state model; parameters ``p = [θ (P, absent without KNODE); d̂ (6)]``.

    ``d̂ = [f_σ (world, m/s²); m_σ (body, rad/s²)]`` enters v̇ and ω̇ (eq. 12). It is always a
    parameter (zero without L1), so the same compiled code serves both variants.
    """
    if layout is not None and (layout.n_in, layout.n_out) != (STATE_DIM + INPUT_DIM, STATE_DIM):
        raise ValueError(
            f"full-state MPC needs a KNODE layout with n_in={STATE_DIM + INPUT_DIM}, "
            f"n_out={STATE_DIM}; got n_in={layout.n_in}, n_out={layout.n_out}"
        )
    x = ca.SX.sym("x", STATE_DIM)
    u = ca.SX.sym("u", INPUT_DIM)
    n_theta = 0 if layout is None else layout.n_params
    p = ca.SX.sym("p", n_theta + 6)
    theta, d_hat = p[:n_theta], p[n_theta:]
    d_theta = None if layout is None else residual_casadi_function(layout)
    zeros3, zeros4 = ca.SX.zeros(3), ca.SX.zeros(4)

    def xdot(xx, uu):
        f = quadrotor_xdot(xx, uu, nominal, CASADI)  # eq. (3)
        if d_theta is not None:
            f = f + d_theta(xx, uu, theta)  # eq. (5)
        return f + ca.vertcat(zeros3, d_hat[:3], zeros4, d_hat[3:])  # eq. (12)

    x_next = rk4_discretize(xdot, x, u, config.dt_s, config.rk4_substeps)
    kind = "nominal" if layout is None else f"knode{layout.hidden}"
    xdot_fn = ca.Function("f_full", [x, u, p], [xdot(x, u)], ["x", "u", "p"], ["xdot"])
    tau = np.asarray(config.moment_max_Nm)
    return OcpDefinition(
        name=f"full_{kind}",
        horizon_steps=config.horizon_steps,
        dt_s=config.dt_s,
        dynamics=ca.Function("F_full", [x, u, p], [x_next], ["x", "u", "p"], ["x_next"]),
        q_diag=np.asarray(config.q_diag, dtype=float),
        r_diag=np.asarray(config.r_diag, dtype=float),
        p_diag=np.asarray(config.p_diag, dtype=float),
        u_lb=np.concatenate([[config.thrust_min_N], -tau]),
        u_ub=np.concatenate([[config.thrust_max_N], tau]),
        xdot=xdot_fn,
        rk4_substeps=config.rk4_substeps,
    )


def align_quaternions(q_ref_wxyz: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Flip the sign of reference quaternions (rows) so each lies on the side of ``q``.

    The first row is aligned to the measured ``q``, each later row to the row before, so a
    reference that winds through more than 180° of yaw stays continuous.
    """
    out = np.array(q_ref_wxyz, dtype=float, copy=True)
    prev = np.asarray(q_wxyz, dtype=float)
    if not np.isfinite(prev).all():
        prev = out[0]
    for k in range(out.shape[0]):
        if float(out[k] @ prev) < 0.0:
            out[k] = -out[k]
        prev = out[k]
    return out


# ---------------------------------------------------------------------------------------------
# Back-ends
# ---------------------------------------------------------------------------------------------
@plain_dataclass(frozen=True)
class BackendResult:
    """What a back-end returns for one step."""

    x_traj: np.ndarray
    """(N+1, nx)."""
    u_traj: np.ndarray
    """(N, nu)."""
    success: bool
    status: str
    iterations: int


class Backend(Protocol):
    def __init__(self, ocp: OcpDefinition, config: Any) -> None: ...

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
        """``shift_stages``: how far the warm start was shifted from the previous call's plan,
        in stages (None: it is not that plan, e.g. a cold start)."""
        ...


class IpoptBackend:
    """Reference back-end: the NLP of eq. (4) built once as a CasADi ``nlpsol`` with IPOPT.

    Decision variables ``w = [vec(X) (nx, N+1); vec(U) (nu, N)]``; ``x_0`` is fixed through its
    bounds. Parameters ``[vec(x_ref); vec(u_ref); p]``. Each step only updates these, the
    bounds of ``x_0`` and the primal warm start. The model is SX and expanded, so IPOPT gets
    exact SX Hessians of the network (the paper's solver and formulation).
    """

    def __init__(self, ocp: OcpDefinition, config: Any) -> None:
        self.ocp = ocp
        n, nx, nu = ocp.horizon_steps, ocp.nx, ocp.nu
        X = ca.SX.sym("X", nx, n + 1)
        U = ca.SX.sym("U", nu, n)
        Xr = ca.SX.sym("Xr", nx, n + 1)
        Ur = ca.SX.sym("Ur", nu, n)
        P = ca.SX.sym("P", ocp.n_params)
        F = ocp.dynamics.map(n)
        dX = X - Xr
        dU = U - Ur
        cost = ca.sum2(ca.mtimes(ocp.q_diag[None, :], dX[:, :n] ** 2))
        cost += ca.sum2(ca.mtimes(ocp.r_diag[None, :], dU**2))
        cost += ca.mtimes(ocp.p_diag[None, :], dX[:, n] ** 2)
        g = [ca.vec(X[:, 1:] - F(X[:, :n], U, P))]
        lbg = [np.zeros(nx * n)]
        ubg = [np.zeros(nx * n)]
        if ocp.constraint is not None:
            g.append(ca.vec(ocp.constraint.map(n)(U)))
            lbg.append(np.tile(ocp.h_lb, n))
            ubg.append(np.tile(ocp.h_ub, n))
        opts = {
            "ipopt.print_level": int(config.ipopt_print_level),
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.max_iter": int(config.ipopt_max_iter),
            "ipopt.tol": float(config.ipopt_tol),
            "ipopt.hessian_approximation": config.ipopt_hessian,
            "error_on_fail": False,
        }
        nlp = {
            "x": ca.vertcat(ca.vec(X), ca.vec(U)),
            "p": ca.vertcat(ca.vec(Xr), ca.vec(Ur), P),
            "f": cost,
            "g": ca.vertcat(*g),
        }
        self._solver = ca.nlpsol(f"mpc_{ocp.name}", "ipopt", nlp, opts)
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        inf = np.full((nx, n + 1), np.inf)
        self._x_lb, self._x_ub = -inf, inf.copy()
        self._u_lb = np.tile(ocp.u_lb[:, None], (1, n))
        self._u_ub = np.tile(ocp.u_ub[:, None], (1, n))

    def solve(self, x0, x_ref, u_ref, params, x_guess, u_guess, deadline, clock, **_):
        ocp = self.ocp
        n, nx = ocp.horizon_steps, ocp.nx
        x_lb, x_ub = self._x_lb.copy(), self._x_ub.copy()
        x_lb[:, 0] = x0
        x_ub[:, 0] = x0
        lbx = np.concatenate([x_lb.ravel(order="F"), self._u_lb.ravel(order="F")])
        ubx = np.concatenate([x_ub.ravel(order="F"), self._u_ub.ravel(order="F")])
        w0 = np.concatenate([x_guess.T.ravel(order="F"), u_guess.T.ravel(order="F")])
        w0 = np.clip(w0, lbx, ubx)
        p = np.concatenate([x_ref.T.ravel(order="F"), u_ref.T.ravel(order="F"), params])
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        nxw = nx * (n + 1)
        return BackendResult(
            x_traj=w[:nxw].reshape((n + 1, nx)),
            u_traj=w[nxw:].reshape((n, ocp.nu)),
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            iterations=int(stats.get("iter_count", 0)),
        )


def _rti_backend(ocp: OcpDefinition, config: Any):
    from groundstation.control.rti import RtiBackend  # imported lazily: pulls in codegen

    return RtiBackend(ocp, config)


#: Interchangeable solver back-ends, selected by ``config.backend``.
BACKENDS: dict[str, Callable[[OcpDefinition, Any], Backend]] = {
    "ipopt": IpoptBackend,
    "rti": _rti_backend,
}


# ---------------------------------------------------------------------------------------------
# The controller core shared by FullStateMpc and AccelMpc
# ---------------------------------------------------------------------------------------------
@plain_dataclass(frozen=True)
class MpcSolution:
    """Result of one MPC step. The command ``u0`` is always finite."""

    u0: np.ndarray
    """First input to apply, (nu,) (full state: [η N, τ N·m body])."""
    u_traj: np.ndarray
    """Planned inputs, (N, nu)."""
    x_traj: np.ndarray
    """Predicted states, (N+1, nx)."""
    status: str
    """Solver status text (``"exception"``, ``"nonfinite"``, ``"overrun (...)"`` on faults)."""
    success: bool
    """The solver succeeded in time with finite numbers (``fallback == "none"``)."""
    solve_time_s: float
    """Wall time of the solve, s."""
    iterations: int
    """Solver iterations (IPOPT) or QP solves (RTI)."""
    fallback: str
    """``"none"``, ``"shifted"`` or ``"hover"``: which rung of the fallback ladder was used."""


class MpcCore:
    """Warm start, back-end call and fallback ladder for any :class:`OcpDefinition`.

    ``hover_u`` is the input of the hover fallback. ``clock`` is injectable for tests.
    """

    def __init__(
        self,
        ocp: OcpDefinition,
        config: Any,
        hover_u: np.ndarray,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.ocp = ocp
        self.config = config
        self.backend: Backend = BACKENDS[config.backend](ocp, config)
        self.hover_u = np.asarray(hover_u, dtype=float)
        self.clock = clock
        self.ladder = FallbackLadder(
            dt_s=ocp.dt_s, horizon_steps=ocp.horizon_steps, budget_s=config.budget_s, clock=clock
        )
        self._guess: Plan | None = None
        self._last_x0 = np.zeros(ocp.nx)
        self.last_solution: MpcSolution | None = None

    @property
    def diagnostics(self) -> FallbackDiagnostics:
        return self.ladder.diagnostics

    def reset(self) -> None:
        """Forget the warm start and the last good plan (e.g. after a jump of the reference)."""
        self._guess = None
        self.ladder.reset()

    def _initial_guess(self, x0, x_ref, u_ref, elapsed_s) -> Plan:
        if self._guess is None:
            # Cold start: the reference itself, starting from the measured state.
            x_guess = x_ref.copy()
            x_guess[0] = x0
            return Plan(u_traj=u_ref.copy(), x_traj=x_guess)
        return shift_plan(self._guess, elapsed_s, self.ocp.dt_s)

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        params: np.ndarray,
        elapsed_s: float | None = None,
    ) -> MpcSolution:
        ocp = self.ocp
        n = ocp.horizon_steps
        x_ref = _as_matrix(x_ref, (n + 1, ocp.nx), "x_ref")
        u_ref = _as_matrix(u_ref, (n, ocp.nu), "u_ref")
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (ocp.nx,):
            raise ValueError(f"x0 has shape {x0.shape}, the MPC needs ({ocp.nx},)")
        if elapsed_s is None:
            elapsed_s = self.config.period_s
        if not (math.isfinite(elapsed_s) and elapsed_s >= 0):
            raise ValueError(f"elapsed_s must be finite and non-negative, got {elapsed_s}")
        if np.isfinite(x0).all():
            self._last_x0 = x0
        result: list[BackendResult] = []

        def attempt(deadline: float) -> tuple[Plan, bool, str]:
            if not np.isfinite(x0).all():
                raise FloatingPointError("non-finite value in the measured state x0")
            warm = self._guess is not None
            guess = self._initial_guess(x0, x_ref, u_ref, elapsed_s)
            r = self.backend.solve(
                *(x0, x_ref, u_ref, params, guess.x_traj, guess.u_traj, deadline, self.clock),
                shift_stages=elapsed_s / self.ocp.dt_s if warm else None,
            )
            result.append(r)
            plan = Plan(u_traj=r.u_traj, x_traj=r.x_traj)
            if plan.is_finite():
                # Keep a finite answer as the next warm start even if it failed or came late.
                self._guess = plan
            return plan, r.success, r.status

        plan, kind, status, solve_time_s = self.ladder.step(attempt, self._hover_plan, elapsed_s)
        self.last_solution = MpcSolution(
            u0=plan.u_traj[0].copy(),
            u_traj=plan.u_traj,
            x_traj=plan.x_traj,
            status=status,
            success=kind == "none",
            solve_time_s=solve_time_s,
            iterations=result[0].iterations if result else 0,
            fallback=kind,
        )
        return self.last_solution

    def _hover_plan(self) -> Plan:
        n = self.ocp.horizon_steps
        return Plan(
            u_traj=np.tile(self.hover_u, (n, 1)),
            x_traj=np.tile(self._last_x0, (n + 1, 1)),
        )


def _as_matrix(a: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, the MPC needs {shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


class _DiagnosticsMixin:
    _core: MpcCore

    @property
    def diagnostics(self) -> FallbackDiagnostics:
        """All counters; the four most used are also properties of the controller."""
        return self._core.diagnostics

    @property
    def n_fallback_shifted(self) -> int:
        return self._core.diagnostics.n_fallback_shifted

    @property
    def n_fallback_hover(self) -> int:
        return self._core.diagnostics.n_fallback_hover

    @property
    def n_overruns(self) -> int:
        return self._core.diagnostics.n_overruns

    @property
    def n_failures(self) -> int:
        return self._core.diagnostics.n_failures

    @property
    def qp_solver_calls(self) -> int | None:
        """QPs handed to the QP solver since construction; with the RTI's unconstrained
        shortcut, the iterations whose bounds were active (None: no such counter)."""
        qp = getattr(self._core.backend, "qp", None)
        return getattr(qp, "n_qp", None)

    @property
    def last_qp_iterations(self) -> int | None:
        """Iterations of the last solve (RTI: QPs; IPOPT: its iterations), None before any."""
        last = self._core.last_solution
        return None if last is None else last.iterations

    def reset(self) -> None:
        """Forget the warm start and the last good plan (counters are kept)."""
        self._core.reset()


# ---------------------------------------------------------------------------------------------
# Public full-state MPC
# ---------------------------------------------------------------------------------------------
class FullStateMpc(_DiagnosticsMixin):
    """Eq. (4) on the 13-state quadrotor: nominal, KNODE, or KNODE + L1 (*Int* variant).

    Built once in the constructor (IPOPT: the NLP; RTI: compiled stage functions, cached on
    disk). ``layout=None`` is the nominal model; ``with_l1=True`` enables ``d_hat``.
    """

    def __init__(
        self,
        config: MpcConfig,
        nominal: NominalParams,
        layout: KnodeLayout | None = None,
        with_l1: bool = False,
        *,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.config = config
        self.nominal = nominal
        self.layout = layout
        self.with_l1 = with_l1
        self.ocp = build_full_state_ocp(config, nominal, layout)
        hover = np.array([nominal.mass_kg * nominal.gravity_mps2, 0.0, 0.0, 0.0])
        hover[0] = float(np.clip(hover[0], config.thrust_min_N, config.thrust_max_N))
        self._core = MpcCore(self.ocp, config, hover, clock=clock)

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        theta: np.ndarray | None = None,
        d_hat: np.ndarray | None = None,
        *,
        elapsed_s: float | None = None,
    ) -> MpcSolution:
        """One MPC step from state ``x0`` (13) toward ``x_ref`` (N+1, 13), ``u_ref`` (N, 4).

        ``theta``: KNODE weights (P,), required iff a layout was given. ``d_hat``:
        ``[f_σ (world, m/s²); m_σ (body, rad/s²)]`` (6), added to v̇ and ω̇ and held constant
        over the horizon; only with ``with_l1``. ``elapsed_s``: time since the previous call,
        used to shift the warm start (default ``config.control_period_s`` or ``dt_s``).
        """
        params = self._params(theta, d_hat)
        x_ref = np.array(x_ref, dtype=float, copy=True)
        if x_ref.ndim == 2 and x_ref.shape[1] == STATE_DIM:
            x_ref[:, 6:10] = align_quaternions(x_ref[:, 6:10], np.asarray(x0, dtype=float)[6:10])
        return self._core.solve(x0, x_ref, u_ref, params, elapsed_s)

    def _params(self, theta, d_hat) -> np.ndarray:
        parts = []
        if self.layout is None:
            if theta is not None:
                raise ValueError("theta was given but this MPC uses the nominal model (no layout)")
        else:
            n_theta = self.ocp.n_params - 6
            if theta is None:
                raise ValueError(f"this KNODE MPC needs theta ({n_theta},)")
            theta = np.asarray(theta, dtype=float)
            if theta.shape != (n_theta,):
                raise ValueError(f"theta has shape {theta.shape}, layout needs ({n_theta},)")
            if not np.isfinite(theta).all():
                raise ValueError("theta contains NaN or inf")
            parts.append(theta)
        if d_hat is None:
            d_hat = np.zeros(6)
        elif not self.with_l1:
            raise ValueError("d_hat was given but the MPC was built with with_l1=False")
        d_hat = np.asarray(d_hat, dtype=float)
        if d_hat.shape != (6,) or not np.isfinite(d_hat).all():
            raise ValueError(f"d_hat must be 6 finite numbers [f_sigma; m_sigma], got {d_hat}")
        parts.append(d_hat)
        return np.concatenate(parts)
