"""What the dashboard costs the control loop: a 100 Hz loop of real MPC solves, six ways.

Each step is what the station does per control period: one acceleration-MPC solve
(``AccelMpc`` with ``accel_rti``, nominal model) on a double-integrator vehicle following
the 1 m / 0.4 m/s circle under a constant side disturbance, then, with a dashboard, handing
it the step's values with ``push_later``: its render thread builds the
:class:`DashboardFrame`, as for the station. (Building the frame in the loop, with ``push``,
cost 17–27 % of this loop's tick latency: 2026-12-15, four interleaved 15 s rounds, one-off.) The
loop is paced by absolute deadlines. Configurations, ``--duration`` seconds each, in this order:

1. ``none``: no dashboard;
2. ``dashboard``: the dashboard running (render thread at 10 Hz, viser server), no client;
3. ``ws client``: the same with a bare websocket client receiving the stream in another
   process (the server's cost of a connected page, without a page's rendering);
4. ``browser``: the same with headless Chromium showing the page (Playwright), at the
   loop's priority: on a GPU-less machine its software WebGL takes most of a core;
5. ``browser, nice 19``: the same with the browser at a lower priority, as an operator's
   machine would run a GUI beside a control loop;
6. ``none (again)``: the baseline repeated, to show how much the shared machine drifted;
7. ``none, pinned`` and ``browser, other core``: this process on the last CPU, and then
   Chromium on the others (``taskset``): as near as one machine comes to a browser on
   another computer; compared with each other.

Two latencies per step: ``compute`` (wake-up to step done: solve + frame + push) and
``tick`` (scheduled tick to step done: adds the sleep's overshoot and any wait for the
GIL held by the render or viser threads, the cost a thread-based GUI can impose).

    groundstation bench dashboard [--duration 30] [--alternate ROUNDS]
        [--json PATH]

``--alternate ROUNDS`` runs only cases 1, 2 and 4 (none, dashboard, browser), interleaved:
ROUNDS rounds of all three, each compared with its own round's ``none``, and reports the
median and range of those ratios. On a shared machine one pass of each case is a noisy
judge (the browser case gave +2 % and +11 % in two runs of the same code).

Writes ``bench/results/dashboard_<date>.json`` unless ``--json`` says otherwise.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from groundstation.control.accel_mpc import AccelMpc, load_accel_mpc_config
from groundstation.dashboard import Dashboard, DashboardFrame
from groundstation.reference import load_trajectory, sample_flat

PERIOD_S = 0.01  # 100 Hz, the station's control rate
GRAVITY_MPS2 = 9.81
DISTURBANCE_MPS2 = np.array([0.0, 0.3, 0.0])  # a side force the nominal model does not know
CHROMIUM = os.environ.get("DASHBOARD_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
]


def tilt_quaternion(accel_mps2: np.ndarray) -> np.ndarray:
    """q_wxyz (yaw 0) turning body z onto the thrust direction a + g e3."""
    z = accel_mps2 + np.array([0.0, 0.0, GRAVITY_MPS2])
    z = z / np.linalg.norm(z)
    axis = np.array([-z[1], z[0], 0.0])  # e3 × z
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    angle = math.atan2(s, z[2])
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis / s])


def bench_frame(t_s, p_m, v_mps, a_mps2, p_ref_m, v_ref_mps, solve_time_s, latency_s):
    """The dashboard frame of one bench step (built by the dashboard's render thread)."""
    return DashboardFrame(
        t_s=t_s,
        p_m=p_m,
        v_mps=v_mps,
        q_wxyz=tilt_quaternion(a_mps2),
        p_ref_m=p_ref_m,
        v_ref_mps=v_ref_mps,
        sigma_hat={"σ̂ (m/s², world)": DISTURBANCE_MPS2},
        u_l1_mps2=np.zeros(3),
        accel_cmd_mps2=a_mps2,
        solve_time_s=solve_time_s,
        loop_latency_s=latency_s,
        mocap_rate_hz=100.0,
        mocap_age_s=0.005,
        heartbeats_seen=int(t_s) + 1,
        packet_loss_frac=0.0,
        armed=True,
        mode="OFFBOARD",
        controller="mpc",
        fallback_counts={"shifted": 0, "hover": 0},
        mocap_marker_p_m=p_m,
    )


class Loop:
    """The vehicle, the reference and the MPC; ``step`` is one control period."""

    def __init__(self) -> None:
        self.config = load_accel_mpc_config("accel_rti")
        self.mpc = AccelMpc(self.config)  # nominal model: compiles once, then cached
        self.traj = load_trajectory("circle_1m_0p4mps")
        n, h = self.config.horizon_steps, self.config.dt_s
        self.offsets_s = h * np.arange(n + 1)
        start = sample_flat(self.traj, [0.0])
        self.p = start.position_m[0].copy()
        self.v = np.zeros(3)
        self.t_s = 0.0
        self.last_latency_s = math.nan

    def reference_path(self) -> np.ndarray:
        return sample_flat(self.traj, np.linspace(0.0, 40.0, 800)).position_m

    def step(self, dash: Dashboard | None) -> None:
        ref = sample_flat(self.traj, self.t_s + self.offsets_s)
        sol = self.mpc.solve(
            np.concatenate([self.p, self.v]),
            ref.position_m,
            ref.velocity_mps,
            ref.acceleration_mps2[:-1],
            elapsed_s=PERIOD_S,
        )
        a = sol.u0
        if dash is not None:
            # As the station does: the render thread builds and checks the frame.
            dash.push_later(
                bench_frame,
                self.t_s,
                self.p,
                self.v,
                a,
                ref.position_m[0],
                ref.velocity_mps[0],
                sol.solve_time_s,
                self.last_latency_s,
            )
        total = a + DISTURBANCE_MPS2  # exact double integrator over one period
        self.p = self.p + PERIOD_S * self.v + 0.5 * PERIOD_S**2 * total
        self.v = self.v + PERIOD_S * total
        self.t_s += PERIOD_S


def run_loop(loop: Loop, dash: Dashboard | None, duration_s: float) -> dict:
    n = round(duration_s / PERIOD_S)
    compute, tick_latency = np.empty(n), np.empty(n)
    start = time.perf_counter() + PERIOD_S
    for k in range(n):
        tick = start + k * PERIOD_S
        delay = tick - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        wake = time.perf_counter()
        loop.step(dash)
        done = time.perf_counter()
        compute[k] = done - wake
        tick_latency[k] = done - tick
        loop.last_latency_s = tick_latency[k]
    return {
        "steps": n,
        "compute_median_ms": 1e3 * float(np.median(compute)),
        "compute_p99_ms": 1e3 * float(np.percentile(compute, 99)),
        "tick_median_ms": 1e3 * float(np.median(tick_latency)),
        "tick_p99_ms": 1e3 * float(np.percentile(tick_latency, 99)),
        "tick_max_ms": 1e3 * float(np.max(tick_latency)),
        "overruns": int(np.sum(tick_latency > PERIOD_S)),
        "loadavg_1min_after": os.getloadavg()[0],  # how busy the shared machine was
    }


def dashboard_stats(dash: Dashboard) -> dict:
    s = dash.stats
    return {
        "renders": s.renders,
        "mean_render_ms": 1e3 * s.mean_render_s,
        "max_render_ms": 1e3 * s.max_render_s,
        "frames_dropped": s.frames_dropped,
        "render_errors": s.render_errors,
    }


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _chromium_pids() -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and "chrom" in (entry / "comm").read_text():
                pids.append(int(entry.name))
        except OSError:
            pass
    return pids


# A websocket client that only receives (no decoding, no drawing): what serving a connected
# page costs the station's process, without the page's rendering competing for the CPU.
WS_READER = """
import asyncio, signal, sys, time, websockets
n_bytes, t0 = 0, time.monotonic()
async def main():
    global n_bytes
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    async with websockets.connect(sys.argv[1], subprotocols=[sys.argv[2]], max_size=None) as ws:
        print("connected", flush=True)
        async def read():
            global n_bytes
            async for msg in ws:
                n_bytes += len(msg)
        task = asyncio.create_task(read())
        await stop.wait()
        task.cancel()
    print(n_bytes / (time.monotonic() - t0), flush=True)
asyncio.run(main())
"""


def run_with_ws_client(loop: Loop, duration_s: float) -> dict:
    import viser

    with Dashboard(port=0) as dash:
        dash.set_reference_path(loop.reference_path())
        dash.set_controllers(["mpc"])
        url = f"ws://127.0.0.1:{dash.port}"
        proc = subprocess.Popen(
            [sys.executable, "-c", WS_READER, url, f"viser-v{viser.__version__}"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert proc.stdout is not None
            if proc.stdout.readline().strip() != "connected":
                raise RuntimeError("the websocket reader did not connect")
            time.sleep(1.0)
            row = run_loop(loop, dash, duration_s) | dashboard_stats(dash)
        finally:
            proc.terminate()
            out, _ = proc.communicate(timeout=10)
        row["ws_bytes_per_s"] = float(out.strip().splitlines()[-1]) if out.strip() else math.nan
    return row


def run_with_browser(
    loop: Loop, duration_s: float, nice: int, browser_cpus: set[int] | None = None
) -> dict:
    """The dashboard with headless Chromium showing it; ``nice`` > 0 runs the browser at a
    lower priority than the loop, as an operator's machine would give the GUI;
    ``browser_cpus``: the browser runs on these CPUs only (``taskset``; this process keeps
    the others), the nearest this machine comes to a browser on another computer."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp, Dashboard(port=0) as dash, sync_playwright() as pw:
        executable = CHROMIUM
        prefix = f"nice -n {nice} " if nice else ""
        if browser_cpus:
            prefix += f"taskset -c {','.join(map(str, sorted(browser_cpus)))} "
        if prefix:
            executable = str(Path(tmp) / "chromium-wrapped")
            Path(executable).write_text(f'#!/bin/sh\nexec {prefix}{CHROMIUM} "$@"\n')
            os.chmod(executable, 0o755)
        dash.set_reference_path(loop.reference_path())
        dash.set_controllers(["mpc"])
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(dash.url, wait_until="load", timeout=60_000)
            loop.step(dash)  # a first frame, so the page has something to show
            page.get_by_text("heartbeats").first.wait_for(timeout=60_000)
            # SwiftShader compiles the page's shaders for a few seconds after load; measure
            # the steady state, not that.
            page.wait_for_timeout(3000)
            pids = _chromium_pids()
            cpu0 = {pid: _cpu_s(pid) for pid in pids}
            wall0 = time.perf_counter()
            row = run_loop(loop, dash, duration_s) | dashboard_stats(dash)
            wall = time.perf_counter() - wall0
            row["chromium_cpu_cores"] = (
                sum(_cpu_s(p) - cpu0[p] for p in pids if Path(f"/proc/{p}").exists()) / wall
            )
            page.wait_for_timeout(1000)
            shown = re.search(r"t = ([0-9.]+) s", page.inner_text("body"))
            # Proof that the page kept up: the time it shows against the loop's last.
            row["browser_shows_t_s"] = float(shown.group(1)) if shown else math.nan
            row["loop_last_t_s"] = loop.t_s - PERIOD_S
        finally:
            browser.close()
    return row


def run_with_dashboard(loop: Loop, duration_s: float) -> dict:
    with Dashboard(port=0) as dash:
        dash.set_reference_path(loop.reference_path())
        dash.set_controllers(["mpc"])
        return run_loop(loop, dash, duration_s) | dashboard_stats(dash)


def alternate(loop: Loop, rounds: int, duration_s: float) -> dict:
    """``rounds`` rounds of none, dashboard, browser (same CPUs), in that order each round,
    so that the machine's drift over minutes hits every configuration alike. Each
    configuration's tick-latency median is compared with the same round's ``none``; the
    result is the median and range of those per-round ratios."""
    runs: dict[str, list[dict]] = {"none": [], "dashboard": [], "browser": []}
    for k in range(rounds):
        print(
            f"round {k + 1}/{rounds}: none, dashboard, browser, {duration_s:.0f} s each …",
            flush=True,
        )
        runs["none"].append(run_loop(loop, None, duration_s))
        runs["dashboard"].append(run_with_dashboard(loop, duration_s))
        runs["browser"].append(run_with_browser(loop, duration_s, 0))
    summary: dict[str, dict] = {}
    for name in ("dashboard", "browser"):
        ratios = [
            r["tick_median_ms"] / base["tick_median_ms"]
            for r, base in zip(runs[name], runs["none"], strict=True)
        ]
        summary[name] = {
            "tick_median_ratio_median": float(np.median(ratios)),
            "tick_median_ratio_min": float(np.min(ratios)),
            "tick_median_ratio_max": float(np.max(ratios)),
            "tick_median_ratios": ratios,
            "overruns": [r["overruns"] for r in runs[name]],
        }
        print(
            f"{name}: median tick latency {100 * (np.median(ratios) - 1):+.1f} % over"
            f" {rounds} rounds (range {100 * (min(ratios) - 1):+.1f} to"
            f" {100 * (max(ratios) - 1):+.1f} %; goal < 10 %); ticks > 10 ms per round:"
            f" {summary[name]['overruns']} (none: {[r['overruns'] for r in runs['none']]})"
        )
    return {"runs": runs, "summary": summary}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per configuration")
    ap.add_argument(
        "--alternate",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="instead: ROUNDS rounds of none / dashboard / browser, compared within each round",
    )
    ap.add_argument("--json", help="output file (default bench/results/dashboard_<date>.json)")
    args = ap.parse_args(argv)
    if args.alternate < 0:
        raise SystemExit("--alternate: give a number of rounds ≥ 1 (0: the usual sequence)")

    loop = Loop()
    run_loop(loop, None, 1.0)  # warm up: caches, first solves
    today = dt.date.today().isoformat()
    out = Path(args.json) if args.json else Path("bench/results") / f"dashboard_{today}.json"
    meta = {
        "date": today,
        "command": "groundstation bench dashboard " + f"--duration {args.duration:g}",
        "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} cores (shared)",
        "period_s": PERIOD_S,
        "duration_s_each": args.duration,
        "mpc": "AccelMpc accel_rti, nominal",
    }
    if args.alternate:
        meta["command"] += f" --alternate {args.alternate}"
        result = alternate(loop, args.alternate, args.duration)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"meta": meta} | result, indent=2) + "\n")
        print(f"wrote {out}")
        return
    rows: dict[str, dict] = {}

    print(f"none: {args.duration:.0f} s …", flush=True)
    rows["none"] = run_loop(loop, None, args.duration)

    print(f"dashboard (no browser): {args.duration:.0f} s …", flush=True)
    rows["dashboard"] = run_with_dashboard(loop, args.duration)

    print(f"dashboard + websocket client (no rendering): {args.duration:.0f} s …", flush=True)
    rows["ws client"] = run_with_ws_client(loop, args.duration)

    for name, nice in (("browser", 0), ("browser, nice 19", 19)):
        print(f"dashboard + headless Chromium (nice {nice}): {args.duration:.0f} s …", flush=True)
        rows[name] = run_with_browser(loop, args.duration, nice)

    # The loop on the last CPU, the browser on the others: a browser on another computer,
    # as far as this machine can show it. Against a baseline pinned the same way.
    all_cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(all_cpus) >= 2:
        loop_cpu, others = {all_cpus[-1]}, set(all_cpus[:-1])
        try:
            os.sched_setaffinity(0, loop_cpu)
            print(f"none, pinned: {args.duration:.0f} s …", flush=True)
            rows["none, pinned"] = run_loop(loop, None, args.duration)
            print(f"headless Chromium on another core: {args.duration:.0f} s …", flush=True)
            rows["browser, other core"] = run_with_browser(loop, args.duration, 0, others)
        finally:
            os.sched_setaffinity(0, set(all_cpus))

    print(f"none (again): {args.duration:.0f} s …", flush=True)
    rows["none (again)"] = run_loop(loop, None, args.duration)

    for name, row in rows.items():
        # The pinned browser is compared with the pinned baseline, the rest with "none".
        ref = rows["none, pinned"] if name == "browser, other core" else rows["none"]
        row["compute_median_ratio"] = row["compute_median_ms"] / ref["compute_median_ms"]
        row["tick_median_ratio"] = row["tick_median_ms"] / ref["tick_median_ms"]

    print()
    print(
        f"{'configuration':17s} {'compute median':>14s} {'p99':>8s} {'tick median':>12s} "
        f"{'p99':>8s} {'max':>8s} {'>10ms':>6s} {'ratio':>6s} {'renders':>8s} {'render':>8s}"
    )
    for name, r in rows.items():
        renders = f"{r['renders']:8d} {r['mean_render_ms']:6.2f}ms" if "renders" in r else ""
        print(
            f"{name:17s} {r['compute_median_ms']:12.3f}ms {r['compute_p99_ms']:6.3f}ms "
            f"{r['tick_median_ms']:10.3f}ms {r['tick_p99_ms']:6.3f}ms {r['tick_max_ms']:6.2f}ms "
            f"{r['overruns']:6d} {r['compute_median_ratio']:6.3f} {renders}"
        )
    print()
    for name in ("dashboard", "ws client", "browser", "browser, nice 19", "browser, other core"):
        if name not in rows:
            continue
        r = rows[name]
        line = (
            f"{name}: median compute {100 * (r['compute_median_ratio'] - 1):+.1f} %, "
            f"median tick latency {100 * (r['tick_median_ratio'] - 1):+.1f} % (goal < 10 %)"
        )
        if "ws_bytes_per_s" in r:
            line += f"; it received {r['ws_bytes_per_s'] / 1e3:.0f} kB/s"
        if "chromium_cpu_cores" in r:
            line += (
                f"; Chromium used {r['chromium_cpu_cores']:.2f} cores; the page showed "
                f"t = {r['browser_shows_t_s']:.2f} s at loop t = {r['loop_last_t_s']:.2f} s"
            )
        print(line)

    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
