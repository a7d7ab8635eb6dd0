"""Tests of the L1 adaptive module (eqs. 6–9, 13): closed forms, hand values, simulations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.control.l1 import (
    Z_ROWS,
    L1Adaptive,
    L1Config,
    L1InputError,
    L1State,
    L1Translational,
    L1TranslationalState,
    adaptation_gain,
    load_l1_config,
    lowpass_step,
)
from groundstation.models.nominal import NUMPY, NominalParams, quadrotor_xdot
from quadcommon.config import ConfigError
from quadcommon.integrators import dopri5_step
from quadcommon.rotation import quat_from_axis_angle, quat_to_rotmat
from quadcommon.state import GRAVITY_MPS2, STATE_DIM

NOM = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
M, J = NOM.mass_kg, np.array(NOM.inertia_diag_kgm2)
PLANT_DT_S = 0.002  # the paper's RK45 plant step (Sec. IV-A)
MODES = ("hold", "interpolate")


def _config(a=-1.0, mode="interpolate", **kw) -> L1Config:
    return L1Config(a_diag=(a,) * 6, predictor_inputs=mode, **kw)


def _truth_xdot(x: np.ndarray, u: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Nominal dynamics plus σ written out from the paper's G (independent of the module)."""
    x = x.copy()
    x[6:10] /= np.linalg.norm(x[6:10])
    R = quat_to_rotmat(x[6:10])
    xdot = quadrotor_xdot(x, u, NOM, NUMPY)
    # thrust σ0 along body z, unmatched σ4, σ5 along body x, y; moments σ1:4 through J⁻¹
    xdot[3:6] += R @ np.array([sigma[4], sigma[5], sigma[0]]) / M
    xdot[10:13] += sigma[1:4] / J
    return xdot


def _simulate(x, u, sigma_fn, t0, duration):
    """Truth at the 2 ms plant step with dopri5 (u held, σ(t) evaluated inside)."""
    n = max(1, round(duration / PLANT_DT_S))
    h = duration / n
    t = t0
    for _ in range(n):
        x = dopri5_step(lambda tt, y: _truth_xdot(y, u, sigma_fn(tt)), t, x, h)
        t += h
    x[6:10] /= np.linalg.norm(x[6:10])
    return x


def _equilibrium(sigma_m_thrust=0.05, sigma_tau=(3e-4, -2e-4, 1e-4)):
    """A tilted, non-rotating vehicle at constant velocity whose σ the input exactly balances.

    Gravity is carried by thrust plus the unmatched body-x/y forces, so all six σ channels are
    non-zero while ż = 0.
    """
    q = quat_from_axis_angle([1.0, 2.0, 0.0], 0.3)
    R = quat_to_rotmat(q)
    f_body = R.T @ np.array([0.0, 0.0, M * GRAVITY_MPS2])  # body force that holds the weight
    sigma = np.array([sigma_m_thrust, *sigma_tau, f_body[0], f_body[1]])
    u = np.array([f_body[2] - sigma_m_thrust, *(-np.array(sigma_tau))])
    x = np.zeros(STATE_DIM)
    x[0:3] = [0.5, -1.0, 2.0]
    x[3:6] = [1.0, 0.0, 0.2]
    x[6:10] = q
    return x, u, sigma


# --------------------------------------------------------------------------- shared nominal model


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-3, 3), min_size=13, max_size=13),
    st.lists(st.floats(-0.5, 0.5), min_size=4, max_size=4),
)
def test_nominal_rows_equal_first_bracket_plus_G1_u(xs, us):
    """Rows v̇, ω̇ of quadrotor_xdot are eq. (6)'s [−g e3; −J⁻¹(ω×Jω)] + G1 ū."""
    x = np.array(xs)
    if np.linalg.norm(x[6:10]) < 0.1:
        x[6] = 1.0
    x[6:10] /= np.linalg.norm(x[6:10])
    u = np.array(us)
    l1 = L1Adaptive(_config(), NOM, 0.02)
    omega = x[10:13]
    bracket = np.concatenate([[0.0, 0.0, -GRAVITY_MPS2], -np.cross(omega, J * omega) / J])
    G1 = l1.G(x)[:, :4]
    expected = bracket + G1 @ u
    np.testing.assert_allclose(quadrotor_xdot(x, u, NOM, NUMPY)[Z_ROWS], expected, atol=1e-9)
    np.testing.assert_allclose(l1.z_dynamics(x, u), expected, atol=1e-9)


# --------------------------------------------------------------------------- G, G⁻¹, the law


def test_G_Ginv_and_law_match_hand_values_for_30deg_roll():
    """Attitude: 30° roll. R e1 = (1,0,0), R e2 = (0,c,s), R e3 = (0,−s,c), c=cos30°, s=½."""
    x = np.zeros(STATE_DIM)
    x[6:10] = [math.cos(math.pi / 12), math.sin(math.pi / 12), 0.0, 0.0]
    l1 = L1Adaptive(load_l1_config("sim"), NOM, 0.02)
    c = math.sqrt(3) / 2
    G_hand = np.zeros((6, 6))
    G_hand[0:3, 0] = [0.0, -16.666666667, 28.867513459]  # R e3 / m, m = 0.03 kg
    G_hand[0:3, 4] = [33.333333333, 0.0, 0.0]  # R e1 / m
    G_hand[0:3, 5] = [0.0, 28.867513459, 16.666666667]  # R e2 / m
    G_hand[3:6, 1:4] = np.diag([69930.06993, 69930.06993, 34602.07612])  # J⁻¹
    np.testing.assert_allclose(l1.G(x), G_hand, rtol=1e-9, atol=1e-8)

    Gi_hand = np.zeros((6, 6))
    Gi_hand[0, 0:3] = [0.0, -0.015, 0.025980762]  # m (R e3)ᵀ
    Gi_hand[1:4, 3:6] = np.diag([1.43e-5, 1.43e-5, 2.89e-5])  # J
    Gi_hand[4, 0:3] = [0.03, 0.0, 0.0]  # m (R e1)ᵀ
    Gi_hand[5, 0:3] = [0.0, 0.025980762, 0.015]  # m (R e2)ᵀ
    np.testing.assert_allclose(l1.G_inv(x), Gi_hand, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(l1.G(x) @ l1.G_inv(x), np.eye(6), atol=1e-12)

    # A = −I, T = 0.02: (e^{AT} − I)⁻¹ A e^{AT} = 1/(e^{0.02} − 1) = 1/x − 1/2 + x/12 − x³/720
    gain = 50.0 - 0.5 + 0.02 / 12 - 0.02**3 / 720
    assert gain == pytest.approx(49.5016666556, rel=1e-11)
    np.testing.assert_allclose(l1.adaptation_gain, np.full(6, gain), rtol=1e-12)
    law = l1.law_matrix(x)
    assert law[0, 2] == pytest.approx(M * c * gain, rel=1e-12)  # thrust from z-velocity error
    assert law[5, 1] == pytest.approx(M * c * gain, rel=1e-12)  # body-y force from y error
    assert law[2, 4] == pytest.approx(1.43e-5 * gain, rel=1e-12)  # τy from ωy error
    np.testing.assert_allclose(law, Gi_hand * gain, rtol=1e-8, atol=1e-12)


def test_adaptation_gain_matches_matrix_exponential():
    a = np.array([-1.0, -2.0, -0.5, -5.0, -10.0, -1.5])
    T = 0.013
    A = np.diag(a)
    E = scipy.linalg.expm(A * T)
    law = np.linalg.solve(E - np.eye(6), A @ E)
    np.testing.assert_allclose(np.diag(adaptation_gain(a, T)), law, rtol=1e-10, atol=1e-12)
    assert adaptation_gain([-2.0], 0.01)[0] == pytest.approx(2 / math.expm1(0.02), rel=1e-13)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_G_inv_is_the_inverse_of_G_at_any_attitude(q):
    x = np.zeros(STATE_DIM)
    x[6:10] = np.array(q) / np.linalg.norm(q)
    l1 = L1Adaptive(_config(), NOM, 0.02)
    np.testing.assert_allclose(l1.G_inv(x), np.linalg.inv(l1.G(x)), rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- predictor (RK5)


def test_predictor_step_matches_exact_solution_of_held_eq6():
    """With terms held at x_{k−1}, eq. (6) is linear: ẑ(T) = z + e^{AT}(ẑ0 − z) + Φ·forcing."""
    rng = np.random.default_rng(3)
    a = np.array([-1.0, -2.0, -3.0, -4.0, -6.0, -8.0])
    T = 0.05
    l1 = L1Adaptive(L1Config(a_diag=tuple(a), predictor_inputs="hold"), NOM, T)
    x_prev = np.zeros(STATE_DIM)
    x_prev[3:6] = rng.normal(size=3)
    x_prev[6:10] = quat_from_axis_angle(rng.normal(size=3), 0.7)
    x_prev[10:13] = rng.normal(size=3)
    u = np.array([0.35, 1e-4, -2e-4, 5e-5])
    sigma_prev = np.array([0.02, 1e-4, -1e-4, 2e-5, 0.01, -0.01])
    z_hat0 = x_prev[Z_ROWS] + rng.normal(size=6) * 0.1
    state = L1State(z_hat0, sigma_prev, np.zeros(4), True, x_prev)
    x_now = x_prev.copy()  # the measurement at k only enters the law
    new = l1.step(state, x_now, u)

    R = quat_to_rotmat(x_prev[6:10])
    w = x_prev[10:13]
    forcing = np.concatenate(
        [
            np.array([0, 0, -GRAVITY_MPS2])
            + R @ np.array([sigma_prev[4], sigma_prev[5], 0]) / M
            + R[:, 2] * (u[0] + sigma_prev[0]) / M,
            (u[1:] + sigma_prev[1:4] - np.cross(w, J * w)) / J,
        ]
    )
    z_prev = x_prev[Z_ROWS]
    phi = np.expm1(a * T) / a
    z_exact = z_prev + np.exp(a * T) * (z_hat0 - z_prev) + phi * forcing
    # Dormand–Prince on ż = a z reproduces e^{aT} up to (1/600 − 1/720)(aT)^6 = 1.1e-6 at
    # aT = −0.4 (its stability polynomial's sixth-order term is z^6/600)
    np.testing.assert_allclose(new.z_hat, z_exact, rtol=2e-6, atol=1e-9)
    # and the law then reads σ̂ from that prediction error (eq. 9)
    np.testing.assert_allclose(
        new.sigma_hat, l1.G_inv(x_now) @ (l1.adaptation_gain * (z_prev - new.z_hat)), rtol=1e-12
    )


def test_interpolated_predictor_matches_a_direct_evaluation():
    """The batched "interpolate" predictor against eq. (6) written out stage by stage."""
    rng = np.random.default_rng(5)
    T = 0.02
    a = np.array([-1.0, -2.0, -3.0, -1.0, -2.0, -3.0])
    l1 = L1Adaptive(L1Config(a_diag=tuple(a)), NOM, T)
    x_prev = np.zeros(STATE_DIM)
    x_prev[3:6] = rng.normal(size=3)
    x_prev[6:10] = quat_from_axis_angle([0.3, -1.0, 0.2], 0.5)
    x_prev[10:13] = [1.0, -2.0, 0.5]
    x_now = x_prev.copy()
    x_now[3:6] += rng.normal(size=3) * 0.05
    x_now[6:10] = -quat_from_axis_angle([0.3, -1.0, 0.2], 0.53)  # sign flip: same rotation
    x_now[10:13] += [0.1, 0.05, -0.1]
    u = np.array([0.3, 1e-5, -1e-5, 2e-6])
    sigma = np.array([0.02, 1e-5, -1e-5, 2e-6, 0.01, -0.01])
    state = L1State(x_prev[Z_ROWS] + 0.01, sigma, np.zeros(4), True, x_prev)
    x_end = x_now.copy()
    x_end[6:10] *= -1.0

    def rhs_ref(t, z_hat):
        xt = x_prev + (t / T) * (x_end - x_prev)
        xt[6:10] /= np.linalg.norm(xt[6:10])
        f = quadrotor_xdot(xt, u, NOM, NUMPY)[Z_ROWS] + l1.G(xt) @ sigma
        return f + a * (z_hat - xt[Z_ROWS])

    z_ref = dopri5_step(rhs_ref, 0.0, np.asarray(state.z_hat), T)
    np.testing.assert_allclose(l1.step(state, x_now, u).z_hat, z_ref, rtol=1e-12, atol=1e-12)
    # off the Dormand–Prince nodes the predictor evaluates directly (another integrator)
    rhs = l1._rhs_interpolate(state, x_now, u, u)
    z_probe = np.asarray(state.z_hat) + 0.1
    np.testing.assert_allclose(rhs(0.37 * T, z_probe), rhs_ref(0.37 * T, z_probe), rtol=1e-12)


def _tanh_net(n_in, n_out, seed):
    """A small residual network, written batch-first: (..., n_state), (n_u,) -> (..., n_out)."""
    rng = np.random.default_rng(seed)
    W1, W2 = rng.normal(size=(8, n_in)), rng.normal(size=(n_out, 8)) * 0.1

    def d(x, u):
        xu = np.concatenate([x, np.broadcast_to(u, (*np.shape(x)[:-1], len(u)))], axis=-1)
        return np.tanh(xu @ W1.T) @ W2.T

    return d


@pytest.mark.parametrize("mode", MODES)
def test_batched_and_per_sample_residual_agree(mode):
    net = _tanh_net(17, 6, seed=1)
    x, u, sigma = _equilibrium()
    x1 = _simulate(x, u, lambda _t: sigma, 0.0, 0.02)
    results = []
    for batched in (False, True):
        l1 = L1Adaptive(_config(mode=mode), NOM, 0.02, net, residual_batched=batched)
        results.append(l1.step(l1.initial_state(x), x1, u).sigma_hat)
    np.testing.assert_allclose(results[0], results[1], rtol=1e-12, atol=1e-15)
    net3 = _tanh_net(9, 3, seed=2)
    cfg = L1Config(a_diag=(-2.0,) * 3, predictor_inputs=mode)
    x6, x6b = np.array([0, 0, 1, 0.2, 0, 0]), np.array([0.002, 0, 1, 0.25, 0.01, 0])
    out = []
    for batched in (False, True):
        l1 = L1Translational(cfg, 0.01, net3, residual_batched=batched)
        s = l1.step(l1.initial_state(x6), x6b[3:], np.ones(3), x_for_residual=x6b)
        out.append(s.sigma_hat)
    np.testing.assert_allclose(out[0], out[1], rtol=1e-12, atol=1e-15)
    assert np.abs(out[0]).max() > 1e-3  # the residual did enter


@pytest.mark.parametrize("mode", MODES)
def test_residual_is_evaluated_at_the_input_the_config_names(mode):
    """``residual_input``: "baseline" evaluates d_θ,z at ``u_baseline`` and the nominal part at
    the applied input; "applied" (eq. 6 as written) ignores ``u_baseline``. With a linear
    residual d = c a on z = v the difference of the two predictions is c (a − a_b) T, closed."""
    c = np.array([0.5, -1.0, 2.0])

    def d_lin(x6, a):
        return np.broadcast_to(c * np.asarray(a), (*np.shape(x6)[:-1], 3))

    x6, x6b = np.array([0, 0, 1, 0.2, 0, 0]), np.array([0.002, 0, 1, 0.25, 0.01, 0])
    a, a_b = np.array([0.3, -0.2, 1.0]), np.array([0.1, 0.1, 0.4])
    z = {}
    for choice in ("baseline", "applied"):
        cfg = L1Config(a_diag=(-2.0,) * 3, predictor_inputs=mode, residual_input=choice)
        l1 = L1Translational(cfg, 0.01, d_lin, residual_batched=True)
        s0 = l1.initial_state(x6)
        z[choice] = l1.step(s0, x6b, a, u_baseline=a_b).z_hat
        np.testing.assert_array_equal(  # without u_baseline both readings are "applied"
            l1.step(s0, x6b, a).z_hat, L1Translational(
                L1Config(a_diag=(-2.0,) * 3, predictor_inputs=mode, residual_input="applied"),
                0.01, d_lin, residual_batched=True).step(s0, x6b, a).z_hat,
        )  # fmt: skip
    # v̂̇ differs by the constant c (a_b − a); over T through e^{AT}: Φ c (a_b − a).
    phi = np.expm1(-2.0 * 0.01) / -2.0
    np.testing.assert_allclose(z["baseline"] - z["applied"], phi * c * (a_b - a), rtol=1e-9)


# --------------------------------------------------------------------------- recovery of σ


@pytest.mark.parametrize("mode", MODES)
def test_constant_sigma_in_equilibrium_converges_to_the_closed_form(mode):
    """Sim config (A = −I, T = 0.02 s): σ̂ → e^{AT} σ exactly (dead-beat from the first step).

    This is eq. (9)'s own steady state; e^{−0.02} = 0.980, so at T = 0.02 s the law is 2 % low.
    """
    x, u, sigma = _equilibrium()
    T = 0.02
    l1 = L1Adaptive(_config(-1.0, mode), NOM, T)
    state = l1.initial_state(x)
    for k in range(5):
        x = _simulate(x, u, lambda _t: sigma, k * T, T)
        state = l1.step(state, x, u)
        np.testing.assert_allclose(state.sigma_hat, math.exp(-T) * sigma, rtol=1e-8, atol=1e-13)
    assert np.all(np.abs(state.sigma_hat / sigma - 1) < 0.021)


@pytest.mark.parametrize(("mode", "T"), [("hold", 0.0025), ("interpolate", 0.005)])
def test_constant_sigma_recovered_within_1pct_while_manoeuvring(mode, T):
    """Tilted, rotating, accelerating vehicle, all six channels, A = −I.

    Eq. (9) leaves σ̂ low by 1 − e^{aT}, and "hold" adds (|a|T/2)ż (module docstring), so 1 %
    needs a short period: 5 ms when interpolating; 2.5 ms (L1Quad's 400 Hz) when holding,
    since here |ż| ≈ 3 m/s² against an unmatched 0.67 m/s².
    """
    sigma = np.array([0.03, 5e-6, -5e-6, 2e-6, 0.02, -0.015])
    x = np.zeros(STATE_DIM)
    x[3:6] = [1.0, 0.5, -0.2]
    x[6:10] = quat_from_axis_angle([1.0, -1.0, 0.5], 0.25)
    x[10:13] = [0.2, -0.1, 0.3]
    u = np.array([0.27, 1e-6, 0.0, -1e-6])
    l1 = L1Adaptive(_config(-1.0, mode), NOM, T)
    state = l1.initial_state(x)
    for k in range(20):
        x = _simulate(x, u, lambda _t: sigma, k * T, T)
        state = l1.step(state, x, u)
        if k >= 2:  # "after a few steps"
            rel = np.abs(state.sigma_hat / sigma - 1)
            assert np.all(rel < 0.01), (k, rel)
    accel = np.linalg.norm(_truth_xdot(x, u, sigma)[3:6])
    assert accel > 0.5  # the check above did run off equilibrium


def _case2(t):
    """Paper eqs. (14)–(15): roll moment d_Mx(t) and side force d_Fy(t) (body y)."""
    d_mx = 5e-4 * math.sin(0.75 * t) + 6e-4
    d_fy = 0.025 * (math.sin(t) + 0.5 * math.cos(1.5 * t) + 0.1 * t)
    return np.array([0.0, d_mx, 0.0, 0.0, 0.0, d_fy])


def _baseline(x):
    """Level-attitude PD and altitude hold: a stand-in for the baseline controller u_b."""
    q, w = x[6:10], x[10:13]
    e_att = 2.0 * np.sign(q[0]) * q[1:4]
    tau = J * (-100.0 * e_att - 20.0 * w)
    R33 = quat_to_rotmat(q)[2, 2]
    eta = M * (GRAVITY_MPS2 - 4.0 * x[2] - 4.0 * x[5]) / R33
    return np.array([eta, *tau])


@pytest.mark.parametrize("with_l1", [True, False])
def test_time_varying_case2_disturbance_tracked_in_closed_loop(with_l1):
    """Algorithm 1 at 50 Hz with the sim config: σ̂ tracks the paper's Case-2 disturbances and
    u_L1 = −σ̂_m cancels the roll moment (the roll error shrinks by far without L1)."""
    cfg = load_l1_config("sim")
    T = 0.02
    l1 = L1Adaptive(cfg, NOM, T)
    x = np.zeros(STATE_DIM)
    x[6] = 1.0
    state = l1.initial_state(x)
    u_bar = _baseline(x)
    err_mx, err_fy, roll = [], [], []
    for k in range(250):  # 5 s
        x = _simulate(x, u_bar, _case2, k * T, T)
        state = l1.step(state, x, u_bar)
        t = (k + 1) * T
        if t > 1.0:
            true = _case2(t - T / 2)  # σ̂(k) estimates σ over the last period
            err_mx.append(abs(state.sigma_hat[1] - true[1]))
            err_fy.append(abs(state.sigma_hat[5] - true[5]))
            roll.append(abs(2 * x[7]))
        u_bar = _baseline(x) + (state.u_l1 if with_l1 else 0.0)
    # Roll moment: e^{AT} makes σ̂ 2 % low (the law's closed form); the rest is σ's change
    # over a step. Peaks: d_Mx 1.1e-3 N·m, d_Fy 0.05 N over the first 5 s.
    assert max(err_mx) < 0.025 * 1.1e-3
    if with_l1:
        assert max(err_fy) < 0.02 * 0.05
        assert max(roll) < 0.03  # rad; the residual is the 2 % of d_Mx left uncancelled
    else:
        # The PD alone leaves d_Mx/(J kp) ≈ 0.4 rad of roll. (The vehicle then accelerates at
        # up to 9 m/s², where the hold bias (|a|T/2)ż dominates the side-force estimate, so
        # d_Fy is only checked in the level flight above.)
        assert min(roll) > 0.2


def test_knode_residual_that_models_sigma_leaves_nothing_to_adapt():
    """d_θ,z carries the known part of the dynamics, so σ̂ ≈ 0 (the point of eq. 6's d_θ,z)."""
    x, u, sigma = _equilibrium()

    def residual(xx, _u):
        return L1Adaptive(_config(), NOM, 0.02).G(xx) @ sigma

    l1 = L1Adaptive(_config(), NOM, 0.02, residual_z=residual)
    state = l1.initial_state(x)
    for k in range(4):
        x = _simulate(x, u, lambda _t: sigma, k * 0.02, 0.02)
        state = l1.step(state, x, u)
    np.testing.assert_allclose(state.sigma_hat, 0.0, atol=1e-9 * np.abs(sigma).max())


def test_d_hat_is_G_sigma_and_recovers_the_acceleration():
    x, u, sigma = _equilibrium()
    l1 = L1Adaptive(_config(), NOM, 0.02)
    state = l1.initial_state(x)
    for k in range(3):
        x = _simulate(x, u, lambda _t: sigma, k * 0.02, 0.02)
        state = l1.step(state, x, u)
    d = l1.d_hat(state, x)
    np.testing.assert_allclose(d, l1.G(x) @ state.sigma_hat, rtol=1e-12)
    true_accel = _truth_xdot(x, u, sigma)[Z_ROWS] - quadrotor_xdot(x, u, NOM, NUMPY)[Z_ROWS]
    np.testing.assert_allclose(d, math.exp(-0.02) * true_accel, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("cutoff", [None, (2.0, 5.0, 5.0, 8.0)])
def test_d_hat_filtered_filters_the_matched_channels_only(cutoff):
    """``G [F σ̂_m; σ̂_um]``: with the identity filter it is ``d_hat`` exactly; with a filter
    the matched channels are ``−u_L1`` and the unmatched ones are σ̂'s. ``mpc_d_hat`` is the one
    the config names."""
    x, u, sigma = _equilibrium()
    raw_l1 = L1Adaptive(_config(cutoff_radps=cutoff), NOM, 0.02)
    filt_l1 = L1Adaptive(_config(cutoff_radps=cutoff, int_estimate="filtered"), NOM, 0.02)
    state = raw_l1.initial_state(x)
    for k in range(4):
        x = _simulate(x, u, lambda _t: sigma, k * 0.02, 0.02)
        state = raw_l1.step(state, x, u)
    G = raw_l1.G(x)
    filtered = G @ np.concatenate([-state.u_l1, state.sigma_hat[4:]])
    np.testing.assert_allclose(raw_l1.d_hat_filtered(state, x), filtered, rtol=1e-12)
    np.testing.assert_array_equal(raw_l1.mpc_d_hat(state, x), raw_l1.d_hat(state, x))
    np.testing.assert_array_equal(filt_l1.mpc_d_hat(state, x), raw_l1.d_hat_filtered(state, x))
    if cutoff is None:
        np.testing.assert_array_equal(raw_l1.d_hat_filtered(state, x), raw_l1.d_hat(state, x))
    else:  # four steps of a 2-8 rad/s filter pass 15-50 % of the matched estimate
        frac = -state.u_l1 / state.sigma_hat[:4]
        assert np.all((frac > 0.1) & (frac < 0.6)), frac


def test_translational_d_hat_filtered_is_minus_u_l1():
    cfg = load_l1_config("gs_translational")
    assert cfg.int_estimate == "filtered"  # the station's Int holds F σ̂ (docs/controllers.md)
    l1 = L1Translational(cfg, 0.01)
    states = _run_translational(l1, np.array([0.4, -0.3, -1.2]), np.zeros(3), 30)
    s = states[-1]
    np.testing.assert_array_equal(l1.d_hat_filtered(s), -s.u_l1)
    np.testing.assert_array_equal(l1.mpc_d_hat(s), -s.u_l1)
    np.testing.assert_array_equal(l1.d_hat(s), s.sigma_hat)
    assert np.all(np.abs(s.u_l1) < np.abs(s.sigma_hat))  # filtered: smaller than σ̂


# --------------------------------------------------------------------------- filter (eq. 13)


def test_discrete_filter_matches_continuous_first_order_step_response():
    gamma = np.array([0.5, 3.0, 10.0, 40.0])
    T = 0.01
    decay = np.exp(-gamma * T)
    sigma = np.array([0.1, -2e-3, 1e-3, 5e-4])
    u = np.zeros(4)
    for k in range(1, 301):
        u = lowpass_step(u, sigma, decay)
        np.testing.assert_allclose(-u, sigma * (1 - np.exp(-gamma * k * T)), rtol=1e-12)


def test_discrete_filter_matches_continuous_filter_for_piecewise_constant_input():
    """Eq. (13) against ẏ = γ(σ̂ − y), u = −y, integrated by scipy over each held interval."""
    rng = np.random.default_rng(7)
    gamma, T = np.array([0.125, 0.75, 5.0]), 0.02
    decay = np.exp(-gamma * T)
    u, y = np.zeros(3), np.zeros(3)
    for _ in range(60):
        s = rng.normal(size=3)
        u = lowpass_step(u, s, decay)
        sol = scipy.integrate.solve_ivp(
            lambda _t, yy, s=s: gamma * (s - yy), (0, T), y, rtol=1e-11, atol=1e-13
        )
        y = sol.y[:, -1]
        np.testing.assert_allclose(u, -y, atol=1e-9)


def test_no_filter_is_identity():
    s = np.array([1.0, -2.0, 3.0, 4.0])
    np.testing.assert_array_equal(lowpass_step(np.ones(4), s, None), -s)


# --------------------------------------------------------------------------- projection, inputs


def test_sigma_is_projected_into_the_configured_box():
    """A disturbance twice the bound in one channel saturates it; the others are unaffected."""
    x, u, sigma = _equilibrium()
    bound = np.abs(sigma) * 3.0
    bound[4] = abs(sigma[4]) / 2.0  # body-x force bound exceeded 2×
    l1 = L1Adaptive(_config(sigma_bound=tuple(bound)), NOM, 0.02)
    state = l1.initial_state(x)
    for k in range(10):
        x = _simulate(x, u, lambda _t: sigma, k * 0.02, 0.02)
        state = l1.step(state, x, u)
        assert np.all(np.abs(state.sigma_hat) <= bound)
    assert state.sigma_hat[4] == pytest.approx(np.sign(sigma[4]) * bound[4], rel=1e-12)
    others = [0, 1, 2, 3, 5]
    np.testing.assert_allclose(state.sigma_hat[others], math.exp(-0.02) * sigma[others], rtol=1e-7)


def test_random_large_disturbance_never_leaves_bound():
    rng = np.random.default_rng(11)
    cfg = load_l1_config("sim")
    bound = np.array(cfg.sigma_bound)
    l1 = L1Adaptive(cfg, NOM, 0.02)
    x = np.zeros(STATE_DIM)
    x[6] = 1.0
    state = l1.initial_state(x)
    for _ in range(30):
        x_new = x.copy()
        x_new[Z_ROWS] += rng.normal(size=6) * 5.0  # measurement jumps: 2× bound and more
        state = l1.step(state, x_new, rng.normal(size=4))
        assert np.all(np.abs(state.sigma_hat) <= bound)


def test_bad_measurements_raise_and_leave_state_untouched():
    l1 = L1Adaptive(_config(), NOM, 0.02)
    x = np.zeros(STATE_DIM)
    x[6] = 1.0
    state = l1.initial_state(x)
    bad = x.copy()
    bad[4] = np.nan
    with pytest.raises(L1InputError, match="state x has non-finite entries at \\[4\\]"):
        l1.step(state, bad, np.zeros(4))
    with pytest.raises(L1InputError, match="u_bar must have shape \\(4,\\)"):
        l1.step(state, x, np.zeros(3))
    with pytest.raises(L1InputError, match="u_bar has non-finite"):
        l1.step(state, x, [np.inf, 0, 0, 0])
    q_bad = x.copy()
    q_bad[6] = 2.0
    with pytest.raises(L1InputError, match="quaternion"):
        l1.step(state, q_bad, np.zeros(4))
    np.testing.assert_array_equal(state.z_hat, x[Z_ROWS])
    np.testing.assert_array_equal(state.sigma_hat, 0.0)


def test_step_is_pure_and_state_read_only():
    x, u, sigma = _equilibrium()
    l1 = L1Adaptive(_config(), NOM, 0.02)
    s0 = l1.initial_state(x)
    x1 = _simulate(x, u, lambda _t: sigma, 0.0, 0.02)
    a, b = l1.step(s0, x1, u), l1.step(s0, x1, u)
    np.testing.assert_array_equal(a.sigma_hat, b.sigma_hat)
    np.testing.assert_array_equal(s0.sigma_hat, 0.0)
    with pytest.raises(ValueError):
        a.sigma_hat[0] = 1.0
    x1[3] += 1.0  # the caller's array is not aliased by the state
    assert a.x_prev[3] != x1[3]


def test_uninitialized_state_initialises_on_first_step():
    x, u, _ = _equilibrium()
    l1 = L1Adaptive(_config(), NOM, 0.02)
    s = l1.step(L1State.uninitialized(), x, u)
    assert s.initialized
    np.testing.assert_array_equal(s.z_hat, x[Z_ROWS])
    np.testing.assert_array_equal(s.sigma_hat, 0.0)


# --------------------------------------------------------------------------- translational form


def _run_translational(l1, sigma, a_cmd, steps, v0=(0.3, -0.2, 0.1)):
    """Truth v̇ = a + σ (world) is exactly linear in t, so it needs no integrator."""
    T = l1.sample_time_s
    v = np.array(v0)
    state = l1.initial_state(v)
    out = []
    for _ in range(steps):
        v = v + T * (a_cmd + sigma)
        state = l1.step(state, v, a_cmd)
        out.append(state)
    return out


def test_gs_config_matches_paper():
    cfg = load_l1_config("gs_translational")
    assert cfg.a_diag == (-2.0, -2.0, -2.0)
    assert cfg.cutoff_radps == (0.125, 0.125, 0.75)
    sim = load_l1_config("sim")
    assert sim.a_diag == (-1.0,) * 6 and sim.cutoff_radps is None


@pytest.mark.parametrize("mode", MODES)
def test_translational_constant_sigma_closed_form(mode):
    """z = v, A = −2I, T = 0.01 s. "hold": σ̂ = e^{aT}(σ + (T/Φ − 1)(a + σ)); "interpolate":
    σ̂ = e^{aT} σ (module docstring), from the first step on."""
    base = load_l1_config("gs_translational")
    cfg = L1Config(a_diag=base.a_diag, cutoff_radps=base.cutoff_radps, predictor_inputs=mode)
    T, a = 0.01, -2.0
    l1 = L1Translational(cfg, T)
    sigma = np.array([0.4, -0.3, -1.2])  # m/s², e.g. a slung payload's pull
    a_cmd = np.array([0.5, 0.2, -0.1])
    states = _run_translational(l1, sigma, a_cmd, 5)
    phi = math.expm1(a * T) / a
    if mode == "hold":
        expected = math.exp(a * T) * (sigma + (T / phi - 1) * (a_cmd + sigma))
    else:
        expected = math.exp(a * T) * sigma
    for s in states:
        np.testing.assert_allclose(s.sigma_hat, expected, rtol=1e-9)
    np.testing.assert_allclose(l1.d_hat(states[-1]), expected, rtol=1e-9)
    assert np.all(np.abs(expected / sigma - 1) < 0.03)


def test_translational_filter_follows_per_axis_first_order_response():
    """u_L1 = −F σ̂ with γ = 0.125, 0.125, 0.75 rad/s: since σ̂ is constant from the first step,
    u_L1(k) = −σ̂ (1 − e^{−γ k T}) exactly."""
    cfg = load_l1_config("gs_translational")
    T = 0.01
    l1 = L1Translational(cfg, T)
    sigma = np.array([0.4, -0.3, -1.2])
    states = _run_translational(l1, sigma, np.zeros(3), 1000)  # 10 s
    gamma = np.array(cfg.cutoff_radps)
    for k, s in enumerate(states, start=1):
        np.testing.assert_allclose(s.u_l1, -s.sigma_hat * (1 - np.exp(-gamma * k * T)), rtol=1e-9)
    # after 10 s: x, y at 1 − e^{−1.25} = 71 %, z at 1 − e^{−7.5} ≈ 100 %
    frac = -states[-1].u_l1 / states[-1].sigma_hat
    np.testing.assert_allclose(frac, [1 - math.exp(-1.25)] * 2 + [1 - math.exp(-7.5)], rtol=1e-9)


@pytest.mark.parametrize("mode", MODES)
def test_translational_residual_and_projection(mode):
    sigma = np.array([0.4, -0.3, -8.0])  # z beyond the 5 m/s² bound

    def residual(x6, _a):
        assert x6.shape == (6,)
        return np.array([0.4, -0.3, 0.0])  # KNODE already knows the horizontal part

    base = load_l1_config("gs_translational")
    cfg = L1Config(
        a_diag=base.a_diag,
        cutoff_radps=base.cutoff_radps,
        sigma_bound=base.sigma_bound,
        predictor_inputs=mode,
    )
    l1 = L1Translational(cfg, 0.01, residual_z=residual)
    p, v = np.zeros(3), np.zeros(3)
    state = l1.initial_state(np.concatenate([p, v]))
    for _ in range(5):
        v = v + 0.01 * sigma
        state = l1.step(state, v, np.zeros(3), x_for_residual=np.concatenate([p, v]))
    if mode == "interpolate":
        np.testing.assert_allclose(state.sigma_hat[:2], 0.0, atol=1e-12)
    else:
        # nothing left to adapt in x, y but the hold bias e^{aT}(T/Φ − 1) ż of the closed
        # form (here ż = σ): 1 % of the residual-modelled acceleration
        a, T = -2.0, 0.01
        bias = math.exp(a * T) * (T * a / math.expm1(a * T) - 1) * sigma[:2]
        np.testing.assert_allclose(state.sigma_hat[:2], bias, rtol=1e-9)
    assert state.sigma_hat[2] == pytest.approx(-5.0)
    with pytest.raises(L1InputError, match="needs the \\[p, v\\] state"):
        l1.step(state, v, np.zeros(3))


def test_translational_uninitialized_and_bad_input():
    l1 = L1Translational(load_l1_config("gs_translational"), 0.01)
    s = l1.step(L1TranslationalState.uninitialized(), [1.0, 2.0, 3.0], np.zeros(3))
    np.testing.assert_array_equal(s.z_hat, [1.0, 2.0, 3.0])
    with pytest.raises(L1InputError, match="a_applied has non-finite"):
        l1.step(s, [1.0, 2.0, 3.0], [0.0, np.nan, 0.0])


# --------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a_diag = [1.0, -1.0, -1.0]", "a_diag.0"),
        ("a_diag = [-1.0, -1.0]", "6 entries"),
        ("a_diag = [-1.0, -1.0, -1.0]\ncutoff_radps = [1.0, 1.0, 1.0, 1.0]", "cutoff_radps"),
        ("a_diag = [-1.0, -1.0, -1.0]\nsigma_bound = [1.0, 1.0]", "sigma_bound"),
        ("a_diag = [-1.0, -1.0, -1.0]\nsigma_bound = [1.0, 0.0, 1.0]", "sigma_bound.1"),
        ("a_diag = [-1.0, -1.0, -1.0]\ncutof_radps = [1.0, 1.0, 1.0]", "unknown key"),
        ('a_diag = [-1.0, -1.0, -1.0]\npredictor_inputs = "euler"', "predictor_inputs"),
    ],
)
def test_bad_config_is_rejected_with_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_l1_config(path)


def test_form_and_sample_time_are_checked():
    with pytest.raises(ValueError, match="L1Adaptive needs an L1 config with 6"):
        L1Adaptive(load_l1_config("gs_translational"), NOM, 0.01)
    with pytest.raises(ValueError, match="L1Translational needs an L1 config with 3"):
        L1Translational(load_l1_config("sim"), 0.01)
    with pytest.raises(ValueError, match="positive number of seconds"):
        L1Adaptive(load_l1_config("sim"), NOM, 0.0)


def test_closed_form_dopri5_of_a_linear_ode_equals_the_stage_by_stage_step():
    """The L1 predictor's linear ODE y' = r(t) + a ⊙ y: the closed-form Dormand–Prince step
    and :func:`dopri5_step` agree to rounding, for tabulated and for constant forcing, and
    both match the exact solution to the method's order for a smooth r."""
    from quadcommon.integrators import DP5_NODES, LinearDopri5, dopri5_step

    rng = np.random.default_rng(5)
    h = 0.01
    a = np.array([-2.0, -0.5, -40.0])
    lin = LinearDopri5(a, h)
    for _ in range(20):
        y0 = rng.normal(0, 1, 3)
        table = rng.normal(0, 3, (len(DP5_NODES), 3))
        rows = {c * h: table[i] for i, c in enumerate(DP5_NODES)}
        ref = dopri5_step(lambda t, y, rows=rows: rows[t] + a * y, 0.0, y0, h)
        np.testing.assert_allclose(lin.step(y0, table), ref, rtol=1e-13, atol=1e-15)
        r = table[0]
        ref_c = dopri5_step(lambda t, y, r=r: r + a * y, 0.0, y0, h)
        np.testing.assert_allclose(lin.step_constant(y0, r), ref_c, rtol=1e-13, atol=1e-15)
    # r(t) = cos(t): exact y(h) of y' = cos t + a y, y(0) = y0.
    y0 = np.array([0.3, -0.2, 1.0])
    forcing = np.cos(np.array(DP5_NODES) * h)[:, None] * np.ones(3)
    exact = (y0 + a / (a**2 + 1)) * np.exp(a * h) + (np.sin(h) - a * np.cos(h)) / (a**2 + 1)
    got = lin.step(y0, forcing)
    np.testing.assert_allclose(got[:2], exact[:2], rtol=0, atol=1e-11)
    np.testing.assert_allclose(got[2], exact[2], rtol=0, atol=(40 * h) ** 6 / 720)  # a h = -0.4
