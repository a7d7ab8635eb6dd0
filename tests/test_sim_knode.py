"""The shipped simulation-study KNODE-32: its card, its committed flights, its physics."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from groundstation.experiments.knode_sim import (
    SHIPPED_SIM_MODEL,
    Excitation,
    _Dithered,
    flight_files,
    load_flight,
    load_sim_knode,
    physics_checks,
    truth_residual,
)
from groundstation.learning.model_card import card_paths, load_card


@pytest.fixture(scope="module")
def shipped():
    torch.set_num_threads(1)
    return load_sim_knode(), load_card(SHIPPED_SIM_MODEL)


def test_shipped_card_belongs_to_the_shipped_model(shipped):
    model, card = shipped
    digest = hashlib.sha256(np.ascontiguousarray(model.theta, dtype="<f8").tobytes()).hexdigest()
    assert card["model"]["theta_sha256"] == digest
    assert card["model"]["file"] == SHIPPED_SIM_MODEL.name
    assert card_paths(SHIPPED_SIM_MODEL)["png"].stat().st_size > 20_000
    assert card["data"]["validation_is_separate_flight"]


def test_shipped_model_predicts_1s_at_most_half_the_nominal_error(shipped):
    _, card = shipped
    names = {c["name"] for c in card["prediction_checks"]}
    assert {f"{w}_1s_rmse_ratio_{g}" for w in ("validation", "test") for g in "pv"} <= names
    for c in card["prediction_checks"]:
        assert c["passed"] and c["value"] <= 0.5, c
    for where in ("validation", "test"):
        k = card["prediction"][where]["knode"]["multi_step"]
        n = card["prediction"][where]["nominal"]["multi_step"]
        assert k["v"] <= 0.5 * n["v"] and k["p"] <= 0.5 * n["p"]


def test_shipped_models_physics_checks_pass_and_match_its_card(shipped):
    """Recomputed here from the shipped θ (not read from the card): every check passes."""
    model, card = shipped
    recorded = {c["name"]: c for c in card["physics_checks"]}
    checks = physics_checks(model)
    assert {c.name for c in checks} == set(recorded)
    for c in checks:
        assert c.passed, c
        assert c.value == pytest.approx(recorded[c.name]["value"], rel=1e-6, abs=1e-9)
    assert card["passed"]


def test_committed_flights_are_the_cards_data(shipped):
    model, card = shipped
    excited = bool(model.training["collection"]["train"].get("excitation"))
    files = flight_files(excited)
    for role in ("train", "validation", "test"):
        data, meta = load_flight(files[role])  # checks the samples against their hash
        assert card["data"][role]["sha256"] == data.content_hash() == meta["sha256"]
    assert model.training["data_sha256"] == card["data"]["train"]["sha256"]
    # the validation and test flights are other trajectories than the training circle
    trajectories = {model.training["collection"][r]["trajectory"] for r in card["data"] if r in
                    ("train", "validation", "test")}  # fmt: skip
    assert len(trajectories) == 3


def test_truth_residual_is_the_mass_error():
    """At level hover with thrust η: d_z = η (1/0.04 − 1/0.03), nothing else."""
    x = np.zeros(13)
    x[6] = 1.0
    d = truth_residual(x, np.array([0.39, 0.0, 0.0, 0.0]))
    assert d[5] == pytest.approx(0.39 * (1 / 0.04 - 1 / 0.03), rel=1e-12)
    assert np.all(d[[0, 1, 2, 3, 4]] == 0) and np.allclose(d[6:], 0, atol=1e-15)


@dataclass
class _Out:
    u: np.ndarray
    diagnostics: object = None


class _Constant:
    period_s = 0.02

    def update(self, t_s, x, trajectory):
        return _Out(np.array([0.4, 0.0, 0.0, 0.0]))


def test_dither_is_bounded_binary_and_held_for_its_bit():
    ex = Excitation(eta_N=0.03, tau_Nm=(3e-6, 3e-6, 2e-6), bit_s=0.1, start_s=1.0, seed=3)
    ctrl = _Dithered(_Constant(), ex)
    t = np.arange(250) * 0.02
    u = np.array([ctrl.update(tk, None, None).u for tk in t])
    dither = u - [0.4, 0, 0, 0]
    assert np.all(dither[t < 1.0] == 0)
    after = dither[t >= 1.0]
    amp = np.array([0.03, 3e-6, 3e-6, 2e-6])
    assert np.allclose(np.abs(after), amp, rtol=1e-9, atol=0)
    # one sign vector per 0.1 s bit (5 control steps, give or take one at a float edge)
    bit = ((t[t >= 1.0] - 1.0) // 0.1).astype(int)
    counts = np.bincount(bit)
    assert set(counts[:-1]) <= {4, 5, 6} and counts.sum() == len(after)
    for b in range(bit.max() + 1):
        assert np.all(after[bit == b] == after[bit == b][0])
    assert len({tuple(np.sign(after[bit == b][0])) for b in range(bit.max() + 1)}) >= 6
    assert np.all((after > 0).any(axis=0) & (after < 0).any(axis=0))
