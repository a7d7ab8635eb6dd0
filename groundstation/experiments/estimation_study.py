"""The paper's uncertainty-estimation test (Fig. 2).

Case 2's roll moment ``d_Mx`` and side force ``d_Fy`` are applied *separately*, and the L1
estimates are compared with the truth: ``σ̂_τx`` against ``d_Mx`` and ``σ̂_um,y`` against
``d_Fy`` (body y).

The comparison is made in the units the estimator actually identifies, accelerations: the
adaptation law returns ``σ̂`` such that ``G σ̂`` is the residual acceleration (eq. 11), and
``G`` holds the *nominal* mass (0.03 kg) while the plant's true mass is 0.04 kg. So a side
force ``F`` is estimated as ``σ̂ = (m_nominal / m_true) F``, 25 % low in newtons but exact in
m/s². We score ``RMSE(G σ̂ − a_d) / RMS(a_d)`` with ``a_d = d / m_true`` (or ``d / J_xx``)
after the first second, and report the raw force comparison beside it.

Two estimators are flown: the L1 module on the nominal model (L1-MPC) and the L1 module whose
predictor includes the learned residual ``d_θ,z`` (L1-KNODE-MPC-Int). In the second the
estimate also absorbs the residual's own errors off its training data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_sim.airframe import load_vehicle
from firmware_sim.scenario import load_scenario
from groundstation.control.controllers import build_controller, load_controller_config, load_nominal
from groundstation.control.lockstep import LOCKSTEP_BUDGET_S
from groundstation.experiments.closed_loop import FlightResult, run_flight
from groundstation.models.knode import KnodeModel
from groundstation.reference import load_trajectory
from quadcommon.rotation import quat_to_rotmat

__all__ = ["ESTIMATORS", "EstimationCase", "estimation_cases", "run_estimation_study"]

#: Index of each estimated channel in σ̂ = [η, τx, τy, τz, F_bx, F_by].
SIGMA_TAU_X, SIGMA_F_BODY_Y = 1, 5
#: Controllers whose L1 module is scored: without and with the learned residual.
ESTIMATORS = ("l1_mpc", "l1_knode_mpc_int")


@dataclass(frozen=True)
class EstimationCase:
    name: str
    scenario: str
    sigma_index: int
    label: str
    unit: str
    accel_unit: str


def estimation_cases() -> list[EstimationCase]:
    return [
        EstimationCase(
            "roll_moment", "case2_roll_only", SIGMA_TAU_X, "roll moment d_Mx", "N·m", "rad/s²"
        ),
        EstimationCase(
            "side_force", "case2_side_force_only", SIGMA_F_BODY_Y, "side force d_Fy", "N", "m/s²"
        ),
    ]


def true_channel(result: FlightResult, case: EstimationCase) -> np.ndarray:
    """The disturbance in σ̂'s own coordinates: body moment x [N·m] or body-y force [N]."""
    if case.sigma_index == SIGMA_TAU_X:
        return result.true_moment_body_Nm[:, 0]
    forces_body = [
        quat_to_rotmat(x[6:10]).T @ f
        for x, f in zip(result.x, result.true_force_world_N, strict=True)
    ]
    return np.array(forces_body)[:, 1]


def normalised_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((estimate - truth) ** 2)) / np.sqrt(np.mean(truth**2)))


def _scales(case: EstimationCase, nominal, vehicle) -> tuple[float, float]:
    """Divisors that turn σ̂ (nominal model) and d (truth) into accelerations."""
    if case.sigma_index == SIGMA_TAU_X:
        return nominal.inertia_diag_kgm2[0], float(vehicle.inertia[0, 0])
    return nominal.mass_kg, vehicle.mass_kg


def run_estimation_study(
    out_dir: str | Path,
    knode: KnodeModel,
    *,
    estimators: tuple[str, ...] = ESTIMATORS,
    trajectory: str = "circle_3m_1mps",
    duration_s: float = 15.0,
    skip_s: float = 1.0,
) -> dict:
    """Fly both cases with each estimator; write ``estimation.png`` and ``estimation.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vehicle = load_vehicle("crazyflie_sim")
    traj = load_trajectory(trajectory)
    summary: dict = {
        "trajectory": trajectory,
        "duration_s": duration_s,
        "metric": f"RMSE(G sigma_hat - d/m_true) / RMS(d/m_true) over t >= {skip_s} s",
        "cases": {},
    }
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, case in zip(axes, estimation_cases(), strict=True):
        summary["cases"][case.name] = {"scenario": case.scenario, "estimators": {}}
        truth_plotted = False
        for k, name in enumerate(estimators):
            cfg = load_controller_config(name)
            nominal = load_nominal(cfg.nominal)
            ctrl = build_controller(cfg, knode, mpc_budget_s=LOCKSTEP_BUDGET_S)
            try:
                r = run_flight(ctrl, vehicle, load_scenario(case.scenario), traj, duration_s)
            finally:
                ctrl.close()
            s_est, s_true = _scales(case, nominal, vehicle)
            truth, est = true_channel(r, case), r.sigma_hat[:, case.sigma_index]
            keep = r.t_s >= skip_s
            score = normalised_rmse(est[keep] / s_est, truth[keep] / s_true)
            summary["cases"][case.name]["estimators"][name] = {
                "label": cfg.label,
                "normalised_rmse": score,
                "normalised_rmse_raw_units": normalised_rmse(est[keep], truth[keep]),
                "raw_unit": case.unit,
                "position_rmse_m": r.metrics.rmse_m,
                "diverged": r.diverged,
            }
            if not truth_plotted:
                ax.plot(r.t_s, truth / s_true, "k-", lw=2, label="true")
                truth_plotted = True
            ax.plot(
                r.t_s,
                est / s_est,
                f"C{k + 1}--",
                lw=1.2,
                label=f"σ̂, {cfg.label} ({100 * score:.1f} %)",
            )
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{case.label} as acceleration [{case.accel_unit}]")
        ax.set_title(f"{case.label} ({case.scenario})")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("L1 uncertainty estimates against the truth (normalised RMSE after 1 s)")
    fig.tight_layout()
    fig.savefig(out / "estimation.png", dpi=120)
    plt.close(fig)
    (out / "estimation.json").write_text(json.dumps(summary, indent=2))
    return summary
