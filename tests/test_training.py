"""KNODE training through torchdiffeq: datasets, integration, learning the mass mismatch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from groundstation.learning.dataset import (
    FlightData,
    make_windows,
    split_train_holdout,
    synthetic_flight,
)
from groundstation.learning.train import (
    SOLVERS,
    TrainingConfig,
    load_training_config,
    normalisation,
    step,
    train_knode,
)
from groundstation.models.knode import (
    INPUT_GROUPS,
    double_integrator_xdot,
    hover_thrust_N,
    layout_for,
    load_model,
    model_nominal_torch,
    save_model,
)
from groundstation.models.nominal import NominalParams, quadrotor_xdot, torch_ops
from quadcommon.config import ConfigError
from quadcommon.integrators import dopri5_step
from quadcommon.state import GRAVITY_MPS2

NOMINAL = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
TRUE_MASS_KG = 0.04
OPS = torch_ops()


def f_nominal(x, u):
    return quadrotor_xdot(x, u, NOMINAL, OPS)


@pytest.fixture(scope="module")
def flight() -> FlightData:
    # The paper's collection flight: a 3 m circle at 1 m/s, mass mismatch only, 50 Hz.
    return synthetic_flight(duration_s=20.0, true_mass_kg=TRUE_MASS_KG, seed=0)


@pytest.fixture(scope="module")
def trained(flight):
    torch.set_num_threads(1)
    config = load_training_config("sim_knode32")
    return train_knode(flight, f_nominal, config, config.layout(), nominal=NOMINAL)


# ---- data -----------------------------------------------------------------------------------


def test_windows_are_slices_of_the_recording(flight):
    win = make_windows(flight, window_len=6, stride=4)
    assert win.x.shape == (len(range(0, len(flight) - 5, 4)), 6, 13)
    assert win.u.shape == (win.x.shape[0], 5, 4)
    k = 7
    s = int(win.start_index[k])
    assert s == 4 * k
    assert np.array_equal(win.x[k], flight.x[s : s + 6])
    assert np.array_equal(win.u[k], flight.u[s : s + 5])
    assert np.allclose(win.dt_s, flight.dt_s)


def test_time_split_keeps_order_and_loses_nothing(flight):
    train, hold = split_train_holdout(flight, 0.2)
    assert len(train) + len(hold) == len(flight)
    assert len(hold) == round(0.2 * len(flight))
    assert train.t_s[-1] < hold.t_s[0]
    assert np.array_equal(np.concatenate([train.x, hold.x]), flight.x)


def test_flight_data_rejects_bad_records():
    t = np.arange(5) * 0.02
    with pytest.raises(ValueError, match="fixed sample period"):
        FlightData(np.array([0, 0.02, 0.05, 0.06, 0.08]), np.zeros((5, 6)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        FlightData(t, np.full((5, 6), np.nan), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="K = 5"):
        FlightData(t, np.zeros((4, 6)), np.zeros((5, 3)))


# ---- integration ----------------------------------------------------------------------------


def test_step_holds_the_input_and_scales_time_exactly():
    """Double integrator with held a: p' = p + v Δt + a Δt²/2 (rk4 is exact on it)."""
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.normal(size=(6, 6)))
    a = torch.tensor(rng.normal(size=(6, 3)))
    dt = torch.tensor(rng.uniform(0.005, 0.1, size=6))  # a batch of different lengths
    cfg = TrainingConfig(hidden=4, epochs=1, batch_size=1, window_steps=1, seed=0)
    out = step(double_integrator_xdot, x, a, dt, SOLVERS["rk4"](cfg))
    p, v = x[:, :3], x[:, 3:]
    expected_p = p + v * dt[:, None] + 0.5 * a * dt[:, None] ** 2
    assert torch.allclose(out[:, :3], expected_p, rtol=0, atol=1e-14)
    assert torch.allclose(out[:, 3:], v + a * dt[:, None], rtol=0, atol=1e-14)


def test_torchdiffeq_step_matches_the_plants_dopri5(flight):
    """The training integrator and firmware_sim's Dormand–Prince agree on the nominal model."""
    cfg = TrainingConfig(
        hidden=4,
        epochs=1,
        batch_size=1,
        window_steps=1,
        seed=0,
        solver="dopri5",
        rtol=1e-11,
        atol=1e-13,
    )
    x0, u0 = flight.x[500], flight.u[500]
    with torch.no_grad():
        ours = step(
            f_nominal,
            torch.tensor(x0[None]),
            torch.tensor(u0[None]),
            torch.tensor([flight.dt_s], dtype=torch.float64),
            SOLVERS["dopri5"](cfg),
        )[0].numpy()
    ref, h = x0, flight.dt_s / 20
    for i in range(20):
        ref = dopri5_step(lambda _t, y: quadrotor_xdot(y, u0, NOMINAL), i * h, ref, h)
    assert np.max(np.abs(ours - ref)) < 1e-9


# ---- training -------------------------------------------------------------------------------


@pytest.mark.slow
def test_knode_beats_the_nominal_model_on_held_out_data(trained):
    _, report = trained
    for group in ("p", "v"):
        assert report.knode.one_step[group] < 0.2 * report.nominal.one_step[group]
        assert report.knode.multi_step[group] < 0.2 * report.nominal.multi_step[group]
    # The nominal attitude model is exact here; the residual must not spoil it.
    assert report.knode.multi_step["q"] < 1e-4
    assert report.knode.multi_step["omega"] < 1e-3  # rad/s over 0.5 s
    assert report.train_loss[-1] < 0.01 * report.train_loss[0]


@pytest.mark.parametrize("where", ["mean of the flight", "circle start", "circle centre"])
def test_learned_hover_thrust_is_the_true_weight(trained, flight, where):
    """Level hover at rest, a state the circle never visited (|v| ≈ 1 m/s throughout)."""
    model, _ = trained
    position = {
        "mean of the flight": flight.x[:, :3].mean(axis=0),
        "circle start": flight.x[0, :3],
        "circle centre": [0.0, 0.0, flight.x[:, 2].mean()],
    }[where]
    eta = hover_thrust_N(model, position)
    assert eta == pytest.approx(TRUE_MASS_KG * GRAVITY_MPS2, rel=0.05)
    # ... where the nominal model alone is 25 % off.
    assert abs(eta - NOMINAL.mass_kg * GRAVITY_MPS2) > 0.15 * TRUE_MASS_KG * GRAVITY_MPS2


def test_trained_model_saves_with_its_record(trained, flight, tmp_path):
    model, report = trained
    path = tmp_path / "sim_knode32.json"
    save_model(model, path)
    loaded = load_model(path, expected_layout=layout_for("full", 32))
    assert np.array_equal(loaded.theta, model.theta)
    assert loaded.training["data_sha256"] == flight.content_hash()
    assert loaded.training["config"]["hidden"] == 32
    assert loaded.training["holdout"]["knode"]["multi_step"]["v"] == report.knode.multi_step["v"]
    # The rebuilt nominal f is the one trained against.
    x, u = torch.tensor(flight.x[:3]), torch.tensor(flight.u[:3])
    assert torch.equal(model_nominal_torch(loaded)(x, u), f_nominal(x, u))


def test_training_is_deterministic_for_a_seed(flight):
    data = flight.slice(0, 200)
    cfg = TrainingConfig(hidden=8, epochs=2, batch_size=32, window_steps=2, seed=11)
    a, _ = train_knode(data, f_nominal, cfg, cfg.layout(), nominal=NOMINAL)
    b, _ = train_knode(data, f_nominal, cfg, cfg.layout(), nominal=NOMINAL)
    c, _ = train_knode(
        data, f_nominal, dataclasses.replace(cfg, seed=12), cfg.layout(), nominal=NOMINAL
    )
    assert np.array_equal(a.theta, b.theta)
    assert not np.array_equal(a.theta, c.theta)


def test_group_normalisation_shares_one_std_per_group(flight):
    kw = SOLVERS["rk4"](TrainingConfig(hidden=4, epochs=1, batch_size=1, window_steps=1, seed=0))
    groups = INPUT_GROUPS["full"]
    per = normalisation(flight, f_nominal, kw, 1e-12, 1e-3)
    grouped = normalisation(flight, f_nominal, kw, 1e-12, 1e-3, groups)
    for g in groups:
        assert np.allclose(grouped["in_std"][g], np.sqrt(np.mean(per["in_std"][g] ** 2)))
    # Height barely moves on a level circle: per component it would be blown up.
    assert per["in_std"][2] < 0.1 * grouped["in_std"][2]
    # out_scale of v̇_z is the nominal model's one-step error rate: the 3.27 m/s² mismatch.
    # (η/m_nom − η/m_true at hover thrust η = m_true g: g (m_true/m_nom − 1))
    assert per["out_scale"][5] == pytest.approx(9.81 * (0.04 / 0.03 - 1), rel=0.05)


def test_unrecorded_nominal_is_marked_and_refused_on_rebuild(flight):
    cfg = TrainingConfig(hidden=4, epochs=1, batch_size=64, window_steps=1, seed=0)
    model, _ = train_knode(flight.slice(0, 100), f_nominal, cfg, cfg.layout(), collection={"a": 1})
    assert model.nominal == {"kind": "unspecified"}
    assert model.training["collection"] == {"a": 1}
    with pytest.raises(ValueError, match="without a record of its nominal"):
        model_nominal_torch(model)


def test_training_refuses_mismatched_layout_or_data(flight):
    cfg = TrainingConfig(hidden=8, epochs=1, batch_size=32, window_steps=1, seed=0)
    with pytest.raises(ValueError, match="differs from the config"):
        train_knode(flight, f_nominal, cfg, layout_for("full", 16), nominal=NOMINAL)
    accel = dataclasses.replace(cfg, model_kind="accel")
    with pytest.raises(ValueError, match="state/input sizes"):
        train_knode(flight, f_nominal, accel, accel.layout())


def _accel_flight(seconds: float, rate_hz: float, seed: int) -> FlightData:
    """Acceleration-model truth: v̇ = 0.8 a − 0.3 v − 0.5 e_z (gain loss, drag, sag)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    n = round(seconds * rate_hz) + 1
    t = np.arange(n) * dt
    x = np.zeros((n, 6))
    a = np.zeros((n, 3))
    state = np.array([1.0, 0.0, 1.0, 0.0, 0.4, 0.0])
    w = 0.4  # rad/s: 1 m circle at 0.4 m/s
    for k in range(n):
        ref_p = np.array([np.cos(w * t[k]), np.sin(w * t[k]), 1.0])
        ref_v = 0.4 * np.array([-np.sin(w * t[k]), np.cos(w * t[k]), 0.0])
        cmd = -w * w * ref_p * [1, 1, 0] + 4 * (ref_p - state[:3]) + 3 * (ref_v - state[3:])
        cmd = cmd + 0.3 * rng.standard_normal(3)
        x[k], a[k] = state, cmd

        def f(_t, y, cmd=cmd):
            return np.concatenate([y[3:], 0.8 * cmd - 0.3 * y[3:] - [0, 0, 0.5]])

        state = dopri5_step(f, t[k], state, dt)
    return FlightData(t, x, a)


@pytest.mark.slow
def test_ground_station_accel_model_learns_its_residual():
    torch.set_num_threads(1)
    config = load_training_config("gs_knode4")
    assert config.layout() == layout_for("accel", 4)
    # The generic trainer on the accel kind, with the one-step settings this test was written
    # for (the shipped station model is trained by groundstation.station.training).
    config = dataclasses.replace(
        config, epochs=100, batch_size=128, window_steps=1, window_stride=1,
        weight_decay=1e-4, weight_decay_mode="l2", lr_final_fraction=0.05,
        input_scale={}, output_scale={}, patience=None, std_floor=1e-2,
    )  # fmt: skip
    data = _accel_flight(25.0, 100.0, seed=1)
    model, report = train_knode(data, double_integrator_xdot, config, config.layout())
    assert model.model_kind == "accel" and model.nominal == {"kind": "double_integrator"}
    assert report.knode.one_step["v"] < 0.3 * report.nominal.one_step["v"]
    assert report.knode.multi_step["p"] < 0.3 * report.nominal.multi_step["p"]
    # The learned residual is the truth's: d_v = −0.2 a − 0.3 v − 0.5 e_z, d_p = 0.
    with torch.no_grad():
        d = model.residual()(torch.tensor(data.x), torch.tensor(data.u)).numpy()
    true_dv = -0.2 * data.u - 0.3 * data.x[:, 3:] - [0, 0, 0.5]
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(d[:, 3:] - true_dv) < 0.1 * rms(true_dv)
    assert rms(d[:, :3]) < 0.1 * rms(true_dv)


# ---- configuration --------------------------------------------------------------------------


def test_shipped_configs_load_and_unknown_keys_are_refused(tmp_path):
    sim = load_training_config("sim_knode32")
    assert (sim.hidden, sim.model_kind, sim.lr) == (32, "full", 0.01)
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[training]\nhidden = 4\nepochs = 1\nbatch_size = 1\nwindow_steps = 1\n"
        "seed = 0\nlearning_rate = 0.1\n"
    )
    with pytest.raises(ConfigError, match="learning_rate"):
        load_training_config(bad)
    bad.write_text(
        "[training]\nhidden = 4\nepochs = 1\nbatch_size = 1\nwindow_steps = 1\n"
        'seed = 0\nsolver = "euler"\n'
    )
    with pytest.raises(ConfigError, match="solver"):
        load_training_config(bad)
