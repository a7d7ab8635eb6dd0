"""Slung payload: pendulum period, static weight, momentum, attaching schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.payload import (
    PayloadPiece,
    PayloadSchedule,
    PayloadState,
    attach_piece,
    cable_mode_amplification,
    cable_tension_N,
    pendulum_period_s,
)
from firmware_sim.plant import Plant
from firmware_sim.scenario import Scenario, load_scenario
from quadcommon.integrators import dopri5_step
from quadcommon.state import GRAVITY_MPS2, hover_state

G = GRAVITY_MPS2


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("crazyflie_sim")


def _schedule(mass_kg=0.002, t_s=0.0, **cable) -> PayloadSchedule:
    return PayloadSchedule(pieces=(PayloadPiece(attach_time_s=t_s, mass_kg=mass_kg),), **cable)


def _zero_crossing_period(t: np.ndarray, x: np.ndarray) -> float:
    """Mean period from the upward zero crossings of x(t) (linear interpolation)."""
    idx = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    times = t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])
    return float(np.mean(np.diff(times)))


def test_small_swing_period_from_a_fixed_point_is_2pi_sqrt_L_over_g():
    sched = _schedule(cable_damping_Ns_per_m=0.0)
    m = 0.002

    def f(t, y):  # payload only, anchor fixed at the origin
        tension, ex, ey, ez = cable_tension_N(sched, y[0:3], y[3:6])
        return np.array(
            [y[3], y[4], y[5], -tension * ex / m, -tension * ey / m, -tension * ez / m - G]
        )

    L = sched.cable_length_m + m * G / sched.cable_stiffness_N_per_m  # statically stretched
    theta0 = 0.02  # rad
    y = np.array([L * math.sin(theta0), 0.0, -L * math.cos(theta0), 0.0, 0.0, 0.0])
    h, n = 0.002, 3000
    xs = np.empty(n + 1)
    xs[0] = y[0]
    for k in range(n):
        y = dopri5_step(f, k * h, y, h)
        xs[k + 1] = y[0]
    period = _zero_crossing_period(np.arange(n + 1) * h, xs)
    assert period == pytest.approx(pendulum_period_s(L), rel=2e-3)
    assert pendulum_period_s(0.2) == pytest.approx(2 * math.pi * math.sqrt(0.2 / G))


def test_swing_under_a_free_hovering_vehicle_has_the_two_body_period(vehicle):
    m = 0.002
    plant = Plant(vehicle, Scenario("swing", payload=_schedule(m)))
    plant.reset(hover_state())
    state = plant.payload
    assert state is not None and state.attached and state.mass_kg == m
    # Displace the payload sideways along the (stretched) cable's circle.
    L = 0.2 + m * G / 100.0
    plant.set_payload_state([L * math.sin(0.03), 0.0, -L * math.cos(0.03)], np.zeros(3))
    u = [(vehicle.mass_kg + m) * G, 0.0, 0.0, 0.0]
    n = 2000
    rel = np.empty(n + 1)
    rel[0] = plant.payload.position_m[0] - plant.x[0]
    for k in range(n):
        plant.step(u)
        rel[k + 1] = plant.payload.position_m[0] - plant.x[0]
    period = _zero_crossing_period(np.arange(n + 1) * plant.dt_s, rel)
    expected = pendulum_period_s(L, m, vehicle.mass_kg)
    assert period == pytest.approx(expected, rel=3e-3)
    assert abs(expected - pendulum_period_s(L)) / expected > 0.02  # the two differ


def test_total_momentum_of_vehicle_and_payload_is_conserved(vehicle):
    """Thrust balances both weights, so the cable's internal force cannot change the sum."""
    m = 0.002
    plant = Plant(vehicle, Scenario("swing", payload=_schedule(m)))
    x0 = hover_state()
    x0[3:6] = [0.3, -0.2, 0.1]
    plant.reset(x0)
    hanging = plant.payload
    # the payload swings and bounces on the cable
    plant.set_payload_state(hanging.position_m, hanging.velocity_mps + np.array([0.5, 0.4, 0.0]))
    M = vehicle.mass_kg

    def momentum():
        return M * plant.x[3:6] + m * plant.payload.velocity_mps

    p0 = momentum()
    for _ in range(1000):
        plant.step([(M + m) * G, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(momentum(), p0, atol=1e-13)
    assert np.linalg.norm(plant.payload_force_world_N()) > 0.0


def test_hover_thrust_rises_by_the_payload_weight(vehicle):
    """A PID on height holds the vehicle still; once the payload hangs still its thrust is
    (M + m) g and the cable pulls m g straight down."""
    m = 0.002
    plant = Plant(vehicle, Scenario("p", payload=_schedule(m, t_s=0.5)))
    plant.reset(hover_state((0.0, 0.0, 1.0)))
    M = vehicle.mass_kg
    kp, kd, ki = 12.0, 6.0, 8.0  # on acceleration: a triple pole at -2 rad/s
    integral = 0.0
    thrusts = []
    for _ in range(4000):  # 8 s
        z, vz = plant.x[2], plant.x[5]
        e = 1.0 - z
        integral += e * plant.dt_s
        eta = M * (G + kp * e - kd * vz + ki * integral)
        plant.step([eta, 0.0, 0.0, 0.0])
        thrusts.append(eta)
    assert thrusts[200] == pytest.approx(M * G, rel=1e-9)  # before the payload
    assert thrusts[-1] - M * G == pytest.approx(m * G, rel=5e-3)
    assert plant.x[2] == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(plant.payload_force_world_N(), [0, 0, -m * G], rtol=5e-3, atol=1e-9)
    below = plant.x[0:3] - plant.payload.position_m
    np.testing.assert_allclose(below, [0.0, 0.0, 0.2 + m * G / 100.0], atol=1e-5)


def test_slack_cable_does_not_push():
    sched = _schedule()
    assert cable_tension_N(sched, (0.0, 0.0, -0.1), (0.0, 0.0, 5.0))[0] == 0.0
    # taut but the ends approaching fast: damping may not make the tension negative
    assert cable_tension_N(sched, (0.0, 0.0, -0.2001), (0.0, 0.0, 50.0))[0] == 0.0
    t, *e = cable_tension_N(sched, (0.0, 0.0, -0.21), (0.0, 0.0, 0.0))
    assert t == pytest.approx(1.0) and e == pytest.approx([0.0, 0.0, -1.0])


def test_a_joining_piece_keeps_the_momentum_of_the_hanging_mass():
    sched = PayloadSchedule(
        pieces=(
            PayloadPiece(attach_time_s=1.0, mass_kg=0.002),
            PayloadPiece(attach_time_s=2.0, mass_kg=0.001),
        )
    )
    first = attach_piece(sched, None, sched.pieces[0], (1.0, 2.0, 3.0), (0.4, 0.0, 0.0))
    np.testing.assert_allclose(first.position_m, [1.0, 2.0, 3.0 - 0.2 - 0.002 * G / 100.0])
    np.testing.assert_allclose(first.velocity_mps, [0.4, 0.0, 0.0])
    swinging = PayloadState(first.position_m, np.array([0.5, -0.1, 0.0]), 0.002, True)
    second = attach_piece(sched, swinging, sched.pieces[1], (1.0, 2.0, 3.0), (0.4, 0.0, 0.0))
    assert second.mass_kg == pytest.approx(0.003)
    # momentum of the lump = momentum of the old mass + the piece moving with it
    np.testing.assert_allclose(second.mass_kg * second.velocity_mps, 0.003 * swinging.velocity_mps)


def test_periodic_schedule_attaches_five_pieces_every_15_s(vehicle):
    scenario = load_scenario("payload_periodic")
    assert scenario.payload.total_mass_kg == pytest.approx(0.0049)
    times = [p.attach_time_s for p in scenario.payload.pieces]
    np.testing.assert_allclose(times, 18.5 + 15.0 * np.arange(5))
    plant = Plant(vehicle, scenario)
    M = vehicle.mass_kg
    masses = {}
    for t0 in (18.49, 18.5, 33.5, 50.0, 78.5, 90.0):
        plant.reset(hover_state(), t_s=t0 - 0.01)
        for _ in range(5):
            plant.step([(M + scenario.payload.mass_at(t0)) * G, 0, 0, 0])
        masses[t0] = plant.payload.mass_kg
    assert masses == pytest.approx(
        {18.49: 0.0, 18.5: 0.00098, 33.5: 0.00196, 50.0: 0.00294, 78.5: 0.0049, 90.0: 0.0049}
    )


def test_2g_payload_attaches_at_18_5_s_and_the_vehicle_starts_to_sink(vehicle):
    plant = Plant(vehicle, load_scenario("payload_2g"))
    plant.reset(hover_state(), t_s=18.0)
    u = [vehicle.mass_kg * G, 0.0, 0.0, 0.0]
    for _ in range(249):
        plant.step(u)
    assert not plant.payload.attached
    assert np.linalg.norm(plant.x[0:3]) < 1e-9
    plant.step(u)  # t = 18.5: the piece joins
    assert plant.payload.attached and plant.payload.mass_kg == 0.002
    for _ in range(250):
        plant.step(u)
    # the vehicle carries an extra m g it does not compensate: it accelerates down at
    # about m g / (M + m) once the cable has settled
    assert plant.x[5] < -0.9 * 0.5 * 0.002 * G / (vehicle.mass_kg + 0.002)


def test_schedule_validation():
    with pytest.raises(ValueError, match="attach_time_s"):
        PayloadSchedule(
            pieces=(
                PayloadPiece(attach_time_s=2.0, mass_kg=0.001),
                PayloadPiece(attach_time_s=1.0, mass_kg=0.001),
            )
        )


def test_too_stiff_a_cable_is_refused(vehicle):
    stiff = _schedule(cable_stiffness_N_per_m=1e5)
    with pytest.raises(ValueError, match="too stiff"):
        Plant(vehicle, Scenario("stiff", payload=stiff))


def test_cable_mode_amplification_is_dopri5_stability_function():
    # undamped and stiff: Dormand–Prince is slightly unstable on the imaginary axis
    undamped = _schedule(0.002, cable_stiffness_N_per_m=1.0, cable_damping_Ns_per_m=0.0)
    mu = 0.002 * 0.04 / 0.042
    h = 2.0 / math.sqrt(1.0 / mu)  # h ω = 2
    assert cable_mode_amplification(undamped, 0.04, h) == pytest.approx(1.0318, abs=1e-3)
    # at small h ω the amplification is |e^{hλ}| = 1 to 5th order
    assert cable_mode_amplification(undamped, 0.04, 0.01 * h) == pytest.approx(1.0, abs=1e-12)
    # the shipped cable is damped by the method and the cable at the 2 ms step
    shipped = load_scenario("payload_periodic").payload
    assert cable_mode_amplification(shipped, 0.04, 0.002) < 0.97


def test_payload_stays_bounded_over_a_long_periodic_flight(vehicle):
    """All five pieces, 90 s of hover thrust matched to the load: no numerical blow-up."""
    scenario = load_scenario("payload_periodic")
    plant = Plant(vehicle, scenario)
    plant.reset(hover_state(), t_s=78.0)
    M = vehicle.mass_kg
    for _ in range(1000):
        plant.step([(M + scenario.payload.mass_at(plant.t_s)) * G, 0.0, 0.0, 0.0])
    hanging = plant.payload
    assert hanging.mass_kg == pytest.approx(0.0049)
    below = plant.x[0:3] - hanging.position_m
    np.testing.assert_allclose(below, [0.0, 0.0, 0.2 + 0.0049 * G / 100.0], atol=2e-4)
