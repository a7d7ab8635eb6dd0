"""The six controllers in closed loop on the true plant (the paper's closed-loop claims,
docs/results.md)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.scenario import load_scenario
from groundstation.control.controllers import (
    build_controller,
    controller_names,
    load_controller_config,
)
from groundstation.control.lockstep import LOCKSTEP_BUDGET_S
from groundstation.experiments.closed_loop import run_flight
from groundstation.experiments.knode_sim import load_sim_knode
from groundstation.reference import load_trajectory
from quadcommon.config import ConfigError

PAPER_SIX = [
    "mpc",
    "knode_mpc",
    "l1_mpc",
    "knode_mpc_online",
    "l1_knode_mpc_direct",
    "l1_knode_mpc_int",
]


@pytest.fixture(scope="module")
def knode():
    return load_sim_knode()


def fly(name, knode, scenario, duration_s=6.0, trajectory="circle_3m_1mps"):
    ctrl = build_controller(name, knode, mpc_budget_s=LOCKSTEP_BUDGET_S)
    try:
        return run_flight(
            ctrl,
            load_vehicle("crazyflie_sim"),
            load_scenario(scenario),
            load_trajectory(trajectory),
            duration_s,
        )
    finally:
        ctrl.close()


def test_registry_lists_the_papers_six_in_order():
    assert controller_names()[:6] == PAPER_SIX
    labels = [load_controller_config(n).label for n in PAPER_SIX]
    assert labels == [
        "MPC",
        "KNODE-MPC",
        "L1-MPC",
        "KNODE-MPC-Online",
        "L1-KNODE-MPC-Direct",
        "L1-KNODE-MPC-Int",
    ]


def test_controller_config_errors_name_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nlabel = "X"\nmodel = "knode"\nl1 = "sideways"\nperiod_s = 0.02\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*'l1'"):
        load_controller_config(bad)


def test_knode_controller_needs_a_model():
    with pytest.raises(ConfigError, match="needs a trained KNODE model"):
        build_controller("knode_mpc", None)


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_SIX)
def test_every_controller_flies_a_short_circle(name, knode):
    r = fly(name, knode, "case2", duration_s=4.0)
    assert not r.diverged
    assert np.all(np.isfinite(r.u))
    assert r.metrics.rmse_m < 0.5, r.metrics


def test_case1_direct_beats_mpc(knode):
    direct = fly("l1_knode_mpc_direct", knode, "case1")
    mpc = fly("mpc", knode, "case1")
    assert direct.metrics.rmse_m < mpc.metrics.rmse_m, (direct.metrics, mpc.metrics)


def test_case2_int_beats_direct_and_l1_mpc(knode):
    int_ = fly("l1_knode_mpc_int", knode, "case2")
    direct = fly("l1_knode_mpc_direct", knode, "case2")
    l1_mpc = fly("l1_mpc", knode, "case2")
    assert int_.metrics.rmse_m < direct.metrics.rmse_m, (int_.metrics, direct.metrics)
    assert int_.metrics.rmse_m < l1_mpc.metrics.rmse_m, (int_.metrics, l1_mpc.metrics)


def test_l1_estimates_are_reported_only_by_l1_controllers(knode):
    with_l1 = fly("l1_knode_mpc_int", knode, "case1", duration_s=2.0)
    without = fly("knode_mpc", knode, "case1", duration_s=2.0)
    assert np.abs(with_l1.sigma_hat).max() > 0
    assert np.abs(without.sigma_hat).max() == 0


def test_flights_are_deterministic(knode):
    a = fly("l1_knode_mpc_int", knode, "case3", duration_s=2.0)
    b = fly("l1_knode_mpc_int", knode, "case3", duration_s=2.0)
    np.testing.assert_array_equal(a.x, b.x)
