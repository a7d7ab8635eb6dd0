"""The paper's six controllers as configs (``configs/controllers/*.toml``), built at a level.

Every controller is the one loop of :mod:`groundstation.control.loop` with two switches:

| name                    | model   | L1     | what it adds                                        |
|-------------------------|---------|--------|-----------------------------------------------------|
| ``mpc``                 | nominal | none   | nonlinear MPC on the nominal model (benchmark 1)    |
| ``knode_mpc``           | knode   | none   | MPC on nominal + learned residual (benchmark 2)     |
| ``l1_mpc``              | nominal | direct | nominal MPC + L1 control law on its output (bm. 3)  |
| ``knode_mpc_online``    | online  | none   | residual relearned during flight (benchmark 4)      |
| ``l1_knode_mpc_direct`` | knode   | direct | Algorithm 1: ``ū = u*_0 + u_L1``                    |
| ``l1_knode_mpc_int``    | knode   | int    | Algorithm 2: ``G σ̂`` inside the MPC model (eq. 12)  |

:func:`build_controller` turns a config into a :class:`~groundstation.control.loop.Controller`
at either level (:data:`~groundstation.control.levels.LEVELS`: ``"full_state"`` for the
simulation study, ``"acceleration"`` for the ground station): the model switch, the online
learner's set-up and the residual the L1 predictor uses are made here once for both. A seventh
controller is a new ``configs/controllers/<name>.toml`` (docs/controllers.md).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field
from pydantic.dataclasses import dataclass as config_dataclass

from groundstation.control.accel_mpc import AccelMpcConfig
from groundstation.control.levels import LEVELS, LevelParts
from groundstation.control.loop import Controller, ResidualWeights
from groundstation.control.mpc import MpcConfig
from groundstation.learning.online import OnlineLearner, load_online_config
from groundstation.models.knode import KnodeModel, NumpyResidual
from groundstation.models.nominal import NominalParams
from quadcommon.config import CONFIG_DIR, STRICT, ConfigError, find_config, load_toml

__all__ = [
    "L1_MODES",
    "MODEL_KINDS",
    "PAPER_ORDER",
    "ControllerConfig",
    "NominalModelConfig",
    "build_controller",
    "controller_names",
    "load_controller_config",
    "load_nominal",
]

MODEL_KINDS = ("nominal", "knode", "online")
L1_MODES = ("none", "direct", "int")
PAPER_ORDER = (
    "mpc",
    "knode_mpc",
    "l1_mpc",
    "knode_mpc_online",
    "l1_knode_mpc_direct",
    "l1_knode_mpc_int",
)
"""The six controllers of the paper, in its order."""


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
    found = sorted(p.stem for p in (CONFIG_DIR / "controllers").glob("*.toml"))
    return [n for n in PAPER_ORDER if n in found] + [n for n in found if n not in PAPER_ORDER]


def build_controller(
    config: ControllerConfig | str | Path,
    knode: KnodeModel | None = None,
    *,
    level: str = "full_state",
    seed: int = 0,
    mpc: str | Path | MpcConfig | AccelMpcConfig | None = None,
    l1_config: str | Path | None = None,
    online: str | Path | None = None,
    period_s: float | None = None,
    online_synchronous: bool = True,
    mpc_budget_s: float | None = None,
    mpc_clock: Callable[[], float] | None = None,
) -> Controller:
    """The controller ``config`` names, at ``level`` (``"full_state"`` or ``"acceleration"``).

    ``knode``: the offline KNODE model of the level's kind (needed for model "knode"; model
    "online" starts from it, or from the nominal model alone without it). The controller
    config names its parts; ``mpc`` (a name, a path or a config object), ``l1_config``,
    ``online`` and ``period_s`` override them (the ground station passes its own, and an
    acceleration-level MPC config is always needed there). ``seed`` seeds what is random in
    the controller (online learning). ``online_synchronous``: the online learner trains inside
    the step when a window completes (in-process simulation, lockstep, replay); False: in a
    background thread (realtime). ``mpc_budget_s`` overrides the MPC's wall-clock budget per
    step (a lockstep study passes a large one, so that its results do not depend on the
    machine's load); ``mpc_clock`` is the MPC's wall clock (replay passes a frozen one).
    """
    cfg = config if isinstance(config, ControllerConfig) else load_controller_config(config)
    if level not in LEVELS:
        raise ConfigError(f"unknown controller level {level!r}; known: {sorted(LEVELS)}")
    kind = LEVELS[level]
    period = cfg.period_s if period_s is None else float(period_s)
    if cfg.model == "knode" and knode is None:
        raise ConfigError(f"controller '{cfg.name}': model 'knode' needs a trained KNODE model")
    learned = knode if cfg.model != "nominal" else None
    if learned is not None and learned.model_kind != kind.knode_kind:
        raise ConfigError(
            f"controller '{cfg.name}': the {kind.name} level needs a '{kind.knode_kind}' KNODE "
            f"model, got a '{learned.model_kind}' one"
        )
    nominal = load_nominal(cfg.nominal)

    weights, layout, residual_z, learner = ResidualWeights(), None, None, None
    if cfg.model == "knode":
        layout = knode.layout
        weights = ResidualWeights(theta=knode.theta)
        if cfg.l1 != "none":
            residual, rows = NumpyResidual(layout, knode.theta), kind.z_rows

            def residual_z(x, u):  # d_θ,z: the z rows of the learned residual (eq. 6)
                return residual(x, u)[..., rows]

    elif cfg.model == "online":
        f_torch, f_casadi = kind.online_nominal(nominal)
        learner = OnlineLearner(
            knode,
            f_torch,
            load_online_config(cfg.online if online is None else online),
            seed=seed,
            synchronous=online_synchronous,
            nominal_casadi=f_casadi,
        )
        layout = learner.combined_layout
        weights = ResidualWeights(learner=learner)

    parts = LevelParts(
        mpc=cfg.mpc if mpc is None else mpc,
        l1_config=None if cfg.l1 == "none" else (cfg.l1_config if l1_config is None else l1_config),
        period_s=period,
        layout=layout,
        residual_z=residual_z,
        with_l1=cfg.l1 == "int",
        nominal=nominal,
        knode=learned,
        mpc_budget_s=mpc_budget_s,
        clock=mpc_clock,
    )
    built = kind.build(parts)
    if learner is not None and not online_synchronous:
        learner.start()
    return Controller(cfg.name, period, built, weights, cfg.l1)
