"""The dashboard attached to the station: frames from step records, buttons to commands."""

from __future__ import annotations

import dataclasses

import numpy as np

from firmware_sim.emulator import load_emulator_config
from groundstation.dashboard.station import StationDashboard, frame_from_step
from groundstation.station.config import load_station_config
from groundstation.station.core import PoseSample, StationInputs, build_station_core
from groundstation.station.inproc import fly_in_process


def _station(controller="l1_mpc"):
    c = load_station_config()
    m = dataclasses.replace(c.mission, takeoff_s=1.0, settle_s=0.5, duration_s=1.0)
    return build_station_core(dataclasses.replace(c, controller=controller, mission=m))


def test_every_step_with_a_pose_becomes_a_frame():
    station = _station("l1_knode_mpc_int")
    frames = []
    flight = fly_in_process(
        station,
        load_emulator_config("default"),
        on_step=lambda i, r: frames.append(frame_from_step(r, i, controller="x")),
    )
    assert len(frames) == len(flight.records)
    drawn = [f for f in frames if f is not None]
    assert len(drawn) == len(frames)  # the first pose comes with the first step
    k = 80
    np.testing.assert_array_equal(drawn[k].p_m, flight.records[k].p_m)
    np.testing.assert_array_equal(
        drawn[k].sigma_hat["σ̂ (m/s², world)"], flight.records[k].command.sigma_hat_mps2
    )


def test_buttons_queue_station_commands_and_switch_only_at_hover():
    station = _station("l1_mpc")
    dash = StationDashboard(station, port=0)  # not started: dispatch works without a server
    q = np.array([1.0, 0, 0, 0])
    for k in range(20):
        t = 0.01 * k
        station.step(StationInputs(t, PoseSample(t, np.zeros(3), q)))
    assert "only at hover" in dash.dashboard.dispatch("switch_controller", "mpc").message
    assert dash.dashboard.dispatch("stop_trajectory").ok
    cmd = dash.pop_command()
    assert cmd == "hold"
    station.step(StationInputs(0.2, PoseSample(0.2, np.zeros(3), q), command=cmd))
    assert station.phase == "hold"
    assert "takes over" in dash.dashboard.dispatch("switch_controller", "mpc").message
    assert dash.pop_command() is None
    assert station.controller.name == "mpc"
    dash.dashboard.dispatch("start_trajectory")
    assert dash.pop_command() == "resume"
    dash.dashboard.dispatch("emergency_land")
    assert dash.pop_command() == "land"
