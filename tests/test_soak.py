"""The soak benchmark's quick profile: a few seconds of realtime flight, everything wired."""

from __future__ import annotations

import json

import pytest

from groundstation.bench import soak


@pytest.mark.realtime
def test_short_soak_logs_every_step_and_attributes_every_miss(tmp_path):
    out = tmp_path / "soak.json"
    r = soak.run(4.0, dropout_probability=0.05, jitter_s=0.004, json_path=out)
    assert json.loads(out.read_text())["steps"] == r["steps"] > 300
    assert r["final_phase"] == "done" and r["landed"]
    log = r["log"]
    assert log["complete"], log
    assert log["steps_logged"] == r["steps"] and log["tlog_packets_read_back"] > 0
    assert log["mcap_files"] == 1 and r["log_segment_s"] == 300.0  # 4 s: one segment
    # Dropouts reach the station as sequence gaps (5 % of ~500 samples: 25 ± 15 idle). A
    # loaded machine adds late, superseded samples: 166 and 293 gaps (of 477 steps) measured
    # at load 12 and 17 on 2 cores beside a busy loop (docs/testing.md).
    print(f"soak: {r['steps']} steps, {r['mocap_sequence_gaps']} mocap sequence gaps")
    assert 5 <= r["mocap_sequence_gaps"] <= 0.8 * r["steps"]
    assert r["mocap_latency_jitter_s"] == 0.004
    # Jitter of under half a period costs no step of its own: the steps without a pose are
    # the dropouts' (before the overdue wait, about a quarter of all steps were).
    no_pose = r["steps"] - log["poses_used"]
    assert no_pose <= r["mocap_sequence_gaps"] + 0.02 * r["steps"], (no_pose, r["steps"])
    # Every miss is in the detail, with a cause; the probes ran on every CPU.
    assert len(r["deadline_miss_detail"]) == r["deadline_misses"]
    assert sum(r["deadline_miss_causes"].values()) == r["deadline_misses"]
    probe = r["stall_probe"]
    assert len(probe["stalls_per_cpu"]) == len(probe["cpus"]) >= 1
    assert 0 <= r["stale_episodes_with_a_probe_stall_over_a_period"] <= r["stale_episodes"]
    assert all("probe_stall_ms" in o for o in r["longest_stale_episodes"])
    assert r["memory"][0]["label"] == "start" and r["memory"][-1]["label"] == "end"


def test_bad_arguments_are_refused_by_name(capsys):
    for argv, name in (
        (["--dropout", "1.5"], "--dropout"),
        (["--jitter-ms", "-1"], "--jitter-ms"),
        (["--duration", "0"], "--duration"),
    ):
        with pytest.raises(SystemExit) as exc:
            soak.main(argv)
        assert exc.value.code == 2
        assert name in capsys.readouterr().err
