"""``groundstation bench station``: the live loop's timing against a realtime emulator.

The emulator (``firmware-sim``) runs as its own process, as in use; the station flies the
paper's experiment (1 m circle at 0.4 m/s, 2 g payload at 18.5 s) in realtime for
``duration_s`` of trajectory with L1-KNODE-MPC-Int, logging as always. Reported: the
mocap → setpoint latency (arrival of the pose in the Zenoh callback to the setpoint
leaving the socket) median, p90, p99 and max, the core's step time, and the deadline misses
(latency above one control period, 10 ms). Goals (docs/performance.md): median ≤ 1 ms,
p99 ≤ 3 ms, no miss over 60 s. The machine is shared and has 2 cores: the emulator takes
one of them.

As in ``groundstation fly``, a hold that a mocap blip began is resumed at once
(:class:`~groundstation.station.operator.BlipResumer`); the resumes are counted, and so is
the CPU time the hypervisor took from the VM during the flight (``cpu_steal_s``, from
``/proc/stat``): the blips measured here were the emulator's own periods running 20-80 ms
late, at the moments of steal. Each miss is attributed with a stall probe per CPU
(``groundstation.bench.stalls``; ``probe=False`` / ``--no-probe`` turns them off): this VM's
hypervisor
reports almost no steal, but the probes see its CPUs stop.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from groundstation.bench.options import positive_float
from groundstation.bench.stalls import (
    StallProbes,
    attribute_misses,
    count_causes,
    cpu_steal_s,
    miss_of,
    stall_summary_of,
)
from groundstation.dashboard.station import StationDashboard
from groundstation.station.app import (
    free_port,
    start_emulator,
    station_config_for,
    stop_process,
    wait_for_port_owner,
)
from groundstation.station.core import build_station_core
from groundstation.station.operator import BlipResumer
from groundstation.station.recording import StationRecorder, open_station_log
from groundstation.station.runner import fly_over_wire
from groundstation.station.station_config import load_station_config


def run(
    json_path: str | None = None,
    duration_s: float = 60.0,
    controller: str = "l1_knode_mpc_int",
    dashboard: bool = False,
    pin: bool = False,
    probe: bool = True,
) -> dict:
    """One benchmark flight (module docstring). ``pin``: the station on the last CPU, the
    emulator on the others (restored afterwards)."""

    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    cfg = station_config_for(
        load_station_config(),
        controller=controller,
        duration_s=duration_s,
        zenoh_port=zport,
        mavlink_port=mport,
    )
    cpus_before = None
    emulator_cpus = None
    probes = stalls = None
    t_flight = 0.0
    if pin:
        if not hasattr(os, "sched_setaffinity"):
            raise SystemExit("--pin needs Linux (os.sched_setaffinity)")
        cpus_before = os.sched_getaffinity(0)
        cpus = sorted(cpus_before)
        if len(cpus) < 2:
            raise SystemExit("--pin needs at least 2 CPUs")
        emulator_cpus = set(cpus[:-1])
        os.sched_setaffinity(0, {cpus[-1]})
    proc = start_emulator(mport, zport, scenario="payload_2g", cpus=emulator_cpus)
    dash = None
    with tempfile.TemporaryDirectory() as tmp:
        try:
            if probe:  # one per CPU, including any the pin took from this process
                probes = StallProbes(Path(tmp), cpus=cpus_before).start()
            wait_for_port_owner(proc)
            station = build_station_core(cfg, online_synchronous=False)
            log = open_station_log(cfg, root=tmp, lockstep=False, online_synchronous=False)
            rec = StationRecorder(log, cfg.mocap_body)
            sinks = [rec.on_step]
            if dashboard:
                dash = StationDashboard(station, port=free_port())
                dash.start()
                sinks.append(dash.on_step)

            def on_step(inp, r, timing):
                for s in sinks:
                    s(inp, r, timing)

            # As `groundstation fly` does: a hold that a mocap blip began is resumed (the
            # 2-core VM stalls for 30-80 ms now and then; see BlipResumer), counted below.
            resumer = BlipResumer(station, dash.pop_command if dash is not None else None)
            steal0 = cpu_steal_s()
            t_flight = time.monotonic()
            flight = fly_over_wire(
                station,
                lockstep=False,
                on_step=on_step,
                on_packet=rec.on_packet,
                command_source=resumer,
            )
            steal = cpu_steal_s() - steal0
            log.close()
        finally:
            if dash is not None:
                dash.stop()
            stop_process(proc)
            if probes is not None:
                stalls = probes.stop()
            if cpus_before is not None:
                os.sched_setaffinity(0, cpus_before)
    lat = flight.latencies_s() * 1e3
    step = np.array([t.step_wall_s for t in flight.timing]) * 1e3
    track = [r.command.solve_time_s for r in flight.records if r.command is not None]
    misses = [
        miss_of(t, r)
        for t, r in zip(flight.timing, flight.records, strict=True)
        if t.latency_s > cfg.period_s  # nan (no pose) is not a miss
    ]
    attributed = attribute_misses(misses, stalls["windows"] if stalls else [], cfg.period_s)
    result = {
        "date": dt.date.today().isoformat(),
        "controller": controller,
        "duration_s": duration_s,
        "dashboard": dashboard,
        "pinned": pin,
        "steps": len(flight.records),
        "latency_median_ms": float(np.median(lat)),
        "latency_p90_ms": float(np.percentile(lat, 90)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "latency_max_ms": float(np.max(lat)),
        "step_median_ms": float(np.median(step)),
        "solve_median_ms": 1e3 * float(np.median(track)),
        "deadline_misses": flight.deadline_misses,
        "deadline_miss_causes": count_causes(attributed) if stalls else "not attributed",
        "deadline_miss_detail": attributed,
        "stall_probe": None if stalls is None else stall_summary_of(stalls, t_flight),
        "blip_resumes": resumer.resumed,
        "cpu_steal_s": steal,
        "loadavg_1min": os.getloadavg()[0],
        "landed": flight.landed,
    }
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=2))
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="groundstation bench station", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--json", default=None, help="also write the result to this file")
    ap.add_argument("--duration", type=positive_float, default=60.0, help="trajectory s")
    ap.add_argument("--controller", default="l1_knode_mpc_int")
    ap.add_argument(
        "--pin",
        action="store_true",
        help="run the station on the last CPU and the emulator on the others (as if the "
        "vehicle were its own computer); Linux only",
    )
    ap.add_argument(
        "--no-probe",
        action="store_true",
        help="no stall probes (one SCHED_FIFO sleeper per CPU that attributes the misses)",
    )
    args = ap.parse_args(argv)
    result = run(
        args.json,
        duration_s=args.duration,
        controller=args.controller,
        pin=args.pin,
        probe=not args.no_probe,
    )
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
