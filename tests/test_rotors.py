"""Rotor model: X mixer, allocation, saturation, motor lag, and the plant driven by rotors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.physics.rotors import (
    MotorBank,
    allocate,
    mixer_matrix,
    rotor_positions_body_m,
    rotor_wrench,
)
from firmware_sim.plant import Plant
from quadcommon.state import GRAVITY_MPS2, hover_state

G = GRAVITY_MPS2


@pytest.fixture(scope="module", params=["crazyflie_sim", "crazyflie_hil"])
def vehicle(request):
    return load_vehicle(request.param)


def test_mixer_is_the_sum_of_rotor_forces_and_moments(vehicle):
    rotor = vehicle.rotor
    r = rotor_positions_body_m(rotor)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), rotor.arm_length_m)
    # X configuration: motors at ±45° and ±135° from body x, M1 front-right
    angles = np.degrees(np.arctan2(r[:, 1], r[:, 0]))
    np.testing.assert_allclose(angles, [-45.0, -135.0, 135.0, 45.0])
    rng = np.random.default_rng(0)
    f = rng.uniform(0.0, 0.1, size=4)
    kappa = rotor.k_m_Nm_per_radps2 / rotor.k_f_N_per_radps2
    spin_cw = [True, False, True, False]
    moment = sum(np.cross(r[i], [0, 0, f[i]]) for i in range(4))
    # a clockwise rotor (seen from above) pushes the body counter-clockwise: +z
    yaw = sum((kappa if cw else -kappa) * fi for cw, fi in zip(spin_cw, f, strict=True))
    moment = moment + np.array([0.0, 0.0, yaw])
    np.testing.assert_allclose(mixer_matrix(rotor) @ f, [f.sum(), *moment], rtol=1e-12)


def test_signs_of_single_rotor_increments(vehicle):
    rotor = vehicle.rotor
    B = mixer_matrix(rotor)
    # faster M1 (front-right): more thrust, roll left-side-down (τx < 0), nose up (τy < 0),
    # and, spinning clockwise, a counter-clockwise reaction (τz > 0)
    eta, tx, ty, tz = B @ [1.0, 0.0, 0.0, 0.0]
    assert eta == 1.0 and tx < 0 and ty < 0 and tz > 0


def test_hover_speeds_give_the_weight_and_no_moment(vehicle):
    rotor = vehicle.rotor
    w = allocate([vehicle.mass_kg * G, 0.0, 0.0, 0.0], rotor)
    np.testing.assert_allclose(w, math.sqrt(vehicle.mass_kg * G / (4 * rotor.k_f_N_per_radps2)))
    np.testing.assert_allclose(rotor_wrench(w, rotor), [vehicle.mass_kg * G, 0, 0, 0], atol=1e-15)


def test_allocate_inverts_the_mixer_inside_the_limits(vehicle):
    rotor = vehicle.rotor
    rng = np.random.default_rng(1)
    for _ in range(20):
        w = rng.uniform(0.3, 0.95, size=4) * rotor.omega_max_radps
        u = rotor_wrench(w, rotor)
        np.testing.assert_allclose(allocate(u, rotor), w, rtol=1e-10)


def test_allocate_saturates(vehicle):
    rotor = vehicle.rotor
    w = allocate([10.0 * vehicle.max_thrust_N, 0.0, 0.0, 0.0], rotor)
    np.testing.assert_allclose(w, rotor.omega_max_radps)
    w = allocate([-1.0, 0.0, 0.0, 0.0], rotor)
    np.testing.assert_allclose(w, rotor.omega_min_radps)
    with pytest.raises(ValueError, match="finite"):
        allocate([np.nan, 0, 0, 0], rotor)


def test_motor_lag_is_the_exact_first_order_response(vehicle):
    rotor = vehicle.rotor
    bank = MotorBank(rotor, np.full(4, 1000.0))
    cmd = np.array([2000.0, 1500.0, 500.0, 1e6])  # the last one saturates at omega_max
    target = np.minimum(cmd, rotor.omega_max_radps)
    h, n = 0.002, 17
    mean_sq = None
    for _ in range(n):
        mean_sq = bank.step(cmd, h)
    tau = rotor.motor_time_constant_s
    expected = target + (1000.0 - target) * math.exp(-n * h / tau)
    np.testing.assert_allclose(bank.omega_radps, expected, rtol=1e-12)
    # the mean of ω² over the last step matches a fine quadrature of the exact response
    s = np.linspace((n - 1) * h, n * h, 2001)
    w = target[None, :] + (1000.0 - target[None, :]) * np.exp(-s[:, None] / tau)
    np.testing.assert_allclose(mean_sq, np.trapezoid(w**2, s, axis=0) / h, rtol=1e-6)


def test_plant_hovers_on_rotor_commands(vehicle):
    plant = Plant(vehicle)
    plant.reset(hover_state((0.0, 0.0, 1.0)))
    w = allocate([vehicle.mass_kg * G, 0.0, 0.0, 0.0], vehicle.rotor)
    for _ in range(1000):
        plant.step_rotors(w)
    assert np.linalg.norm(plant.x[0:3] - [0, 0, 1]) < 1e-9
    np.testing.assert_allclose(plant.rotor_speeds_radps, w)


def test_plant_on_rotors_follows_the_lagged_wrench(vehicle):
    """A step in M1's command: after the lag, roll and pitch rates grow with the mixer's sign."""
    plant = Plant(vehicle)
    plant.reset(hover_state())
    w = allocate([vehicle.mass_kg * G, 0.0, 0.0, 0.0], vehicle.rotor)
    cmd = w.copy()
    cmd[0] *= 1.05
    for _ in range(50):
        plant.step_rotors(cmd)
    wx, wy, wz = plant.x[10:13]
    assert wx < 0 and wy < 0 and wz > 0
    # the rotor speed lags towards the command, not jumping to it
    expected = cmd[0] + (w[0] - cmd[0]) * math.exp(-0.1 / vehicle.rotor.motor_time_constant_s)
    assert plant.rotor_speeds_radps[0] == pytest.approx(expected, rel=1e-12)
