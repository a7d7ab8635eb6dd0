"""The one L1-KNODE-MPC loop (control/loop.py) at both levels: what it hands each part.

A stub level with a fixed MPC answer checks the step against the L1 recurrence written out
by hand (Algorithm 1); the real levels check that Int hands the MPC the L1 module's own
estimate (full state: G σ̂; station: the filtered F σ̂ = −u_L1) and that the command the L1
predictor is told was applied is the limited one.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from groundstation.control.controllers import build_controller
from groundstation.control.l1 import L1Translational, adaptation_gain, load_l1_config
from groundstation.control.levels import LEVELS, AccelReference
from groundstation.control.lockstep import LOCKSTEP_BUDGET_S
from groundstation.control.loop import Controller, ResidualWeights
from groundstation.control.mpc import MpcSolution
from groundstation.experiments.knode_sim import load_sim_knode
from groundstation.models.knode import load_model
from groundstation.reference import flat_to_state, load_trajectory
from groundstation.station.core import build_station_controller
from groundstation.station.station_config import DEFAULT_GS_MODEL, load_station_config
from quadcommon.config import ConfigError

T = 0.01


class _StubMpc:
    """An MPC whose first input is fixed; it records the parameters it was given."""

    class config:
        horizon_steps, dt_s = 4, 0.05

    def __init__(self, u0):
        self.u0, self.calls, self.resets = np.asarray(u0, dtype=float), [], 0

    def reset(self):
        self.resets += 1


class _StubLevel:
    """Three channels, the command clipped to |u_i| ≤ 1."""

    name, sigma_dim, z_dim, input_dim = "stub", 3, 3, 3

    def __init__(self, l1, u0):
        self.mpc, self.l1 = _StubMpc(u0), l1

    def hover_input(self):
        return np.zeros(3)

    def measurement(self, x):
        return np.asarray(x, dtype=float)

    def solve(self, t_s, x, reference, theta, d_hat, elapsed_s):
        self.mpc.calls.append((t_s, reference, theta, None if d_hat is None else d_hat.copy()))
        n = self.mpc.config.horizon_steps
        return MpcSolution(
            u0=self.mpc.u0.copy(),
            u_traj=np.tile(self.mpc.u0, (n, 1)),
            x_traj=np.zeros((n + 1, 6)),
            status="stub",
            success=True,
            solve_time_s=0.0,
            iterations=1,
            fallback="none",
        )

    def limit(self, u):
        return np.clip(u, -1.0, 1.0)


def _translational_l1(filtered: bool) -> L1Translational:
    base = load_l1_config("gs_translational")
    cfg = dataclasses.replace(base, int_estimate="filtered" if filtered else "raw")
    return L1Translational(cfg, T)


def _velocities(n: int) -> list[np.ndarray]:
    """A [p, v] sequence with a growing unmodelled pull, so σ̂ and u_L1 move."""
    return [np.array([0, 0, 1.0, -0.01 * k, 0.02 * k, 0.03 * k**1.5]) for k in range(n)]


def test_direct_step_follows_algorithm_1_written_out():
    """ū(k) = clip(u*_0 + u_L1(k)), with u_L1 from eqs. 6, 9, 13 driven by the applied ū."""
    u0 = np.array([0.3, -0.99, 0.5])  # y: u_L1 < 0 pushes it into the limit
    ctrl = Controller("stub_direct", T, _StubLevel(_translational_l1(False), u0),
                      ResidualWeights(), "direct")  # fmt: skip
    cfg = ctrl.l1.config
    a, gain = np.array(cfg.a_diag), adaptation_gain(cfg.a_diag, T)
    decay, bound = np.exp(-np.array(cfg.cutoff_radps) * T), np.array(cfg.sigma_bound)
    v_hat = sigma = u_l1 = applied = None
    clipped = 0
    for k, x in enumerate(_velocities(12)):
        out = ctrl.update(k * T, x, "ref")
        v = x[3:6]
        if k == 0:  # line 1: ẑ ← z, σ̂ = 0, u_L1 = 0
            v_hat, sigma, u_l1, v_prev = v.copy(), np.zeros(3), np.zeros(3), v.copy()
        else:  # eq. (6) with v̇ = a: linear in v̂, exact over the step for v linear in t
            dv = v - v_prev
            forcing = applied + sigma - a * v_prev  # v̂̇ = forcing − a dv s/T + a v̂
            e = np.exp(a * T)
            v_hat = e * v_hat + (e - 1) / a * forcing - a * dv * ((e - 1 - a * T) / (a * a * T))
            sigma = np.clip(gain * (v - v_hat), -bound, bound)
            u_l1 = (u_l1 + sigma) * decay - sigma
            v_prev = v.copy()
        applied = np.clip(u0 + u_l1, -1, 1)
        np.testing.assert_allclose(out.sigma_hat, sigma, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(out.u_l1, u_l1, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(out.u, applied, rtol=1e-6, atol=1e-12)
        np.testing.assert_array_equal(out.mpc_u0, u0)
        clipped += bool(np.any(out.u != u0 + out.u_l1))
    assert np.abs(out.u_l1).max() > 1e-4 and clipped > 0  # the check had something to check
    assert all(d is None for *_, d in ctrl.level.mpc.calls)  # Direct: nothing in the model
    assert ctrl.level.mpc.calls[-1][1] == "ref"  # the reference goes to the level untouched


@pytest.mark.parametrize("filtered", [False, True])
def test_int_hands_the_mpc_the_estimate_the_l1_config_names(filtered):
    ctrl = Controller("stub_int", T, _StubLevel(_translational_l1(filtered), np.zeros(3)),
                      ResidualWeights(), "int")  # fmt: skip
    for k, x in enumerate(_velocities(8)):
        out = ctrl.update(k * T, x, None)
        d_hat = ctrl.level.mpc.calls[-1][3]
        state = ctrl._l1_state
        expected = -state.u_l1 if filtered else state.sigma_hat
        np.testing.assert_array_equal(d_hat, expected)
        np.testing.assert_array_equal(out.u_l1, np.zeros(3))  # Int adds nothing outside
    assert np.abs(d_hat).max() > 1e-4
    if filtered:  # the filter (0.125/0.75 rad/s) passes a small part of σ̂ after 8 steps
        assert np.all(np.abs(d_hat) < 0.1 * np.abs(ctrl._l1_state.sigma_hat))


def test_reset_restarts_the_l1_module_and_the_mpc():
    ctrl = Controller("stub_direct", T, _StubLevel(_translational_l1(False), np.zeros(3)),
                      ResidualWeights(), "direct")  # fmt: skip
    xs = _velocities(5)
    for k, x in enumerate(xs):
        out = ctrl.update(k * T, x, None)
    assert np.abs(out.sigma_hat).max() > 0
    resets = ctrl.level.mpc.resets
    ctrl.reset()
    out = ctrl.update(0.0, xs[-1], None)  # line 1 again: ẑ ← z, σ̂ = 0
    np.testing.assert_array_equal(out.sigma_hat, np.zeros(3))
    np.testing.assert_array_equal(out.z_hat, xs[-1][3:6])
    assert ctrl.level.mpc.resets == resets + 1


def test_l1_mode_must_agree_with_the_level():
    with pytest.raises(ValueError, match="do not agree"):
        Controller("x", T, _StubLevel(None, np.zeros(3)), ResidualWeights(), "int")
    with pytest.raises(ValueError, match="unknown L1 mode"):
        Controller("x", T, _StubLevel(None, np.zeros(3)), ResidualWeights(), "sideways")


def test_a_level_refuses_the_other_levels_model():
    gs_model = load_model(DEFAULT_GS_MODEL)
    with pytest.raises(ConfigError, match="full_state level needs a 'full' KNODE model"):
        build_controller("knode_mpc", gs_model)
    with pytest.raises(ConfigError, match="unknown controller level"):
        build_controller("mpc", level="sideways")
    assert set(LEVELS) == {"full_state", "acceleration"}


# --------------------------------------------------------------------------- the real levels


def _spy_l1(ctrl):
    """Record the input each L1 step is told was applied, and the state it returns."""
    seen, step = [], ctrl.l1.step

    def spy(state, x, u):
        new = step(state, x, u)
        seen.append((np.array(u), new))
        return new

    ctrl.level.l1.step = spy
    return seen


def _spy_solve(ctrl):
    seen, solve = [], ctrl.level.solve

    def spy(t_s, x, reference, theta, d_hat, elapsed_s):
        seen.append(None if d_hat is None else np.array(d_hat))
        return solve(t_s, x, reference, theta, d_hat, elapsed_s)

    ctrl.level.solve = spy
    return seen


def _full_state_flight(ctrl, steps=6):
    """The controller from hover at the circle's start, the state nudged each step."""
    traj = load_trajectory("circle_3m_1mps")
    vehicle = load_vehicle("crazyflie_sim")
    x, _ = flat_to_state(traj.flat(0.0), vehicle.mass_kg, vehicle.inertia)
    outs, xs = [], []
    for k in range(steps):
        x = x.copy()
        x[3:6] += np.array([0.002, -0.001, -0.004]) * k  # an unmodelled pull
        x[10:13] += np.array([0.01, 0.0, -0.005]) * k
        xs.append(x)
        outs.append(ctrl.update(k * ctrl.period_s, x, traj))
    return outs, xs


def test_full_state_int_holds_g_sigma_hat_in_the_mpc_and_direct_adds_u_l1():
    knode = load_sim_knode()
    ctrl = build_controller("l1_knode_mpc_int", knode, mpc_budget_s=LOCKSTEP_BUDGET_S)
    l1_seen, d_seen = _spy_l1(ctrl), _spy_solve(ctrl)
    outs, xs = _full_state_flight(ctrl)
    for (_, state), d_hat, x in zip(l1_seen, d_seen, xs, strict=True):
        np.testing.assert_array_equal(d_hat, ctrl.l1.d_hat(state, x))  # G σ̂, eq. (10)
    assert np.abs(d_seen[-1]).max() > 1e-3
    for k in range(1, len(outs)):  # the L1 predictor is told the command sent last step
        np.testing.assert_array_equal(l1_seen[k][0], outs[k - 1].u)

    direct = build_controller("l1_knode_mpc_direct", knode, mpc_budget_s=LOCKSTEP_BUDGET_S)
    d_seen = _spy_solve(direct)
    outs, _ = _full_state_flight(direct)
    assert all(d is None for d in d_seen)
    lo, hi = direct.level._u_min, direct.level._u_max
    for out in outs:
        np.testing.assert_array_equal(out.u, np.clip(out.mpc_u0 + out.u_l1, lo, hi))
    assert np.abs(outs[-1].u_l1).max() > 1e-4


def test_station_int_holds_the_filtered_estimate_in_the_mpc():
    cfg = dataclasses.replace(load_station_config(), controller="l1_knode_mpc_int")
    ctrl = build_station_controller(cfg, deadline=False)
    assert ctrl.l1.config.int_estimate == "filtered"  # configs/l1/gs_translational.toml
    l1_seen, d_seen = _spy_l1(ctrl), _spy_solve(ctrl)
    n, _ = ctrl.horizon
    ref = AccelReference(
        np.tile([0.0, 0.0, 1.0], (n + 1, 1)), np.zeros((n + 1, 3)), np.zeros((n, 3))
    )
    outs = []
    for k, x in enumerate(_velocities(10)):
        outs.append(ctrl.update(k * T, x, ref, T))
    for (_, state), d_hat in zip(l1_seen, d_seen, strict=True):
        np.testing.assert_array_equal(d_hat, -state.u_l1)  # F σ̂ = −u_L1
    for k in range(1, len(outs)):
        np.testing.assert_array_equal(l1_seen[k][0], outs[k - 1].u)
    assert np.abs(d_seen[-1]).max() > 1e-5
    assert np.abs(d_seen[-1]).max() < np.abs(l1_seen[-1][1].sigma_hat).max()
