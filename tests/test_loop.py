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
from groundstation.models.knode import NumpyResidual, load_model
from groundstation.models.nominal import NUMPY, quadrotor_xdot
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

    def spy(state, x, u, **kw):
        new = step(state, x, u, **kw)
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


# --------------------------------------------------------------------------- d_θ's input


def _spy_residual(l1):
    """Record the input at which the L1 predictor evaluates the learned residual."""
    seen, fn = [], l1.residual_z

    def spy(x, u):
        seen.append(np.array(u))
        return fn(x, u)

    l1.residual_z = spy
    return seen


def test_direct_predictor_and_mpc_evaluate_the_residual_at_the_baseline_input():
    """docs/controllers.md: the predictor's d_θ,z at u_b = ū − u_L1 (the MPC's part of the
    command), the MPC's d_θ at its own input; the nominal part of eq. (6) at the applied ū."""
    knode = load_sim_knode()
    ctrl = build_controller("l1_knode_mpc_direct", knode, mpc_budget_s=LOCKSTEP_BUDGET_S)
    assert ctrl.l1.config.residual_input == "baseline"
    res_seen, l1_seen = _spy_residual(ctrl.l1), _spy_l1(ctrl)
    outs, xs = _full_state_flight(ctrl)
    assert len(res_seen) == len(outs) - 1  # one batched call per step after the first
    for k in range(1, len(outs)):
        prev = outs[k - 1]
        np.testing.assert_allclose(res_seen[k - 1], prev.mpc_u0, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(l1_seen[k][0], prev.u)  # the nominal part: ū
        if k >= 2:  # u_L1 = 0 on the first step (ẑ ← z), then it makes ū and u_b differ
            assert np.abs(prev.u - prev.mpc_u0).max() > 1e-6
    # The MPC's model: f(x, u) + d_θ(x, u) at its own decision variable (eqs. 4-5).
    mpc, x, u = ctrl.mpc, xs[-1], outs[-1].mpc_u0
    params = np.concatenate([knode.theta, np.zeros(6)])
    model = np.asarray(mpc.ocp.xdot(x, u, params)).ravel()
    nominal = quadrotor_xdot(x, u, ctrl.level.nominal, NUMPY)
    np.testing.assert_allclose(model, nominal + NumpyResidual(knode.layout, knode.theta)(x, u),
                               rtol=1e-9, atol=1e-9)  # fmt: skip


def test_station_predictor_evaluates_the_residual_at_the_baseline_setpoint():
    cfg = dataclasses.replace(load_station_config(), controller="l1_knode_mpc_direct")
    ctrl = build_station_controller(cfg, deadline=False)
    assert ctrl.l1.config.residual_input == "baseline"
    res_seen = _spy_residual(ctrl.l1)
    n, _ = ctrl.horizon
    ref = AccelReference(
        np.tile([0.0, 0.0, 1.0], (n + 1, 1)), np.zeros((n + 1, 3)), np.zeros((n, 3))
    )
    outs = [ctrl.update(k * T, x, ref, T) for k, x in enumerate(_velocities(10))]
    for k in range(1, len(outs)):
        np.testing.assert_allclose(res_seen[k - 1], outs[k - 1].mpc_u0, rtol=1e-12, atol=1e-15)
    assert np.abs(outs[-1].u_l1).max() > 1e-4


class _ZLoopMpc:
    """A "perfect" MPC on the model ``v̇ = a + d_θ(a)``, ``d_θ(a) = c a``: the a whose model
    acceleration is a PD law's on the height error (the level's reference is z_ref)."""

    class config:
        horizon_steps, dt_s = 1, 0.01

    def __init__(self, c, kp=4.0, kd=4.0):
        self.c, self.kp, self.kd = c, kp, kd

    def reset(self):
        pass


class _ZLoopLevel(_StubLevel):
    def __init__(self, l1, c):
        self.mpc, self.l1 = _ZLoopMpc(c), l1

    def solve(self, t_s, x, reference, theta, d_hat, elapsed_s):
        m = self.mpc
        a_des = np.array([0.0, 0.0, -m.kp * (x[2] - reference) - m.kd * x[5]])
        u0 = a_des / (1.0 + m.c)  # u + c u = a_des
        return MpcSolution(u0, u0[None, :], np.zeros((2, 6)), "pd", True, 0.0, 1, "none")

    def limit(self, u):
        return u


@pytest.mark.parametrize("residual_input", ["applied", "baseline"])
def test_direct_steady_height_error_with_a_steep_learned_residual(residual_input):
    """Plant v̇ = ū + c ū + w (the learned d_θ = c a is right, w a payload's pull). With d_θ at
    ū in the predictor, σ̂ → ε w (ε = e^{AT}, eq. 9's lag), u_L1 → −ε w, and the MPC never sees
    d_θ(ū) − d_θ(u_b) = c u_L1: the PD loop settles at e = (1 − ε − c ε) w / kp. At u_b the
    predictor's σ = c u_L1 + w includes it, u_L1 → −ε w / (1 + c ε), and only the lag is left:
    e = (1 − ε) w / ((1 + c ε) kp)."""
    c, w, kp = 1.5, -0.5, 4.0  # slope of d_θ, payload (m/s²), PD gain (1/s²)
    base = load_l1_config("gs_translational")
    cfg = dataclasses.replace(base, residual_input=residual_input, sigma_bound=None)

    def d_theta(x6, a):  # the v̇ rows of a residual c a on z
        a = np.broadcast_to(a, (*np.shape(x6)[:-1], 3))
        return np.stack([0 * a[..., 0], 0 * a[..., 1], c * a[..., 2]], axis=-1)

    l1 = L1Translational(cfg, T, d_theta, residual_batched=True)
    ctrl = Controller("z_direct", T, _ZLoopLevel(l1, c), ResidualWeights(), "direct")
    x, z_ref = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), 1.0
    for k in range(12000):  # 120 s: the z filter (0.75 rad/s) and the PD loop settle
        u = ctrl.update(k * T, x, z_ref).u
        a_z = u[2] + c * u[2] + w  # the plant over one period, exact for constant a
        x = x + np.array([0, 0, x[5] * T + 0.5 * a_z * T * T, 0, 0, a_z * T])
    e = x[2] - z_ref
    decay = np.exp(base.a_diag[2] * T)
    if residual_input == "applied":
        expected = (1 - decay - c * decay) * w / kp  # +18 cm: above the reference
    else:
        expected = (1 - decay) * w / ((1 + c * decay) * kp)  # −1 mm
    np.testing.assert_allclose(e, expected, rtol=0.02)
    assert abs(x[5]) < 1e-6  # settled
