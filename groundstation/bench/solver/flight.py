"""``groundstation bench solver``: the same closed-loop flight per model and MPC back-end.

A 15 s Case 2 circle (3 m, 1 m/s) for each model (nominal, KNODE-32, KNODE-32 + L1 Int) and
each back-end (IPOPT reference; real-time iteration, Gauss–Newton with one QP per step; SQP
with the exact Lagrangian Hessian; variants such as ``sqp:rti_iterations=3``, see
:func:`mpc_for`), all in one invocation so the ratios are side by side on the same machine
state.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import tomllib
from pathlib import Path

import numpy as np

from firmware_sim.airframe import load_vehicle
from firmware_sim.scenario import load_scenario
from groundstation.bench.options import positive_float
from groundstation.control.controllers import build_controller
from groundstation.control.mpc import MpcConfig, load_mpc_config
from groundstation.experiments.closed_loop import run_flight
from groundstation.experiments.knode_sim import load_sim_knode
from groundstation.reference import load_trajectory
from quadcommon.config import ConfigError

MODELS = {
    "nominal": "mpc",
    "knode32": "knode_mpc",
    "knode32+l1": "l1_knode_mpc_int",
}
BACKENDS = {"ipopt": "full_ipopt", "rti": "full_rti", "sqp": "full_sqp"}


def mpc_for(backend: str):
    """The MPC config of a back-end: ``ipopt``, ``rti`` or ``sqp`` (a config name), or such a
    name with fields changed, ``NAME:field=value[:field=value…]`` (values in TOML syntax),
    e.g. ``sqp:rti_iterations=3`` or ``ipopt:ipopt_tol=1e-10``."""

    name, *changes = backend.split(":")
    if name not in BACKENDS:
        raise ValueError(
            f"unknown back-end {backend!r}: use {', '.join(BACKENDS)}, optionally with"
            " :field=value changes (e.g. sqp:rti_iterations=3)"
        )
    if not changes:
        return BACKENDS[name]
    fields = {f.name for f in dataclasses.fields(MpcConfig)}
    values = {}
    for change in changes:
        key, eq, text = change.partition("=")
        if not eq or key.strip() not in fields:
            raise ValueError(f"{backend!r}: {change!r} is not field=value of an MPC config")
        try:
            values[key.strip()] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            raise ValueError(f"{backend!r}: cannot read the value of {change!r}") from None
    try:
        return dataclasses.replace(load_mpc_config(BACKENDS[name]), **values)
    except Exception as exc:  # pydantic's validation error, naming the field
        raise ValueError(f"{backend!r}: {exc}") from None


def fly(ctrl, scenario: str, trajectory: str, duration_s: float):
    """One closed-loop flight of ``ctrl`` on the simulated Crazyflie (a ``FlightResult``)."""

    return run_flight(
        ctrl,
        load_vehicle("crazyflie_sim"),
        load_scenario(scenario),
        load_trajectory(trajectory),
        duration_s,
    )


def _record_last_u0_steps(ctrl) -> list[float]:
    """A list that fills, one entry per control step, with the first-input change of the
    step's last QP (``RtiBackend.last_u0_steps``); stays empty for other back-ends."""
    backend = getattr(ctrl.mpc._core, "backend", None)
    steps: list[float] = []
    if not hasattr(backend, "last_u0_steps"):
        return steps
    solve = backend.solve

    def recording(*args, **kwargs):
        result = solve(*args, **kwargs)
        if backend.last_u0_steps:
            steps.append(backend.last_u0_steps[-1])
        return result

    backend.solve = recording
    return steps


def _median_or_none(values: list[float], q: float = 50.0) -> float | None:
    return float(np.percentile(values, q)) if values else None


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

    knode = load_sim_knode(knode_path)
    rows = []
    for model, controller in MODELS.items():
        if model not in models:
            continue
        for backend in backends:
            ctrl = build_controller(controller, knode, mpc=mpc_for(backend))
            u0_steps = _record_last_u0_steps(ctrl)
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
                    # how far each step's last QP was from converged: its change of the first
                    # input, scaled by the inputs' half ranges (RTI and SQP only)
                    "last_qp_u0_step_median": _median_or_none(u0_steps),
                    "last_qp_u0_step_p90": _median_or_none(u0_steps, 90),
                    "rmse_m": r.metrics.rmse_m,
                    "diverged": r.diverged,
                    "flight_wall_s": wall,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    by = {(r["model"], r["backend"]): r for r in rows}
    for model in MODELS:
        for fast in backends:
            if fast != "ipopt" and (model, "ipopt") in by and (model, fast) in by:
                ipopt, row = by[(model, "ipopt")], by[(model, fast)]
                row["speedup_vs_ipopt_median"] = ipopt["median_ms"] / row["median_ms"]
                row["rmse_ratio_vs_ipopt"] = row["rmse_m"] / ipopt["rmse_m"]
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(rows, fh, indent=2)
    return rows


def _choice(flag: str, text: str, allowed) -> tuple[str, ...]:
    picked = tuple(v.strip() for v in text.split(",") if v.strip())
    unknown = [v for v in picked if v not in allowed]
    if unknown or not picked:
        raise ConfigError(f"{flag}: unknown value(s) {unknown}; choose from {list(allowed)}")
    return picked


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="groundstation bench solver flight", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    ap.add_argument("--duration", type=positive_float, default=15.0, help="flight s")
    ap.add_argument(
        "--backends",
        default="ipopt,rti,sqp",
        help="comma-separated: ipopt,rti,sqp, or one with changes, e.g. sqp:rti_iterations=3",
    )
    ap.add_argument(
        "--models", default=None, help="comma-separated: nominal,knode32,knode32+l1 (default all)"
    )
    ap.add_argument("--knode", default=None, help="KNODE-32 model file (default: shipped)")
    args = ap.parse_args(argv)
    backends = tuple(v.strip() for v in args.backends.split(",") if v.strip())
    if not backends:
        raise ConfigError("--backends: name at least one back-end")
    for backend in backends:
        try:
            mpc_for(backend)
        except ValueError as exc:
            raise ConfigError(f"--backends: {exc}") from None
    models = tuple(MODELS) if args.models is None else _choice("--models", args.models, MODELS)
    if args.knode is not None and not Path(args.knode).is_file():
        raise ConfigError(f"--knode: no such file: {args.knode}")
    rows = run(
        args.json, duration_s=args.duration, backends=backends, models=models, knode_path=args.knode
    )
    w = max([7, *(len(r["backend"]) for r in rows)])
    print(f"{'model':<12} {'backend':<{w}} {'median':>9} {'p99':>9} {'max':>9} {'RMSE m':>7} fb")
    for r in rows:
        print(
            f"{r['model']:<12} {r['backend']:<{w}} {r['median_ms']:>6.2f} ms {r['p99_ms']:>6.2f} ms"
            f" {r['max_ms']:>6.2f} ms {r['rmse_m']:>7.4f} {r['fallbacks']:>2}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
