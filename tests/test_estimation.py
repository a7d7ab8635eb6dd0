"""The paper's uncertainty-estimation test (Fig. 2): σ̂ follows Case 2's d_Mx and d_Fy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from groundstation.experiments.estimation_study import run_estimation_study
from groundstation.experiments.knode_sim import load_sim_knode


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("estimation")
    result = run_estimation_study(out, load_sim_knode(), duration_s=8.0)
    assert (out / "estimation.png").stat().st_size > 10_000
    assert json.loads((out / "estimation.json").read_text()) == json.loads(json.dumps(result))
    return result


@pytest.mark.parametrize("case", ["roll_moment", "side_force"])
def test_l1_estimate_follows_each_disturbance(summary, case):
    est = summary["cases"][case]["estimators"]["l1_mpc"]
    assert not est["diverged"]
    assert est["normalised_rmse"] < 0.10, est


def test_with_the_learned_residual_the_roll_moment_is_still_estimated(summary):
    est = summary["cases"]["roll_moment"]["estimators"]["l1_knode_mpc_int"]
    assert est["normalised_rmse"] < 0.10, est
    # The side-force channel is scored and reported, not bounded: with d_θ,z in the predictor
    # it also carries the residual's errors off its training data (README, estimation test).
    side = summary["cases"]["side_force"]["estimators"]["l1_knode_mpc_int"]
    assert np.isfinite(side["normalised_rmse"]) and not side["diverged"]


def test_force_is_estimated_at_the_nominal_mass(summary):
    # σ̂ is a force at the nominal mass: 0.03/0.04 of the true side force, so the raw-unit
    # error is close to the 25 % scale error while the acceleration error is small.
    est = summary["cases"]["side_force"]["estimators"]["l1_mpc"]
    assert 0.15 < est["normalised_rmse_raw_units"] < 0.35, est
