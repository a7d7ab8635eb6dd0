"""``firmware-sim`` writes its own run directory: tlog, true state per period, manifest."""

from __future__ import annotations

import socket

import numpy as np

from groundstation.station.app import free_port, start_emulator, station_config_for, stop_process
from groundstation.station.core import build_station_core
from groundstation.station.runner import fly_over_wire
from groundstation.station.station_config import load_station_config
from quadcommon.logbook.run import open_run


def test_emulator_run_log_has_every_period_and_the_traffic(tmp_path):
    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    proc = start_emulator(mport, zport, lockstep=True, run_log_dir=tmp_path)
    try:
        cfg = station_config_for(
            load_station_config(), controller="mpc", duration_s=0.5, zenoh_port=zport,
            mavlink_port=mport,
        )  # fmt: skip
        flight = fly_over_wire(build_station_core(cfg, deadline=False), lockstep=True)
    finally:
        assert stop_process(proc) == 0
    (run_dir,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    run = open_run(run_dir)
    assert run.manifest["kind"] == "emulator" and run.problems == []
    truth = run["/emulator/truth"]
    assert run.manifest["extra"]["periods"] == len(truth) >= len(flight.records)
    t = np.array([r.data["t_s"] for r in truth])
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    kinds = {type(m).__name__ for _, m in run.tlog()}
    assert {"MAVLink_heartbeat_message", "MAVLink_set_position_target_local_ned_message"} <= kinds
