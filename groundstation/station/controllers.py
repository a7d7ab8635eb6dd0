"""The paper's six controllers at the acceleration level (Sec. IV-B), one loop with two switches.

The switches are those of the simulation study (``configs/controllers/<name>.toml``: ``model``
nominal | knode | online, ``l1`` none | direct | int), but the parts are the ground station's:
the translational MPC on ``x = [p, v]`` with the acceleration setpoint as input
(:mod:`groundstation.control.accel_mpc`), the L1 module on ``z = v`` with ``A = −2I`` and the
per-axis filters (:class:`~groundstation.control.l1.L1Translational`), and the 9 → 6 KNODE
with 4 tanh units. At step k:

1. L1 (if any) propagates its predictor with the setpoint sent over the last period and
   the new ``v(k)``, giving ``σ̂(k)`` (world, m/s²) and ``u_L1(k) = −F σ̂``;
2. the MPC is solved from ``x(k)`` toward the mission reference, with the filtered estimate
   ``F σ̂`` in its model for ``int`` (the paper filters σ̂ in both schemes on hardware);
3. ``direct`` adds ``u_L1`` to the MPC's first input; the sum is limited in magnitude and
   tilt (:mod:`.limits`), and that limited setpoint is what L1 is told was applied.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_sim.config import ConfigError
from groundstation.control.accel_mpc import AccelMpc, AccelMpcConfig
from groundstation.control.controllers import ControllerConfig, load_controller_config
from groundstation.control.l1 import L1Translational, L1TranslationalState, load_l1_config
from groundstation.models.knode import KnodeModel, NumpyResidual, double_integrator_xdot
from groundstation.station.limits import limit_acceleration

__all__ = ["AccelCommand", "AccelController", "build_accel_controller"]

_ZERO3 = np.zeros(3)


@dataclass(frozen=True)
class AccelCommand:
    """One control step's setpoint and what was computed for it."""

    accel_mps2: np.ndarray
    """Setpoint to send: kinematic world acceleration, ENU, gravity excluded, m/s² (3)."""
    mpc_u0_mps2: np.ndarray
    """The MPC's first input (before u_L1 and the limits), m/s² (3)."""
    sigma_hat_mps2: np.ndarray
    """σ̂: unmodelled world acceleration estimated by L1, m/s² (3); zeros without L1."""
    z_hat_mps: np.ndarray
    """L1 predictor state v̂, world m/s (3); zeros without L1."""
    u_l1_mps2: np.ndarray
    """u_L1 = −F σ̂ (added for Direct), m/s² (3); zeros without L1."""
    x_plan: np.ndarray
    """The MPC's predicted [p, v] over the horizon, (N+1, 6)."""
    solve_time_s: float
    solver_status: str
    fallback: str
    model_version: int = 0


@dataclass
class AccelController:
    """The one loop; see the module docstring."""

    config: ControllerConfig
    mpc: AccelMpc
    l1: L1Translational | None
    theta: np.ndarray | None
    learner: object | None = None
    gravity_mps2: float = 9.81
    _l1_state: L1TranslationalState | None = None
    _a_applied: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if self.l1 is not None:
            self._l1_state = L1TranslationalState.uninitialized()

    @property
    def name(self) -> str:
        return self.config.name

    @property
    def horizon(self) -> tuple[int, float]:
        """(N, dt_s) of the MPC."""
        return self.mpc.config.horizon_steps, self.mpc.config.dt_s

    def reset(self) -> None:
        self.mpc.reset()
        self._a_applied = np.zeros(3)
        self._l1_state = L1TranslationalState.uninitialized() if self.l1 is not None else None

    def update(
        self,
        t_s: float,
        x6: np.ndarray,
        p_ref: np.ndarray,
        v_ref: np.ndarray,
        a_ref: np.ndarray,
        elapsed_s: float,
    ) -> AccelCommand:
        """One step from ``x6 = [p, v]`` (world ENU) toward the reference horizon
        (``p_ref``, ``v_ref`` (N+1, 3), ``a_ref`` (N, 3)); ``elapsed_s`` since the last step."""
        x6 = np.asarray(x6, dtype=float)
        theta, version = self.theta, 0
        if self.learner is not None:
            theta, version = self.learner.latest_theta(), self.learner.version
        sigma, z_hat, u_l1 = _ZERO3, _ZERO3, _ZERO3
        if self.l1 is not None:
            self._l1_state = self.l1.step(self._l1_state, x6, self._a_applied)
            sigma, z_hat = self._l1_state.sigma_hat, self._l1_state.z_hat
            if self.config.l1 == "direct":
                u_l1 = self._l1_state.u_l1
        # Int: the MPC's model holds the *filtered* estimate F σ̂ = −u_L1. In the physical
        # experiments "these filters are implemented for both proposed schemes" (Sec. IV-B);
        # the raw σ̂ (gain ≈ 1/T) fed straight into the model excites the firmware's lag.
        sigma_model = -self._l1_state.u_l1 if self.config.l1 == "int" else None
        sol = self.mpc.solve(
            x6,
            p_ref,
            v_ref,
            a_ref,
            theta=theta,
            sigma_hat=sigma_model,
            elapsed_s=elapsed_s,
        )
        c = self.mpc.config
        a = limit_acceleration(sol.u0 + u_l1, c.accel_max_mps2, c.tilt_max_rad, c.gravity_mps2)
        self._a_applied = a
        if self.learner is not None:
            self.learner.add_sample(t_s, x6, a)
        return AccelCommand(
            accel_mps2=a,
            mpc_u0_mps2=np.array(sol.u0),
            sigma_hat_mps2=np.array(sigma),
            z_hat_mps=np.array(z_hat),
            u_l1_mps2=np.array(u_l1),
            x_plan=np.array(sol.x_traj),
            solve_time_s=sol.solve_time_s,
            solver_status=sol.status,
            fallback=sol.fallback,
            model_version=version,
        )

    def close(self) -> None:
        if self.learner is not None:
            self.learner.stop()


def build_accel_controller(
    controller: str | Path | ControllerConfig,
    mpc_config: AccelMpcConfig,
    l1_config: str | Path,
    knode: KnodeModel | None,
    online_config: str | Path,
    period_s: float,
    *,
    seed: int = 0,
    online_synchronous: bool = True,
    clock=None,
) -> AccelController:
    """The named controller (``configs/controllers/<name>.toml`` gives its two switches) built
    from the ground station's parts. ``knode``: the 9 → 6 model (needed unless nominal).
    ``online_synchronous``: train inside the step (lockstep, replay) or in a thread
    (realtime). ``clock``: the MPC's wall clock (replay passes a frozen one)."""
    cfg = (
        controller
        if isinstance(controller, ControllerConfig)
        else load_controller_config(controller)
    )
    if cfg.model != "nominal":
        if knode is None:
            raise ConfigError(f"controller '{cfg.name}': model '{cfg.model}' needs a KNODE model")
        if knode.model_kind != "accel":
            raise ConfigError(
                f"controller '{cfg.name}': the ground station needs an 'accel' (9 -> 6) KNODE "
                f"model, got a '{knode.model_kind}' one"
            )
    layout, theta, learner = None, None, None
    if cfg.model == "knode":
        layout, theta = knode.layout, knode.theta
    elif cfg.model == "online":
        from groundstation.learning.online import OnlineLearner, load_online_config

        learner = OnlineLearner(
            knode,
            double_integrator_xdot,
            load_online_config(online_config),
            seed=seed,
            synchronous=online_synchronous,
        )
        if not online_synchronous:
            learner.start()
        layout = learner.combined_layout
    l1 = None
    if cfg.l1 != "none":
        residual = None
        if cfg.model == "knode":
            rows = NumpyResidual(layout, theta)

            def residual(x6, a, _r=rows):  # d_θ,v: the v̇ rows of the residual (eq. 6)
                return _r(x6, a)[..., 3:6]

        l1 = L1Translational(load_l1_config(l1_config), period_s, residual, residual_batched=True)
    kw = {} if clock is None else {"clock": clock}
    mpc = AccelMpc(mpc_config, layout, with_l1=(cfg.l1 == "int"), **kw)
    return AccelController(
        config=cfg,
        mpc=mpc,
        l1=l1,
        theta=theta,
        learner=learner,
        gravity_mps2=mpc_config.gravity_mps2,
    )
