"""Recorded-log replay: bit-exact setpoints, divergence reports, crash-safe logs, reruns."""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.emulator import EmulatorConfig
from groundstation.cli import main as gs_main
from groundstation.logbook.run import open_run
from groundstation.station.config import dataclass_from_dict, station_config_from_dict
from groundstation.station.core import build_station_core
from groundstation.station.inproc import fly_in_process
from groundstation.station.recording import STEP_TOPIC
from groundstation.station.replay import replay_run
from groundstation.station.testlogs import VARIANTS

DATA = Path(__file__).parent / "data" / "replay"


@pytest.mark.parametrize("name", [v[0] for v in VARIANTS])
def test_recorded_log_replays_bit_for_bit(name):
    result = replay_run(DATA / name, check=True)
    assert result.steps > 200
    assert result.divergences == [], result.first.text()
    assert result.problems == []


def test_failsafe_and_payload_logs_show_what_they_are_named_for():
    phases = [r.data["phase"] for r in open_run(DATA / "mocap_loss_failsafe")[STEP_TOPIC]]
    assert "hold" in phases and phases[-1] == "land"
    steps = open_run(DATA / "payload_attach")[STEP_TOPIC]
    sig = {
        round(r.data["t_s"], 2): r.data["controller"]["sigma_hat_mps2"][2]
        for r in steps
        if r.data["controller"]
    }
    before, after = (
        np.mean([sig[t] for t in sig if 1.6 <= t < 2.0]),
        min(sig[t] for t in sig if 2.0 <= t < 2.6),
    )
    assert after < before - 0.2  # the 2 g payload pulls σ̂_z down (m/s², ≈ -0.55 for 2/36 g)


def test_a_change_in_control_behaviour_is_reported_as_a_divergence(tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(DATA / "l1_mpc", run)
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["extra"]["station_config"]["estimator"]["tau_s"] = 0.06  # a "code change"
    (run / "manifest.json").write_text(json.dumps(manifest))
    result = replay_run(run, check=True)
    first = result.first
    assert first is not None and first.step >= 1
    assert first.max_abs_diff > 1e-9
    assert gs_main(["replay", str(run), "--check"]) == 1
    out = capsys.readouterr().out
    assert f"step {first.step}" in out and "recorded setpoint" in out


def test_the_manifest_is_enough_to_rerun_the_flight():
    run = open_run(DATA / "payload_attach")
    extra = run.manifest["extra"]
    cfg = station_config_from_dict(extra["station_config"])
    cfg = dataclasses.replace(cfg, knode_model=str(DATA / "payload_attach" / "knode_model.json"))
    emu = dataclass_from_dict(EmulatorConfig, run.manifest["configs"]["emulator"]["values"])
    assert emu.scenario == "payload_2g_early"
    station = build_station_core(cfg, online_synchronous=True, deadline=False)
    flight = fly_in_process(station, emu)
    recorded = [r.data["setpoint_mps2"] for r in run[STEP_TOPIC]]
    assert len(recorded) == len(flight.records)
    for k, (a, r) in enumerate(zip(recorded, flight.records, strict=True)):
        if a is None:
            assert r.setpoint_mps2 is None, k
        else:
            np.testing.assert_allclose(
                np.asarray(a), r.setpoint_mps2, rtol=0, atol=1e-9, err_msg=f"step {k}"
            )


_WRITER = textwrap.dedent(
    """
    import dataclasses, sys
    from firmware_sim.emulator import load_emulator_config
    from groundstation.station.config import load_station_config
    from groundstation.station.core import build_station_core
    from groundstation.station.inproc import fly_in_process
    from groundstation.station.recording import StationRecorder, open_station_log
    c = load_station_config()
    c = dataclasses.replace(c, controller="l1_mpc")
    st = build_station_core(c, deadline=False)
    log = open_station_log(c, root=sys.argv[1], lockstep=True, online_synchronous=True,
                           run_id="killed")
    rec = StationRecorder(log)
    print("started", flush=True)
    fly_in_process(st, load_emulator_config("default"), on_step=rec.on_step)
    """
)


def test_sigkill_mid_run_keeps_a_replayable_prefix(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(3.0)  # a 29 s flight takes longer than this
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    with pytest.warns(UserWarning):
        result = replay_run(tmp_path / "killed", check=True)
    assert result.steps > 50
    assert result.divergences == []
