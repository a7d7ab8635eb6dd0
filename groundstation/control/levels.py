"""The two levels at which the L1-KNODE-MPC loop (:mod:`.loop`) runs.

* :class:`FullStateLevel`, the paper's simulation study (Sec. IV-A): state ``x`` (13), input
  ``u = [η N, τx, τy, τz N·m]``, the full-state MPC, the L1 module on ``z = [v, ω]``
  (:class:`~groundstation.control.l1.L1Adaptive`), the 17 → 13 KNODE; the reference is a
  trajectory turned into the MPC's horizon by differential flatness; the command is clipped to
  the rotors' thrust and moment box.
* :class:`AccelLevel`, the physical experiments run on the ground station (Sec. IV-B): state
  ``[p, v]`` (6, world ENU), input the kinematic acceleration setpoint (world m/s², gravity
  excluded), the translational MPC, the L1 module on ``z = v`` with its filters
  (:class:`~groundstation.control.l1.L1Translational`), the 9 → 6 KNODE; the reference is a
  horizon (:class:`AccelReference`) the station samples from its mission; the command is
  limited in magnitude and tilt (:mod:`.limits`).

Each class also says how its parts are built (``knode_kind``, ``z_rows``, ``online_nominal``,
``build``), so that :func:`groundstation.control.controllers.build_controller` assembles
either level the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import casadi as ca
import numpy as np

from groundstation.control.accel_mpc import AccelMpc, AccelMpcConfig, load_accel_mpc_config
from groundstation.control.l1 import (
    FULL_DIM,
    TRANSLATIONAL_DIM,
    Z_ROWS,
    L1Adaptive,
    L1Translational,
    load_l1_config,
)
from groundstation.control.limits import limit_acceleration
from groundstation.control.mpc import FullStateMpc, MpcConfig, MpcSolution, load_mpc_config
from groundstation.models.knode import KnodeModel, double_integrator_xdot, hover_thrust_N
from groundstation.models.knode_layout import KnodeLayout
from groundstation.models.nominal import CASADI, NominalParams, quadrotor_xdot, torch_ops
from groundstation.reference import (
    PreviewTable,
    Trajectory,
    held_reference_horizon,
    reference_horizon,
)
from quadcommon.state import INPUT_DIM, STATE_DIM

__all__ = ["LEVELS", "AccelLevel", "AccelReference", "FullStateLevel", "LevelParts"]

ResidualZ = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class LevelParts:
    """What :func:`~groundstation.control.controllers.build_controller` hands a level's
    ``build``: the controller's choices, already resolved."""

    mpc: str | Path | MpcConfig | AccelMpcConfig
    """Name or path of the MPC config, or the config itself."""
    l1_config: str | Path | None
    """Name or path of the L1 config; None: no L1 module."""
    period_s: float
    """Control period T, s (the L1 module's sample time)."""
    layout: KnodeLayout | None
    """Layout of the learned residual in the MPC's model; None: the nominal model."""
    residual_z: ResidualZ | None
    """``d_θ,z(x, u)``: the z rows of the offline KNODE residual for the L1 predictor (eq. 6),
    batched over x; None: no residual in the predictor."""
    with_l1: bool
    """The MPC's model holds the Int estimate (eq. 11)."""
    nominal: NominalParams
    """What the controller believes about the vehicle (``configs/nominal``; the full-state
    level's nominal model; the acceleration level's is the double integrator ``v̇ = a``)."""
    knode: KnodeModel | None
    """The offline KNODE model when the MPC's model is learned (knode, online), else None."""
    mpc_budget_s: float | None = None
    """Overrides the MPC config's wall-clock budget per step."""
    clock: Callable[[], float] | None = None
    """The MPC's wall clock (None: the default)."""


def _clock_kw(parts: LevelParts) -> dict:
    return {} if parts.clock is None else {"clock": parts.clock}


def _mpc_config(parts: LevelParts, config_type: type, load: Callable):
    """The level's MPC config: the one given, or loaded by name; the budget overridden."""
    config = parts.mpc if isinstance(parts.mpc, config_type) else load(parts.mpc)
    if parts.mpc_budget_s is not None:
        config = dataclasses.replace(config, budget_s=parts.mpc_budget_s)
    return config


_HOVER_THRUST: dict[int, tuple[KnodeModel, np.ndarray, float]] = {}


def _model_hover_thrust_N(knode: KnodeModel) -> float:
    """The model's hover thrust at (0, 0, 1) m, once per model and weights in a process (a
    study builds a controller per flight from one loaded model; torch takes tens of ms)."""
    theta = np.asarray(knode.theta)
    hit = _HOVER_THRUST.get(id(knode))
    if hit is None or not np.array_equal(hit[1], theta):  # the model held: its id stays
        thrust = hover_thrust_N(knode, (0.0, 0.0, 1.0))
        hit = _HOVER_THRUST[id(knode)] = (knode, theta.copy(), thrust)
    return hit[2]


class FullStateLevel:
    """The simulation study's level (module docstring)."""

    name: ClassVar[str] = "full_state"
    knode_kind: ClassVar[str] = "full"
    """The KNODE model kind this level's MPC and L1 predictor take (17 → 13)."""
    z_rows: ClassVar[np.ndarray] = Z_ROWS
    """Rows of the residual that form z = [v, ω] (eq. 6)."""
    sigma_dim: ClassVar[int] = FULL_DIM
    z_dim: ClassVar[int] = FULL_DIM
    input_dim: ClassVar[int] = INPUT_DIM

    def __init__(
        self,
        mpc: FullStateMpc,
        l1: L1Adaptive | None,
        nominal: NominalParams,
        reference_mass_kg: float = 0.0,
        period_s: float | None = None,
    ) -> None:
        self.mpc = mpc
        self.l1 = l1
        self.nominal = nominal
        self.reference_mass_kg = reference_mass_kg if reference_mass_kg > 0 else nominal.mass_kg
        """Mass for the flatness feed-forward u_ref: the model's own hover mass, so the input
        cost does not pull thrust away from what the model knows it needs."""
        self._inertia = np.diag(nominal.inertia_diag_kgm2)
        self.period_s = period_s
        """Control period, s: the previewed horizons at its instants k·T are tabulated
        (:class:`~groundstation.reference.PreviewTable`); None: each evaluated on its own."""
        self._preview: PreviewTable | None = None
        c = mpc.config
        self._u_max = np.array([c.thrust_max_N, *c.moment_max_Nm])
        self._u_min = np.array([c.thrust_min_N, *(-np.array(c.moment_max_Nm))])

    def hover_input(self) -> np.ndarray:
        return np.array([self.nominal.mass_kg * self.nominal.gravity_mps2, 0.0, 0.0, 0.0])

    def measurement(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (STATE_DIM,):
            raise ValueError(f"state must have shape ({STATE_DIM},), got {x.shape}")
        return x

    def solve(
        self,
        t_s: float,
        x: np.ndarray,
        reference: Trajectory,
        theta: np.ndarray | None,
        d_hat: np.ndarray | None,
        elapsed_s: float,
    ) -> MpcSolution:
        x_ref, u_ff = self.horizon(t_s, reference)
        # The feed-forward is the cold start's guess either way; the cost's u_ref is zero
        # under the authors' ‖u‖² (MpcConfig.input_cost).
        u_ref = u_ff if self.mpc.config.input_cost == "deviation" else np.zeros_like(u_ff)
        return self.mpc.solve(
            x, x_ref, u_ref, theta=theta, d_hat=d_hat, elapsed_s=elapsed_s, u_guess=u_ff
        )

    def horizon(self, t_s: float, reference: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        """``(x_ref (N+1, 13), u_ff (N, 4))`` at ``t_s``: the trajectory previewed by flatness
        at the model's hover mass, or the current reference held (MpcConfig.horizon_reference)."""
        c = self.mpc.config
        if c.horizon_reference == "preview":
            if self.period_s is None:
                return reference_horizon(
                    reference, t_s, c.dt_s, c.horizon_steps, self.reference_mass_kg, self._inertia
                )
            if self._preview is None or self._preview.trajectory is not reference:
                self._preview = PreviewTable(
                    reference,
                    self.period_s,
                    c.dt_s,
                    c.horizon_steps,
                    self.reference_mass_kg,
                    self._inertia,
                )
            return self._preview(t_s)
        return held_reference_horizon(
            reference, t_s, c.horizon_steps, self.reference_mass_kg, self.nominal.gravity_mps2
        )

    def limit(self, u: np.ndarray) -> np.ndarray:
        # Direct adds u_L1 outside the MPC: keep the sum within what the rotors can deliver.
        return np.clip(u, self._u_min, self._u_max)

    # ---- how the parts are built

    @staticmethod
    def online_nominal(nominal: NominalParams):
        """(torch, CasADi) nominal dynamics the online learner's residual corrects."""
        ops = torch_ops()
        return (
            lambda x, u: quadrotor_xdot(x, u, nominal, ops),
            lambda x, u: quadrotor_xdot(x, u, nominal, CASADI),
        )

    @classmethod
    def build(cls, parts: LevelParts) -> FullStateLevel:
        nominal = parts.nominal
        reference_mass_kg = nominal.mass_kg
        if parts.knode is not None:
            # The model's own hover mass (FullStateLevel.reference_mass_kg).
            reference_mass_kg = _model_hover_thrust_N(parts.knode) / nominal.gravity_mps2
        mpc_config = _mpc_config(parts, MpcConfig, load_mpc_config)
        l1 = None
        if parts.l1_config is not None:
            l1 = L1Adaptive(
                load_l1_config(parts.l1_config),
                nominal,
                parts.period_s,
                parts.residual_z,
                residual_batched=True,
            )
        mpc = FullStateMpc(
            mpc_config, nominal, layout=parts.layout, with_l1=parts.with_l1, **_clock_kw(parts)
        )
        return cls(mpc, l1, nominal, reference_mass_kg, parts.period_s)


def _double_integrator_casadi(x: ca.SX, u: ca.SX) -> ca.SX:
    """:func:`~groundstation.models.knode.double_integrator_xdot` in CasADi (x = [p, v])."""
    return ca.vertcat(x[3:6], u)


@dataclass(frozen=True)
class AccelReference:
    """The acceleration level's reference over the MPC horizon (world ENU)."""

    p_m: np.ndarray
    """Positions, m (N+1, 3)."""
    v_mps: np.ndarray
    """Velocities, m/s (N+1, 3)."""
    a_mps2: np.ndarray
    """Feed-forward accelerations, m/s², gravity excluded (N, 3)."""


class AccelLevel:
    """The ground station's level (module docstring)."""

    name: ClassVar[str] = "acceleration"
    knode_kind: ClassVar[str] = "accel"
    """The KNODE model kind this level's MPC and L1 predictor take (9 → 6)."""
    z_rows: ClassVar[slice] = slice(3, 6)
    """Rows of the residual that form z = v (eq. 6)."""
    sigma_dim: ClassVar[int] = TRANSLATIONAL_DIM
    z_dim: ClassVar[int] = TRANSLATIONAL_DIM
    input_dim: ClassVar[int] = TRANSLATIONAL_DIM

    def __init__(self, mpc: AccelMpc, l1: L1Translational | None) -> None:
        self.mpc = mpc
        self.l1 = l1

    def hover_input(self) -> np.ndarray:
        return np.zeros(TRANSLATIONAL_DIM)  # gravity excluded: hover is a = 0

    def measurement(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (2 * TRANSLATIONAL_DIM,):
            raise ValueError(f"state [p, v] must have shape (6,), got {x.shape}")
        return x

    def solve(
        self,
        t_s: float,
        x: np.ndarray,
        reference: AccelReference,
        theta: np.ndarray | None,
        d_hat: np.ndarray | None,
        elapsed_s: float,
    ) -> MpcSolution:
        r = reference
        return self.mpc.solve(
            x, r.p_m, r.v_mps, r.a_mps2, theta=theta, sigma_hat=d_hat, elapsed_s=elapsed_s
        )

    def limit(self, u: np.ndarray) -> np.ndarray:
        c = self.mpc.config
        return limit_acceleration(u, c.accel_max_mps2, c.tilt_max_rad, c.gravity_mps2)

    # ---- how the parts are built

    @staticmethod
    def online_nominal(nominal: NominalParams):
        """(torch, CasADi) nominal dynamics the online learner's residual corrects: ṗ = v,
        v̇ = a, the acceleration MPC's model."""
        return double_integrator_xdot, _double_integrator_casadi

    @classmethod
    def build(cls, parts: LevelParts) -> AccelLevel:
        mpc_config = _mpc_config(parts, AccelMpcConfig, load_accel_mpc_config)
        l1 = None
        if parts.l1_config is not None:
            l1 = L1Translational(
                load_l1_config(parts.l1_config),
                parts.period_s,
                parts.residual_z,
                residual_batched=True,
            )
        mpc = AccelMpc(mpc_config, parts.layout, with_l1=parts.with_l1, **_clock_kw(parts))
        return cls(mpc, l1)


LEVELS: dict[str, type[FullStateLevel] | type[AccelLevel]] = {
    FullStateLevel.name: FullStateLevel,
    AccelLevel.name: AccelLevel,
}
"""The levels by name: ``"full_state"`` (simulation study), ``"acceleration"`` (station)."""
