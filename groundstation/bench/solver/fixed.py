"""Per-step solve time of each MPC back-end on one fixed sequence of problems, side by side.

Every back-end solves the same sequence, in order and warm-started as in a closed loop: the
states are samples of a reference (a 1 m circle at 1 m/s) plus seeded perturbations, so no
back-end's own tracking changes what the others are given. The IPOPT reference runs in the
same process, so the speed-up is measured under the same machine load.

Models: the full-state KNODE (1 hidden layer, ``--hidden`` tanh neurons, default 32) with the
L1 residual d̂, and the acceleration MPC with the 4-neuron KNODE and σ̂. Weights are random
but shaped like a trained residual (accelerations only). The budget is lifted so that every
solve is measured; the share of steps over the shipped config's budget is reported.

    groundstation bench solver fixed [--steps 60] [--ipopt-steps 30]
        [--hidden 32]

First use compiles the stage functions (about a minute for 32 neurons); later runs load
them from the codegen cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from groundstation.control.accel_mpc import AccelMpc, load_accel_mpc_config
from groundstation.control.mpc import FullStateMpc, load_mpc_config
from groundstation.models.knode_layout import KnodeLayout, pack_theta, unpack_theta
from groundstation.models.nominal import NominalParams
from groundstation.reference import Circle, reference_horizon

NOMINAL = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
DT = 0.05
WARMUP = 5  # steps excluded from the input comparison


def residual_theta(layout: KnodeLayout, accel_slices: list[slice], seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocks = unpack_theta(layout, rng.normal(0.0, 0.5, layout.n_params))
    blocks["in_mean"][:] = 0.0
    blocks["in_std"][:] = np.abs(blocks["in_std"]) + 0.5
    scale = np.zeros(layout.n_out)
    for sl, size in zip(accel_slices, (1.0, 10.0), strict=False):
        scale[sl] = size
    blocks["out_scale"][:] = scale
    return pack_theta(layout, blocks)


def full_state_problems(n_steps: int, horizon: int, seed: int = 1):
    traj = Circle(radius_m=1.0, speed_mps=1.0, height_m=1.0, ramp_s=0.5)
    J = np.diag(NOMINAL.inertia_diag_kgm2)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_steps):
        x_ref, u_ref = reference_horizon(traj, k * DT, DT, horizon, NOMINAL.mass_kg, J)
        x0 = x_ref[0].copy()
        x0[:3] += rng.normal(0, 0.02, 3)
        x0[3:6] += rng.normal(0, 0.05, 3)
        x0[10:13] += rng.normal(0, 0.2, 3)
        out.append((x0, x_ref, u_ref))
    return out


def time_full_state(config, layout, theta, d_hat, problems):
    mpc = FullStateMpc(config, NOMINAL, layout, with_l1=True)
    times, u0s = [], []
    for x0, x_ref, u_ref in problems:
        sol = mpc.solve(x0, x_ref, u_ref, theta=theta, d_hat=d_hat, elapsed_s=DT)
        times.append(sol.solve_time_s)
        u0s.append(sol.u0)
    return np.array(times), np.array(u0s), mpc.diagnostics


def time_accel(config, layout, theta, sigma, problems):
    mpc = AccelMpc(config, layout, with_l1=True)
    times, u0s = [], []
    for x0, x_ref, u_ref in problems:
        sol = mpc.solve(
            x0[:6], x_ref[:, :3], x_ref[:, 3:6], u_ref, theta=theta, sigma_hat=sigma, elapsed_s=DT
        )
        times.append(sol.solve_time_s)
        u0s.append(sol.u0)
    return np.array(times), np.array(u0s), mpc.diagnostics


def accel_problems(full):
    """The same states, projected on [p, v]; a_ref from the flatness thrust direction."""
    out = []
    g = NOMINAL.gravity_mps2
    for x0, x_ref, u_ref in full:
        q = x_ref[:-1, 6:10]
        bz = np.stack(
            [
                2 * (q[:, 1] * q[:, 3] + q[:, 0] * q[:, 2]),
                2 * (q[:, 2] * q[:, 3] - q[:, 0] * q[:, 1]),
                1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2),
            ],
            axis=1,
        )
        a_ref = bz * (u_ref[:, :1] / NOMINAL.mass_kg) - np.array([0.0, 0.0, g])
        out.append((x0, x_ref, a_ref))
    return out


def summary(name, times, budget_s, u0s=None, u0_ref=None, u_range=None):
    row = {
        "backend": name,
        "steps": len(times),
        "median_ms": 1e3 * float(np.median(times)),
        "p99_ms": 1e3 * float(np.percentile(times, 99)),
        "max_ms": 1e3 * float(np.max(times)),
        "over_budget": float(np.mean(times > budget_s)),
    }
    if u0_ref is not None:
        # After the first few steps: one RTI step from a cold start is not converged.
        k = min(len(u0s), len(u0_ref))
        diff = np.max(np.abs(u0s[WARMUP:k] - u0_ref[WARMUP:k]) / u_range, axis=1)
        row["median_u0_diff_vs_ipopt"] = float(np.median(diff))
        row["max_u0_diff_vs_ipopt"] = float(np.max(diff))
    return row


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="problems per fast back-end")
    ap.add_argument("--ipopt-steps", type=int, default=30, help="problems for IPOPT (slow)")
    ap.add_argument("--hidden", type=int, default=32, help="full-state KNODE hidden width")
    ap.add_argument("--qp", nargs="*", default=["daqp", "hpipm", "osqp", "qrqp"])
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    rows = []

    # --- full-state KNODE + L1 ------------------------------------------------------------
    rti_cfg = load_mpc_config("full_rti")
    ipopt_cfg = load_mpc_config("full_ipopt")
    n = rti_cfg.horizon_steps
    layout = KnodeLayout(hidden=args.hidden)
    theta = residual_theta(layout, [slice(3, 6), slice(10, 13)])
    d_hat = np.array([0.1, -0.05, 0.3, 2.0, -1.0, 0.5])
    problems = full_state_problems(max(args.steps, args.ipopt_steps), n)
    u_range = np.array([rti_cfg.thrust_max_N, *rti_cfg.moment_max_Nm])
    t0 = time.perf_counter()
    FullStateMpc(rti_cfg, NOMINAL, layout, with_l1=True)  # compile or load before timing
    print(f"full-state KNODE-{args.hidden}: build/compile {time.perf_counter() - t0:.1f} s")
    big = dict(budget_s=1e3)
    ip_times, ip_u0, _ = time_full_state(
        dataclasses.replace(ipopt_cfg, **big), layout, theta, d_hat, problems[: args.ipopt_steps]
    )
    rows.append(summary(f"full KNODE-{args.hidden} ipopt", ip_times, ipopt_cfg.budget_s))
    for qp in args.qp:
        c = dataclasses.replace(rti_cfg, qp_solver=qp, **big)
        times, u0s, _ = time_full_state(c, layout, theta, d_hat, problems[: args.steps])
        row = summary(
            f"full KNODE-{args.hidden} rti/{qp}", times, rti_cfg.budget_s, u0s, ip_u0, u_range
        )
        row["speedup_vs_ipopt_median"] = float(np.median(ip_times) / np.median(times))
        rows.append(row)

    # --- acceleration MPC, KNODE-4 + σ̂ -------------------------------------------------------
    arti = load_accel_mpc_config("accel_rti")
    aipopt = load_accel_mpc_config("accel_ipopt")
    alayout = KnodeLayout(hidden=4, n_in=9, n_out=6)
    atheta = residual_theta(alayout, [slice(3, 6)])
    sigma = np.array([0.1, -0.05, 0.3])
    aprob = accel_problems(problems)
    a_range = np.full(3, arti.accel_max_mps2)
    ip_times, ip_u0, _ = time_accel(
        dataclasses.replace(aipopt, **big), alayout, atheta, sigma, aprob[: args.ipopt_steps]
    )
    rows.append(summary("accel KNODE-4 ipopt", ip_times, aipopt.budget_s))
    for qp in args.qp:
        c = dataclasses.replace(arti, qp_solver=qp, **big)
        times, u0s, _ = time_accel(c, alayout, atheta, sigma, aprob[: args.steps])
        row = summary(f"accel KNODE-4 rti/{qp}", times, arti.budget_s, u0s, ip_u0, a_range)
        row["speedup_vs_ipopt_median"] = float(np.median(ip_times) / np.median(times))
        rows.append(row)

    head = f"{'back-end':32s} {'steps':>5s} {'median':>9s} {'p99':>9s} {'max':>9s}"
    print(head + f" {'>budget':>8s} {'speedup':>8s}  |Δu0|/range vs IPOPT (median, max)")
    for r in rows:
        line = (
            f"{r['backend']:32s} {r['steps']:5d} {r['median_ms']:8.3f}m {r['p99_ms']:8.3f}m "
            f"{r['max_ms']:8.3f}m {100 * r['over_budget']:7.1f}%"
        )
        if "speedup_vs_ipopt_median" in r:
            line += f" {r['speedup_vs_ipopt_median']:7.0f}x  {r['median_u0_diff_vs_ipopt']:.1e}"
            line += f", {r['max_u0_diff_vs_ipopt']:.1e}"
        print(line)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
