"""Does the RTI (Gauss–Newton or SQP) converge on the MPC problems of an Int flight?

    groundstation bench solver convergence [--duration 6] [--every 25] [--knode PATH]
        [--mpc NAME]
                                    [--json FILE]

Flies a Case 2 circle (3 m, 1 m/s) with the IPOPT reference back-end, keeps every
``--every``-th MPC problem with IPOPT's optimum, and then, for each kept problem and for
four variants of its parameters (the KNODE-32 network on or off, σ̂ as estimated or zero),
re-solves it with IPOPT and runs RTI steps (``--mpc``: ``full_rti``, one Gauss–Newton QP
per step, or ``full_sqp``, four QPs with the Lagrangian Hessian) started at that optimum
with the inputs perturbed by 1e-6 (relative). A locally convergent iteration returns to the
optimum; the report is the largest input error after 5, 10 and 20 steps, scaled by each
input's range. (IPOPT's optimum is always a fixed point: a KKT point of the same problem;
the first check below confirms it to the QP's tolerance.)

Takes about 3 min: the IPOPT flight is most of it.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from firmware_sim.airframe import load_vehicle
from firmware_sim.scenario import load_scenario
from groundstation.control.controllers import build_controller
from groundstation.control.ipopt_backend import IpoptBackend
from groundstation.control.mpc import load_mpc_config
from groundstation.control.rti import RtiBackend
from groundstation.experiments.closed_loop import run_flight
from groundstation.experiments.knode_sim import load_sim_knode
from groundstation.models.knode_layout import pack_theta, unpack_theta
from groundstation.reference import load_trajectory

U_RANGE = np.array([0.575, 6e-3, 6e-3, 1.5e-3])  # thrust N, moments N·m (full_rti.toml)


def capture(duration_s: float, every: int, knode: str | None) -> tuple[object, list[dict]]:
    """The IPOPT flight's MPC problems, every ``every``-th step, with IPOPT's answers."""

    ctrl = build_controller("l1_knode_mpc_int", load_sim_knode(knode), mpc="full_ipopt")
    backend = ctrl.mpc._core.backend
    solve, kept, count = backend.solve, [], [0]

    def recording_solve(x0, x_ref, u_ref, params, x_guess, u_guess, deadline, clock, **kw):
        r = solve(x0, x_ref, u_ref, params, x_guess, u_guess, deadline, clock, **kw)
        if count[0] % every == 0:
            kept.append({"x0": x0.copy(), "x_ref": x_ref.copy(), "u_ref": u_ref.copy()})
            kept[-1].update(params=params.copy(), x_guess=x_guess.copy(), u_guess=u_guess.copy())
        count[0] += 1
        return r

    backend.solve = recording_solve
    run_flight(
        ctrl,
        load_vehicle("crazyflie_sim"),
        load_scenario("case2"),
        load_trajectory("circle_3m_1mps"),
        duration_s,
    )
    backend.solve = solve
    return ctrl, kept


def variants(ctrl, params: np.ndarray) -> dict[str, np.ndarray]:
    """The problem's parameters with the network's output scale zeroed and/or σ̂ zeroed."""

    layout = ctrl.mpc.layout
    blocks = unpack_theta(layout, params[:-6])
    blocks["out_scale"][:] = 0.0
    off = np.concatenate([pack_theta(layout, blocks), params[-6:]])
    no_sigma = params.copy()
    no_sigma[-6:] = 0.0
    off_no_sigma = off.copy()
    off_no_sigma[-6:] = 0.0
    return {
        "knode32 + sigma": params,
        "knode32": no_sigma,
        "network off + sigma": off,
        "nominal": off_no_sigma,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=6.0, help="IPOPT flight, s")
    ap.add_argument("--every", type=int, default=25, help="keep every n-th MPC problem")
    ap.add_argument("--knode", help="KNODE-32 model file (default: the shipped one)")
    ap.add_argument("--mpc", default="full_rti", help="RTI config: full_rti or full_sqp")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)

    ctrl, problems = capture(args.duration, args.every, args.knode)
    ocp = ctrl.mpc.ocp
    ipopt = IpoptBackend(ocp, load_mpc_config("full_ipopt"))
    rti = RtiBackend(ocp, load_mpc_config(args.mpc))  # one step per solve call
    rng = np.random.default_rng(0)
    far = time.perf_counter() + 1e9
    rows = []
    for k, prob in enumerate(problems):
        for name, params in variants(ctrl, prob["params"]).items():
            args_ = (prob["x0"], prob["x_ref"], prob["u_ref"], params)
            opt = ipopt.solve(*args_, prob["x_guess"], prob["u_guess"], far, time.perf_counter)
            at_opt = rti.solve(*args_, opt.x_traj, opt.u_traj, far, time.perf_counter)
            fixed = float(np.max(np.abs(at_opt.u_traj - opt.u_traj) / U_RANGE))
            X = opt.x_traj.copy()
            U = opt.u_traj * (1.0 + 1e-6 * rng.normal(size=opt.u_traj.shape))
            err = []
            for i in range(20):
                # From the second step on the warm start is the previous plan, unshifted.
                shift = None if i == 0 else 0.0
                r = rti.solve(*args_, X, U, far, time.perf_counter, shift_stages=shift)
                X, U = r.x_traj, r.u_traj
                err.append(float(np.max(np.abs(U - opt.u_traj) / U_RANGE)))
            rows.append(
                {
                    "problem": k,
                    "variant": name,
                    "ipopt_success": bool(opt.success),
                    "sigma_moment_radps2": [float(v) for v in params[-3:]],
                    "step_at_optimum": fixed,
                    "error_after_5": err[4],
                    "error_after_10": err[9],
                    "error_after_20": err[19],
                }
            )
            print(
                f"problem {k:2d}  {name:<20} step at optimum {fixed:.0e}  perturbed 1e-6 ->"
                f" {err[4]:.0e} (5 steps), {err[9]:.0e} (10), {err[19]:.0e} (20)",
                flush=True,
            )
    print("\nlargest scaled input error after 20 steps, median over problems:")
    for name in variants(ctrl, problems[0]["params"]):
        errs = [r["error_after_20"] for r in rows if r["variant"] == name]
        print(f"  {name:<20} {np.median(errs):.1e}  (max {max(errs):.1e})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
