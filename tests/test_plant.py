"""The true plant: eq. (1)-(2) integrated by Dormand–Prince at a fixed step."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.physics.rigid_body import RigidBody, rigid_body_xdot
from firmware_sim.plant import Plant
from quadcommon.integrators import dopri5_step
from quadcommon.rotation import quat_from_axis_angle, quat_to_rotmat
from quadcommon.state import GRAVITY_MPS2, hover_state

G = GRAVITY_MPS2
# A full, non-diagonal inertia (Förster's Crazyflie 2.0 identification, off-diagonals included).
J_FULL = np.array(
    [
        [16.571710e-6, 0.830806e-6, 0.718277e-6],
        [0.830806e-6, 16.655602e-6, 1.800197e-6],
        [0.718277e-6, 1.800197e-6, 29.261652e-6],
    ]
)


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("crazyflie_sim")


@pytest.fixture(scope="module")
def vehicle_full_inertia(vehicle):
    return dataclasses.replace(vehicle, inertia_kgm2=tuple(map(tuple, J_FULL)))


def _random_state(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(size=13)
    x[6:10] /= np.linalg.norm(x[6:10])
    x[10:13] *= 3.0
    return x


def test_float_and_numpy_derivatives_agree():
    rng = np.random.default_rng(0)
    body = RigidBody(0.04, J_FULL)
    for _ in range(20):
        x = _random_state(rng)
        u = rng.normal(size=4) * [0.3, 1e-4, 1e-4, 1e-5]
        f = rng.normal(size=3) * 0.05
        m = rng.normal(size=3) * 1e-4
        ref = rigid_body_xdot(x, u, 0.04, J_FULL, f, m)
        np.testing.assert_allclose(body(x, u, f, m), ref, rtol=1e-11, atol=1e-9)


def test_rigid_body_matches_nominal_model_for_diagonal_inertia():
    from groundstation.models.nominal import NominalParams, quadrotor_xdot

    rng = np.random.default_rng(1)
    J = np.diag([1.43e-5, 1.43e-5, 2.89e-5])
    nominal = NominalParams(0.04, (1.43e-5, 1.43e-5, 2.89e-5))
    for _ in range(10):
        x = _random_state(rng)
        u = rng.normal(size=4) * [0.3, 1e-4, 1e-4, 1e-5]
        np.testing.assert_allclose(
            rigid_body_xdot(x, u, 0.04, J), quadrotor_xdot(x, u, nominal), rtol=1e-12, atol=1e-9
        )


def test_rigid_body_rejects_bad_inertia():
    with pytest.raises(ValueError, match="positive definite"):
        RigidBody(0.04, np.diag([1e-5, -1e-5, 2e-5]))
    with pytest.raises(ValueError, match="mass_kg"):
        RigidBody(-0.04, J_FULL)


def test_hover_drifts_less_than_a_micrometre_in_10_s(vehicle):
    plant = Plant(vehicle)
    plant.reset(hover_state((0.3, -0.2, 1.0), yaw_rad=0.7))
    u = [vehicle.mass_kg * G, 0.0, 0.0, 0.0]
    for _ in range(5000):
        plant.step(u)
    assert plant.t_s == pytest.approx(10.0)
    assert np.linalg.norm(plant.x[0:3] - [0.3, -0.2, 1.0]) < 1e-6


def test_free_fall_matches_g_t_squared_over_two(vehicle):
    plant = Plant(vehicle)
    x0 = hover_state((1.0, 2.0, 3.0))
    x0[3:6] = [0.5, -0.25, 2.0]
    plant.reset(x0)
    traj = plant.run([0.0, 0.0, 0.0, 0.0], 1000)
    t = np.arange(1001) * 0.002
    expected = x0[0:3] + np.outer(t, x0[3:6]) - np.outer(0.5 * G * t**2, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(traj[:, 0:3], expected, atol=1e-10)
    np.testing.assert_allclose(traj[-1, 5], 2.0 - G * 2.0, atol=1e-10)


def test_torque_free_spin_conserves_energy_and_angular_momentum(vehicle_full_inertia):
    plant = Plant(vehicle_full_inertia)
    x0 = hover_state()
    x0[6:10] = quat_from_axis_angle([1.0, 2.0, -0.5], 0.8)
    x0[10:13] = [6.0, -4.0, 9.0]  # rad/s, tumbling about no principal axis
    plant.reset(x0)
    J = J_FULL

    def invariants(x):
        w = x[10:13]
        return 0.5 * w @ J @ w, quat_to_rotmat(x[6:10]) @ (J @ w)

    e0, h0 = invariants(plant.x)
    for _ in range(2500):  # 5 s, many tumbling periods
        plant.step([0.0, 0.0, 0.0, 0.0])
    e1, h1 = invariants(plant.x)
    assert abs(e1 - e0) / e0 < 1e-9
    assert np.linalg.norm(h1 - h0) / np.linalg.norm(h0) < 1e-9
    # and the spin really tumbled: ω in the body changed a lot
    assert np.linalg.norm(plant.x[10:13] - x0[10:13]) > 1.0


def test_quaternion_stays_unit(vehicle_full_inertia):
    plant = Plant(vehicle_full_inertia)
    x0 = hover_state()
    x0[10:13] = [20.0, -15.0, 30.0]
    plant.reset(x0)
    norms = []
    for _ in range(1000):
        plant.step([0.3, 1e-5, -2e-5, 3e-6])
        norms.append(np.linalg.norm(plant.x[6:10]))
    assert max(abs(n - 1.0) for n in norms) < 1e-14


def test_integrator_error_falls_at_fifth_order(vehicle_full_inertia):
    """Global error at t = 0.4 s for h, h/2, h/4 against h/64: ratio ≈ 2⁵ per halving."""
    x0 = hover_state()
    x0[3:6] = [1.0, -0.5, 0.2]
    x0[6:10] = quat_from_axis_angle([0.3, -1.0, 0.4], 0.6)
    x0[10:13] = [8.0, -6.0, 10.0]
    u = [0.5, 2e-4, -1e-4, 5e-5]

    def final(h: float) -> np.ndarray:
        plant = Plant(vehicle_full_inertia, dt_s=h)
        plant.reset(x0)
        for _ in range(round(0.4 / h)):
            plant.step(u)
        return plant.x

    ref = final(0.04 / 64)
    errors = [np.linalg.norm(final(h) - ref) for h in (0.04, 0.02, 0.01)]
    orders = [math.log2(a / b) for a, b in itertools.pairwise(errors)]
    assert all(4.5 < p < 5.6 for p in orders), (errors, orders)


def test_plant_step_equals_one_dopri5_step_of_the_numpy_reference(vehicle_full_inertia):
    x0 = _random_state(np.random.default_rng(5))
    u = np.array([0.45, 1e-4, 2e-4, -3e-5])
    plant = Plant(vehicle_full_inertia)
    plant.reset(x0)
    plant.step(u)
    x0n = x0.copy()
    x0n[6:10] /= np.linalg.norm(x0n[6:10])
    ref = dopri5_step(lambda t, x: rigid_body_xdot(x, u, 0.04, J_FULL), 0.0, x0n, 0.002)
    ref[6:10] /= np.linalg.norm(ref[6:10])
    np.testing.assert_allclose(plant.x, ref, rtol=1e-12, atol=1e-12)


def test_bad_input_is_refused(vehicle):
    plant = Plant(vehicle)
    with pytest.raises(ValueError, match="finite"):
        plant.step([np.nan, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="13 finite"):
        plant.reset(np.zeros(12))
    with pytest.raises(ValueError, match="quaternion"):
        plant.reset(np.zeros(13))
    with pytest.raises(ValueError, match="dt_s"):
        Plant(vehicle, dt_s=0.0)


def test_state_and_time_accessors_are_copies(vehicle):
    plant = Plant(vehicle)
    plant.reset(hover_state(), t_s=2.0)
    x = plant.x
    x[0] = 99.0
    assert plant.x[0] == 0.0
    for _ in range(500):
        plant.step([vehicle.mass_kg * G, 0, 0, 0])
    assert plant.t_s == pytest.approx(3.0, abs=1e-12)
    assert plant.payload is None
    np.testing.assert_array_equal(plant.payload_force_world_N(), np.zeros(3))
