"""The emulator's plain-float fast paths give the same bits as the NumPy formulas they replace."""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.airframe import load_vehicle
from firmware_sim.physics.rigid_body import RigidBody
from firmware_sim.physics.rotors import MotorBank
from quadcommon import frames
from quadcommon.integrators import dopri5_step, dopri5_step_floats
from quadcommon.rotation import quat_from_axis_angle


def test_float_dopri5_equals_the_array_step_bit_for_bit():
    v = load_vehicle("crazyflie_hil")
    body = RigidBody(v.mass_kg, v.inertia)
    rng = np.random.default_rng(3)
    for _ in range(50):
        y = np.concatenate(
            [rng.normal(size=6), quat_from_axis_angle(rng.normal(size=3), 0.7), rng.normal(size=3)]
        )
        u = (0.3 + 0.1 * rng.random(), *rng.normal(0.0, 1e-4, 3))

        def f_list(t, s, u=u):
            return body.xdot(s, *u, 0.01 * math.sin(t), 0.0, 0.0, 0.0, 0.0, 1e-5 * t)

        def f_array(t, s, f=f_list):
            return np.array(f(t, s.tolist()))

        h = 0.002 * (1 + rng.random())
        ref = dopri5_step(f_array, 0.3, y, h)
        np.testing.assert_array_equal(np.array(dopri5_step_floats(f_list, 0.3, y.tolist(), h)), ref)


def test_float_motor_lag_equals_the_array_formula_bit_for_bit():
    rotor = load_vehicle("crazyflie_hil").rotor
    rng = np.random.default_rng(4)
    bank = MotorBank(rotor, np.full(4, 1500.0))
    omega = bank.omega_radps
    for _ in range(200):
        cmd = rng.uniform(-500.0, 1.3 * rotor.omega_max_radps, 4)
        dt = 0.002
        c = np.clip(cmd, rotor.omega_min_radps, rotor.omega_max_radps)
        tau = rotor.motor_time_constant_s
        a = math.exp(-dt / tau)
        d = omega - c
        r = tau / dt
        expected = c * c + 2.0 * c * d * r * (1.0 - a) + d * d * (0.5 * r) * (1.0 - a * a)
        np.testing.assert_array_equal(bank.step(cmd, dt), expected)
        omega = c + d * a
        np.testing.assert_array_equal(bank.omega_radps, omega)


def test_frame_fast_paths_equal_the_stacked_ones():
    rng = np.random.default_rng(5)
    batch = rng.normal(size=(20, 3))
    stacked = frames.ned_to_enu(batch)
    for row, out in zip(batch, stacked, strict=True):
        np.testing.assert_array_equal(frames.ned_to_enu(row), out)
        np.testing.assert_array_equal(frames.ned_to_enu(list(row)), out)
        np.testing.assert_array_equal(frames.enu_to_ned(tuple(row)), out)
    for row, out in zip(batch, frames.flu_to_frd(batch), strict=True):
        np.testing.assert_array_equal(frames.flu_to_frd(row), out)
        np.testing.assert_array_equal(frames.frd_to_flu(row), out)
