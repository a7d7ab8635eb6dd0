"""Emulator and station as separate processes on loopback (MAVLink + Zenoh), lockstep, realtime."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.station.app import free_port, start_emulator, station_config_for, stop_process
from groundstation.station.core import build_station_core
from groundstation.station.runner import LinkError, fly_over_wire
from groundstation.station.station_config import load_station_config


def _station(controller: str, duration_s: float, zport: int, mport: int, **mission):
    cfg = station_config_for(
        load_station_config(),
        controller=controller,
        duration_s=duration_s,
        zenoh_port=zport,
        mavlink_port=mport,
    )
    cfg = dataclasses.replace(cfg, mission=dataclasses.replace(cfg.mission, **mission))
    return cfg


def _rmse(station, flight) -> float:
    rows = [
        r
        for r in flight.records
        if r.command is not None and r.mission_t_s >= station.mission.track_start_s
    ]
    e = np.array([r.p_m - r.p_ref_m for r in rows])
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


@pytest.fixture
def ports():
    return free_port(), free_port(__import__("socket").SOCK_DGRAM)


def test_lockstep_flight_over_mavlink_and_zenoh(ports, tmp_path):
    zport, mport = ports
    proc = start_emulator(
        mport, zport, scenario="payload_2g", lockstep=True, log_path=tmp_path / "emu.log"
    )
    try:
        cfg = _station("l1_knode_mpc_int", 10.0, zport, mport, takeoff_s=2.0, settle_s=0.5)
        station = build_station_core(cfg, deadline=False)
        flight = fly_over_wire(station, lockstep=True)
    finally:
        code = stop_process(proc)
    assert code == 0, (tmp_path / "emu.log").read_text()
    assert flight.landed
    assert station.phase == "done"
    # Every step of the mission got its own pose (lockstep: no dropouts configured).
    stamps = [i.pose.stamp_s for i in flight.inputs if i.pose is not None]
    assert len(stamps) == len(flight.inputs)
    np.testing.assert_allclose(np.diff(stamps), 0.01, atol=1e-9)
    assert _rmse(station, flight) < 0.05
    assert all(r.command.fallback == "none" for r in flight.records if r.command)
    assert flight.link_counters == {} and flight.mocap_rejected == {}


@pytest.mark.realtime
def test_realtime_smoke_flight(ports, tmp_path):
    zport, mport = ports
    proc = start_emulator(mport, zport, log_path=tmp_path / "emu.log")
    try:
        cfg = _station("l1_mpc", 1.5, zport, mport, takeoff_s=1.5, settle_s=0.5)
        station = build_station_core(cfg)

        def operator() -> str | None:
            # On a loaded 2-core machine a pose can arrive > 30 ms late: the station then
            # holds, as it must, and waits for an operator. This smoke test is that operator.
            return "resume" if station.phase == "hold" else None

        flight = fly_over_wire(station, lockstep=False, command_source=operator)
    finally:
        code = stop_process(proc)
    assert code == 0
    assert flight.landed and station.phase == "done"
    lat = flight.latencies_s()
    # ~100 Hz for 3.5 s, a latency for each step with a pose: 250 measured at load 12 on 2
    # cores beside a busy loop (docs/testing.md), so at least half.
    print(f"realtime smoke: {lat.size} steps with a pose latency")
    assert lat.size > 175
    assert np.all(lat > 0)
    # The loop's timeline of a step with a pose: the step before ends, the pose arrives (or
    # came already), the loop has it in hand, the setpoint leaves.
    for t in flight.timing[1:]:
        if t.latency_s == t.latency_s:
            assert t.previous_end_s <= t.woke_s and t.arrival_s <= t.woke_s
            assert t.woke_s - t.arrival_s + t.step_wall_s <= t.latency_s
    last = [r for r in flight.records if r.command is not None][-1]
    assert abs(last.p_m[2] - last.p_ref_m[2]) < 0.1  # it climbed to the circle's height


def test_no_vehicle_is_a_clear_error(ports):
    zport, mport = ports
    cfg = _station("mpc", 1.0, zport, mport)
    with pytest.raises(LinkError, match="no HEARTBEAT from the vehicle"):
        fly_over_wire(build_station_core(cfg), lockstep=True, connect_timeout_s=1.0)
