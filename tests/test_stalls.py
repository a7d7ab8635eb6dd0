"""The stall probe and the attribution of deadline misses (groundstation.bench.stalls)."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from groundstation.bench.stalls import (
    Miss,
    StallProbes,
    attribute_misses,
    intersect,
    merge,
    overlap_s,
)

T = 0.01


def test_interval_helpers():
    assert merge([(5, 6), (1, 3), (2, 4), (4, 4.5)]) == [(1, 4.5), (5, 6)]
    assert intersect([(0, 2), (3, 5)], [(1, 4)]) == [(1, 2), (3, 4)]
    assert intersect([(0, 1)], [(1, 2)]) == []
    assert overlap_s([(1, 2), (3, 5)], 1.5, 4) == pytest.approx(1.5)


def test_attribution_by_the_time_the_machine_stood_still():
    # CPU 0 stalled 100.000-100.008 and 200.000-200.015; CPU 1 100.002-100.009 and 300.0-300.02.
    stalls = [[(100.000, 100.008), (200.000, 200.015)], [(100.002, 100.009), (300.0, 300.02)]]
    misses = [
        Miss(99.999, 0.016, 0.001),  # both stalled 6 ms of it: 10 ms left -> machine stall
        Miss(99.999, 0.018, 0.001),  # 12 ms left after both; 9 ms after any: vCPU stall
        Miss(200.000, 0.030, 0.002),  # only CPU 0 stalled, 15 ms: 15 ms left, short step
        Miss(400.000, 0.012, 0.011, 0.0105),  # no stall; the step computed for 11 ms
        Miss(500.000, 0.012, 0.011, 0.001),  # no stall; an 11 ms step, 1 ms on the CPU
        Miss(300.005, 0.020, 0.0005),  # CPU 1 only, 15 ms of it: 5 ms left -> vCPU stall
        # no stall, a short step; the loop had the pose 10 ms late, 8 ms of it still busy
        Miss(600.000, 0.012, 0.001, 0.001, wake_delay_s=0.010, busy_s=0.008),
        Miss(700.000, 0.012, 0.001, 0.001, wake_delay_s=0.010, busy_s=0.001),  # just late
    ]
    got = attribute_misses(misses, stalls, T)
    assert [g["cause"] for g in got] == [
        "machine stall",
        "vCPU stall",
        "unexplained",
        "long step, computing",
        "long step, off CPU",
        "vCPU stall",
        "previous step's tail",
        "late wake-up",
    ]
    assert got[0]["stall_all_ms"] == pytest.approx(6.0) and got[0]["stall_any_ms"] == 9.0
    assert got[2]["stall_all_ms"] == 0.0 and got[2]["stall_any_ms"] == pytest.approx(15.0)
    # With one CPU, the intersection is its own windows.
    one = attribute_misses([Miss(200.0, 0.02, 0.0)], stalls[:1], T)
    assert one[0]["cause"] == "machine stall" and one[0]["stall_all_ms"] == pytest.approx(15.0)
    # No probe: nothing is explained by a stall.
    assert attribute_misses([Miss(100.0, 0.02, 0.0)], [], T)[0]["cause"] == "unexplained"


@pytest.mark.realtime
def test_probe_sees_its_own_process_stopped(tmp_path):
    """SIGSTOP stands in for the hypervisor taking the CPU: the probe, once continued, records
    a window as long as the stop, on the shared monotonic clock."""
    probes = StallProbes(tmp_path, cpus=[min(os.sched_getaffinity(0))]).start()
    (proc,) = probes.procs
    try:
        time.sleep(1.0)  # interpreter start-up
        t_stop = time.monotonic()
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.2)
        os.kill(proc.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        time.sleep(0.2)
    finally:
        result = probes.stop()
    (windows,) = result["windows"]
    longest = max(windows, key=lambda w: w[1] - w[0])
    assert longest[1] - longest[0] == pytest.approx(t_cont - t_stop, abs=0.05)
    assert t_stop - 0.01 <= longest[0] and longest[1] <= t_cont + 0.05
    assert result["cpus"] == [min(os.sched_getaffinity(0))]
    assert result["policy"][0].startswith("SCHED_")


def test_stop_before_start_is_an_error(tmp_path):
    with pytest.raises(RuntimeError, match="start"):
        StallProbes(tmp_path).stop()


def test_baseline_runs_a_probe_per_cpu_and_refuses_bad_arguments(tmp_path, capsys):
    from groundstation.bench import stalls

    out = tmp_path / "b.json"
    r = stalls.baseline(1.0, out)
    cpus = sorted(os.sched_getaffinity(0))
    assert r["cpus"] == cpus and len(r["stalls_per_min_per_cpu"]) == len(cpus)
    assert 0.0 <= r["all_cpus_stalled_s"] <= min(r["stalled_s_per_cpu"]) + 1e-9
    assert json.loads(out.read_text())["duration_s"] == 1.0
    for argv, name in ((["--baseline", "0"], "--baseline"), (["--out", "x", "--late-ms", "0"],
                       "--late-ms")):  # fmt: skip
        with pytest.raises(SystemExit):
            stalls.main(argv)
        assert name in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one mode or the other
        stalls.main(["--out", "x", "--baseline", "1"])
