"""The station model's data, lag and shipped model (docs/learning.md, "Ground-station model")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from groundstation.control.controllers import build_controller
from groundstation.control.levels import AccelReference
from groundstation.control.limits import limit_acceleration
from groundstation.experiments.collection import load_steps
from groundstation.learning.lag import fit_fir, fit_lag, lag_weights, lagged_input
from groundstation.learning.model_card import load_card
from groundstation.learning.train import TrainingConfig, knode_rhs
from groundstation.models.knode import double_integrator_xdot, load_model
from groundstation.station.excitation import Excitation, ExcitationConfig
from groundstation.station.station_card import HOVER_TOLERANCE_MPS2, SLOPE_BOUND, physics_slices
from groundstation.station.station_config import DEFAULT_GS_MODEL
from groundstation.station.training import (
    LagModel,
    lagged_flight,
    load_station_model_config,
    rk4_rollout,
)
from quadcommon.config import ConfigError, parse_config

# ---- excitation -------------------------------------------------------------------------------


def test_aprbs_dither_is_bounded_piecewise_constant_and_reproducible():
    cfg = ExcitationConfig(kind="aprbs", amplitude_mps2=(0.5, 0.4, 1.0), seed=3)
    exc = Excitation(cfg, start_s=4.0, end_s=20.0)
    tau = np.arange(0.0, 21.0, 0.01)
    d = np.array([exc(t) for t in tau])
    assert np.all(d[tau < 4.0] == 0.0) and np.all(d[tau >= 20.0] == 0.0)
    on = (tau >= 4.0) & (tau < 20.0)
    assert np.all(np.abs(d[on]) <= np.array(cfg.amplitude_mps2) + 1e-12)
    # Levels spread over the range (not binary) and are held for hold_min_s .. hold_max_s.
    assert np.ptp(d[on, 2]) > 1.5
    switches = np.flatnonzero(np.any(np.diff(d[on], axis=0) != 0, axis=1))
    x_switch = tau[on][1:][np.diff(d[on, 0]) != 0]
    holds = np.diff(x_switch)
    assert holds.min() >= cfg.hold_min_s - 0.011 and holds.max() <= cfg.hold_max_s + 0.011
    assert len(switches) > 16 / cfg.hold_max_s
    again = Excitation(cfg, 4.0, 20.0)
    np.testing.assert_array_equal(d, [again(t) for t in tau])
    other = Excitation(dataclasses.replace(cfg, seed=4), 4.0, 20.0)
    assert not np.array_equal(d, [other(t) for t in tau])
    none = Excitation(ExcitationConfig(), 4.0, 20.0)
    assert not none.active and np.all(none(10.0) == 0.0)


def test_excitation_amplitudes_are_bounded_by_the_tilt_limit():
    with pytest.raises(ConfigError, match="tilt"):
        parse_config(
            {"kind": "aprbs", "amplitude_mps2": [2.0, 2.0, 1.0], "max_tilt_rad": 0.2},
            ExcitationConfig,
            "test",
        )
    with pytest.raises(ConfigError, match="amplitude_mps2"):
        parse_config({"kind": "aprbs", "amplitude_mps2": [0.1, 0.1, 3.0]}, ExcitationConfig, "t")


def test_the_dither_is_sent_within_the_limits_and_l1_is_told_the_sent_value():
    ctrl = build_controller(
        "l1_mpc", None, level="acceleration", mpc="accel_ipopt", l1_config="gs_translational",
        period_s=0.01, mpc_budget_s=10.0,
    )  # fmt: skip
    told = []
    real_step = ctrl.l1.step

    def spy(state, x, u_applied, **kw):
        told.append(np.array(u_applied))
        return real_step(state, x, u_applied, **kw)

    ctrl.level.l1.step = spy
    p = np.tile([0.0, 0.0, 1.0], (21, 1))
    ref = AccelReference(p, np.zeros((21, 3)), np.zeros((20, 3)))
    x6 = np.array([0.0, 0, 1, 0, 0, 0])
    c = ctrl.mpc.config
    sent = []
    for dither in ([0.3, 0.2, -1.0], [4.0, 0.0, 3.0], [0.0, 0.0, 0.0]):  # 2nd: magnitude limit
        step = ctrl.update(0.0, x6, ref, 0.01, dither=np.array(dither))
        want = limit_acceleration(
            step.mpc_u0 + step.u_l1 + dither, c.accel_max_mps2, c.tilt_max_rad, c.gravity_mps2
        )
        np.testing.assert_allclose(step.u, want, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(step.dither, dither)
        sent.append(step.u)
    assert np.linalg.norm(sent[1]) <= c.accel_max_mps2 + 1e-12
    # The L1 predictor is propagated with the setpoint sent the step before, dither included.
    np.testing.assert_array_equal(told[1], sent[0])
    np.testing.assert_array_equal(told[2], sent[1])
    assert ctrl.update(0.0, x6, ref, 0.01).dither is None


# ---- lag ---------------------------------------------------------------------------------------


def _simulate_lag_means(a_cmd, tau_s, delay_s, period_s, fine=200):
    """Per-period means of the delayed first-order lag, stepped exactly on a fine grid."""
    h = period_s / fine
    t = np.arange(len(a_cmd) * fine) * h
    idx = np.floor((t - delay_s) / period_s + 1e-9).astype(int)
    u = np.where(idx >= 0, a_cmd[np.clip(idx, 0, len(a_cmd) - 1)], 0.0)
    decay = math.exp(-h / tau_s)
    y, mean = 0.0, np.zeros(len(t))
    for i in range(len(t)):  # over a fine step with u held: exact mean and end value
        mean[i] = u[i] + (y - u[i]) * (tau_s / h) * (1.0 - decay)
        y = u[i] + (y - u[i]) * decay
    return mean.reshape(-1, fine).mean(axis=1)


@pytest.mark.parametrize(("tau_s", "delay_s"), [(0.012, 0.0), (0.1, 0.022), (0.03, 0.015)])
def test_lag_weights_are_the_means_of_the_delayed_lag(tau_s, delay_s):
    T = 0.01
    w = lag_weights(tau_s, delay_s, T)
    assert w.sum() == pytest.approx(1.0, abs=1e-12) and np.all(w >= -1e-15)
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, 80)
    got = lagged_input(np.concatenate([np.zeros(len(w)), a])[:, None], w)[len(w) :, 0]
    want = _simulate_lag_means(np.concatenate([np.zeros(len(w)), a]), tau_s, delay_s, T)[len(w) :]
    np.testing.assert_allclose(got, want, atol=2e-4)
    # No lag, no delay: the setpoint itself; a delay of one period: the previous setpoint.
    np.testing.assert_allclose(lag_weights(0.0, 0.0, T), [1.0, 0.0])
    np.testing.assert_allclose(lag_weights(0.0, T, T), [0.0, 1.0, 0.0], atol=1e-12)


def test_fit_lag_and_fir_recover_a_known_response():
    T, tau, delay, gain, c = 0.01, 0.04, 0.02, 0.9, -0.5
    rng = np.random.default_rng(1)
    a = np.repeat(rng.uniform(-1, 1, (300, 3)), 5, axis=0)  # held 50 ms, like a dither
    w = lag_weights(tau, delay, T)
    vdot = gain * lagged_input(a, w) + c
    v = np.concatenate([np.zeros((1, 3)), np.cumsum(vdot * T, axis=0)])[:-1]
    fit = fit_lag(v, a, T, (0, 1, 2), tau_max_s=0.1, delay_max_s=0.04)
    assert fit.tau_s == pytest.approx(tau, abs=0.0021)
    assert fit.delay_s == pytest.approx(delay, abs=0.0021)
    assert fit.gain == pytest.approx(gain, rel=1e-3) and fit.intercept_mps2 == pytest.approx(c)
    fir = fit_fir(v, a, T, n_taps=len(w))
    np.testing.assert_allclose(fir.taps[2], gain * w, atol=1e-9)


# ---- the shipped model -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def shipped():
    return load_model(DEFAULT_GS_MODEL)


def test_shipped_station_model_has_the_physical_slope(shipped):
    """Along the 1 m circle at hover and at 0.4 m/s, |∂d_z/∂a_z| ≤ 0.5 for a_z in ±1.5."""
    phys = physics_slices(shipped, n_phase=8, n_a=61)  # recomputed, not read from the card
    assert phys["max_abs_slope"] <= SLOPE_BOUND
    for body in phys["speeds"].values():
        # d_z(a_z = 0) is the mass residual, (32/34 − 1) g = −0.58 m/s², to within 0.15.
        truth = phys["physics_d_z_at_a_z_0_mps2"]
        assert body["d_z_at_a_z_0_mps2"] == pytest.approx(truth, abs=HOVER_TOLERANCE_MPS2)
    # The position columns and the kinematic rows are structurally zero.
    net = shipped.residual()
    assert torch.all(net.W1[:, 0:3] == 0) and torch.all(net.W2[0:3] == 0)


def test_shipped_station_model_predicts_the_validation_flight(shipped):
    """Recomputed from the committed validation flight, not read from the card: the 1 s
    open-loop velocity error is at most half the nominal model's."""
    sm = load_station_model_config("gs_knode4")
    training = shipped.training
    val = load_steps(sm.validation_flight).flight_data()
    train = [load_steps(n).flight_data() for n in sm.train_flights]
    # The model was trained on exactly these committed flights.
    assert training["data_sha256"] == [f.content_hash() for f in train] + [val.content_hash()]
    lag = LagModel.from_dict(training["lag"])
    val_l = lagged_flight(val, lag)
    val_raw = val.slice(len(val) - len(val_l), len(val))
    cfg = parse_config(training["config"], TrainingConfig, "the model's training record")
    assert cfg.hidden == 4
    n = round(cfg.eval_horizon_s / val.dt_s)
    starts = np.arange(0, len(val_raw) - n, 10)
    idx = starts[:, None] + np.arange(n)[None, :]
    x0 = torch.tensor(val_raw.x[starts])
    u = torch.tensor(val_raw.u[idx])
    dt = torch.full(idx.shape, val.dt_s, dtype=torch.float64)
    truth = val_raw.x[idx + 1, 3:6]
    net = shipped.residual()
    with torch.no_grad():
        knode = rk4_rollout(knode_rhs(double_integrator_xdot, net), x0, u, dt).numpy()
        nominal = rk4_rollout(double_integrator_xdot, x0, u, dt).numpy()
    rmse = lambda p: float(np.sqrt(np.mean((p[..., 3:6] - truth) ** 2)))  # noqa: E731
    assert rmse(knode) <= 0.5 * rmse(nominal)
    card = load_card(DEFAULT_GS_MODEL)
    assert card["passed"]
    v = card["prediction"]["validation"]
    card_ratio = v["knode"]["multi_step"]["v"] / v["nominal"]["multi_step"]["v"]
    assert card_ratio == pytest.approx(rmse(knode) / rmse(nominal), rel=0.1)
