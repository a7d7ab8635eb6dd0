"""Plant.set_state and the emulator's floor: moving the vehicle keeps time, motors, payload."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.emulator import EmulatorCore
from firmware_sim.firmware import matched_to
from firmware_sim.plant import Plant
from firmware_sim.scenario import load_scenario
from quadcommon.state import hover_state

SCENARIO = """
name = "two_pieces"
[payload]
cable_length_m = 0.2
cable_stiffness_N_per_m = 100.0
cable_damping_Ns_per_m = 0.2
[[payload.pieces]]
attach_time_s = 0.1
mass_kg = 0.002
[[payload.pieces]]
attach_time_s = 0.4
mass_kg = 0.001
"""


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("crazyflie_sim")


@pytest.fixture
def scenario(tmp_path):
    path = tmp_path / "two_pieces.toml"
    path.write_text(SCENARIO)
    return load_scenario(path)


def test_set_state_validates_and_renormalises(vehicle):
    plant = Plant(vehicle)
    x = hover_state((0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="13 finite"):
        plant.set_state(x[:12])
    bad = x.copy()
    bad[4] = np.nan
    with pytest.raises(ValueError, match="13 finite"):
        plant.set_state(bad)
    half = x.copy()
    half[6:10] *= 0.5
    with pytest.raises(ValueError, match="unit quaternion"):
        plant.set_state(half)
    close = x.copy()
    close[6:10] = [0.9, 0.3, 0.2, 0.25]
    close[6:10] *= (1.0 + 5e-4) / np.linalg.norm(close[6:10])
    plant.set_state(close)
    assert np.linalg.norm(plant.x[6:10]) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(plant.x[6:10], close[6:10] / (1.0 + 5e-4), rtol=1e-14)


def test_set_state_keeps_time_motors_and_the_payload_schedule(vehicle, scenario):
    plant = Plant(vehicle, scenario)
    plant.reset(hover_state((0.0, 0.0, 1.0)), t_s=0.0)
    hover_u = [(vehicle.mass_kg + 0.003) * 9.81, 0.0, 0.0, 0.0]
    for _ in range(100):  # 0.2 s: the first piece hangs since 0.1 s
        plant.step(hover_u)
    plant.set_payload_state(plant.payload.position_m + np.array([0.05, 0.0, 0.0]), [0.3, 0, 0])
    payload_before = plant.payload
    rotors = plant.rotor_speeds_radps
    t = plant.t_s
    moved = hover_state((2.0, -1.0, 1.5), yaw_rad=0.3)
    plant.set_state(moved)
    np.testing.assert_allclose(plant.x, moved, rtol=0, atol=1e-15)  # |q| re-normalised
    assert plant.t_s == t
    np.testing.assert_array_equal(plant.rotor_speeds_radps, rotors)
    after = plant.payload
    np.testing.assert_array_equal(after.position_m, payload_before.position_m)
    np.testing.assert_array_equal(after.velocity_mps, payload_before.velocity_mps)
    assert after.mass_kg == pytest.approx(0.002)
    while plant.t_s < 0.398 - 1e-9:
        plant.step(hover_u)
    assert plant.payload.mass_kg == pytest.approx(0.002)
    plant.step(hover_u)  # reaching 0.4 s attaches the second piece, on time
    assert plant.t_s == pytest.approx(0.4) and plant.payload.mass_kg == pytest.approx(0.003)


def test_the_floor_does_not_reset_a_swinging_payload(vehicle, scenario):
    """On the floor every tick clamps the vehicle; the payload must swing on regardless."""
    core = EmulatorCore(vehicle, matched_to(vehicle), scenario)
    core.reset()  # on the ground, disarmed, motors off
    for _ in range(10):  # 0.1 s: the first piece attaches, below the vehicle
        core.step(None)
    assert core.plant.payload.mass_kg == pytest.approx(0.002)
    p0 = core.plant.payload.position_m
    core.plant.set_payload_state(p0, [0.5, 0.0, 0.0])  # a sideways swing
    for _ in range(5):  # 50 ms, 25 floor contacts
        core.step(None)
    x = core.x
    assert x[2] == 0.0 and np.all(x[3:6] == 0.0)  # the vehicle sits on the floor
    moved = core.plant.payload.position_m[0] - p0[0]
    assert 0.02 < moved < 0.03  # ≈ 0.5 m/s for 50 ms; a re-reset payload would stay put
    assert core.t_s == pytest.approx(0.15)
    for _ in range(26):
        core.step(None)
    assert core.plant.payload.mass_kg == pytest.approx(0.003)  # second piece at 0.4 s
