"""The station model's card: its checks, through the generic card writer (docs/learning.md).

The card (``<model>.card.json``, ``.card.md``, ``.card.png``, written by
:mod:`groundstation.learning.model_card`) is computed from the model file and the flights
alone, so it can be checked again without training:

- **Held-out 1 s prediction.** Open-loop rollouts of 1 s (the MPC's horizon) on the
  validation flight, a different flight from the training ones, fed the setpoints as the MPC
  feeds its model: the KNODE's RMSE beside the nominal double integrator's, per group
  (p, v); each ratio at most 0.5.
- **Physics of the vertical residual.** The emulator's firmware believes 32 g, the vehicle
  weighs 34 g, so ``v̇ = (m_fw/m_true)(a + g e3) − g e3``, i.e. ``d_v = (m_fw/m_true − 1)
  (a + g e3)``: slope ``∂d_z/∂a_z = −0.059``, ``d_z(a_z = 0) = −0.58 m/s²``. Checked: the
  largest ``|∂d_z/∂a_z|`` over ``a_z ∈ [−1.5, 1.5] m/s²`` at points along the 1 m circle, at
  hover and at 0.4 m/s (at most 0.5), and ``d_z`` there at ``a_z = 0`` (within 0.15 of the
  truth).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.learning.dataset import FlightData
from groundstation.learning.model_card import (
    Check,
    ResidualSlice,
    card_document,
    card_paths,
    heldout_checks,
    plot_card,
    write_card,
)
from groundstation.learning.train import (
    SOLVERS,
    STATE_GROUPS,
    TrainingConfig,
    TrainingReport,
    evaluate,
    horizon_samples,
    knode_rhs,
)
from groundstation.models.knode import KnodeModel, NumpyResidual, double_integrator_xdot
from groundstation.station.training import LagModel, lagged_flight
from quadcommon.config import parse_config
from quadcommon.state import GRAVITY_MPS2

__all__ = [
    "FIRMWARE_MASS_KG",
    "SLOPE_BOUND",
    "TRUE_MASS_KG",
    "physics_slices",
    "station_card_document",
    "write_station_card",
]

FIRMWARE_MASS_KG, TRUE_MASS_KG = 0.032, 0.034
"""configs/firmware/crazyflie.toml and configs/vehicles/crazyflie_hil.toml."""
SLOPE_BOUND = 0.5
"""Largest allowed |∂d_z/∂a_z| (the physics: |m_fw/m_true − 1| = 0.059)."""
HOVER_TOLERANCE_MPS2 = 0.15
"""Allowed distance of d_z(a_z = 0) from the mass residual (m_fw/m_true − 1) g."""
A_Z_RANGE_MPS2 = (-1.5, 1.5)
SPEEDS_MPS = (0.0, 0.4)


def _circle_points(speed_mps: float, n_phase: int, radius_m: float = 1.0, height_m: float = 1.0):
    """States [p, v] (n, 6) and the centripetal acceleration (n, 3) along the circle."""
    phi = 2.0 * math.pi * np.arange(n_phase) / n_phase
    c, s = np.cos(phi), np.sin(phi)
    p = np.column_stack([radius_m * c, radius_m * s, np.full(n_phase, height_m)])
    v = speed_mps * np.column_stack([-s, c, np.zeros(n_phase)])
    a = -(speed_mps**2 / radius_m) * np.column_stack([c, s, np.zeros(n_phase)])
    return np.hstack([p, v]), a


def physics_slices(
    model: KnodeModel, n_phase: int = 12, n_a: int = 121, h_mps2: float = 1e-4
) -> dict[str, Any]:
    """``∂d_z/∂a_z`` (central differences) and ``d_z(a_z = 0)`` on the grid of the module
    docstring, per speed, with the largest |slope| overall."""
    res = NumpyResidual(model.layout, model.theta)
    a_z = np.linspace(*A_Z_RANGE_MPS2, n_a)
    speeds: dict[str, Any] = {}
    for speed in SPEEDS_MPS:
        x, a_c = _circle_points(speed, n_phase)
        X = np.repeat(x[:, None, :], n_a, axis=1)  # (phase, a_z, 6)
        A = np.repeat(a_c[:, None, :], n_a, axis=1)
        A[..., 2] = a_z[None, :]
        up, dn = A.copy(), A.copy()
        up[..., 2] += h_mps2
        dn[..., 2] -= h_mps2
        slope = (res(X, up)[..., 5] - res(X, dn)[..., 5]) / (2 * h_mps2)
        at_zero = A[:, :1].copy()
        at_zero[..., 2] = 0.0
        speeds[f"{speed:g}"] = {
            "max_abs_slope": float(np.max(np.abs(slope))),
            "mean_slope": float(np.mean(slope)),
            "d_z_at_a_z_0_mps2": float(np.mean(res(X[:, :1], at_zero)[..., 5])),
        }
    k = FIRMWARE_MASS_KG / TRUE_MASS_KG - 1.0
    return {
        "speeds": speeds,
        "max_abs_slope": max(b["max_abs_slope"] for b in speeds.values()),
        "physics_slope": k,
        "physics_d_z_at_a_z_0_mps2": k * GRAVITY_MPS2,
    }


def _physics_checks(phys: dict[str, Any]) -> list[Check]:
    checks = [
        Check.at_most(
            "max_abs_dd_z_da_z",
            phys["max_abs_slope"],
            SLOPE_BOUND,
            "1",
            "largest |∂d_z/∂a_z| over a_z in [-1.5, 1.5] m/s² along the 1 m circle at hover and "
            f"at 0.4 m/s (physics m_fw/m_true - 1 = {phys['physics_slope']:.3f})",
        )
    ]
    for speed, body in phys["speeds"].items():
        checks.append(
            Check.near(
                f"d_z_at_a_z_0_{speed}mps",
                body["d_z_at_a_z_0_mps2"],
                phys["physics_d_z_at_a_z_0_mps2"],
                HOVER_TOLERANCE_MPS2,
                "m/s²",
                f"vertical residual at a_z = 0 on the 1 m circle at {speed} m/s: the mass "
                "residual (m_fw/m_true - 1) g",
            )
        )
    return checks


def _slices(phys: dict[str, Any]) -> list[ResidualSlice]:
    values = np.linspace(*A_Z_RANGE_MPS2, 61)
    out = []
    for speed in SPEEDS_MPS:
        x, a_c = _circle_points(speed, 1)
        out.append(
            ResidualSlice(
                name=f"d_z vs a_z on the 1 m circle at {speed:g} m/s",
                x=x[0],
                u=a_c[0],
                input_index=8,
                values=values,
                output_index=5,
                input_label="a_z (m/s²)",
                output_label="d_z (m/s²)",
                truth=phys["physics_slope"] * (values + GRAVITY_MPS2),
            )
        )
    return out


def _concatenated(flights: list[FlightData]) -> FlightData:
    """The flights back to back on one time grid (for the card's data record only)."""
    dt = flights[0].dt_s
    x = np.concatenate([f.x for f in flights])
    u = np.concatenate([f.u for f in flights])
    return FlightData(dt * np.arange(len(x)), x, u)


def station_card_document(
    model: KnodeModel,
    lag: LagModel | None,
    validation: FlightData,
    *,
    train: list[FlightData],
    model_file: str,
    command: str,
    date_utc: str | None = None,
) -> dict[str, Any]:
    """The card of a station model (module docstring), from the model and the flights."""
    training = model.training
    cfg = parse_config(training["config"], TrainingConfig, "the model's training record")
    kw = SOLVERS[cfg.solver](cfg)
    horizon = horizon_samples(validation, cfg.eval_horizon_s)
    groups = STATE_GROUPS["accel"]
    n_lag = len(validation) - len(lagged_flight(validation, lag))
    val = validation.slice(n_lag, len(validation))  # the samples the training validated on
    net = model.residual()
    net.eval()
    losses = tuple(training["train_loss"])
    nominal_v = training["nominal_validation_v_rmse_mps"]
    report = TrainingReport(
        knode=evaluate(val, knode_rhs(double_integrator_xdot, net), kw, horizon, groups),
        nominal=evaluate(val, double_integrator_xdot, kw, horizon, groups),
        train_loss=losses,
        n_train_windows=int(training["n_train_windows"]),
        n_holdout_samples=len(val),
        wall_time_s=0.0,
        validation_ratio=tuple(v / nominal_v for v in training["validation_v_rmse_mps"]),
        best_epoch=int(training["best_epoch"]) - 1,  # index into train_loss
        validation_source="separate flight",
    )
    phys = physics_slices(model)
    coll = training.get("collection", {})
    names = [m.get("file") or m.get("run_id", "?") for m in coll.get("train", [])]
    val_name = coll.get("validation", {}).get("file") or coll.get("validation", {}).get("run_id")
    notes = [
        "Prediction: the setpoint as the MPC feeds its model; the model was trained with each "
        "increment paired with the lagged setpoint (training record 'lag').",
    ]
    if lag is not None:
        h, z = lag.horizontal, lag.vertical
        notes.append(
            f"Identified lag on the training flights: horizontal tau {1e3 * h.tau_s:.0f} ms + "
            f"delay {1e3 * h.delay_s:.0f} ms, gain {h.gain:.3f}; vertical tau "
            f"{1e3 * z.tau_s:.0f} ms + delay {1e3 * z.delay_s:.0f} ms, gain {z.gain:.3f} "
            f"(physics: gain m_fw/m_true = {FIRMWARE_MASS_KG / TRUE_MASS_KG:.3f})."
        )
    notes.append(f"Training data hashes (per flight): {training.get('data_sha256')}")
    doc = card_document(
        model,
        report,
        model_file=model_file,
        command=command,
        train=_concatenated(train),
        train_source=", ".join(names) + " (back to back)",
        validation=val,
        validation_source=str(val_name),
        physics_checks=_physics_checks(phys),
        prediction_checks=heldout_checks(report),
        notes=notes,
        date_utc=date_utc,
    )
    doc["physics"] = phys
    return doc


def write_station_card(
    model_path: str | Path,
    model: KnodeModel,
    lag: LagModel | None,
    validation: FlightData,
    *,
    train: list[FlightData],
    command: str,
) -> dict[str, Any]:
    """Write the card (JSON, Markdown, PNG) beside ``model_path``; returns the document."""
    doc = station_card_document(
        model, lag, validation, train=train, model_file=Path(model_path).name, command=command
    )
    paths = write_card(model_path, doc)
    n_lag = len(validation) - len(lagged_flight(validation, lag))
    plot_card(
        card_paths(model_path)["png"],
        model,
        validation.slice(n_lag, len(validation)),
        state_indices=[3, 4, 5],
        state_labels=["v_x (m/s)", "v_y (m/s)", "v_z (m/s)"],
        slices=_slices(doc["physics"]),
        nominal_xdot=double_integrator_xdot,
    )
    return {**doc, "_paths": {k: str(v) for k, v in paths.items()}}
