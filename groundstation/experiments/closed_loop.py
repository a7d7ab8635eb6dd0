"""In-process closed loop: the true plant at 2 ms, a controller at its own period.

Deterministic for a given seed: there are no threads or clocks in the loop (an online learner
runs synchronously in simulated time here). Returns a typed time series and the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.airframe import VehicleParams
from firmware_sim.scenario import Scenario
from groundstation.control.loop import Controller
from groundstation.experiments.compiled_plant import CompiledPlant
from groundstation.metrics import TrackingMetrics, tracking_metrics
from groundstation.reference import Trajectory, flat_to_state, sample_flat
from quadcommon.state import POS

__all__ = [
    "DIVERGENCE_LIMIT_M",
    "FlightResult",
    "run_flight",
]

#: A flight whose position error exceeds this is stopped and marked diverged.
DIVERGENCE_LIMIT_M = 10.0


@dataclass(frozen=True)
class FlightResult:
    """Time series at the control instants ``t_s`` (K samples) and the flight's metrics."""

    t_s: np.ndarray
    """Control instants, s (K,)."""
    x: np.ndarray
    """True state at each control instant (K, 13)."""
    p_ref_m: np.ndarray
    """Reference position, world ENU m (K, 3)."""
    u: np.ndarray
    """Command applied from each instant on [η N, τ N·m] (K, 4)."""
    sigma_hat: np.ndarray
    """L1 estimates σ̂ (K, 6); zeros for controllers without L1."""
    u_l1: np.ndarray
    """L1 control signal (K, 4)."""
    true_force_world_N: np.ndarray
    """The scenario's disturbance force at each instant, world (K, 3), payload excluded."""
    true_moment_body_Nm: np.ndarray
    """The scenario's disturbance moment at each instant, body (K, 3)."""
    solve_time_s: np.ndarray
    """MPC solve time per step, s (K,)."""
    fallbacks: int
    """Steps whose command came from a fallback rather than a fresh solution."""
    diverged: bool
    metrics: TrackingMetrics


def run_flight(
    controller: Controller,
    vehicle: VehicleParams,
    scenario: Scenario | None,
    trajectory: Trajectory,
    duration_s: float,
    *,
    plant_dt_s: float = 0.002,
    x0: np.ndarray | None = None,
) -> FlightResult:
    """Fly ``trajectory`` for ``duration_s`` and return what happened.

    The vehicle starts at the reference state at t = 0 (hover at the start point) unless
    ``x0`` is given.
    """
    ratio = controller.period_s / plant_dt_s
    substeps = round(ratio)
    if substeps < 1 or abs(ratio - substeps) > 1e-9:
        raise ValueError(
            f"control period {controller.period_s} s is not a multiple of the plant step "
            f"{plant_dt_s} s"
        )
    plant = CompiledPlant(vehicle, scenario, dt_s=plant_dt_s)  # bit for bit the Python plant
    if x0 is None:
        x0, _ = flat_to_state(trajectory.flat(0.0), vehicle.mass_kg, vehicle.inertia)
    plant.reset(np.asarray(x0, dtype=float), 0.0)
    controller.reset()

    n_steps = round(duration_s / controller.period_s)
    # The reference positions at every control instant in one evaluation (the same k·T).
    times_s = np.arange(n_steps) * controller.period_s
    p_refs = sample_flat(trajectory, times_s).position_m if n_steps > 0 else np.empty((0, 3))
    rows: dict[str, list] = {k: [] for k in ("t", "x", "pr", "u", "s", "ul1", "f", "m", "st")}
    fallbacks = 0
    diverged = False
    for k in range(n_steps):
        t = k * controller.period_s
        x = plant.x
        p_ref = p_refs[k]
        if not np.all(np.isfinite(x)) or np.linalg.norm(x[POS] - p_ref) > DIVERGENCE_LIMIT_M:
            diverged = True
            break
        out = controller.update(t, x, trajectory)
        wrench = plant.disturbance_wrench()
        rows["t"].append(t)
        rows["x"].append(x)
        rows["pr"].append(p_ref)
        rows["u"].append(out.u)
        rows["s"].append(out.sigma_hat)
        rows["ul1"].append(out.u_l1)
        rows["f"].append(wrench.force_world_N)
        rows["m"].append(wrench.moment_body_Nm)
        rows["st"].append(out.solve_time_s)
        fallbacks += out.fallback != "none"
        for _ in range(substeps):
            plant.step(out.u)

    arr = {k: np.array(v) for k, v in rows.items()}
    if len(arr["t"]) == 0:
        raise RuntimeError("the flight ended before its first control step")
    metrics = tracking_metrics(arr["x"][:, POS], arr["pr"])
    return FlightResult(
        t_s=arr["t"],
        x=arr["x"],
        p_ref_m=arr["pr"],
        u=arr["u"],
        sigma_hat=arr["s"],
        u_l1=arr["ul1"],
        true_force_world_N=arr["f"],
        true_moment_body_Nm=arr["m"],
        solve_time_s=arr["st"],
        fallbacks=int(fallbacks),
        diverged=diverged,
        metrics=metrics,
    )
