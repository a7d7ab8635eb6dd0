"""Tracking of the fast back-ends against IPOPT over several flights, not one.

    python -m bench.solver_flights [--controller l1_knode_mpc_int] [--jobs 2] [--json FILE]

One flight's position RMSE is sensitive to tiny differences in the MPC's answers: IPOPT's own
RMSE on the 15 s Case 2 circle moves by several per cent between ``ipopt_tol`` 1e-6, 1e-8
and 1e-10. So the back-ends are compared here on a set of flights (Cases 2 and 3, circles
and lemniscates of the paper's grid, 15 s each) by the mean of their per-flight RMSE ratios
to IPOPT. Every flight has a large MPC budget (60 s), so no back-end falls back and the
result does not depend on the machine's load; solve times are not measured here (see
``groundstation bench solver``). Each IPOPT flight with the KNODE-32 takes about 6 min, so
the default set (8 flights × 3 back-ends) takes about 30 min with two jobs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import numpy as np

BACKENDS = {"ipopt": "full_ipopt", "rti": "full_rti", "sqp": "full_sqp"}
SCENARIOS = ("case2", "case3")
TRAJECTORIES = (
    "circle_3m_1mps",
    "lemniscate_3m_1mps",
    "circle_6m_1p5mps",
    "lemniscate_6m_1p5mps",
)


def fly_backend(
    controller: str, backend: str, scenario: str, trajectory: str, duration_s: float
) -> dict:
    from bench.solver import fly
    from groundstation.control.controllers import build_controller
    from groundstation.experiments.knode_sim import load_sim_knode

    ctrl = build_controller(
        controller, load_sim_knode(None), mpc=BACKENDS[backend], mpc_budget_s=60.0
    )
    r = fly(ctrl, scenario, trajectory, duration_s)
    return {
        "controller": controller,
        "backend": backend,
        "scenario": scenario,
        "trajectory": trajectory,
        "rmse_m": r.metrics.rmse_m,
        "fallbacks": r.fallbacks,
        "diverged": r.diverged,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="l1_knode_mpc_int")
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="write the rows and the summary here")
    args = ap.parse_args()
    tasks = [
        (args.controller, b, s, t, args.duration)
        for s in SCENARIOS
        for t in TRAJECTORIES
        for b in BACKENDS
    ]
    with ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn")) as pool:
        rows = []
        for row in pool.map(fly_backend, *zip(*tasks, strict=True)):
            rows.append(row)
            print(json.dumps(row), flush=True)
    ref = {(r["scenario"], r["trajectory"]): r["rmse_m"] for r in rows if r["backend"] == "ipopt"}
    summary = {}
    for backend in BACKENDS:
        ratios = [
            r["rmse_m"] / ref[(r["scenario"], r["trajectory"])]
            for r in rows
            if r["backend"] == backend
        ]
        summary[backend] = {
            "mean_rmse_ratio_vs_ipopt": float(np.mean(ratios)),
            "min_ratio": float(np.min(ratios)),
            "max_ratio": float(np.max(ratios)),
            "flights": len(ratios),
        }
        print(
            f"{backend:6s} RMSE / IPOPT's: mean {np.mean(ratios):.3f}"
            f" (min {np.min(ratios):.3f}, max {np.max(ratios):.3f}) over {len(ratios)} flights"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "summary": summary}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
