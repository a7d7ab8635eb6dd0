"""``groundstation bench plant``: plant steps per second (median of several repeats).

Cases: the bare rigid body (``nominal``), the heaviest configuration (Case 3's three sources
plus a hanging 2 g payload), the simulation study's compiled step beside the Python one
(``compiled_*``, ``python_*``: nominal and Case 3), the rotor path (``step_rotors``), and for
comparison the same Dormand–Prince step driven by a NumPy derivative (small-array maths with
J⁻¹ precomputed: what the float-arithmetic derivative of ``Plant`` replaces) and by the
validating NumPy reference ``rigid_body_xdot``. Wall-clock numbers on a shared machine
are noisy; compare ratios measured in one run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np

from firmware_sim.airframe import load_vehicle
from firmware_sim.physics.rigid_body import rigid_body_xdot
from firmware_sim.physics.rotors import allocate
from firmware_sim.plant import Plant
from firmware_sim.scenario import Scenario, load_scenario
from groundstation.experiments.compiled_plant import CompiledPlant
from quadcommon.integrators import dopri5_step
from quadcommon.rotation import omega_matrix, quat_to_rotmat
from quadcommon.state import GRAVITY_MPS2, hover_state

N_STEPS = 2000
REPEATS = 7


def _rate(step: Callable[[], None], n_steps: int, repeats: int) -> dict:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_steps):
            step()
        rates.append(n_steps / (time.perf_counter() - t0))
    return {
        "median_steps_per_s": statistics.median(rates),
        "min_steps_per_s": min(rates),
        "max_steps_per_s": max(rates),
        "median_us_per_step": 1e6 / statistics.median(rates),
    }


def run(json_path: str | None = None, n_steps: int = N_STEPS, repeats: int = REPEATS) -> dict:

    vehicle = load_vehicle("crazyflie_sim")
    x0 = hover_state((0.0, 0.0, 1.0))
    x0[3:6] = [1.0, 0.5, 0.0]  # moving, so the drag is not zero
    u = np.array([vehicle.mass_kg * GRAVITY_MPS2, 0.0, 0.0, 0.0])
    results: dict = {"n_steps": n_steps, "repeats": repeats, "dt_s": 0.002}

    plant = Plant(vehicle, Scenario.nominal())
    plant.reset(x0)
    results["nominal"] = _rate(lambda: plant.step(u), n_steps, repeats)

    case3 = load_scenario("case3")
    payload = load_scenario("payload_2g").payload
    heavy = Scenario("case3+payload_2g", disturbance=case3.disturbance, payload=payload)
    plant_heavy = Plant(vehicle, heavy)
    plant_heavy.reset(x0, t_s=18.5)  # the payload attaches at once
    assert plant_heavy.payload is not None and plant_heavy.payload.attached
    u_heavy = u * (vehicle.mass_kg + 0.002) / vehicle.mass_kg
    results["case3_payload"] = _rate(lambda: plant_heavy.step(u_heavy), n_steps, repeats)

    # The simulation study's plant: the same steps, compiled (bit for bit the Python plant).
    for name, scenario in (("nominal", Scenario.nominal()), ("case3", case3)):
        python, compiled = Plant(vehicle, scenario), CompiledPlant(vehicle, scenario)
        python.reset(x0)
        compiled.reset(x0)
        results[f"python_{name}"] = _rate(lambda p=python: p.step(u), n_steps, repeats)
        results[f"compiled_{name}"] = _rate(lambda p=compiled: p.step(u), n_steps, repeats)

    plant_rot = Plant(vehicle, Scenario.nominal())
    plant_rot.reset(x0)
    w = allocate(u, vehicle.rotor)
    results["rotors_nominal"] = _rate(lambda: plant_rot.step_rotors(w), n_steps, repeats)

    J = vehicle.inertia
    J_inv = np.linalg.inv(J)
    e3 = np.array([0.0, 0.0, 1.0])
    m = vehicle.mass_kg

    def numpy_xdot(t: float, x: np.ndarray) -> np.ndarray:
        # eq. (1) with NumPy on small arrays, J⁻¹ precomputed: what the float code replaces
        w = x[10:13]
        vdot = quat_to_rotmat(x[6:10])[:, 2] * (u[0] / m) - GRAVITY_MPS2 * e3
        wdot = J_inv @ (u[1:4] - np.cross(w, J @ w))
        return np.concatenate([x[3:6], vdot, 0.5 * omega_matrix(w) @ x[6:10], wdot])

    def run_numpy(xdot: Callable) -> Callable[[], None]:
        state = {"y": x0.copy()}

        def step() -> None:
            y = dopri5_step(xdot, 0.0, state["y"], 0.002)
            y[6:10] /= np.linalg.norm(y[6:10])
            state["y"] = y

        return step

    results["numpy_derivative_nominal"] = _rate(run_numpy(numpy_xdot), n_steps // 4, repeats)
    results["numpy_reference_rigid_body_xdot"] = _rate(
        run_numpy(lambda t, x: rigid_body_xdot(x, u, m, J)), n_steps // 4, repeats
    )
    results["flight_7500_steps_s"] = {
        k: 7500.0 / results[k]["median_steps_per_s"]
        for k in ("nominal", "case3_payload", "compiled_nominal", "compiled_case3")
    }
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(results, fh, indent=2)
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="groundstation bench plant", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--json", default=None, help="also write the result to this file")
    args = ap.parse_args(argv)
    print(json.dumps(run(args.json), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
