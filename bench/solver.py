"""``groundstation bench solver``: the same closed-loop flight per model and MPC back-end.

A 15 s Case 2 circle (3 m, 1 m/s) for each model (nominal, KNODE-32, KNODE-32 + L1 Int) and
each back-end (IPOPT reference; real-time iteration, Gauss–Newton with one QP per step; SQP
with the exact Lagrangian Hessian and two QPs per step), all in one invocation so the ratios
are side by side on the same machine state.
"""

from __future__ import annotations

import json
import time

import numpy as np

MODELS = {
    "nominal": "mpc",
    "knode32": "knode_mpc",
    "knode32+l1": "l1_knode_mpc_int",
}
BACKENDS = {"ipopt": "full_ipopt", "rti": "full_rti", "sqp": "full_sqp"}


def fly(ctrl, scenario: str, trajectory: str, duration_s: float):
    """One closed-loop flight of ``ctrl`` on the simulated Crazyflie (a ``FlightResult``)."""
    from firmware_sim.params import load_vehicle
    from firmware_sim.scenario import load_scenario
    from groundstation.experiments.closed_loop import run_flight
    from groundstation.reference import load_trajectory

    return run_flight(
        ctrl,
        load_vehicle("crazyflie_sim"),
        load_scenario(scenario),
        load_trajectory(trajectory),
        duration_s,
    )


def run(
    json_path: str | None = None,
    *,
    duration_s: float = 15.0,
    scenario: str = "case2",
    trajectory: str = "circle_3m_1mps",
    backends: tuple[str, ...] = tuple(BACKENDS),
    models: tuple[str, ...] = tuple(MODELS),
    knode_path: str | None = None,
) -> list[dict]:
    from groundstation.control.controllers import build_controller
    from groundstation.experiments.knode_sim import load_sim_knode

    knode = load_sim_knode(knode_path)
    rows = []
    for model, controller in MODELS.items():
        if model not in models:
            continue
        for backend in backends:
            ctrl = build_controller(controller, knode, mpc=BACKENDS[backend])
            t0 = time.perf_counter()
            r = fly(ctrl, scenario, trajectory, duration_s)
            wall = time.perf_counter() - t0
            st = 1e3 * r.solve_time_s
            qp = getattr(getattr(ctrl.mpc._core, "backend", None), "qp", None)
            rows.append(
                {
                    "knode": knode_path or "shipped",
                    "model": model,
                    "backend": backend,
                    "controller": controller,
                    "steps": int(st.size),
                    "median_ms": float(np.median(st)),
                    "p90_ms": float(np.percentile(st, 90)),
                    "p99_ms": float(np.percentile(st, 99)),
                    "max_ms": float(st.max()),
                    "qp_iterations": getattr(ctrl.mpc, "last_qp_iterations", None),
                    "fallbacks": r.fallbacks,
                    # steps whose Lagrangian Hessian was projected to keep the QP convex
                    "hessian_projections": getattr(qp, "n_projected", None),
                    "rmse_m": r.metrics.rmse_m,
                    "diverged": r.diverged,
                    "flight_wall_s": wall,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    by = {(r["model"], r["backend"]): r for r in rows}
    for model in MODELS:
        for fast in ("rti", "sqp"):
            if (model, "ipopt") in by and (model, fast) in by:
                ipopt, row = by[(model, "ipopt")], by[(model, fast)]
                row["speedup_vs_ipopt_median"] = ipopt["median_ms"] / row["median_ms"]
                row["rmse_ratio_vs_ipopt"] = row["rmse_m"] / ipopt["rmse_m"]
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(rows, fh, indent=2)
    return rows


if __name__ == "__main__":
    import sys

    run(sys.argv[1] if len(sys.argv) > 1 else None)
