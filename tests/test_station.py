"""The ground station's pure parts and its in-process lockstep flight."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.emulator import load_emulator_config
from groundstation.control.limits import limit_acceleration, tilt_rad
from groundstation.experiments.inproc import fly_in_process
from groundstation.link.samples import PoseSample
from groundstation.metrics import recovery_time_s
from groundstation.reference import load_trajectory
from groundstation.station.core import StationInputs, build_station_core
from groundstation.station.estimation import VelocityEstimator, world_acceleration
from groundstation.station.mission import Mission
from groundstation.station.station_config import load_station_config
from groundstation.station.watchdog import MocapWatchdog

G = 9.81
TILT = math.pi / 4

finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.tuples(finite, finite, finite), st.floats(0.5, 30.0))
def test_limited_acceleration_respects_tilt_and_magnitude(a, a_max):
    out = limit_acceleration(a, a_max, TILT, G)
    assert np.all(np.isfinite(out))
    assert np.linalg.norm(out) <= a_max * (1 + 1e-12)
    assert tilt_rad(out, G) <= TILT + 1e-12
    assert out[2] + G >= 0.5 - 1e-12  # thrust never points down


def test_acceleration_inside_the_limits_is_unchanged_and_nan_is_refused():
    a = np.array([1.0, -2.0, 0.5])
    np.testing.assert_array_equal(limit_acceleration(a, 5.0, TILT, G), a)
    with pytest.raises(ValueError, match="not finite"):
        limit_acceleration([np.nan, 0, 0], 5.0, TILT, G)
    # 45° exactly: horizontal 9.81 at a_z = 0 is the edge; beyond it is scaled back.
    out = limit_acceleration([20.0, 0.0, 0.0], 100.0, TILT, G)
    assert out[0] == pytest.approx(G)


def test_velocity_filter_is_exact_for_constant_velocity_and_half_a_sample_late_on_a_ramp():
    dt, v0, acc = 0.01, np.array([0.3, -0.2, 0.1]), np.array([0.5, 0.0, -0.4])
    est = VelocityEstimator(tau_s=0.05)
    for k in range(200):
        v = est.update(k * dt, v0 * k * dt, np.zeros(3))
    np.testing.assert_allclose(v, v0, atol=1e-9)
    # p = a t²/2 with the true acceleration fed in: the steady state is the mid-interval
    # velocity a (t − dt/2), whatever tau (the finite difference is a central one).
    est = VelocityEstimator(tau_s=0.05)
    for k in range(400):
        t = k * dt
        v = est.update(t, 0.5 * acc * t**2, acc)
    np.testing.assert_allclose(v, acc * (t - dt / 2), atol=1e-9)


def test_velocity_filter_attenuates_mocap_noise():
    rng = np.random.default_rng(0)
    dt, sigma = 0.01, 5e-4
    est = VelocityEstimator(tau_s=0.05)
    raw, filt = [], []
    p_prev = None
    for k in range(3000):
        p = rng.normal(0, sigma, 3)
        filt.append(est.update(k * dt, p, np.zeros(3)))
        if p_prev is not None:
            raw.append((p - p_prev) / dt)
        p_prev = p
    ratio = np.std(filt[100:]) / np.std(raw)
    alpha = 0.05 / 0.06
    # White position noise σ: the finite difference has variance 2σ²/dt²; through the
    # filter (1 − α)(1 − z⁻¹)/(1 − α z⁻¹) the variance gain is (1 − α)² 2/(1 + α) / dt²,
    # so the std ratio is (1 − α)/sqrt(1 + α).
    assert ratio == pytest.approx((1 - alpha) / np.sqrt(1 + alpha), rel=0.05)


def test_world_acceleration_from_the_accelerometer_at_rest_is_zero():
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # any yaw, level
    np.testing.assert_allclose(world_acceleration([0, 0, G], q, G), 0.0, atol=1e-12)


def test_watchdog_detects_staleness_within_50_ms_and_lands_after_half_a_second():
    w = MocapWatchdog(stale_after_s=0.03, land_after_s=0.5, nominal_period_s=0.01)
    t = 0.0
    for k in range(10):
        t = k * 0.01
        w.sample(t, t)
        assert not w.stale(t)
    last = t
    detected = None
    for k in range(1, 200):  # the station still steps every period, no poses
        now = last + k * 0.01
        if w.stale(now) and detected is None:
            detected = now
        if w.should_land(now):
            land = now
            break
    assert detected - last <= 0.05
    assert land - detected == pytest.approx(0.5, abs=0.011)
    w.sample(land + 0.1, land + 0.1)  # a jump of stamps is a gap
    assert w.gaps == 1 and not w.stale(land + 0.1)


def test_mission_is_continuous_and_starts_and_ends_the_climb_at_rest():
    traj = load_trajectory("circle_1m_0p4mps")
    m = Mission(traj, (0.2, -0.1, 0.0), takeoff_s=3.0, settle_s=1.0, duration_s=10.0)
    t = np.arange(0, m.end_s, 0.001)
    p, v, _a = m.sample(t)
    assert np.max(np.abs(np.diff(p, axis=0))) < 1e-3
    assert np.max(np.abs(np.diff(v, axis=0))) < 1e-2
    np.testing.assert_allclose(p[0], [0.2, -0.1, 0.0])
    np.testing.assert_allclose(v[0], 0.0, atol=1e-12)
    goal = traj.flat(0.0).position_m
    p3, v3, _a3 = m.sample([3.0])
    np.testing.assert_allclose(p3[0], goal, atol=1e-12)
    np.testing.assert_allclose(v3[0], 0.0, atol=1e-12)
    # The climb's velocity integrates to its displacement (quintic closed form).
    climb = t < 3.0
    np.testing.assert_allclose(np.trapezoid(v[climb], t[climb], axis=0), goal - p[0], atol=1e-5)


def test_recovery_time_definition():
    t = np.arange(0, 10, 0.1)
    e = np.where((t > 5) & (t < 7.05), 0.1, 0.0)
    assert recovery_time_s(t, e, 5.0, 0.05) == pytest.approx(2.1, abs=1e-9)
    assert recovery_time_s(t, np.zeros_like(t), 5.0) == 0.0
    assert recovery_time_s(t, np.where(t > 5, 1.0, 0.0), 5.0) == math.inf


def _short_config(controller: str, duration_s: float = 4.0):
    c = load_station_config()
    mission = dataclasses.replace(c.mission, duration_s=duration_s, takeoff_s=2.0, settle_s=0.5)
    return dataclasses.replace(c, controller=controller, mission=mission)


def test_mission_clock_is_measurement_time_not_a_step_count():
    """Jittered arrivals, steps taken without a pose and a dropout leave the mission clock on
    the poses' stamps: it moves by their difference, exact whole periods on a 100 Hz grid,
    the stamp difference itself off it (a 120 Hz mocap)."""
    core = build_station_core(_short_config("mpc", duration_s=10.0))
    q = np.array([1.0, 0, 0, 0])
    rng = np.random.default_rng(0)
    expected_steps = 0
    stamps = [k * 0.01 for k in range(40) if k != 17]  # one dropout
    rec = None
    for stamp in stamps:
        arrival = stamp + 0.005 * rng.random()
        rec = core.step(StationInputs(arrival, PoseSample(stamp, np.zeros(3), q), arrival))
        assert rec.command is not None
        assert rec.mission_t_s == pytest.approx(stamp, abs=1e-12)
        expected_steps += 1
        if stamp in (0.05, 0.2, 0.3):  # overdue: a step with no pose, which moves nothing
            rec = core.step(StationInputs(arrival + 0.004))
            assert rec.command is not None and rec.mission_t_s == pytest.approx(stamp, abs=1e-12)
    # Exactly a whole number of periods: the sum is of 0.01 and 0.02 terms, on the table grid.
    assert rec.mission_t_s == pytest.approx(0.39, abs=1e-12)
    idx = rec.mission_t_s / 0.01
    assert abs(idx - round(idx)) < 1e-9
    # 120 Hz stamps: the clock follows them, not the 10 ms period.
    core = build_station_core(_short_config("mpc", duration_s=10.0))
    for k in range(60):
        t = k / 120
        rec = core.step(StationInputs(t + 0.002, PoseSample(t, np.zeros(3), q), t + 0.002))
    assert rec.mission_t_s == pytest.approx(59 / 120, abs=1e-9)
    # Lockstep (a pose every period): one period a step, summed exactly as before.
    core = build_station_core(_short_config("mpc", duration_s=10.0))
    total = 0.0
    for k in range(30):
        rec = core.step(StationInputs(k * 0.01, PoseSample(k * 0.01, np.zeros(3), q)))
        assert rec.mission_t_s == total
        total += 0.01


def test_core_holds_on_stale_mocap_lands_and_resumes_only_on_command():
    core = build_station_core(_short_config("l1_mpc"))
    q = np.array([1.0, 0, 0, 0])
    t = 0.0
    for k in range(50):
        t = k * 0.01
        rec = core.step(StationInputs(t, PoseSample(t, np.array([0, 0, 0.0]), q)))
    assert rec.phase == "track" and rec.setpoint_mps2 is not None
    tau = core.mission_t_s
    # Mocap stops: hover (zero acceleration) within 50 ms, mission clock frozen.
    phases = []
    for k in range(1, 80):
        rec = core.step(StationInputs(t + k * 0.01))
        phases.append((rec.phase, rec.action))
        if rec.phase == "hold":
            np.testing.assert_array_equal(rec.setpoint_mps2, 0.0)
    first_hold = next(i for i, (p, _) in enumerate(phases) if p == "hold") + 1
    assert first_hold * 0.01 <= 0.05
    assert core.mission_t_s - tau <= 0.03 + 1e-9  # tracks on the last pose until stale
    assert ("land", "land") in phases  # after 0.5 s stale
    land_at = phases.index(("land", "land")) + 1
    assert (land_at - first_hold) * 0.01 == pytest.approx(0.5, abs=0.02)

    # A fresh core: mocap comes back before the landing timeout -> still holding until resume.
    core = build_station_core(_short_config("l1_mpc"))
    for k in range(50):
        t = k * 0.01
        core.step(StationInputs(t, PoseSample(t, np.array([0, 0, 0.0]), q)))
    for k in range(1, 10):
        core.step(StationInputs(t + k * 0.01))
    t += 0.1
    for _ in range(20):
        t += 0.01
        rec = core.step(StationInputs(t, PoseSample(t, np.array([0, 0, 0.0]), q)))
        assert rec.phase == "hold"
        np.testing.assert_allclose(rec.p_ref_m, [0, 0, 0])  # holds where the hold began
    rec = core.step(StationInputs(t + 0.01, PoseSample(t + 0.01, np.zeros(3), q), command="resume"))
    assert rec.phase == "track"
    with pytest.raises(ValueError, match="unknown station command"):
        core.step(StationInputs(t + 0.02, command="jump"))


@pytest.mark.parametrize("controller", ["mpc", "l1_knode_mpc_direct", "l1_knode_mpc_int"])
def test_in_process_lockstep_flight_tracks_the_circle(controller):
    station = build_station_core(_short_config(controller, duration_s=6.0), deadline=False)
    flight = fly_in_process(station, load_emulator_config("default"))
    assert flight.records[-1].phase == "done"
    rows = [
        (r, x)
        for r, x in zip(flight.records, flight.truth_x, strict=True)
        if r.command is not None and r.mission_t_s >= station.mission.track_start_s
    ]
    err = np.array([x[0:3] - r.p_ref_m for r, x in rows])
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    assert rmse < 0.06, rmse
    assert all(r.command.fallback == "none" for r, _ in rows)
    sp = np.array([r.setpoint_mps2 for r, _ in rows])
    assert np.all(np.isfinite(sp))


def test_prepare_between_steps_changes_nothing():
    """The realtime runner's idle-time ``prepare()`` precomputes the next reference: a flight
    with it (a mocap loss and hold included) is bit-identical to one without."""
    setpoints = {}
    for prepared in (False, True):
        station = build_station_core(_short_config("l1_knode_mpc_int", duration_s=3.0),
                                     deadline=False)  # fmt: skip
        hook = (lambda inp, rec, s=station: s.prepare()) if prepared else None
        flight = fly_in_process(
            station, load_emulator_config("default"), on_step=hook,
            drop_pose=lambda t: 2.0 <= t < 2.06,
        )  # fmt: skip
        setpoints[prepared] = [r.setpoint_mps2 for r in flight.records]
        assert any(r.phase == "hold" for r in flight.records)
    assert len(setpoints[True]) == len(setpoints[False])
    for a, b in zip(setpoints[True], setpoints[False], strict=True):
        assert (a is None and b is None) or np.array_equal(a, b)


def test_mission_table_agrees_with_direct_evaluation():
    from groundstation.station.mission import MissionTable

    m = Mission(load_trajectory("lemniscate_3m_1mps"), (0.0, 0.0, 0.0), 2.0, 1.0, 10.0)
    table = MissionTable(m, 0.01)
    taus = 0.01 * np.arange(0, 1400, 7) + 0.0  # on the grid, past the end too
    for a, b in zip(table.sample(taus), m.sample(taus), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    off = np.array([0.123456, 5.5555])
    for a, b in zip(table.sample(off), m.sample(off), strict=True):
        np.testing.assert_array_equal(a, b)


def test_mission_table_chunks_are_bitwise_the_whole_table_and_stay_few():
    from groundstation.station.mission import MissionTable

    m = Mission(load_trajectory("circle_1m_0p4mps"), (0.1, -0.2, 0.05), 3.0, 2.0, 60.0)
    whole = MissionTable(m, 0.01, chunk_rows=10**9)  # one chunk: the table built at once
    n, dt = 20, 0.1
    taus = [0.01 * k + dt * np.arange(n + 1) for k in range(0, 6000, 37)]
    taus.append(0.01 * 12 + dt * np.arange(n + 1))  # back to the start: a dropped chunk
    for chunk_rows in (1, 7, 512):
        table = MissionTable(m, 0.01, chunk_rows=chunk_rows)
        for tau in taus:
            for a, b in zip(table.sample(tau), whole.sample(tau), strict=True):
                assert a.tobytes() == b.tobytes()
            # the rows asked for and at most one chunk either side
            assert table.chunks_held <= 2 + -(-200 // chunk_rows) + 1
    with pytest.raises(ValueError, match="chunk_rows"):
        MissionTable(m, 0.01, chunk_rows=0)


def test_a_hold_nobody_resumes_ends_in_a_landing():
    cfg = _short_config("l1_mpc")
    cfg = dataclasses.replace(cfg, watchdog=dataclasses.replace(cfg.watchdog, hold_timeout_s=1.0))
    core = build_station_core(cfg)
    q = np.array([1.0, 0, 0, 0])
    t = 0.0
    for k in range(300):
        t = k * 0.01
        cmd = "hold" if k == 20 else None
        rec = core.step(StationInputs(t, PoseSample(t, np.zeros(3), q), command=cmd))
        if rec.action == "land":
            break
    assert rec.phase == "land"
    assert t == pytest.approx(0.2 + 1.0, abs=0.011)


def test_the_demo_operator_resumes_blips_but_not_outages_or_operator_holds():
    from groundstation.station.operator import BlipResumer

    core = build_station_core(_short_config("l1_mpc", duration_s=10.0))
    op = BlipResumer(core, max_blip_s=0.25)
    q = np.array([1.0, 0, 0, 0])
    t = [0.0]

    def step(pose=True, command=None):
        cmd = command or op()
        t[0] += 0.01
        pose_ = PoseSample(t[0], np.zeros(3), q) if pose else None
        return core.step(StationInputs(t[0], pose_, command=cmd))

    for _ in range(30):
        step()
    for _ in range(5):  # a 50 ms blip: hold, then resumed once mocap is back
        step(pose=False)
    assert core.phase == "hold"
    phases = [step().phase for _ in range(3)]
    assert phases[-1] == "track" and op.resumed == 1
    for _ in range(40):  # a 400 ms outage: still holding after it, waiting for a person
        step(pose=False)
    assert [step().phase for _ in range(5)] == ["hold"] * 5
    step(command="resume")
    assert core.phase == "track"
    step(command="hold")  # the operator's own hold is never resumed by it
    assert [step().phase for _ in range(5)] == ["hold"] * 5 and op.resumed == 1


def test_decide_and_finish_must_alternate():
    station = build_station_core(_short_config("mpc", duration_s=1.0), deadline=False)
    q = np.array([1.0, 0, 0, 0])
    with pytest.raises(RuntimeError, match="without decide"):
        station.finish()
    station.decide(StationInputs(0.0, PoseSample(0.0, np.zeros(3), q)))
    with pytest.raises(RuntimeError, match="twice"):
        station.decide(StationInputs(0.01, PoseSample(0.01, np.zeros(3), q)))
    rec = station.finish()
    assert rec.t_s == 0.0 and rec.setpoint_mps2 is not None
