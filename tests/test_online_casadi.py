"""The compiled online trainer is the torch trainer, only faster: same step, gradient, update."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from groundstation.learning.dataset import synthetic_flight
from groundstation.learning.online import OnlineConfig, OnlineLearner, combine_cascade
from groundstation.learning.online_casadi import AdamSettings, BlockTrainer
from groundstation.learning.train import SOLVERS, TrainingConfig, fit, step, train_knode
from groundstation.models.knode import KnodeModel, KnodeResidual, layout_for
from groundstation.models.knode_layout import pack_theta
from groundstation.models.nominal import CASADI, NominalParams, quadrotor_xdot, torch_ops

NOMINAL = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
OPS = torch_ops()


def f_torch(x, u):
    return quadrotor_xdot(x, u, NOMINAL, OPS)


def f_casadi(x, u):
    return quadrotor_xdot(x, u, NOMINAL, CASADI)


def _random_theta(layout, rng, scale=1.0):
    blocks = {name: scale * rng.normal(size=shape) for name, shape in layout.shapes.items()}
    blocks["in_mean"] = rng.normal(size=layout.n_in)
    blocks["in_std"] = rng.uniform(0.2, 3.0, size=layout.n_in)
    blocks["out_scale"] = rng.uniform(0.1, 2.0, size=layout.n_out)
    return pack_theta(layout, blocks)


def _window(rng, n=8):
    data = synthetic_flight(duration_s=1.0, true_mass_kg=0.04, seed=int(rng.integers(100)))
    k = int(rng.integers(0, len(data) - n - 1))
    x0, u, x1 = data.x[k : k + n], data.u[k : k + n], data.x[k + 1 : k + n + 1]
    dt = np.diff(data.t_s[k : k + n + 1])
    return x0, u, dt, x1


FROZEN, BLOCK = layout_for("full", 10), layout_for("full", 4)


@pytest.fixture(scope="module")
def trainers():
    return {s: BlockTrainer(f_casadi, FROZEN, BLOCK, substeps=s) for s in (1, 2)}


def _torch_rhs(theta_frozen, theta_block):
    frozen = KnodeResidual.from_theta(FROZEN, theta_frozen).requires_grad_(False)
    block = KnodeResidual.from_theta(BLOCK, theta_block)
    return block, lambda x, u: f_torch(x, u) + frozen(x, u) + block(x, u)


@pytest.mark.slow
@pytest.mark.parametrize("substeps", [1, 2])
def test_step_agrees_with_torchdiffeq(trainers, substeps):
    """Kutta's 3/8 rule written out = torchdiffeq's rk4, to 1e-10 of the state."""
    rng = np.random.default_rng(substeps)
    th_f, th_b = _random_theta(FROZEN, rng, 0.3), _random_theta(BLOCK, rng, 0.3)
    x0, u, dt, _ = _window(rng)
    got = trainers[substeps].predict(th_b, th_f, x0, u, dt)
    _, rhs = _torch_rhs(th_f, th_b)
    kw = SOLVERS["rk4"](OnlineConfig(substeps=substeps))
    with torch.no_grad():
        want = step(rhs, torch.tensor(x0), torch.tensor(u), torch.tensor(dt), kw).numpy()
    assert np.max(np.abs(got - want)) <= 1e-10
    assert np.max(np.abs(got - x0)) > 1e-3  # the step moved the state: not a vacuous match


def test_gradient_agrees_with_autograd(trainers):
    rng = np.random.default_rng(3)
    th_f, th_b = _random_theta(FROZEN, rng, 0.3), _random_theta(BLOCK, rng, 0.3)
    x0, u, dt, x1 = _window(rng)
    scale = rng.uniform(1e-3, 1e-1, size=13)
    loss, grad = trainers[1].loss_and_grad(th_b, th_f, x0, u, dt, x1, scale)
    block, rhs = _torch_rhs(th_f, th_b)
    pred = step(
        rhs, torch.tensor(x0), torch.tensor(u), torch.tensor(dt), SOLVERS["rk4"](OnlineConfig())
    )
    want = torch.mean(((pred - torch.tensor(x1)) / torch.tensor(scale)) ** 2)
    want.backward()
    assert abs(loss - want.item()) <= 1e-12 * want.item()
    g = KnodeResidual.from_theta(BLOCK, grad)  # the gradient laid out like θ
    for name in ("W1", "b1", "W2", "b2"):
        ref = getattr(block, name).grad.numpy()
        got = getattr(g, name).detach().numpy()
        assert np.max(np.abs(got - ref)) <= 1e-10 * max(1.0, np.max(np.abs(ref))), name
    assert np.max(np.abs(block.W1.grad.numpy())) > 0  # W1 does get a gradient here


def test_adam_run_agrees_with_train_fit(trainers):
    """80 epochs of full-batch Adam with L2 on the weights: the same block as train.fit."""
    rng = np.random.default_rng(4)
    th_f = _random_theta(FROZEN, rng, 0.3)
    x0, u, dt, x1 = _window(rng)
    scale = np.maximum(np.std(np.diff(np.vstack([x0, x1[-1:]]), axis=0), axis=0), 1e-9)
    gen = torch.Generator().manual_seed(0)
    init = KnodeResidual.initialised(
        BLOCK, x0.mean(0).tolist() + [0.1] * 4, np.ones(17), np.ones(13), gen
    )
    th0 = init.theta()
    got, history = trainers[1].train(
        th0, th_f, x0, u, dt, x1, scale, epochs=80, adam=AdamSettings(lr=0.01, weight_decay=1e-3)
    )
    block, rhs = _torch_rhs(th_f, th0)
    ref = fit(
        block,
        lambda _net: rhs,
        torch.stack([torch.tensor(x0), torch.tensor(x1)], dim=1),
        torch.tensor(u)[:, None],
        torch.tensor(dt)[:, None],
        torch.tensor(scale),
        epochs=80,
        batch_size=len(x0),
        lr=0.01,
        weight_decay=1e-3,
        odeint_kwargs=SOLVERS["rk4"](OnlineConfig()),
        generator=gen,
    )
    assert history[-1] < 0.5 * history[0]  # it trained
    assert np.allclose(history, ref, rtol=1e-9, atol=0)
    assert np.max(np.abs(got - block.theta())) <= 1e-9 * np.max(np.abs(got))


@pytest.fixture(scope="module")
def base_model():
    cfg = TrainingConfig(hidden=6, epochs=5, batch_size=64, window_steps=1, seed=0)
    base, _ = train_knode(synthetic_flight(duration_s=4.0, seed=1), f_torch, cfg, cfg.layout())
    return base


@pytest.mark.parametrize("with_base", [True, False])
def test_learner_publishes_the_same_models_with_either_trainer(base_model, with_base):
    """Five updates (the cascade fills and drops its oldest block): same θ, same losses."""
    base: KnodeModel | None = base_model if with_base else None
    cfg = OnlineConfig(hidden_per_block=4, cascade_len=3, epochs=30, trainer="torch")
    flight = synthetic_flight(duration_s=1.2, true_mass_kg=0.05, seed=4)
    learners = {
        name: OnlineLearner(
            base,
            f_torch,
            dataclasses.replace(cfg, trainer=name),
            nominal_casadi=f_casadi,
            synchronous=True,
        )
        for name in ("torch", "casadi")
    }
    for k in range(len(flight)):
        for lrn in learners.values():
            lrn.add_sample(flight.t_s[k], flight.x[k], flight.u[k])
        a, b = learners["torch"].last_result, learners["casadi"].last_result
        assert (a is None) == (b is None)
        if a is not None:
            assert a.version == b.version and a.n_transitions == b.n_transitions
            assert b.loss_before == pytest.approx(a.loss_before, rel=1e-10)
            assert b.loss_after == pytest.approx(a.loss_after, rel=1e-9)
    t, c = learners["torch"], learners["casadi"]
    assert t.version == c.version >= 5
    th_t, th_c = t.latest_theta(), c.latest_theta()
    assert np.max(np.abs(th_t - th_c)) <= 1e-8 * np.max(np.abs(th_t))
    assert np.max(np.abs(th_t - OnlineLearner(base, f_torch, cfg).latest_theta())) > 1e-3


def test_casadi_trainer_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="nominal_casadi"):
        OnlineLearner(None, f_torch, OnlineConfig(trainer="casadi"))
    with pytest.raises(ValueError, match="rk4 only"):
        OnlineLearner(
            None, f_torch, OnlineConfig(trainer="casadi", solver="dopri5"), nominal_casadi=f_casadi
        )


def test_frozen_fold_is_what_the_torch_cascade_evaluates(base_model):
    """The folded frozen network equals base + weighted old blocks (as _cascade_rhs sums)."""
    rng = np.random.default_rng(8)
    lay = layout_for("full", 6 + 2 * 4)
    blocks = [_random_theta(BLOCK, rng, 0.3) for _ in range(2)]
    w = np.array([0.5, 0.8])
    from groundstation.models.knode_layout import unpack_theta

    norm = {k: v for k, v in unpack_theta(base_model.layout, base_model.theta).items()}
    th = combine_cascade(
        lay, (base_model.layout, base_model.theta), [(BLOCK, b) for b in blocks], w, 4, norm
    )
    x, u = torch.tensor(rng.normal(size=(5, 13))), torch.tensor(rng.normal(size=(5, 4)))
    with torch.no_grad():
        want = KnodeResidual.from_theta(base_model.layout, base_model.theta)(x, u) + sum(
            wi * KnodeResidual.from_theta(BLOCK, b)(x, u) for wi, b in zip(w, blocks, strict=True)
        )
        got = KnodeResidual.from_theta(lay, th)(x, u)
    assert torch.max(torch.abs(got - want)) <= 1e-10 * max(1.0, float(torch.max(torch.abs(want))))
