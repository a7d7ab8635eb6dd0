"""Disturbance sources against the paper's formulas (Sec. IV-A, Cases 1-3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.disturbances import (
    CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M,
    DISTURBANCES,
    ConstantForce,
    DisturbanceSum,
    QuadraticDrag,
    RollMoment,
    SideForce,
    Wrench,
)
from firmware_sim.plant import Plant
from firmware_sim.scenario import load_scenario
from quadcommon.rotation import quat_from_axis_angle, quat_to_rotmat
from quadcommon.state import GRAVITY_MPS2, hover_state

TIMES_S = np.array([0.0, 0.37, 1.0, 2.5, 4.2, 7.77, 10.0, 14.99])


def d_mx(t):  # eq. (roll_dist)
    return 5e-4 * np.sin(0.75 * t) + 6e-4


def d_fy(t):  # eq. (side_force_dist)
    return 0.025 * (np.sin(t) + 0.5 * np.cos(1.5 * t) + 0.1 * t)


def _tilted_moving_state() -> np.ndarray:
    x = hover_state((1.0, 2.0, 0.5))
    x[3:6] = [1.2, -0.7, 0.4]
    x[6:10] = quat_from_axis_angle([0.2, -0.4, 1.0], 1.1)
    x[10:13] = [0.3, -0.2, 0.5]
    return x


def _drag_force_world(x, cd, m=None):
    R = quat_to_rotmat(x[6:10])
    vb = R.T @ x[3:6]
    return R @ (-np.asarray(cd) * np.sign(vb) * vb**2)


@pytest.mark.parametrize("name", ["case1", "case2_roll_only"])
def test_roll_moment_cases_match_eq_roll_dist(name):
    scenario = load_scenario(name)
    x = _tilted_moving_state()
    for t in TIMES_S:
        w = scenario.disturbance.wrench(t, x)
        np.testing.assert_allclose(w.moment_body_Nm, [d_mx(t), 0.0, 0.0], rtol=1e-13, atol=0)
        np.testing.assert_array_equal(w.force_world_N, np.zeros(3))


def test_side_force_only_matches_eq_side_force_dist_along_body_y():
    scenario = load_scenario("case2_side_force_only")
    x = _tilted_moving_state()
    body_y_world = quat_to_rotmat(x[6:10])[:, 1]
    for t in TIMES_S:
        w = scenario.disturbance.wrench(t, x)
        np.testing.assert_allclose(w.force_world_N, d_fy(t) * body_y_world, rtol=1e-12, atol=1e-16)
        np.testing.assert_array_equal(w.moment_body_Nm, np.zeros(3))


def test_case2_is_the_sum_of_roll_moment_and_side_force():
    scenario = load_scenario("case2")
    x = _tilted_moving_state()
    R = quat_to_rotmat(x[6:10])
    for t in TIMES_S:
        w = scenario.disturbance.wrench(t, x)
        np.testing.assert_allclose(w.moment_body_Nm, [d_mx(t), 0, 0], rtol=1e-13)
        np.testing.assert_allclose(w.force_world_N, R @ [0, d_fy(t), 0], rtol=1e-12, atol=1e-16)


def test_case3_adds_quadratic_body_drag():
    scenario = load_scenario("case3")
    x = _tilted_moving_state()
    R = quat_to_rotmat(x[6:10])
    cd = CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M
    for t in TIMES_S:
        w = scenario.disturbance.wrench(t, x)
        expected = R @ [0, d_fy(t), 0] + _drag_force_world(x, cd)
        np.testing.assert_allclose(w.force_world_N, expected, rtol=1e-12, atol=1e-16)
        np.testing.assert_allclose(w.moment_body_Nm, [d_mx(t), 0, 0], rtol=1e-13)


def test_drag_opposes_body_velocity_and_grows_with_its_square():
    drag = QuadraticDrag(drag_coefficient_kg_per_m=(0.01, 0.02, 0.03))
    x = hover_state()
    x[6:10] = quat_from_axis_angle([0, 0, 1], math.pi / 2)  # yawed 90°: body x = world y
    x[3:6] = [0.0, 2.0, 0.0]  # flying forward along body x at 2 m/s
    f = drag.wrench(0.0, x).force_world_N
    np.testing.assert_allclose(f, [0.0, -0.01 * 4.0, 0.0], atol=1e-15)
    x[3:6] = [0.0, -3.0, -1.0]  # backwards and down
    f = drag.wrench(0.0, x).force_world_N
    np.testing.assert_allclose(f, [0.0, 0.01 * 9.0, 0.03 * 1.0], atol=1e-15)
    # drag never does positive work
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = _tilted_moving_state()
        x[3:6] = rng.normal(size=3)
        assert drag.wrench(0.0, x).force_world_N @ x[3:6] <= 0.0


def test_world_and_body_frames_differ_only_by_rotation():
    x = _tilted_moving_state()
    R = quat_to_rotmat(x[6:10])
    world = ConstantForce(force_N=(0.1, -0.2, 0.3), frame="world").wrench(0.0, x)
    body = ConstantForce(force_N=(0.1, -0.2, 0.3), frame="body").wrench(0.0, x)
    np.testing.assert_allclose(world.force_world_N, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(body.force_world_N, R @ [0.1, -0.2, 0.3], rtol=1e-13)
    s_world = SideForce(frame="world").wrench(2.0, x).force_world_N
    np.testing.assert_allclose(s_world, [0.0, d_fy(2.0), 0.0], rtol=1e-13)


def test_sum_is_the_sum_of_its_parts_and_empty_is_zero():
    x = _tilted_moving_state()
    parts = (RollMoment(), SideForce(), QuadraticDrag())
    total = DisturbanceSum(parts).wrench(3.3, x)
    acc = Wrench.zero()
    for p in parts:
        acc = acc + p.wrench(3.3, x)
    np.testing.assert_allclose(total.force_world_N, acc.force_world_N, rtol=1e-14)
    np.testing.assert_allclose(total.moment_body_Nm, acc.moment_body_Nm, rtol=1e-14)
    nothing = DisturbanceSum().wrench(1.0, x)
    assert not np.any(nothing.force_world_N) and not np.any(nothing.moment_body_Nm)


def test_any_object_with_wrench_can_join_a_sum():
    class Gust:
        def wrench(self, t_s, x):
            return Wrench(np.array([0.01 * t_s, 0.0, 0.0]), np.array([0.0, 0.0, 1e-5]))

    x = _tilted_moving_state()
    w = DisturbanceSum((Gust(), RollMoment())).wrench(2.0, x)
    np.testing.assert_allclose(w.force_world_N, [0.02, 0.0, 0.0])
    np.testing.assert_allclose(w.moment_body_Nm, [d_mx(2.0), 0.0, 1e-5])


def test_registry_names_the_sources():
    assert {"roll_moment", "side_force", "quadratic_drag"} <= set(DISTURBANCES)
    assert DISTURBANCES["roll_moment"] is RollMoment


def test_plant_feels_the_case1_moment():
    """Hover thrust, no control: ω̇_x equals J⁻¹ d_Mx, so ω_x(T) = ∫ d_Mx / Jxx."""
    vehicle = load_vehicle("crazyflie_sim")
    plant = Plant(vehicle, load_scenario("case1"))
    plant.reset(hover_state())
    np.testing.assert_allclose(plant.disturbance_wrench().moment_body_Nm, [d_mx(0.0), 0, 0])
    for _ in range(50):  # 0.1 s: the attitude stays small enough for ω_x alone to respond
        plant.step([vehicle.mass_kg * GRAVITY_MPS2, 0, 0, 0])
    T = 0.1
    integral = 5e-4 * (1 - math.cos(0.75 * T)) / 0.75 + 6e-4 * T
    jxx = vehicle.inertia[0, 0]
    assert plant.x[10] == pytest.approx(integral / jxx, rel=1e-9)
