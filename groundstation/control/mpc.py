"""The full-state MPC of the paper's eq. (4): its config, its problem and the controller class.

Problem: :class:`~groundstation.control.ocp.OcpDefinition` on the 13-state quadrotor, input
``u = [η (N), τ (N·m, body)]``. Model (one definition,
``groundstation.models.nominal.quadrotor_xdot``):

- nominal: ``ẋ = f(x, u)`` (eq. 3);
- KNODE: ``ẋ = f(x, u) + d_θ(x, u)`` (eq. 5), θ a parameter (online learning never rebuilds);
- KNODE + L1 (the *Int* variant, eqs. 10–12): ``ẋ = f + d_θ + [0; f_σ; 0; m_σ]`` with
  ``[f_σ; m_σ] = G σ̂`` held constant over the horizon, a parameter ``d_hat`` (6).

Design choices:

- The cost is on ``u − u_ref``, with ``u_ref`` the feed-forward input from differential
  flatness, not on ``‖u‖²`` as in the authors' code (that biases the thrust below hover).
  ``input_cost = "absolute"`` is the authors' ``‖u‖²_R`` (``u_ref = 0``: the thrust in N
  itself, not its deviation from hover), and ``horizon_reference = "held"`` their current
  reference held over the horizon; the full-state level builds ``x_ref`` and ``u_ref`` from
  these keys (docs/authors-conventions.md).
- Quaternion error is ``q − q_ref`` with each ``q_ref`` sign-aligned to the measured ``q``
  (then to its predecessor), which is correct to first order near the reference and keeps
  the cost a linear least-squares one, so the Gauss–Newton Hessian of the RTI back-end is
  exact and constant.
- ``rk4_substeps = 1`` by default: at dt = 0.05 s, one RK4 step differs from 4 substeps by
  0.15 mm in position after 1 s of a manoeuvre with 20 rad/s² angular accelerations, far
  below the tracking errors, while the stage Jacobian costs 4× less (the authors used 4).
- N = 20, dt = 0.05 s (1 s horizon), as in the authors' public KNODE-MPC code.
- Warm start: the previous plan shifted by the time since the previous call. Pass
  ``elapsed_s`` to :meth:`FullStateMpc.solve`, or set ``control_period_s``; otherwise
  ``dt_s`` is assumed. At a 0.02 s period a 0.05 s shift measurably worsens one-iteration
  RTI tracking.
- Built once: IPOPT's NLP and the RTI's compiled functions are made in the constructor;
  each step only sets parameters (x₀, references, θ, d̂) and the warm start.

Back-ends (``groundstation.control.mpc_core.BACKENDS``): ``"ipopt"`` (reference, exact
Hessian by default) and ``"rti"`` (``groundstation.control.rti``, Gauss–Newton real-time
iteration on compiled stage functions, or with ``rti_hessian = "lagrangian"`` an SQP with
the exact Lagrangian Hessian: ``configs/mpc/full_sqp.toml``). Both solve the same
problem, so iterated to convergence they agree.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

import casadi as ca
import numpy as np
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from groundstation.control.mpc_core import MpcCore, MpcDiagnosticsMixin, MpcSolution
from groundstation.control.ocp import OcpDefinition, rk4_discretize
from groundstation.control.solver_settings import SolverSettings
from groundstation.models.knode_layout import KnodeLayout, residual_casadi_function
from groundstation.models.nominal import CASADI, NominalParams, quadrotor_xdot
from quadcommon.config import STRICT, find_config, load_toml
from quadcommon.state import INPUT_DIM, STATE_DIM

__all__ = [
    "FullStateMpc",
    "MpcConfig",
    "MpcSolution",
    "align_quaternions",
    "build_full_state_ocp",
    "load_mpc_config",
]

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
PositiveInt = Annotated[int, Field(ge=1)]


@dataclass(config=STRICT)
class MpcConfig(SolverSettings):
    """Full-state MPC settings (``configs/mpc/full_*.toml``): the problem's fields below and
    the solver's (:class:`~groundstation.control.solver_settings.SolverSettings`). Weights
    are diagonals."""

    horizon_steps: PositiveInt = 20
    """N, intervals in the horizon (authors' code: 20)."""
    dt_s: PositiveFloat = 0.05
    """Interval length, s (authors' code: 0.05)."""
    rk4_substeps: PositiveInt = 1
    """RK4 steps per interval (see the module docstring for why 1)."""
    q_diag: tuple[NonNegFloat, ...] = (
        *(20.0, 20.0, 30.0),  # position, 1/m²
        *(1.0, 1.0, 1.0),  # velocity, (s/m)²
        *(0.5, 0.5, 0.5, 0.5),  # quaternion components
        *(0.01, 0.01, 0.01),  # body rates, (s/rad)²
    )
    """Stage weight Q on x − x_ref (13): position 1/m², velocity (s/m)², quaternion
    components (dimensionless), body rates (s/rad)²."""
    r_diag: tuple[PositiveFloat, ...] = (10.0, 2.0e4, 2.0e4, 2.0e4)
    """Stage weight R on u − u_ref (4): thrust 1/N², moments 1/(N·m)²."""
    p_diag: tuple[NonNegFloat, ...] = (
        *(40.0, 40.0, 60.0),
        *(2.0, 2.0, 2.0),
        *(1.0, 1.0, 1.0, 1.0),
        *(0.02, 0.02, 0.02),
    )
    """Terminal weight P on x_N − x_ref,N (13), units as ``q_diag``."""
    thrust_min_N: NonNegFloat = 0.0
    """Lowest collective thrust, N (authors: 0)."""
    thrust_max_N: PositiveFloat = 0.575
    """Highest collective thrust, N (authors: 0.575 = 4 k_f ω_max²)."""
    moment_max_Nm: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (6e-3, 6e-3, 1.5e-3)
    """|τ| bound per body axis, N·m: about what the Crazyflie mixer can add at hover thrust."""
    control_period_s: PositiveFloat | None = None
    """Time between solve calls, s, used to shift the warm start (None: dt_s)."""
    input_cost: Literal["deviation", "absolute"] = "deviation"
    """Input term of the stage cost: ``deviation``, ``‖u − u_ref‖²_R`` with ``u_ref`` the
    flatness feed-forward at the model's hover mass; ``absolute``, ``‖u‖²_R`` as eq. (4) is
    written and the authors' code has it (``u_ref = 0``: thrust in N, moments in N·m, so
    the hover thrust itself is penalised)."""
    horizon_reference: Literal["preview", "held"] = "preview"
    """Reference over the horizon: ``preview``, the trajectory sampled at ``t + i dt_s``
    by flatness; ``held``, the current position and velocity at every stage with a level
    attitude and zero rates, as the authors' code has it
    (``groundstation.reference.held_reference_horizon``)."""

    @model_validator(mode="after")
    def _check(self) -> MpcConfig:
        sizes = (("q_diag", self.q_diag, STATE_DIM), ("r_diag", self.r_diag, INPUT_DIM))
        for key, values, n in (*sizes, ("p_diag", self.p_diag, STATE_DIM)):
            got = len(values)
            if got != n:
                raise ValueError(f"{key} needs {n} numbers, got {got}")
        if self.thrust_min_N >= self.thrust_max_N:
            raise ValueError("thrust_min_N must be below thrust_max_N")
        self.check_horizon(self.horizon_steps)
        return self

    @property
    def period_s(self) -> float:
        """Time between solve calls, s: ``control_period_s``, else ``dt_s``."""
        return self.control_period_s if self.control_period_s is not None else self.dt_s


def load_mpc_config(name_or_path: str | Path) -> MpcConfig:
    """Load ``configs/mpc/<name>.toml`` (or a TOML file at a path) into :class:`MpcConfig`."""
    return load_toml(find_config(name_or_path, "mpc"), MpcConfig)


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
# Public full-state MPC
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _shared_full_state_ocp(
    config: MpcConfig, nominal: NominalParams, layout: KnodeLayout | None
) -> OcpDefinition:
    """:func:`build_full_state_ocp`, one OCP object per (config, nominal, layout) in a
    process: the back-end's functions are memoised per OCP object (``cached_per_ocp``)."""
    return build_full_state_ocp(config, nominal, layout)


class FullStateMpc(MpcDiagnosticsMixin):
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
        self.ocp = _shared_full_state_ocp(config, nominal, layout)
        hover = np.array([nominal.mass_kg * nominal.gravity_mps2, 0.0, 0.0, 0.0])
        hover[0] = float(np.clip(hover[0], config.thrust_min_N, config.thrust_max_N))
        self._core = MpcCore(self.ocp, config, hover, config.period_s, clock=clock)

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        theta: np.ndarray | None = None,
        d_hat: np.ndarray | None = None,
        *,
        elapsed_s: float | None = None,
        u_guess: np.ndarray | None = None,
    ) -> MpcSolution:
        """One MPC step from state ``x0`` (13) toward ``x_ref`` (N+1, 13), ``u_ref`` (N, 4).

        ``theta``: KNODE weights (P,), required iff a layout was given. ``d_hat``:
        ``[f_σ (world, m/s²); m_σ (body, rad/s²)]`` (6), added to v̇ and ω̇ and held constant
        over the horizon; only with ``with_l1``. ``elapsed_s``: time since the previous call,
        used to shift the warm start (default ``config.control_period_s`` or ``dt_s``).
        ``u_guess`` (N, 4): the inputs of a cold start (default ``u_ref``; with ``‖u‖²`` the
        reference is zero thrust, a poor point to linearise at).
        """
        params = self._params(theta, d_hat)
        x_ref = np.array(x_ref, dtype=float, copy=True)
        if x_ref.ndim == 2 and x_ref.shape[1] == STATE_DIM:
            x_ref[:, 6:10] = align_quaternions(x_ref[:, 6:10], np.asarray(x0, dtype=float)[6:10])
        return self._core.solve(x0, x_ref, u_ref, params, elapsed_s, u_guess=u_guess)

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
