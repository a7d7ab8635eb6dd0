"""The dashboard attached to the station: frames from step records, buttons to commands."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_sim.emulator import load_emulator_config
from groundstation.dashboard.station import StationDashboard, frame_from_step
from groundstation.experiments.inproc import fly_in_process
from groundstation.link.samples import PoseSample
from groundstation.station.core import StationInputs, build_station_core
from groundstation.station.station_config import load_station_config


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
        drawn[k].sigma_hat["σ̂ (m/s², world)"], flight.records[k].command.sigma_hat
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


def test_on_step_hands_the_render_thread_frames_with_the_mocap_rate():
    """The station sink defers each frame to the render thread (push_later) and measures the
    pose rate over the last second: 100 Hz while two or more of its poses are under a second
    old, 0 once none is."""
    station = _station("l1_mpc")
    dash = StationDashboard(station, port=0)  # not started: frames wait in the inbox
    q = np.array([1.0, 0, 0, 0])
    for k in range(300):
        t = 0.01 * k
        pose = PoseSample(t, np.zeros(3), q) if k < 200 else None  # poses stop at 2 s
        inp = StationInputs(t, pose)
        dash.on_step(inp, station.step(inp))
    inbox = list(dash.dashboard._inbox)
    assert len(inbox) == 300 and all(callable(build) for build, _ in inbox)
    frames = [build(*args) for build, args in inbox]
    rates = np.array([f.mocap_rate_hz for f in frames])
    assert math.isnan(rates[0])  # one pose: no rate yet
    np.testing.assert_allclose(rates[100:200], 100.0, rtol=1e-9)
    assert rates[250] == pytest.approx(100.0, rel=1e-9)  # 49 poses of the last second
    assert rates[298] == rates[299] == 0.0  # one, then no pose in the last second
    np.testing.assert_array_equal(frames[150].p_m, np.zeros(3))
