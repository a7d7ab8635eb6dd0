"""The generic KNODE trainer: physical scaling, AdamW, Jacobian penalty, validation flight."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from groundstation.learning.dataset import FlightData, synthetic_accel_flight
from groundstation.learning.train import (
    SOLVERS,
    STATE_GROUPS,
    JacobianPenalty,
    TrainingConfig,
    evaluate,
    fit,
    horizon_samples,
    knode_rhs,
    named_input_groups,
    normalisation,
    residual_jacobian,
    train_knode,
)
from groundstation.models.knode import KnodeResidual, double_integrator_xdot, layout_for
from quadcommon.state import GRAVITY_MPS2

K_THRUST = 0.032 / 0.034  # believed / true mass: d_z = (K − 1)(a_z + g)


def accel_flight(seconds: float, speed_mps: float, seed: int) -> FlightData:
    return synthetic_accel_flight(
        duration_s=seconds, speed_mps=speed_mps, thrust_ratio=K_THRUST, seed=seed
    )


ACCEL_CFG = TrainingConfig(
    model_kind="accel",
    hidden=4,
    epochs=40,
    batch_size=64,
    window_steps=1,
    seed=0,
    lr=0.01,
    lr_final_fraction=0.1,
    weight_decay=1e-3,
    input_scale={"p": 1.0, "v": 1.0, "a": 1.0},
    output_scale={"p": 0.1, "v": 1.0},
)


@pytest.fixture(scope="module")
def flights():
    torch.set_num_threads(1)
    return accel_flight(12.0, 0.4, seed=1), accel_flight(8.0, 0.8, seed=2)


@pytest.fixture(scope="module")
def trained(flights):
    train, val = flights
    return train_knode(train, double_integrator_xdot, ACCEL_CFG, ACCEL_CFG.layout(), validation=val)


def _d(model, x, u):
    with torch.no_grad():
        return model.residual()(torch.tensor(x), torch.tensor(u)).numpy()


def test_residual_of_a_known_mass_error_recovers_value_and_slope(trained):
    """d_z = (m_fw/m_true − 1)(a_z + g): −0.577 m/s² at a_z = 0, slope −0.059 per m/s²."""
    model, _ = trained
    x = np.array([1.0, 0.0, 1.0, 0.0, 0.4, 0.0])
    a_z = np.linspace(-1.0, 1.0, 21)
    u = np.stack([np.zeros_like(a_z), np.zeros_like(a_z), a_z], axis=1)
    d_z = _d(model, np.tile(x, (21, 1)), u)[:, 5]
    truth = (K_THRUST - 1) * (a_z + GRAVITY_MPS2)
    assert np.max(np.abs(d_z - truth)) < 0.05
    slope = np.polyfit(a_z, d_z, 1)[0]
    assert slope == pytest.approx(K_THRUST - 1, abs=0.02)
    # and the slope from the closed-form Jacobian at the hover point
    with torch.no_grad():
        jac = residual_jacobian(model.residual(), torch.tensor(x[None]), torch.zeros(1, 3))
    assert float(jac[0, 5, 8]) == pytest.approx(K_THRUST - 1, abs=0.03)


def test_early_stopping_keeps_the_best_validation_epoch(flights, trained):
    """The kept weights' validation ratio, recomputed here, is the smallest of all epochs."""
    model, report = trained
    _, val = flights
    assert report.validation_source == "separate flight"
    assert len(report.validation_ratio) == len(report.train_loss) == ACCEL_CFG.epochs
    assert report.best_epoch == int(np.argmin(report.validation_ratio))
    kw = SOLVERS["rk4"](ACCEL_CFG)
    h = horizon_samples(val, 1.0)
    assert h == 50
    groups = STATE_GROUPS["accel"]
    kn = evaluate(val, knode_rhs(double_integrator_xdot, model.residual()), kw, h, groups)
    nom = evaluate(val, double_integrator_xdot, kw, h, groups)
    ratio = np.mean([kn.multi_step[g] / nom.multi_step[g] for g in ("p", "v")])
    assert ratio == pytest.approx(min(report.validation_ratio), rel=1e-9)
    assert report.knode.multi_step == kn.multi_step
    assert model.training["validation"]["data_sha256"] == val.content_hash()
    # held-out over 1 s: well below half the nominal's
    assert kn.multi_step["v"] < 0.2 * nom.multi_step["v"]


def test_patience_stops_after_that_many_epochs_without_improvement(flights):
    train, val = flights
    cfg = dataclasses.replace(ACCEL_CFG, epochs=30, patience=3, lr=0.05, weight_decay=0.5)
    _, report = train_knode(train, double_integrator_xdot, cfg, cfg.layout(), validation=val)
    r = report.validation_ratio
    assert len(r) == len(report.train_loss)
    best = int(np.argmin(r))
    assert report.best_epoch == best
    # stopped exactly 3 epochs after the best, or ran out of epochs
    assert len(r) == min(cfg.epochs, best + 4)
    if len(r) < cfg.epochs:
        assert min(r[best + 1 :]) >= r[best]


def test_without_a_validation_flight_the_tail_is_used_and_recorded(flights):
    train, _ = flights
    cfg = dataclasses.replace(ACCEL_CFG, epochs=2)
    model, report = train_knode(train, double_integrator_xdot, cfg, cfg.layout())
    assert report.validation_source == "tail of the training flight"
    assert model.training["validation"]["samples"] == round(0.2 * len(train))


def test_physical_input_scale_replaces_the_data_spread(flights):
    """A named group takes its physical scale; the others keep the data's (no 0.01 floor)."""
    train, _ = flights
    kw = SOLVERS["rk4"](ACCEL_CFG)
    named = named_input_groups("accel")
    data_only = normalisation(train, double_integrator_xdot, kw, 1e-9, 1e-3, list(named.values()))
    scaled = normalisation(
        train,
        double_integrator_xdot,
        kw,
        1e-9,
        1e-3,
        list(named.values()),
        input_scale=[(named["a"], 2.5)],
        output_scale=[(STATE_GROUPS["accel"]["v"], 0.7)],
    )
    assert np.all(scaled["in_std"][6:9] == 2.5)
    assert np.array_equal(scaled["in_std"][:6], data_only["in_std"][:6])
    assert np.all(scaled["out_scale"][3:6] == 0.7)
    assert np.array_equal(scaled["out_scale"][:3], data_only["out_scale"][:3])
    # the nominal's one-step error rate of v_z is the mass error (K − 1)(a_z + g) ≈ −0.58
    assert data_only["out_scale"][5] == pytest.approx(
        np.sqrt(np.mean(((K_THRUST - 1) * (train.u[:-1, 2] + GRAVITY_MPS2)) ** 2)), rel=0.02
    )
    with pytest.raises(ValueError, match="unknown input group"):
        TrainingConfig(
            hidden=4, epochs=1, batch_size=1, window_steps=1, seed=0, input_scale={"z": 1}
        )


def test_closed_form_jacobian_matches_autograd():
    rng = np.random.default_rng(3)
    lay = layout_for("full", 8)
    gen = torch.Generator().manual_seed(0)
    net = KnodeResidual.initialised(
        lay, rng.normal(size=17), rng.uniform(0.1, 2, 17), rng.uniform(0.1, 3, 13), gen
    )
    with torch.no_grad():
        net.W2.copy_(torch.tensor(rng.normal(size=(13, 8))))
        net.b1.copy_(torch.tensor(rng.normal(size=8)))
    x, u = torch.tensor(rng.normal(size=(5, 13))), torch.tensor(rng.normal(size=(5, 4)))
    got = residual_jacobian(net, x, u)
    for b in range(5):
        ref = torch.autograd.functional.jacobian(
            lambda xu, b=b: net(xu[:13], xu[13:]), torch.cat([x[b], u[b]])
        )
        assert torch.allclose(got[b], ref, rtol=1e-12, atol=1e-14)


def test_adamw_decay_is_decoupled_from_the_gradients_scale(flights):
    """One step with W2 = 0 (so W1 gets no gradient): AdamW scales W1 by exactly 1 − lr·wd;
    Adam's coupled L2 moves every element by lr (the step Adam takes on any gradient)."""
    train, _ = flights
    lay = layout_for("accel", 4)
    win_x = torch.tensor(np.stack([train.x[:-1], train.x[1:]], axis=1))
    win_u = torch.tensor(train.u[:-1, None])
    dt = torch.full((len(train) - 1, 1), train.dt_s, dtype=torch.float64)
    out = {}
    for decoupled in (True, False):
        gen = torch.Generator().manual_seed(0)
        net = KnodeResidual.initialised(lay, np.zeros(9), np.ones(9), np.ones(6), gen)
        w1 = net.W1.detach().clone()
        fit(
            net,
            lambda m: knode_rhs(double_integrator_xdot, m),
            win_x,
            win_u,
            dt,
            torch.ones(6, dtype=torch.float64),
            epochs=1,
            batch_size=len(train),
            lr=0.01,
            weight_decay=2.0,
            odeint_kwargs=SOLVERS["rk4"](ACCEL_CFG),
            generator=gen,
            decoupled_weight_decay=decoupled,
        )
        out[decoupled] = (w1, net.W1.detach())
    w1, after = out[True]
    assert torch.allclose(after, w1 * (1 - 0.01 * 2.0), rtol=1e-13, atol=0)
    w1, after = out[False]
    assert torch.allclose((w1 - after).abs(), torch.full_like(w1, 0.01), rtol=1e-6, atol=0)


def test_jacobian_penalty_holds_the_slope_to_its_bound(flights):
    """The truth's slope ∂d_z/∂a_z is −0.059; penalised above |0.01| it stays near 0.01."""
    train, val = flights
    cfg = dataclasses.replace(
        ACCEL_CFG,
        jacobian_penalty=[JacobianPenalty(outputs="v", inputs="a", weight=1e4, bound=0.01)],
        jacobian_points_std=0.5,
    )
    model, _ = train_knode(train, double_integrator_xdot, cfg, cfg.layout(), validation=val)
    x = torch.tensor(np.tile([1.0, 0.0, 1.0, 0.0, 0.4, 0.0], (11, 1)))
    u = torch.zeros(11, 3, dtype=torch.float64)
    u[:, 2] = torch.linspace(-1, 1, 11)
    with torch.no_grad():
        slope = residual_jacobian(model.residual(), x, u)[:, 5, 8].numpy()
    assert np.max(np.abs(slope)) < 0.02
    # and it still learned the offset
    d = _d(model, x.numpy(), u.numpy())[:, 5]
    assert np.mean(d) == pytest.approx((K_THRUST - 1) * GRAVITY_MPS2, abs=0.08)
