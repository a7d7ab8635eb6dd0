"""Tracking of the fast back-ends against IPOPT over several flights, not one.

    groundstation bench solver flights [--controller l1_knode_mpc_int]
        [--backends ipopt,rti,sqp]
                                   [--reference FILE] [--jobs 2] [--json FILE]

One flight's position RMSE is sensitive to tiny differences in the MPC's answers: IPOPT's own
RMSE on the 15 s Case 2 circle moves by several per cent between ``ipopt_tol`` 1e-6, 1e-8
and 1e-10, and a change of rounding in the SQP moves single flights by ±20 %. So the
back-ends are compared here on a set of flights (Cases 2 and 3, circles and lemniscates of
the paper's grid, 15 s each) by the mean of their per-flight RMSE ratios to IPOPT. Every
flight has a large MPC budget (60 s), so no back-end falls back and the result does not
depend on the machine's load; solve times are not measured here (see ``groundstation bench
solver``). Each IPOPT flight with the KNODE-32 takes about 6 min, so the default set
(8 flights × 3 back-ends) takes about 30 min with two jobs.

``--backends`` takes ``ipopt``, ``rti``, ``sqp``, or one of them with config fields changed,
such as ``sqp:rti_iterations=3`` or ``ipopt:ipopt_tol=1e-10``
(``groundstation.bench.solver.flight.mpc_for``).
``--reference FILE`` takes the IPOPT rows from an earlier run's JSON instead of flying them
again (a few minutes instead of 30). Its flights are deterministic, so this is exact as long
as the IPOPT path, the plant and the controller have not changed since that run: the rows
record the run's git commit and the digest of the IPOPT config, and a changed config or a
missing flight is an error.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from groundstation.bench.solver.flight import BACKENDS, fly, mpc_for
from groundstation.control.controllers import build_controller
from groundstation.experiments.knode_sim import load_sim_knode
from groundstation.experiments.results import git_commit
from quadcommon.config import ConfigError, find_config

SCENARIOS = ("case2", "case3")
TRAJECTORIES = (
    "circle_3m_1mps",
    "lemniscate_3m_1mps",
    "circle_6m_1p5mps",
    "lemniscate_6m_1p5mps",
)


def config_digest(name: str) -> str:
    """SHA-256 of a named back-end's config file."""

    return hashlib.sha256(find_config(BACKENDS[name], "mpc").read_bytes()).hexdigest()


def fly_backend(
    controller: str, backend: str, scenario: str, trajectory: str, duration_s: float
) -> dict:

    ctrl = build_controller(
        controller, load_sim_knode(None), mpc=mpc_for(backend), mpc_budget_s=60.0
    )
    r = fly(ctrl, scenario, trajectory, duration_s)
    return {
        "controller": controller,
        "backend": backend,
        "scenario": scenario,
        "trajectory": trajectory,
        "duration_s": duration_s,
        "rmse_m": r.metrics.rmse_m,
        "fallbacks": r.fallbacks,
        "diverged": r.diverged,
        "mpc_config_sha256": config_digest(backend.split(":")[0]),
        "git_commit": git_commit(),
    }


def reference_rows(
    path: str,
    controller: str,
    duration_s: float,
    scenarios: tuple[str, ...] = SCENARIOS,
    trajectories: tuple[str, ...] = TRAJECTORIES,
) -> list[dict]:
    """The IPOPT rows of an earlier run, one per flight of this bench, checked."""
    rows = [r for r in json.loads(Path(path).read_text())["rows"] if r["backend"] == "ipopt"]
    digest = config_digest("ipopt")
    found = {}
    for r in rows:
        if r["controller"] != controller or r.get("duration_s", 15.0) != duration_s:
            continue
        if r.get("mpc_config_sha256", digest) != digest:
            raise SystemExit(f"{path}: its IPOPT rows were flown with another IPOPT config")
        if r["scenario"] in scenarios and r["trajectory"] in trajectories:
            found[(r["scenario"], r["trajectory"])] = r
    missing = [f"{s}/{t}" for s in scenarios for t in trajectories if (s, t) not in found]
    if missing:
        raise SystemExit(f"{path}: no IPOPT row of {controller} for {', '.join(missing)}")
    commits = sorted({r.get("git_commit", "unrecorded") for r in found.values()})
    unchecked = any("mpc_config_sha256" not in r for r in found.values())
    print(
        f"IPOPT rows from {path} (commit {', '.join(commits)})"
        + ("; some rows record no config digest, so their config was not checked" * unchecked),
        flush=True,
    )
    return list(found.values())


def check_flights(scenarios: tuple[str, ...], trajectories: tuple[str, ...]) -> None:
    """Exit with a message naming the first scenario or trajectory that does not exist."""

    if not scenarios or not trajectories:
        raise SystemExit("--scenarios and --trajectories need at least one name each")
    for kind, names in (("scenarios", scenarios), ("trajectories", trajectories)):
        for name in names:
            try:
                find_config(name, kind)
            except ConfigError as exc:
                raise SystemExit(str(exc)) from None


def summarize(rows: list[dict]) -> dict:
    """Per back-end: mean, min and max of the per-flight RMSE ratio to IPOPT's."""
    ref = {(r["scenario"], r["trajectory"]): r["rmse_m"] for r in rows if r["backend"] == "ipopt"}
    summary = {}
    for backend in dict.fromkeys(r["backend"] for r in rows):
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
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="l1_knode_mpc_int")
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument(
        "--backends",
        default=",".join(BACKENDS),
        help="ipopt, rti, sqp, or e.g. sqp:rti_iterations=3",
    )
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated")
    ap.add_argument(
        "--trajectories",
        default=",".join(TRAJECTORIES),
        help="comma-separated; another set than the default checks a choice on fresh flights",
    )
    ap.add_argument("--reference", help="take the IPOPT rows from this earlier JSON")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="write the rows and the summary here")
    args = ap.parse_args(argv)
    backends = parse_backends(args.backends)
    scenarios = tuple(s for s in args.scenarios.split(",") if s)
    trajectories = tuple(t for t in args.trajectories.split(",") if t)
    check_flights(scenarios, trajectories)
    rows = []
    if args.reference:
        rows = reference_rows(
            args.reference, args.controller, args.duration, scenarios, trajectories
        )
        backends = [b for b in backends if b != "ipopt"]
    elif "ipopt" not in backends:
        raise SystemExit("the ratios need IPOPT: include it in --backends or give --reference")
    tasks = [
        (args.controller, b, s, t, args.duration)
        for s in scenarios
        for t in trajectories
        for b in backends
    ]
    rows += fly_all(fly_backend, tasks, args.jobs)
    summary = summarize(rows)
    for backend, s in summary.items():
        print(
            f"{backend:6s} RMSE / IPOPT's: mean {s['mean_rmse_ratio_vs_ipopt']:.3f}"
            f" (min {s['min_ratio']:.3f}, max {s['max_ratio']:.3f}) over {s['flights']} flights"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "summary": summary}, fh, indent=2)
    return 0


def parse_backends(text: str) -> list[str]:
    """The comma-separated back-ends, each checked now (a typo fails before any flight)."""
    backends = [b for b in text.split(",") if b]
    for b in backends:
        try:
            mpc_for(b)
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
    return backends


def fly_all(fn, tasks: list[tuple], jobs: int) -> list[dict]:
    """``fn(*task)`` for every task in a pool of ``jobs`` spawned processes, each row printed
    as JSON as it arrives, in the tasks' order."""
    rows = []
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
        for row in pool.map(fn, *zip(*tasks, strict=True)):
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
