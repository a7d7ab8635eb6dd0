"""The six controllers of the paper behind one interface, built from configs.

Every controller is the same loop with two switches, so the code reads like Algorithms 1–2:

| name                    | model   | L1     | what it adds                                        |
|-------------------------|---------|--------|-----------------------------------------------------|
| ``mpc``                 | nominal | none   | nonlinear MPC on the nominal model (benchmark 1)    |
| ``knode_mpc``           | knode   | none   | MPC on nominal + learned residual (benchmark 2)     |
| ``l1_mpc``              | nominal | direct | nominal MPC + L1 control law on its output (bm. 3)  |
| ``knode_mpc_online``    | online  | none   | residual relearned during flight (benchmark 4)      |
| ``l1_knode_mpc_direct`` | knode   | direct | Algorithm 1: ``ū = u*_0 + u_L1``                    |
| ``l1_knode_mpc_int``    | knode   | int    | Algorithm 2: ``G σ̂`` inside the MPC model (eq. 12)  |

At step ``k``: the L1 module propagates its predictor with the input applied over the last
period and the new measurement, giving ``σ̂(k)`` and ``u_L1(k)``; the MPC is solved from
``x(k)``; ``direct`` adds ``u_L1`` to ``u*_0``, ``int`` passes ``G σ̂`` to the MPC as a
parameter. A seventh controller is a new ``configs/controllers/<name>.toml`` (and, if it needs
a new kind of part, a new entry in :data:`MODEL_KINDS` or :data:`L1_MODES`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Protocol

import numpy as np
from pydantic import Field
from pydantic.dataclasses import dataclass as config_dataclass

from firmware_sim.config import STRICT, ConfigError, find_config, load_toml
from firmware_sim.state import INPUT_DIM, STATE_DIM
from groundstation.control.l1 import Z_ROWS, L1Adaptive, L1State, load_l1_config
from groundstation.control.mpc import FullStateMpc, MpcConfig, MpcSolution, load_mpc_config
from groundstation.models.knode import KnodeModel, hover_thrust_N, residual_numpy
from groundstation.models.nominal import NominalParams
from groundstation.reference import Trajectory, reference_horizon

__all__ = [
    "L1_MODES",
    "MODEL_KINDS",
    "ControlDiagnostics",
    "ControlOutput",
    "Controller",
    "ControllerConfig",
    "NominalModelConfig",
    "build_controller",
    "controller_names",
    "load_controller_config",
    "load_nominal",
]

MODEL_KINDS = ("nominal", "knode", "online")
L1_MODES = ("none", "direct", "int")


@config_dataclass(config=STRICT)
class NominalModelConfig:
    """What the controller believes about the vehicle (``configs/nominal/*.toml``)."""

    mass_kg: Annotated[float, Field(gt=0)]
    inertia_diag_kgm2: tuple[
        Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]
    ]

    def params(self) -> NominalParams:
        return NominalParams(self.mass_kg, self.inertia_diag_kgm2)


@config_dataclass(config=STRICT)
class ControllerConfig:
    """One controller (``configs/controllers/*.toml``)."""

    name: str
    label: str
    """Display name, as in the paper (e.g. "L1-KNODE-MPC-Int")."""
    model: Literal["nominal", "knode", "online"]
    l1: Literal["none", "direct", "int"]
    period_s: Annotated[float, Field(gt=0, le=0.1)]
    """Control period, s (a multiple of the plant's 2 ms step)."""
    mpc: str = "full_rti"
    """Name or path of the MPC config (``configs/mpc``)."""
    l1_config: str = "sim"
    """Name or path of the L1 config (``configs/l1``), used when ``l1`` is not "none"."""
    nominal: str = "crazyflie_sim"
    """Name or path of the nominal model (``configs/nominal``)."""
    online: str = "online_sim"
    """Name or path of the online-learning config (``configs/learning``), for model "online"."""


def load_nominal(name_or_path: str | Path) -> NominalParams:
    return load_toml(find_config(name_or_path, "nominal"), NominalModelConfig).params()


def load_controller_config(name_or_path: str | Path) -> ControllerConfig:
    return load_toml(find_config(name_or_path, "controllers"), ControllerConfig)


def controller_names() -> list[str]:
    """The controllers that have a config file, in the paper's order first."""
    from firmware_sim.config import CONFIG_DIR

    paper = [
        "mpc",
        "knode_mpc",
        "l1_mpc",
        "knode_mpc_online",
        "l1_knode_mpc_direct",
        "l1_knode_mpc_int",
    ]
    found = sorted(p.stem for p in (CONFIG_DIR / "controllers").glob("*.toml"))
    return [n for n in paper if n in found] + [n for n in found if n not in paper]


@dataclass(frozen=True)
class ControlDiagnostics:
    """What a control step computed besides its command."""

    sigma_hat: np.ndarray
    """σ̂ = [σ_m (η N, τ N·m ×3), σ_um (body x, y force N)]; zeros without L1."""
    z_hat: np.ndarray
    """L1 predictor state ẑ = [v world m/s, ω body rad/s]; zeros without L1."""
    u_l1: np.ndarray
    """L1 control signal [N, N·m ×3] added to the MPC output (Direct); zeros otherwise."""
    mpc_u0: np.ndarray
    """The MPC's first input u*_0 [N, N·m ×3]."""
    solve_time_s: float
    solver_status: str
    fallback: str
    model_version: int = 0
    """Version of the learned weights in use (online learning increments it)."""


@dataclass(frozen=True)
class ControlOutput:
    u: np.ndarray
    """Command [η N, τx, τy, τz N·m] to hold until the next control step."""
    diagnostics: ControlDiagnostics


class Controller(Protocol):
    config: ControllerConfig

    @property
    def period_s(self) -> float: ...

    def reset(self, t_s: float, x: np.ndarray) -> None: ...

    def update(self, t_s: float, x: np.ndarray, trajectory: Trajectory) -> ControlOutput: ...


_ZERO6 = np.zeros(6)
_ZERO4 = np.zeros(4)


@dataclass
class KnodeL1MpcController:
    """The one controller loop; the two switches (model, L1 mode) select the paper's six."""

    config: ControllerConfig
    nominal: NominalParams
    mpc: FullStateMpc
    l1: L1Adaptive | None
    theta: np.ndarray | None
    layout: object | None
    learner: object | None = None
    reference_mass_kg: float = 0.0
    """Mass for the flatness feed-forward u_ref: the model's own hover mass, so the input cost
    does not pull thrust away from what the model knows it needs (0 = the nominal mass)."""
    _l1_state: L1State | None = None
    _u_applied: np.ndarray = field(default_factory=lambda: np.zeros(INPUT_DIM))
    _inertia: np.ndarray = field(init=False)
    _u_min: np.ndarray = field(init=False)
    _u_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self._inertia = np.diag(self.nominal.inertia_diag_kgm2)
        c = self.mpc.config
        self._u_max = np.array([c.thrust_max_N, *c.moment_max_Nm])
        self._u_min = np.array([c.thrust_min_N, *(-np.array(c.moment_max_Nm))])
        if self.reference_mass_kg <= 0:
            self.reference_mass_kg = self.nominal.mass_kg
        if self.l1 is not None:
            self._l1_state = L1State.uninitialized()

    @property
    def period_s(self) -> float:
        return self.config.period_s

    def reset(self, t_s: float, x: np.ndarray) -> None:
        self.mpc.reset()
        self._u_applied = np.array([self.nominal.mass_kg * self.nominal.gravity_mps2, 0, 0, 0])
        # The first update initialises ẑ ← z from its own measurement (Algorithms 1-2, line 1).
        self._l1_state = L1State.uninitialized() if self.l1 is not None else None

    def _current_theta(self) -> tuple[np.ndarray | None, int]:
        if self.learner is not None:
            return self.learner.latest_theta(), self.learner.version
        return self.theta, 0

    def update(self, t_s: float, x: np.ndarray, trajectory: Trajectory) -> ControlOutput:
        x = np.asarray(x, dtype=float)
        if x.shape != (STATE_DIM,):
            raise ValueError(f"state must have shape ({STATE_DIM},), got {x.shape}")
        theta, version = self._current_theta()

        sigma_hat, z_hat, u_l1, d_hat = _ZERO6, _ZERO6, _ZERO4, None
        if self.l1 is not None:
            self._l1_state = self.l1.step(self._l1_state, x, self._u_applied)
            sigma_hat, z_hat = self._l1_state.sigma_hat, self._l1_state.z_hat
            if self.config.l1 == "direct":
                u_l1 = self._l1_state.u_l1
            else:  # "int": G σ̂ enters the MPC model (eqs. 10-12)
                d_hat = self.l1.d_hat(self._l1_state, x)

        n, dt = self.mpc.config.horizon_steps, self.mpc.config.dt_s
        x_ref, u_ref = reference_horizon(
            trajectory, t_s, dt, n, self.reference_mass_kg, self._inertia
        )
        sol: MpcSolution = self.mpc.solve(
            x, x_ref, u_ref, theta=theta, d_hat=d_hat, elapsed_s=self.period_s
        )
        # Direct adds u_L1 outside the MPC: keep the sum within what the rotors can deliver.
        u = np.clip(sol.u0 + u_l1, self._u_min, self._u_max)
        self._u_applied = u
        if self.learner is not None:
            # Deployment data: the state measured now and the input applied from now on.
            self.learner.add_sample(t_s, x, u)
        diag = ControlDiagnostics(
            sigma_hat=np.array(sigma_hat),
            z_hat=np.array(z_hat),
            u_l1=np.array(u_l1),
            mpc_u0=np.array(sol.u0),
            solve_time_s=sol.solve_time_s,
            solver_status=sol.status,
            fallback=sol.fallback,
            model_version=version,
        )
        return ControlOutput(u=u, diagnostics=diag)

    def close(self) -> None:
        if self.learner is not None:
            self.learner.stop()


def build_controller(
    config: ControllerConfig | str | Path,
    knode: KnodeModel | None = None,
    *,
    seed: int = 0,
    mpc: str | Path | MpcConfig | None = None,
    online_synchronous: bool = True,
    mpc_budget_s: float | None = None,
) -> KnodeL1MpcController:
    """Build a controller from its config; ``knode`` is needed for the learned models.

    ``mpc`` overrides the controller's MPC config (a name such as ``"full_ipopt"`` for the
    reference back-end, a path, or an :class:`MpcConfig`); ``seed`` seeds what is random in
    the controller (online learning).
    ``online_synchronous``: the online learner trains inside the step when a window completes
    (in-process simulation, as the authors' simulator paused for each model); pass False for a
    realtime loop, where it trains in a background thread.
    ``mpc_budget_s`` overrides the MPC config's wall-clock budget per step (a lockstep study
    passes a large one, so that its results do not depend on the machine's load).
    """
    if not isinstance(config, ControllerConfig):
        config = load_controller_config(config)
    nominal = load_nominal(config.nominal)
    if isinstance(mpc, MpcConfig):
        mpc_config = mpc
    else:
        mpc_config = load_mpc_config(mpc if mpc is not None else config.mpc)
    if mpc_budget_s is not None:
        mpc_config = dataclasses.replace(mpc_config, budget_s=mpc_budget_s)

    if config.model == "knode" and knode is None:
        raise ConfigError(f"controller '{config.name}': model 'knode' needs a trained KNODE model")

    learner = None
    layout = knode.layout if knode is not None else None
    theta = knode.theta if knode is not None else None
    if config.model == "nominal":
        layout, theta = None, None
    elif config.model == "online":
        from groundstation.learning.online import OnlineLearner, load_online_config
        from groundstation.models.nominal import CASADI, quadrotor_xdot, torch_ops

        ops = torch_ops()
        learner = OnlineLearner(
            knode,
            lambda x, u: quadrotor_xdot(x, u, nominal, ops),
            load_online_config(config.online),
            seed=seed,
            synchronous=online_synchronous,
            nominal_casadi=lambda x, u: quadrotor_xdot(x, u, nominal, CASADI),
        )
        if not online_synchronous:
            learner.start()
        layout = learner.combined_layout
        theta = None

    l1 = None
    if config.l1 != "none":
        residual_z = None
        if config.model == "knode":
            # d_θ,z: the rows of the learned residual for z = [v, ω] (eq. 6).
            def residual_z(x, u, _lay=layout, _th=theta):
                return residual_numpy(_lay, _th, x, u)[..., Z_ROWS]

        l1 = L1Adaptive(
            load_l1_config(config.l1_config),
            nominal,
            config.period_s,
            residual_z,
            residual_batched=True,
        )

    reference_mass = nominal.mass_kg
    if config.model != "nominal" and knode is not None:
        reference_mass = hover_thrust_N(knode, (0.0, 0.0, 1.0)) / nominal.gravity_mps2

    mpc = FullStateMpc(mpc_config, nominal, layout=layout, with_l1=(config.l1 == "int"))
    return KnodeL1MpcController(
        config=config,
        nominal=nominal,
        mpc=mpc,
        l1=l1,
        theta=theta,
        layout=layout,
        learner=learner,
        reference_mass_kg=reference_mass,
    )
