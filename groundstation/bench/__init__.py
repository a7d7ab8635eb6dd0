"""Benchmarks for speed: ``groundstation bench NAME [options]`` (or ``python -m groundstation.bench
NAME``). Each bench is a module of this package with ``main(argv)``; the figures they gave, with
command and date, are in docs/performance.md and docs/reliability.md, their latest outputs in
``bench/results/``."""

from __future__ import annotations

import importlib

# name -> (module in this package, what it measures)
_REGISTRY: dict[str, tuple[str, str]] = {
    "plant": ("plant_speed", "plant steps per second"),
    "solver": ("solver", "the MPC back-ends: solve time, tracking and convergence"),
    "station": ("station_latency", "mocap-to-setpoint latency of the live loop, realtime emulator"),
    "station-step": ("station_step", "the station core's step in process"),
    "lockstep": ("lockstep_speed", "lockstep emulator speed, in process and over the wire"),
    "dashboard": ("dashboard", "what the dashboard costs the control loop"),
    "soak": ("soak", "a long realtime flight with dropouts and jitter"),
    "stalls": ("stalls", "machine-stall probes and the attribution of deadline misses"),
    "study": ("study_time", "time flights of the simulation study, extrapolate the sweep"),
}
BENCHES: dict[str, str] = {name: text for name, (_, text) in _REGISTRY.items()}


def run_bench(name: str, argv: list[str]) -> int:
    """Run bench ``name`` with its own command-line options; its exit status."""
    if name not in _REGISTRY:
        raise SystemExit(f"unknown bench {name!r}; choose from {', '.join(sorted(_REGISTRY))}")
    # Imported by name, as a registry entry: each bench pulls in what it measures (the
    # emulator, the browser, Ray), which the others do not need.
    module = importlib.import_module(f"{__name__}.{_REGISTRY[name][0]}")
    return int(module.main(argv) or 0)
