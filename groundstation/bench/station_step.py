"""The station core's step in process, back to back or after a sleep (the idle-CPU cost).

    groundstation bench station-step [--sim-s 30] [--sleep-ms 0]
        [--controller NAME]

Flies the paper's payload experiment in process (``fly_in_process``, lockstep, no sockets)
and reports the median wall time of ``StationCore.step``, of its L1 step and of its MPC
solve. ``--sleep-ms 9`` sleeps before every step, as the realtime loop waits for the next
pose: on a VM that idles the CPU, and the same code runs several times slower. This is the
in-process figure the README quotes beside ``groundstation bench station``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from firmware_sim.emulator import load_emulator_config
from groundstation.experiments.inproc import fly_in_process
from groundstation.station.core import build_station_core
from groundstation.station.station_config import load_station_config


def run(sim_s: float = 30.0, sleep_ms: float = 0.0, controller: str = "l1_knode_mpc_int") -> dict:

    cfg = dataclasses.replace(load_station_config("default"), controller=controller)
    emu = dataclasses.replace(load_emulator_config("default"), scenario="payload_2g")
    station = build_station_core(cfg, online_synchronous=True, deadline=False)
    times: dict[str, list[float]] = {"step": [], "l1": []}

    def timed(fn, key):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            times[key].append(time.perf_counter() - t0)
            return out

        return wrapper

    step = timed(station.step, "step")
    if station.controller.l1 is not None:
        station.controller.l1.step = timed(station.controller.l1.step, "l1")

    def slept_step(inp):
        if sleep_ms > 0:
            time.sleep(sleep_ms / 1e3)
        return step(inp)

    station.step = slept_step
    flight = fly_in_process(station, emu, max_duration_s=sim_s)
    solve = [r.command.solve_time_s for r in flight.records if r.command is not None]
    med = lambda v: 1e3 * float(np.median(v)) if v else float("nan")  # noqa: E731
    return {
        "controller": controller,
        "sleep_ms": sleep_ms,
        "steps": len(times["step"]),
        "step_median_ms": med(times["step"]),
        "l1_median_ms": med(times["l1"]),
        "solve_median_ms": med(solve),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=30.0, help="simulated flight, s")
    ap.add_argument("--sleep-ms", type=float, default=0.0, help="sleep before each step, ms")
    ap.add_argument("--controller", default="l1_knode_mpc_int")
    args = ap.parse_args(argv)
    if args.sim_s <= 0 or args.sleep_ms < 0:
        ap.error("--sim-s must be positive and --sleep-ms not negative")
    print(json.dumps(run(args.sim_s, args.sleep_ms, args.controller), indent=2))


if __name__ == "__main__":
    main()
