"""Time the RTI's compiled stage linearization (x_next, A, B over the horizon) per model.

    groundstation bench solver jacobians [--flags "-O3 -march=native"]
        [--method auto|ad|chain]
                                    [--hidden 0 32 56]

For each model (0 = nominal, else a full-state KNODE with that many hidden units; 56 is the
study's online model: 32 offline + 3 blocks of 8), builds the ``full_rti`` stage functions
with the given gcc flags in a fresh temporary cache (so the compile time is measured), then
times 300 calls of the mapped function over N = 20 stages. ``--method``: ``ad`` (CasADi's
AD of the expanded RK4 map), ``chain`` (the chain rule through the RK4 stages,
``groundstation.control.rti.rk4_linearization``), or ``auto``, what the RTI picks
(``groundstation.control.rti.linearization.CHAIN_RULE_MIN_INSTRUCTIONS``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import tempfile
import time
from dataclasses import replace

import numpy as np

from groundstation import codegen
from groundstation.control.controllers import load_nominal
from groundstation.control.mpc import build_full_state_ocp, load_mpc_config
from groundstation.control.rti import RtiBackend, linearization
from groundstation.models.knode_layout import KnodeLayout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flags", default=None, help="gcc flags (default: full_rti.toml's)")
    ap.add_argument("--method", choices=["auto", "ad", "chain"], default="auto")
    ap.add_argument("--hidden", type=int, nargs="+", default=[0, 32, 56])
    args = ap.parse_args(argv)

    os.environ[codegen.CACHE_ENV_VAR] = tempfile.mkdtemp(prefix="stage_jac_")
    config = load_mpc_config("full_rti")
    if args.flags is not None:
        config = replace(config, codegen_flags=tuple(shlex.split(args.flags)))
    nominal = load_nominal("crazyflie_sim")
    rng = np.random.default_rng(0)
    for hidden in args.hidden:
        ocp = build_full_state_ocp(config, nominal, KnodeLayout(hidden=hidden) if hidden else None)
        if args.method == "ad":
            ocp = replace(ocp, xdot=None)  # RtiBackend then differentiates ocp.dynamics
        elif args.method == "chain":
            linearization.CHAIN_RULE_MIN_INSTRUCTIONS = 0
        method = args.method
        if method == "auto":
            big = ocp.dynamics.n_instructions() >= linearization.CHAIN_RULE_MIN_INSTRUCTIONS
            method = "chain" if big else "ad"
        t0 = time.perf_counter()
        qp = RtiBackend(ocp, config).qp
        build_s = time.perf_counter() - t0
        qp.X_lin[:] = [0, 0, 1, 0.5, -0.3, 0.1, 0.99, 0.1, -0.05, 0.02, 0.5, -0.4, 0.1]
        qp.U_lin[:] = [0.3, 1e-4, -1e-4, 1e-5]
        qp.params[:] = rng.normal(0.0, 0.3, qp.params.shape)
        for _ in range(30):
            qp._lin()
        times = []
        for _ in range(300):
            t = time.perf_counter()
            qp._lin()
            times.append(time.perf_counter() - t)
        print(
            f"hidden {hidden:>2}  {method:<5}  flags "
            f"{' '.join(config.codegen_flags)}: build + compile {build_s:.1f} s, "
            f"stage linearization median {1e3 * statistics.median(times):.3f} ms",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
