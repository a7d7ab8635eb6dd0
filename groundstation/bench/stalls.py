"""A machine-stall probe, and the attribution of deadline misses to the stalls it saw.

    groundstation bench stalls --out FILE [--cpu N] [--period-ms 1] [--late-ms 2]
        # one probe
    groundstation bench stalls --baseline 60 [--json FILE]
        # a probe per CPU alone, summarised

The probe is a sleeper in a process of its own, as ``cyclictest`` is: it sleeps to the next
multiple of the period and records each wake-up more than ``late-ms`` after it was due, as a
window ``[due, woke]`` on ``CLOCK_MONOTONIC`` (the clock every process shares). It asks for
``SCHED_FIFO`` (which needs root or CAP_SYS_NICE; it says which policy it got), so no
ordinary process, ours included, can keep it from running, and it is pinned to one CPU: a
late wake-up under FIFO means that the CPU ran nothing of this machine's, because the
hypervisor had taken the virtual CPU or the kernel held it. Under the normal policy a late
wake-up can also be plain contention. On SIGTERM or SIGINT it writes ``{"policy", "cpu",
"period_s", "late_s", "windows": [[due, woke], ...]}`` as JSON and exits. Each probe costs
about 1000 short wake-ups a second. :class:`StallProbes` runs one per CPU.

:func:`attribute_misses` (pure) compares each deadline miss, the window from a pose's arrival
to its setpoint leaving, with those windows. The time in a miss's window during which every
CPU stood still did not belong to the loop; if the latency without it is within the period,
the stall explains the miss. A stall of only some CPUs explains it only if the loop was on
one of them, which the probes cannot tell; it is reported as its own cause.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "Miss",
    "StallProbes",
    "all_stalled",
    "any_stalled",
    "attribute_misses",
    "count_causes",
    "cpu_steal_s",
    "probe",
    "stall_summary_of",
]


@dataclass(frozen=True)
class Miss:
    """One deadline miss of the loop (monotonic clock, s)."""

    arrival_s: float
    """The pose's arrival in the Zenoh callback."""
    latency_s: float
    """Arrival to the setpoint leaving the socket."""
    decide_s: float
    """Wall time of the station's step (``StationCore.decide``) in it."""
    decide_cpu_s: float = float("nan")
    """CPU time of the loop's thread in that step."""
    solve_s: float = float("nan")
    """Wall time of the MPC solve in that step (its fallback ladder's clock); nan if none."""
    solver_status: str = ""
    fallback: str = ""
    """The ladder's choice: ``none``, ``shifted`` or ``hover`` (empty: no MPC this step)."""
    wake_delay_s: float = float("nan")
    """Arrival to the loop having the pose in hand (it wakes, or finds it when it comes back
    from the step before)."""
    busy_s: float = float("nan")
    """Of the wake delay, the time the loop was still finishing the step before (logging,
    collection) after the pose arrived."""
    qp_solver_calls: int = -1
    """QP-solver calls in that step (0: the RTI's unconstrained shortcut; -1: not counted)."""
    phase: str = ""
    """The station's phase after the step."""
    mission_t_s: float = float("nan")
    """Mission time of the step, s."""


Intervals = list[tuple[float, float]]


def merge(windows) -> Intervals:
    """Sorted, disjoint intervals covering the same time as ``windows``."""
    out: Intervals = []
    for a, b in sorted((float(a), float(b)) for a, b in windows):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def intersect(x: Intervals, y: Intervals) -> Intervals:
    """The time in both of two merged interval lists."""
    out: Intervals = []
    i = j = 0
    while i < len(x) and j < len(y):
        a, b = max(x[i][0], y[j][0]), min(x[i][1], y[j][1])
        if a < b:
            out.append((a, b))
        if x[i][1] < y[j][1]:
            i += 1
        else:
            j += 1
    return out


def any_stalled(stalls_per_cpu) -> Intervals:
    """The time at least one CPU stood still (merged)."""
    return merge(w for cpu in stalls_per_cpu for w in cpu)


def all_stalled(stalls_per_cpu) -> Intervals:
    """The time every CPU stood still (merged; none without probes)."""
    per_cpu = [merge(w) for w in stalls_per_cpu]
    common = per_cpu[0] if per_cpu else []
    for cpu in per_cpu[1:]:
        common = intersect(common, cpu)
    return common


def overlap_s(intervals: Intervals, start: float, end: float) -> float:
    """Time of ``[start, end]`` covered by merged ``intervals``, s."""
    return sum(max(0.0, min(end, b) - max(start, a)) for a, b in intervals)


def attribute_misses(misses: list[Miss], stalls_per_cpu: list[list], period_s: float) -> list[dict]:
    """Each miss with the time machine stalls took from its window, and a cause.

    ``stalls_per_cpu``: each CPU's probe windows. ``stall_all_ms`` is the time of the window
    ``[arrival, arrival + latency]`` in which every CPU stood still, ``stall_any_ms`` that in
    which at least one did. The cause is ``"machine stall"`` when the latency less
    ``stall_all`` is within ``period_s``; ``"vCPU stall"`` when the latency less
    ``stall_any`` is (the loop may have been on the stalled CPU); else, when the station's
    own step took more than half of what is left, ``"long step, computing"`` if the loop's
    thread had the CPU for at least half of the step and ``"long step, off CPU"`` if not
    (it waited for a CPU or for the GIL); else, when the loop took more than half of it to
    have the pose in hand, ``"previous step's tail"`` if it was mostly still busy with the
    step before and ``"late wake-up"`` if not (the thread waited for a CPU or the GIL);
    else ``"unexplained"``.
    """
    common, union = all_stalled(stalls_per_cpu), any_stalled(stalls_per_cpu)
    out = []
    for m in misses:
        start, end = m.arrival_s, m.arrival_s + m.latency_s
        stall_all, stall_any = overlap_s(common, start, end), overlap_s(union, start, end)
        residual = m.latency_s - stall_any
        if m.latency_s - stall_all <= period_s:
            cause = "machine stall"
        elif residual <= period_s:
            cause = "vCPU stall"
        elif m.decide_s > 0.5 * residual:
            computing = m.decide_cpu_s >= 0.5 * m.decide_s  # nan (not measured): off CPU
            cause = "long step, computing" if computing else "long step, off CPU"
        elif m.wake_delay_s > 0.5 * residual:
            busy = m.busy_s >= 0.5 * m.wake_delay_s  # nan (not measured): not busy
            cause = "previous step's tail" if busy else "late wake-up"
        else:
            cause = "unexplained"
        out.append(
            {
                "arrival_s": round(m.arrival_s, 4),
                "latency_ms": round(1e3 * m.latency_s, 2),
                "decide_ms": round(1e3 * m.decide_s, 2),
                "decide_cpu_ms": round(1e3 * m.decide_cpu_s, 2),
                "wake_delay_ms": round(1e3 * m.wake_delay_s, 2),
                "busy_ms": round(1e3 * m.busy_s, 2),
                "stall_all_ms": round(1e3 * stall_all, 2),
                "stall_any_ms": round(1e3 * stall_any, 2),
                "cause": cause,
                "solve_ms": round(1e3 * m.solve_s, 2),
                "solver_status": m.solver_status,
                "fallback": m.fallback,
                "qp_solver_calls": m.qp_solver_calls,
                "phase": m.phase,
                "mission_t_s": round(m.mission_t_s, 3),
            }
        )
    return out


def miss_of(timing, record, qp_solver_calls: int = -1) -> Miss:
    """The :class:`Miss` of one step from its ``StepTiming`` and ``StepRecord``."""
    cmd = record.command
    busy = max(timing.previous_end_s - timing.arrival_s, 0.0)  # nan (first step) stays nan
    return Miss(
        arrival_s=timing.arrival_s,
        latency_s=timing.latency_s,
        decide_s=timing.step_wall_s,
        decide_cpu_s=timing.step_cpu_s,
        solve_s=float("nan") if cmd is None else cmd.solve_time_s,
        solver_status="" if cmd is None else cmd.solver_status,
        fallback="" if cmd is None else cmd.fallback,
        wake_delay_s=timing.woke_s - timing.arrival_s,
        busy_s=busy,
        qp_solver_calls=qp_solver_calls,
        phase=record.phase,
        mission_t_s=record.mission_t_s,
    )


def count_causes(attributed: list[dict]) -> dict[str, int]:
    """How many of :func:`attribute_misses`' misses have each cause."""
    return dict(Counter(m["cause"] for m in attributed))


def stall_summary_of(stalls: dict, t0_s: float) -> dict:
    """What the JSON of a bench keeps of :meth:`StallProbes.stop`'s result; window starts
    are taken from ``t0_s`` (the flight's start, monotonic clock)."""
    union = any_stalled(stalls["windows"])
    return {
        "policy": stalls["policy"],
        "cpus": stalls["cpus"],
        "period_ms": 1e3 * stalls["period_s"],
        "late_ms": 1e3 * stalls["late_s"],
        "stalls_per_cpu": [len(w) for w in stalls["windows"]],
        "stalled_s_per_cpu": [round(sum(b - a for a, b in w), 3) for w in stalls["windows"]],
        "longest_ms": sorted((round(1e3 * (b - a), 1) for a, b in union), reverse=True)[:10],
        "windows_from_start": [  # [start after t0, s; length, ms], any CPU
            [round(a - t0_s, 3), round(1e3 * (b - a), 1)] for a, b in union
        ],
    }


def cpu_steal_s() -> float:
    """CPU time the hypervisor took from this VM so far (all CPUs), s; nan off Linux."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def probe(
    out: Path, period_s: float = 0.001, late_s: float = 0.002, cpu: int | None = None
) -> None:
    """Run the probe (on ``cpu`` if given) until SIGTERM or SIGINT, then write its windows."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        policy = "SCHED_FIFO 50"
    except (OSError, AttributeError):
        policy = "SCHED_OTHER (SCHED_FIFO not permitted)"
    stopping = False

    def stop(*_):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    windows: list[list[float]] = []
    due = time.monotonic()
    while not stopping:
        due += period_s
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        woke = time.monotonic()
        if woke - due > late_s:
            windows.append([round(due, 6), round(woke, 6)])
            due = woke  # no catch-up burst after a stall
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(
        json.dumps(
            {
                "policy": policy,
                "cpu": cpu,
                "period_s": period_s,
                "late_s": late_s,
                "windows": windows,
            }
        )
    )
    tmp.replace(out)  # a reader never sees half a file


class StallProbes:
    """One probe per CPU as child processes: ``start()``, then ``stop()`` returns
    ``{"policy", "period_s", "late_s", "cpus": [cpu, ...], "windows": [per cpu]}``."""

    def __init__(
        self, out_dir: Path, cpus=None, period_s: float = 0.001, late_s: float = 0.002
    ) -> None:
        self.out_dir = Path(out_dir)
        self.cpus = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
        self.period_s, self.late_s = period_s, late_s
        self.procs: list[subprocess.Popen] = []

    def _out(self, cpu: int) -> Path:
        return self.out_dir / f"stalls_cpu{cpu}.json"

    def start(self) -> StallProbes:
        for cpu in self.cpus:
            args = [
                sys.executable, "-m", "groundstation.bench.stalls", "--out", str(self._out(cpu)),
                "--cpu", str(cpu), "--period-ms", repr(1e3 * self.period_s),
                "--late-ms", repr(1e3 * self.late_s),
            ]  # fmt: skip
            self.procs.append(subprocess.Popen(args))
        return self

    def stop(self, timeout_s: float = 10.0) -> dict:
        if not self.procs:
            raise RuntimeError("StallProbes.start() first")
        for proc in self.procs:
            proc.send_signal(signal.SIGTERM)
        results = []
        for cpu, proc in zip(self.cpus, self.procs, strict=True):
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                raise RuntimeError(f"the stall probe on CPU {cpu} did not stop") from None
            if proc.returncode != 0 or not self._out(cpu).exists():
                raise RuntimeError(f"the stall probe on CPU {cpu} failed (exit {proc.returncode})")
            results.append(json.loads(self._out(cpu).read_text()))
        self.procs = []
        return {
            "policy": sorted({r["policy"] for r in results}),
            "period_s": self.period_s,
            "late_s": self.late_s,
            "cpus": self.cpus,
            "windows": [r["windows"] for r in results],
        }


def baseline(duration_s: float, json_path: str | Path | None = None) -> dict:
    """The machine's own stalls: the probes alone, one per CPU, for ``duration_s``."""

    with tempfile.TemporaryDirectory() as tmp:
        probes = StallProbes(Path(tmp)).start()
        t0 = time.monotonic()
        try:
            time.sleep(duration_s)
        finally:
            stalls = probes.stop()
    per_cpu = [merge(w) for w in stalls["windows"]]
    common = all_stalled(per_cpu)
    minutes = duration_s / 60.0
    result = {
        "date": dt.date.today().isoformat(),
        "command": f"groundstation bench stalls --baseline {duration_s:g}",
        "duration_s": duration_s,
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
        "stalls_per_min_per_cpu": [round(len(w) / minutes, 1) for w in per_cpu],
        "all_cpus_stalled_s": round(sum(b - a for a, b in common), 3),
        **stall_summary_of(stalls, t0),
    }
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=2) + "\n")
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--out", help="probe mode: JSON file written on SIGTERM/SIGINT")
    mode.add_argument(
        "--baseline", type=float, metavar="S", help="run a probe per CPU alone for S seconds"
    )
    p.add_argument("--cpu", type=int, help="probe mode: pin the probe to this CPU")
    p.add_argument("--json", help="baseline mode: write the summary here too")
    p.add_argument("--period-ms", type=float, default=1.0, help="sleep period, ms")
    p.add_argument("--late-ms", type=float, default=2.0, help="record wake-ups later than this")
    args = p.parse_args(argv)
    if not (args.period_ms > 0 and args.late_ms > 0):
        p.error("--period-ms and --late-ms must be positive")
    if args.baseline is not None:
        if not args.baseline > 0:
            p.error(f"--baseline must be positive, got {args.baseline}")
        r = baseline(args.baseline, args.json)
        print(json.dumps({k: v for k, v in r.items() if k != "windows_from_start"}, indent=2))
        return 0
    probe(Path(args.out), 1e-3 * args.period_ms, 1e-3 * args.late_ms, args.cpu)
    return 0


if __name__ == "__main__":
    sys.exit(main())
