"""The station model's card: validation and physics checks, written beside the model.

``<model>.card.json`` (the summary, also stored in the model file's training record) and
``<model>.card.png`` (prediction against measurement on the validation flight, and slices
of the vertical residual). The checks (docs/learning.md, "Ground-station model"):

- **Held-out 1 s prediction.** Open-loop rollouts of 1 s (the MPC's horizon) on the
  validation flight, a different flight from the training ones: the KNODE's velocity RMSE
  beside the nominal double integrator's (both with the setpoint as the MPC feeds it, and
  the KNODE also with the lagged setpoint it was trained with).
- **Physics of the vertical residual.** The emulator's firmware believes 32 g, the vehicle
  weighs 34 g, so ``v̇ = (m_fw/m_true)(a + g e3) − g e3`` and ``d_v = (m_fw/m_true − 1)
  (a + g e3)``: slope ``∂d_z/∂a_z = −0.059``, ``d_z(a_z = 0) = −0.58 m/s²``. The check is the
  largest ``|∂d_z/∂a_z|`` over ``a_z ∈ [−1.5, 1.5] m/s²`` at points along the 1 m circle, at
  hover and at 0.4 m/s (bound 0.5).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from firmware_sim.state import GRAVITY_MPS2
from groundstation.learning.dataset import FlightData
from groundstation.learning.train import SOLVERS, TrainingConfig, knode_rhs, rollout
from groundstation.models.knode import KnodeModel, NumpyResidual, double_integrator_xdot
from groundstation.station.training import LagModel, StationTrainingReport, lagged_flight

__all__ = [
    "FIRMWARE_MASS_KG",
    "SLOPE_BOUND",
    "TRUE_MASS_KG",
    "StationModelCard",
    "physics_slices",
    "station_model_card",
]

FIRMWARE_MASS_KG, TRUE_MASS_KG = 0.032, 0.034
"""configs/firmware/crazyflie.toml and configs/vehicles/crazyflie_hil.toml."""
SLOPE_BOUND = 0.5
"""Largest allowed |∂d_z/∂a_z| (the physics: |m_fw/m_true − 1| = 0.059)."""
A_Z_RANGE_MPS2 = (-1.5, 1.5)


def _circle_points(speed_mps: float, n_phase: int, radius_m: float = 1.0, height_m: float = 1.0):
    """States [p, v] (n, 6) and the centripetal acceleration (n, 3) along the circle."""
    phi = 2.0 * math.pi * np.arange(n_phase) / n_phase
    c, s = np.cos(phi), np.sin(phi)
    p = np.column_stack([radius_m * c, radius_m * s, np.full(n_phase, height_m)])
    v = speed_mps * np.column_stack([-s, c, np.zeros(n_phase)])
    a = -(speed_mps**2 / radius_m) * np.column_stack([c, s, np.zeros(n_phase)])
    return np.hstack([p, v]), a


def physics_slices(
    model: KnodeModel,
    speeds_mps: tuple[float, ...] = (0.0, 0.4),
    n_phase: int = 12,
    n_a: int = 121,
    h_mps2: float = 1e-4,
) -> dict[str, Any]:
    """``d_z(a_z)`` and ``∂d_z/∂a_z`` (central differences) on the grid of the module
    docstring; the largest |slope| per speed and overall."""
    res = NumpyResidual(model.layout, model.theta)
    a_z = np.linspace(*A_Z_RANGE_MPS2, n_a)
    out: dict[str, Any] = {"a_z_mps2": a_z.tolist(), "speeds": {}}
    worst = 0.0
    for speed in speeds_mps:
        x, a_c = _circle_points(speed, n_phase)
        X = np.repeat(x[:, None, :], n_a, axis=1)  # (phase, a, 6)
        A = np.repeat(a_c[:, None, :], n_a, axis=1)
        A[..., 2] = a_z[None, :]
        dz = res(X, A)[..., 5]
        up, dn = A.copy(), A.copy()
        up[..., 2] += h_mps2
        dn[..., 2] -= h_mps2
        slope = (res(X, up)[..., 5] - res(X, dn)[..., 5]) / (2 * h_mps2)
        dx_slope = None
        upx, dnx = A.copy(), A.copy()
        upx[..., 0] += h_mps2
        dnx[..., 0] -= h_mps2
        dx_slope = (res(X, upx)[..., 3] - res(X, dnx)[..., 3]) / (2 * h_mps2)
        i0 = int(np.argmin(np.abs(a_z)))
        out["speeds"][f"{speed:g}"] = {
            "max_abs_slope": float(np.max(np.abs(slope))),
            "mean_slope": float(np.mean(slope)),
            "d_z_at_a_z_0_mps2": float(np.mean(dz[:, i0])),
            "mean_dx_dax": float(np.mean(dx_slope)),
            "d_z_mean_mps2": np.mean(dz, axis=0).tolist(),
        }
        worst = max(worst, float(np.max(np.abs(slope))))
    k = FIRMWARE_MASS_KG / TRUE_MASS_KG - 1.0
    out["max_abs_slope"] = worst
    out["physics_slope"] = k
    out["physics_d_z_at_hover_mps2"] = k * GRAVITY_MPS2
    out["bound"] = SLOPE_BOUND
    out["ok"] = worst <= SLOPE_BOUND
    return out


@dataclass(frozen=True)
class StationModelCard:
    summary: dict[str, Any]
    """JSON-able: validation errors, physics checks, lag, data hashes."""
    figure: dict[str, Any]
    """What the PNG plots (arrays)."""

    @staticmethod
    def paths(model_path: str | Path) -> tuple[Path, Path]:
        p = Path(model_path)
        return p.with_suffix(".card.json"), p.with_suffix(".card.png")

    def text(self) -> str:
        s = self.summary
        v = s["validation_1s"]
        ph = s["physics"]
        lines = [
            "model card",
            f"  validation flight   {s['validation_flight']}",
            f"  1 s v RMSE          KNODE {v['knode_mps']:.4f} m/s, nominal {v['nominal_mps']:.4f}"
            f" m/s: ratio {v['ratio']:.3f} (must be <= 0.5)",
            f"  1 s p RMSE          KNODE {v['knode_p_m']:.4f} m, nominal {v['nominal_p_m']:.4f} m",
            f"  max |dd_z/da_z|     {ph['max_abs_slope']:.3f} over a_z in [-1.5, 1.5] on the 1 m "
            f"circle at 0 and 0.4 m/s (physics {ph['physics_slope']:.3f}, bound {ph['bound']})",
        ]
        for speed, body in ph["speeds"].items():
            lines.append(
                f"  at {speed} m/s           d_z(a_z=0) {body['d_z_at_a_z_0_mps2']:+.3f} m/s^2 "
                f"(physics {ph['physics_d_z_at_hover_mps2']:+.3f}), mean dd_z/da_z "
                f"{body['mean_slope']:+.3f}, mean dd_x/da_x {body['mean_dx_dax']:+.3f}"
            )
        lag = s.get("lag")
        if lag:
            h, z = lag["horizontal"], lag["vertical"]
            lines.append(
                f"  lag                 horizontal tau {1e3 * h['tau_s']:.0f} ms + delay "
                f"{1e3 * h['delay_s']:.0f} ms (gain {h['gain']:.3f}); vertical tau "
                f"{1e3 * z['tau_s']:.0f} ms + delay {1e3 * z['delay_s']:.0f} ms "
                f"(gain {z['gain']:.3f})"
            )
        lines.append(f"  checks              {'PASS' if s['ok'] else 'FAIL'}")
        return "\n".join(lines)

    def write(self, model_path: str | Path) -> tuple[Path, Path]:
        json_path, png_path = self.paths(model_path)
        json_path.write_text(json.dumps(self.summary, indent=1, allow_nan=False) + "\n")
        self._plot(png_path)
        return json_path, png_path

    def _plot(self, path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        f = self.figure
        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        t = np.asarray(f["t_s"])
        for ax, i, name in ((axes[0], 0, "v_x"), (axes[1], 2, "v_z")):
            ax.plot(t, np.asarray(f["measured"])[:, i], "k", lw=1.2, label="measured")
            ax.plot(t, np.asarray(f["knode"])[:, i], "C0", lw=1, label="KNODE")
            ax.plot(t, np.asarray(f["nominal"])[:, i], "C3", lw=1, label="nominal")
            ax.set_xlabel("t [s] (1 s open-loop rollouts, restarted each second)")
            ax.set_ylabel(f"{name} [m/s]")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        ph = self.summary["physics"]
        a_z = np.asarray(f["a_z_mps2"])
        for speed, body in f["slices"].items():
            axes[2].plot(a_z, body, label=f"KNODE, {speed} m/s on the 1 m circle")
        axes[2].plot(
            a_z, ph["physics_slope"] * (a_z + GRAVITY_MPS2), "k--", lw=1, label="(m_fw/m - 1)(a_z+g)"
        )
        axes[2].set_xlabel("a_z [m/s^2]")
        axes[2].set_ylabel("d_z [m/s^2]")
        axes[2].grid(alpha=0.3)
        axes[2].legend(fontsize=8)
        fig.suptitle(
            f"validation: {self.summary['validation_flight']}; "
            f"max |dd_z/da_z| {ph['max_abs_slope']:.3f}"
        )
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


def _stitched_rollouts(
    data: FlightData, rhs, kw: dict[str, Any], horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop predictions restarted from the measured state every ``horizon`` samples."""
    n = (len(data) - 1) // horizon
    x = torch.tensor(data.x[: n * horizon + 1 : horizon][:n], dtype=torch.float64)
    idx = np.arange(n)[:, None] * horizon + np.arange(horizon)[None, :]
    u = torch.tensor(data.u[idx], dtype=torch.float64)
    dt = torch.tensor(np.diff(data.t_s)[idx], dtype=torch.float64)
    with torch.no_grad():
        pred = rollout(rhs, x, u, dt, kw).numpy().reshape(n * horizon, -1)
    t = data.t_s[1 : n * horizon + 1] - data.t_s[0]
    return t, pred


def station_model_card(
    model: KnodeModel,
    report: StationTrainingReport,
    lag: LagModel | None,
    validation: FlightData,
) -> StationModelCard:
    """The card of a model trained by :func:`~groundstation.station.training.train_gs_knode`."""
    training = model.training
    cfg = TrainingConfig(**training["config"])
    kw = SOLVERS[cfg.solver](cfg)
    horizon = report.knode.horizon
    net = model.residual()
    net.eval()
    val_l = lagged_flight(validation, lag)
    t, knode = _stitched_rollouts(val_l, knode_rhs(double_integrator_xdot, net), kw, horizon)
    val_raw = validation.slice(len(validation) - len(val_l), len(validation))
    _, nominal = _stitched_rollouts(val_raw, double_integrator_xdot, kw, horizon)
    measured = val_l.x[1 : len(t) + 1]
    physics = physics_slices(model)
    e_k = report.knode_raw_input.multi_step
    e_n = report.nominal.multi_step
    ratio = e_k["v"] / e_n["v"]
    summary = {
        "validation_flight": training.get("collection", {}).get("validation", {}).get("file")
        or training.get("collection", {}).get("validation", {}).get("run_id", "?"),
        "train_flights": [
            m.get("file") or m.get("run_id") for m in training.get("collection", {}).get("train", [])
        ],
        "data_sha256": training.get("data_sha256"),
        "validation_1s": {
            "horizon_samples": horizon,
            "knode_mps": e_k["v"],
            "knode_p_m": e_k["p"],
            "knode_lagged_input_mps": report.knode.multi_step["v"],
            "nominal_mps": e_n["v"],
            "nominal_p_m": e_n["p"],
            "nominal_lagged_input_mps": report.nominal_lagged.multi_step["v"],
            "ratio": ratio,
        },
        "physics": {k: v for k, v in physics.items() if k != "a_z_mps2"},
        "lag": None if lag is None else lag.as_dict(),
        "best_epoch": report.best_epoch,
        "epochs_run": report.epochs_run,
        "ok": bool(physics["ok"] and ratio <= 0.5),
    }
    for body in summary["physics"]["speeds"].values():
        body.pop("d_z_mean_mps2")
    figure = {
        "t_s": t,
        "measured": measured[:, 3:6],
        "knode": knode[:, 3:6],
        "nominal": nominal[:, 3:6],
        "a_z_mps2": physics["a_z_mps2"],
        "slices": {s: b["d_z_mean_mps2"] for s, b in physics["speeds"].items()},
    }
    return StationModelCard(summary, figure)
