"""Offline KNODE training (eq. 5) through torchdiffeq, and held-out prediction error.

The model is ``ẋ = f(x, u) + d_θ(x, u)``. For each recorded transition ``k → k+1`` the
solver integrates it over the sample interval with ``u_k`` held; a training window of
``window_steps`` transitions is rolled out from its measured first state and the loss is the
mean squared error of every predicted state against the measured one, each state scaled by
the spread of its one-step increments in the training data (so a metre of position and a
unit of quaternion weigh alike per step). ``window_steps = 1`` is the authors' one-step loss.

Each interval is its own ``torchdiffeq.odeint`` call over ``τ ∈ [0, 1]`` with the right-hand
side multiplied by the interval's length: the held input then never straddles a solver step,
and transitions of different lengths (online data) batch together.

Normalisation, fixed before training and stored in θ: ``in_mean`` is the mean of ``[x; u]``
over the training data and ``in_std`` its standard deviation, one value per physical group
of inputs (p, v, q, ω, η, τ; or p, v, a) and floored at ``std_floor``; ``out_scale`` is the
RMS over the training data of the nominal model's one-step error rate
``(x_{k+1} − Φ_f(x_k, u_k)) / Δt`` (floored at ``out_scale_floor``), so the network's raw
output is of order one.

Why per group: on the collection flight (the nominal MPC on a level circle) the height, v_z
and η hardly move. Scaled to unit spread one by one, the network became steep along them
and fitted the data with a stiff spurious ``v̇_z ≈ −k v_z`` (k ≈ 100 /s) instead of the
constant mass residual: one-step error was excellent, but the hover thrust it implied was
60 % off. Per-group scales (and L2 on W1, W2 only, biases free) fixed it: 2–6 %.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import Field
from pydantic.dataclasses import dataclass as config_dataclass
from torchdiffeq import odeint

from firmware_sim.config import STRICT, find_config, load_toml
from groundstation.learning.dataset import FlightData, make_windows, split_train_holdout
from groundstation.models.knode import INPUT_GROUPS, KnodeModel, KnodeResidual, layout_for
from groundstation.models.knode_layout import KnodeLayout
from groundstation.models.nominal import NominalParams

__all__ = [
    "SOLVERS",
    "STATE_GROUPS",
    "PredictionError",
    "TrainingConfig",
    "TrainingReport",
    "evaluate",
    "fit",
    "knode_rhs",
    "load_training_config",
    "normalisation",
    "rollout",
    "step",
    "train_knode",
]

TorchXdot = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
PositiveInt = Annotated[int, Field(ge=1)]
PositiveFloat = Annotated[float, Field(gt=0)]


@config_dataclass(config=STRICT)
class TrainingConfig:
    """Offline training settings (``configs/learning/*.toml``, table ``[training]``)."""

    hidden: PositiveInt
    """Tanh units in the hidden layer (32 in the simulation study, 4 on the ground station)."""
    epochs: PositiveInt
    """Passes over the training windows."""
    batch_size: PositiveInt
    """Windows per Adam step."""
    window_steps: PositiveInt
    """Transitions per training window (1 = one-step-ahead loss)."""
    seed: int
    """Seed of the initial weights and of the batch order."""
    model_kind: Literal["full", "accel"] = "full"
    """``full``: 17 → 13 rigid-body model; ``accel``: 9 → 6 acceleration model."""
    lr: PositiveFloat = 0.01
    """Adam learning rate (the authors' 0.01)."""
    weight_decay: Annotated[float, Field(ge=0)] = 0.0
    """L2 penalty (Adam's weight_decay) on the weight matrices W1, W2; biases are free."""
    lr_final_fraction: Annotated[float, Field(gt=0, le=1)] = 1.0
    """Learning rate of the last epoch as a fraction of ``lr`` (exponential decay; 1 = none).
    Adam at a fixed 0.01 keeps the loss jittering; decaying it settles the weights."""
    window_stride: PositiveInt = 1
    """Samples between the starts of consecutive training windows."""
    holdout_fraction: Annotated[float, Field(gt=0, lt=1)] = 0.2
    """Last fraction of the recording held out for evaluation."""
    solver: Literal["rk4", "dopri5"] = "rk4"
    """Integrator of each sample interval (a key of :data:`SOLVERS`)."""
    substeps: PositiveInt = 1
    """Fixed rk4 steps per sample interval (ignored by the adaptive dopri5)."""
    rtol: PositiveFloat = 1e-7
    """dopri5 relative tolerance."""
    atol: PositiveFloat = 1e-9
    """dopri5 absolute tolerance."""
    normalise_by_group: bool = True
    """One in_std per physical group of inputs (p, v, q, ω, η, τ; or p, v, a): see
    :func:`normalisation`. False: one std per component."""
    std_floor: PositiveFloat = 1e-2
    """Floor of in_std, in the inputs' units (keeps near-constant inputs from blowing up)."""
    out_scale_floor: PositiveFloat = 1e-3
    """Floor of out_scale, in the state derivative's units."""
    eval_steps: PositiveInt = 25
    """Horizon of the held-out multi-step prediction, samples."""

    def layout(self) -> KnodeLayout:
        return layout_for(self.model_kind, self.hidden)


def load_training_config(name_or_path: str | Path) -> TrainingConfig:
    """``configs/learning/<name>.toml`` (or a path), table ``[training]``."""
    return load_toml(find_config(name_or_path, "learning"), TrainingConfig, section="training")


# --------------------------------------------------------------------------------------------
# Integration through torchdiffeq
# --------------------------------------------------------------------------------------------

#: solver name -> torchdiffeq.odeint keyword arguments, given the config.
SOLVERS: dict[str, Callable[[TrainingConfig | Any], dict[str, Any]]] = {
    "rk4": lambda c: {"method": "rk4", "options": {"step_size": 1.0 / c.substeps}},
    "dopri5": lambda c: {"method": "dopri5", "rtol": c.rtol, "atol": c.atol},
}

_TAU = torch.tensor([0.0, 1.0], dtype=torch.float64)


def knode_rhs(nominal_xdot: TorchXdot, residual: Callable | None) -> TorchXdot:
    """``f_θ(x, u) = f(x, u) + d_θ(x, u)`` (eq. 5); ``residual=None`` gives the nominal f."""
    if residual is None:
        return nominal_xdot

    def f_theta(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return nominal_xdot(x, u) + residual(x, u)

    return f_theta


def step(
    rhs: TorchXdot,
    x: torch.Tensor,
    u: torch.Tensor,
    dt_s: torch.Tensor,
    odeint_kwargs: dict[str, Any],
) -> torch.Tensor:
    """Integrate ``ẋ = rhs(x, u)`` with ``u`` held over ``dt_s``: x (B, n), u (B, m), dt (B,)."""
    scale = torch.as_tensor(dt_s, dtype=x.dtype)[..., None]  # a float32 Δt would cost 1e-8

    def func(_tau: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return scale * rhs(y, u)

    return odeint(func, x, _TAU, **odeint_kwargs)[-1]


def rollout(
    rhs: TorchXdot,
    x0: torch.Tensor,
    u: torch.Tensor,
    dt_s: torch.Tensor,
    odeint_kwargs: dict[str, Any],
) -> torch.Tensor:
    """Predicted states after each held input: x0 (B, n), u (B, L, m), dt (B, L) -> (B, L, n)."""
    x, out = x0, []
    for k in range(u.shape[1]):
        x = step(rhs, x, u[:, k], dt_s[:, k], odeint_kwargs)
        out.append(x)
    return torch.stack(out, dim=1)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.tensor(np.asarray(a), dtype=torch.float64)


# --------------------------------------------------------------------------------------------
# Normalisation and evaluation
# --------------------------------------------------------------------------------------------


def normalisation(
    data: FlightData,
    nominal_xdot: TorchXdot,
    odeint_kwargs: dict[str, Any],
    std_floor: float,
    out_scale_floor: float,
    input_groups: list[slice] | None = None,
) -> dict[str, np.ndarray]:
    """in_mean, in_std, out_scale (see the module docstring) and the loss's per-state scale.

    With ``input_groups`` (slices of ``[x; u]``), every input of a group shares one std, the
    RMS of the group's per-component stds: a component that barely moved in the data (the
    height on a level circle, η under an MPC) is then not blown up to unit spread, which
    would let the network become steep along it and extrapolate wildly off the data.
    """
    xu = np.concatenate([data.x, data.u], axis=1)
    in_mean = xu.mean(axis=0)
    std = xu.std(axis=0)
    for g in input_groups or []:
        std[g] = np.sqrt(np.mean(std[g] ** 2))
    in_std = np.maximum(std, std_floor)
    dt = np.diff(data.t_s)
    with torch.no_grad():
        x_next = step(nominal_xdot, _t(data.x[:-1]), _t(data.u[:-1]), _t(dt), odeint_kwargs)
    rate = (data.x[1:] - x_next.numpy()) / dt[:, None]
    out_scale = np.maximum(np.sqrt(np.mean(rate**2, axis=0)), out_scale_floor)
    increment = np.diff(data.x, axis=0)
    loss_scale = np.maximum(increment.std(axis=0), 1e-9)
    return {"in_mean": in_mean, "in_std": in_std, "out_scale": out_scale, "loss_scale": loss_scale}


#: model kind -> state group name -> slice of the state, for error reports.
STATE_GROUPS: dict[str, dict[str, slice]] = {
    "full": {"p": slice(0, 3), "v": slice(3, 6), "q": slice(6, 10), "omega": slice(10, 13)},
    "accel": {"p": slice(0, 3), "v": slice(3, 6)},
}


@dataclass(frozen=True)
class PredictionError:
    """Root-mean-square prediction error per state group (units of the group: m, m/s, 1, rad/s).

    RMSE of a group = sqrt(mean over predictions and the group's components of err²).
    """

    one_step: dict[str, float]
    """Over every held-out transition, predicted from the measured state."""
    multi_step: dict[str, float]
    """Over every predicted state of open-loop rollouts of ``horizon`` samples."""
    horizon: int
    """Samples per multi-step rollout."""


def _group_rmse(err: np.ndarray, groups: dict[str, slice]) -> dict[str, float]:
    return {name: float(np.sqrt(np.mean(err[..., s] ** 2))) for name, s in groups.items()}


def evaluate(
    data: FlightData,
    rhs: TorchXdot,
    odeint_kwargs: dict[str, Any],
    horizon: int,
    groups: dict[str, slice],
) -> PredictionError:
    """One-step and ``horizon``-step open-loop prediction error of ``rhs`` on ``data``."""
    with torch.no_grad():
        one = make_windows(data, 2, 1)
        pred1 = step(rhs, _t(one.x[:, 0]), _t(one.u[:, 0]), _t(one.dt_s[:, 0]), odeint_kwargs)
        err1 = pred1.numpy() - one.x[:, 1]
        horizon = min(horizon, len(data) - 1)
        win = make_windows(data, horizon + 1, horizon)
        pred = rollout(rhs, _t(win.x[:, 0]), _t(win.u), _t(win.dt_s), odeint_kwargs)
        errm = pred.numpy() - win.x[:, 1:]
    return PredictionError(_group_rmse(err1, groups), _group_rmse(errm, groups), horizon)


@dataclass(frozen=True)
class TrainingReport:
    """Held-out prediction error of the trained KNODE model beside the nominal model's."""

    knode: PredictionError
    nominal: PredictionError
    train_loss: tuple[float, ...]
    """Mean training loss of each epoch."""
    n_train_windows: int
    n_holdout_samples: int
    wall_time_s: float
    """Training time (information only: the machine is shared)."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def table(self) -> str:
        """Held-out RMSE per state group, KNODE beside nominal, as printable text."""
        lines = [
            f"{'group':<7}{'1-step KNODE':>15}{'nominal':>12}{'multi KNODE':>14}{'nominal':>12}"
        ]
        for g in self.knode.one_step:
            lines.append(
                f"{g:<7}{self.knode.one_step[g]:>15.3e}{self.nominal.one_step[g]:>12.3e}"
                f"{self.knode.multi_step[g]:>14.3e}{self.nominal.multi_step[g]:>12.3e}"
            )
        lines.append(f"(multi-step: open-loop rollouts of {self.knode.horizon} samples)")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def fit(
    net: KnodeResidual,
    rhs_of: Callable[[KnodeResidual], TorchXdot],
    x: torch.Tensor,
    u: torch.Tensor,
    dt_s: torch.Tensor,
    loss_scale: torch.Tensor,
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    odeint_kwargs: dict[str, Any],
    generator: torch.Generator,
    lr_final_fraction: float = 1.0,
) -> list[float]:
    """Adam on the windows x (B, L, n), u (B, L−1, m), dt (B, L−1); returns each epoch's loss.

    ``rhs_of(net)`` builds the right-hand side being trained (``f + d_θ``, or, online,
    ``f + d_base + cascade`` with only the newest block trainable).
    """
    # L2 on the weight matrices only: a constant residual (b2) costs nothing, so what the data
    # cannot pin down (e.g. dependence on a speed that never changed) is left out.
    weights = [p for n, p in net.named_parameters() if p.requires_grad and n.startswith("W")]
    biases = [p for n, p in net.named_parameters() if p.requires_grad and not n.startswith("W")]
    opt = torch.optim.Adam(
        [
            {"params": weights, "weight_decay": weight_decay},
            {"params": biases, "weight_decay": 0.0},
        ],
        lr=lr,
    )
    gamma = lr_final_fraction ** (1.0 / max(epochs - 1, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    rhs = rhs_of(net)
    n = x.shape[0]
    history = []
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        total = 0.0
        for start in range(0, n, batch_size):
            idx = order[start : start + batch_size]
            pred = rollout(rhs, x[idx, 0], u[idx], dt_s[idx], odeint_kwargs)
            loss = torch.mean(((pred - x[idx, 1:]) / loss_scale) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        history.append(total / n)
        sched.step()
    return history


def train_knode(
    data: FlightData,
    nominal_xdot: TorchXdot,
    config: TrainingConfig,
    layout: KnodeLayout,
    nominal: NominalParams | dict[str, Any] | None = None,
    collection: dict[str, Any] | None = None,
) -> tuple[KnodeModel, TrainingReport]:
    """Fit ``d_θ`` so that ``f + d_θ`` reproduces ``data`` (time-split train / held-out).

    ``nominal`` says what ``nominal_xdot`` is, for the model file: pass the NominalParams of
    a full-state model. It defaults to the double integrator for the ``accel`` kind and to
    ``{"kind": "unspecified"}`` for ``full`` (the file then cannot rebuild its nominal f).
    ``collection`` (JSON-able: how the data was flown) is stored in the training record.
    """
    if layout != config.layout():
        raise ValueError(f"layout {layout} differs from the config's {config.layout()}")
    if (data.state_dim, data.input_dim) != (layout.state_dim, layout.input_dim):
        raise ValueError(
            f"data has state/input sizes ({data.state_dim}, {data.input_dim}), layout {layout} "
            f"needs ({layout.state_dim}, {layout.input_dim})"
        )
    if nominal is None:
        kind = "double_integrator" if config.model_kind == "accel" else "unspecified"
        nominal = {"kind": kind}
    t_start = time.perf_counter()
    train, holdout = split_train_holdout(data, config.holdout_fraction)
    kw = SOLVERS[config.solver](config)
    groups = INPUT_GROUPS[config.model_kind] if config.normalise_by_group else None
    norm = normalisation(train, nominal_xdot, kw, config.std_floor, config.out_scale_floor, groups)
    gen = torch.Generator().manual_seed(config.seed)
    net = KnodeResidual.initialised(layout, norm["in_mean"], norm["in_std"], norm["out_scale"], gen)
    win = make_windows(train, config.window_steps + 1, config.window_stride)
    history = fit(
        net,
        lambda m: knode_rhs(nominal_xdot, m),
        _t(win.x),
        _t(win.u),
        _t(win.dt_s),
        _t(norm["loss_scale"]),
        epochs=config.epochs,
        batch_size=config.batch_size,
        lr=config.lr,
        weight_decay=config.weight_decay,
        odeint_kwargs=kw,
        generator=gen,
        lr_final_fraction=config.lr_final_fraction,
    )
    if not all(math.isfinite(v) for v in history):
        raise RuntimeError(f"KNODE training diverged (loss history ends {history[-3:]})")
    groups = STATE_GROUPS[config.model_kind]
    net.eval()
    report = TrainingReport(
        knode=evaluate(holdout, knode_rhs(nominal_xdot, net), kw, config.eval_steps, groups),
        nominal=evaluate(holdout, nominal_xdot, kw, config.eval_steps, groups),
        train_loss=tuple(history),
        n_train_windows=len(win),
        n_holdout_samples=len(holdout),
        wall_time_s=time.perf_counter() - t_start,
    )
    training = {
        "config": asdict(config),
        "data_sha256": data.content_hash(),
        "data_samples": len(data),
        "sample_period_s": data.dt_s,
        "holdout": {"knode": asdict(report.knode), "nominal": asdict(report.nominal)},
        "final_train_loss": history[-1],
        "collection": collection or {},
    }
    model = KnodeModel(layout, net.theta(), nominal, training, config.model_kind)
    return model, report
