"""Full-state MPC (eq. 4) with the IPOPT reference back-end: model, optimum and closed loop."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from groundstation.control.fallback import Plan, shift_plan
from groundstation.control.mpc import (
    FullStateMpc,
    MpcConfig,
    align_quaternions,
    build_full_state_ocp,
    load_mpc_config,
)
from groundstation.models.knode_layout import KnodeLayout, pack_theta, unpack_theta
from groundstation.models.nominal import NominalParams, quadrotor_xdot
from quadcommon.config import ConfigError
from quadcommon.integrators import rk4_step
from quadcommon.state import hover_state

NOMINAL = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
HOVER_N = NOMINAL.mass_kg * NOMINAL.gravity_mps2


def small_config(**kw) -> MpcConfig:
    base = dict(horizon_steps=10, backend="ipopt", budget_s=30.0)
    base.update(kw)
    return MpcConfig(**base)


def random_theta(layout: KnodeLayout, seed: int = 0, out_scale: float = 0.2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocks = unpack_theta(layout, rng.normal(0.0, 0.3, layout.n_params))
    blocks["in_mean"][:] = 0.0
    blocks["in_std"][:] = np.abs(blocks["in_std"]) + 0.5
    blocks["out_scale"][:] = out_scale
    return pack_theta(layout, blocks)


def numpy_residual(layout: KnodeLayout, theta: np.ndarray, x: np.ndarray, u: np.ndarray):
    """Eq. (5)'s network written independently in numpy, from the layout's docstring."""
    b = unpack_theta(layout, theta)
    xi = (np.concatenate([x, u]) - b["in_mean"]) / b["in_std"]
    return b["out_scale"] * (b["W2"] @ np.tanh(b["W1"] @ xi + b["b1"]) + b["b2"])


def hover_refs(n: int, position=(0.0, 0.0, 1.0), thrust_N: float = HOVER_N):
    x_ref = np.tile(hover_state(position), (n + 1, 1))
    u_ref = np.tile([thrust_N, 0.0, 0.0, 0.0], (n, 1))
    return x_ref, u_ref


# --- configuration ---------------------------------------------------------------------------
def test_shipped_configs_load_and_say_what_they_are():
    ipopt = load_mpc_config("full_ipopt")
    rti = load_mpc_config("full_rti")
    assert ipopt.backend == "ipopt" and rti.backend == "rti"
    assert (ipopt.horizon_steps, ipopt.dt_s) == (20, 0.05)
    # Same problem in both, so the back-ends can be compared.
    for key in ("q_diag", "r_diag", "p_diag", "horizon_steps", "dt_s", "rk4_substeps"):
        assert getattr(ipopt, key) == getattr(rti, key)


def test_config_rejects_wrong_weight_length_and_unknown_key(tmp_path):
    with pytest.raises(ValueError, match="q_diag needs 13"):
        MpcConfig(q_diag=(1.0,) * 12)
    bad = tmp_path / "bad.toml"
    bad.write_text("horizon_steps = 10\nhorizon = 3\n")
    with pytest.raises(ConfigError, match="'horizon': unknown key"):
        load_mpc_config(bad)


# --- model --------------------------------------------------------------------------------
@pytest.mark.parametrize("substeps", [1, 3])
def test_stage_dynamics_match_numpy_rk4_of_the_knode_l1_model(substeps):
    """F(x, u; θ, d̂) equals RK4 of f + d_θ + [0; f_σ; 0; m_σ] written in numpy (eqs. 5, 12)."""
    layout = KnodeLayout(hidden=5)
    theta = random_theta(layout)
    d_hat = np.array([0.3, -0.2, 0.5, 4.0, -3.0, 1.0])
    cfg = small_config(rk4_substeps=substeps)
    ocp = build_full_state_ocp(cfg, NOMINAL, layout)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = hover_state((0.1, 0.2, 0.3), yaw_rad=0.4)
        x[3:6] = rng.normal(0, 0.5, 3)
        x[10:13] = rng.normal(0, 1.0, 3)
        u = np.array([0.33, 1e-4, -2e-4, 5e-5])

        def f(t, y, u=u):
            extra = np.concatenate([np.zeros(3), d_hat[:3], np.zeros(4), d_hat[3:]])
            return quadrotor_xdot(y, u, NOMINAL) + numpy_residual(layout, theta, y, u) + extra

        y = x
        for _ in range(substeps):
            y = rk4_step(f, 0.0, y, cfg.dt_s / substeps)
        got = np.asarray(ocp.dynamics(x, u, np.concatenate([theta, d_hat]))).ravel()
        np.testing.assert_allclose(got, y, rtol=1e-12, atol=1e-12)


# --- optimum ------------------------------------------------------------------------------
def test_hover_at_the_reference_is_optimal_with_zero_cost():
    cfg = small_config()
    mpc = FullStateMpc(cfg, NOMINAL)
    x_ref, u_ref = hover_refs(cfg.horizon_steps)
    sol = mpc.solve(x_ref[0], x_ref, u_ref)
    assert sol.success and sol.fallback == "none"
    np.testing.assert_allclose(sol.u0, u_ref[0], atol=1e-8)
    np.testing.assert_allclose(sol.x_traj, x_ref, atol=1e-8)


def test_d_hat_enters_vdot_and_omegadot_with_the_paper_sign():
    """With f_σ, m_σ constant, the feed-forward u_ref = [m(g − f_σz), −J m_σ] holds the hover
    exactly, so the optimum is u_ref and the predicted state never moves (eq. 12)."""
    cfg = small_config()
    mpc = FullStateMpc(cfg, NOMINAL, with_l1=True)
    f_sigma = np.array([0.0, 0.0, 1.5])  # m/s², world
    m_sigma = np.array([20.0, -10.0, 5.0])  # rad/s², body
    J = np.array(NOMINAL.inertia_diag_kgm2)
    thrust = NOMINAL.mass_kg * (NOMINAL.gravity_mps2 - f_sigma[2])
    x_ref, u_ref = hover_refs(cfg.horizon_steps, thrust_N=thrust)
    u_ref[:, 1:] = -J * m_sigma
    sol = mpc.solve(x_ref[0], x_ref, u_ref, d_hat=np.concatenate([f_sigma, m_sigma]))
    assert sol.success
    np.testing.assert_allclose(sol.u0, u_ref[0], rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(sol.x_traj, x_ref, atol=1e-7)
    # Without d̂ the same feed-forward is no longer an equilibrium: the answer changes.
    sol0 = mpc.solve(x_ref[0], x_ref, u_ref, d_hat=np.zeros(6))
    assert abs(sol0.u0[0] - thrust) > 1e-3


def test_knode_bias_and_equal_d_hat_give_the_same_solution():
    """A network whose output is a constant bias on v̇ and ω̇ (W2 = 0) is the same model as
    the nominal one plus that d̂: two model paths, one answer."""
    layout = KnodeLayout(hidden=3)
    blocks = unpack_theta(layout, random_theta(layout))
    blocks["W2"][:] = 0.0
    blocks["out_scale"][:] = 1.0
    bias = np.zeros(13)
    bias[3:6] = [0.4, -0.3, 0.8]
    bias[10:13] = [5.0, -2.0, 1.0]
    blocks["b2"][:] = bias
    theta = pack_theta(layout, blocks)
    cfg = small_config()
    x0 = hover_state((0.2, -0.1, 0.9))
    x_ref, u_ref = hover_refs(cfg.horizon_steps)
    knode = FullStateMpc(cfg, NOMINAL, layout).solve(x0, x_ref, u_ref, theta=theta)
    l1 = FullStateMpc(cfg, NOMINAL, with_l1=True).solve(
        x0, x_ref, u_ref, d_hat=np.concatenate([bias[3:6], bias[10:13]])
    )
    assert knode.success and l1.success
    np.testing.assert_allclose(knode.u_traj, l1.u_traj, rtol=1e-6, atol=1e-9)


def test_input_bounds_hold_and_are_active_on_a_large_step():
    cfg = small_config()
    mpc = FullStateMpc(cfg, NOMINAL)
    x_ref, u_ref = hover_refs(cfg.horizon_steps, position=(0.0, 0.0, 3.0))
    sol = mpc.solve(hover_state((0.0, 0.0, 0.0)), x_ref, u_ref)
    assert sol.success
    tol = 1e-7
    assert np.all(sol.u_traj[:, 0] >= cfg.thrust_min_N - tol)
    assert np.all(sol.u_traj[:, 0] <= cfg.thrust_max_N + tol)
    assert np.all(np.abs(sol.u_traj[:, 1:]) <= np.array(cfg.moment_max_Nm) + tol)
    assert sol.u0[0] == pytest.approx(cfg.thrust_max_N, abs=1e-6)  # climbing 3 m: full thrust


def test_reference_quaternion_sign_does_not_matter():
    cfg = small_config()
    mpc = FullStateMpc(cfg, NOMINAL)
    x0 = hover_state((0.3, 0.0, 1.0), yaw_rad=0.3)
    x_ref, u_ref = hover_refs(cfg.horizon_steps)
    a = mpc.solve(x0, x_ref, u_ref)
    flipped = x_ref.copy()
    flipped[:, 6:10] *= -1.0
    mpc.reset()
    b = mpc.solve(x0, flipped, u_ref)
    np.testing.assert_allclose(a.u_traj, b.u_traj, rtol=1e-7, atol=1e-10)


def test_align_quaternions_keeps_a_winding_reference_continuous():
    yaws = np.linspace(0, 3 * np.pi, 40)
    q = np.stack([np.cos(yaws / 2), 0 * yaws, 0 * yaws, np.sin(yaws / 2)], axis=1)
    q[::2] *= -1.0
    out = align_quaternions(q, q[1])
    assert np.all(np.einsum("ij,ij->i", out[1:], out[:-1]) > 0)
    assert out[0] @ q[1] > 0


def test_wrong_arguments_get_clear_errors():
    cfg = small_config()
    layout = KnodeLayout(hidden=2)
    mpc = FullStateMpc(cfg, NOMINAL, layout)
    x_ref, u_ref = hover_refs(cfg.horizon_steps)
    with pytest.raises(ValueError, match="needs theta"):
        mpc.solve(x_ref[0], x_ref, u_ref)
    with pytest.raises(ValueError, match="with_l1=False"):
        mpc.solve(x_ref[0], x_ref, u_ref, theta=np.zeros(layout.n_params), d_hat=np.zeros(6))
    with pytest.raises(ValueError, match="x_ref has shape"):
        mpc.solve(x_ref[0], x_ref[:-1], u_ref, theta=np.zeros(layout.n_params))
    with pytest.raises(ValueError, match="n_in=17"):
        FullStateMpc(cfg, NOMINAL, KnodeLayout(hidden=2, n_in=9, n_out=6))


# --- warm-start shift ------------------------------------------------------------------------
def test_shift_by_whole_and_fractional_steps():
    u = np.arange(5.0)[:, None] * np.ones((1, 2))
    x = np.arange(6.0)[:, None] * np.ones((1, 3))
    plan = Plan(u_traj=u, x_traj=x)
    one = shift_plan(plan, 0.05, 0.05)
    np.testing.assert_allclose(one.u_traj[:, 0], [1, 2, 3, 4, 4])
    np.testing.assert_allclose(one.x_traj[:, 0], [1, 2, 3, 4, 5, 5])
    part = shift_plan(plan, 0.02, 0.05)  # a 50 Hz controller on a 20 Hz grid
    np.testing.assert_allclose(part.u_traj[:, 0], [0.4, 1.4, 2.4, 3.4, 4.0])
    with pytest.raises(ValueError, match="non-negative"):
        shift_plan(plan, -0.01, 0.05)


# --- closed loop ------------------------------------------------------------------------------
def simulate(mpc, x0, x_ref_fn, n_steps, plant_params=NOMINAL, period_s=0.05, **solve_kw):
    """Closed loop on quadrotor_xdot integrated with RK4 at 2 ms (ZOH input)."""
    x = np.array(x0, dtype=float)
    errors, inputs = [], []
    for k in range(n_steps):
        x_ref, u_ref = x_ref_fn(k * period_s)
        sol = mpc.solve(x, x_ref, u_ref, **solve_kw)
        inputs.append(sol.u0)
        for _ in range(round(period_s / 0.002)):
            x = rk4_step(lambda t, y, u=sol.u0: quadrotor_xdot(y, u, plant_params), 0.0, x, 0.002)
        errors.append(np.linalg.norm(x[:3] - x_ref_fn((k + 1) * period_s)[0][0, :3]))
    return np.array(errors), np.array(inputs), x


def test_ipopt_closed_loop_reaches_a_step_setpoint():
    cfg = small_config()
    mpc = FullStateMpc(cfg, NOMINAL)
    target = hover_refs(cfg.horizon_steps, position=(0.5, -0.3, 1.2))
    errors, inputs, x = simulate(mpc, hover_state((0, 0, 1.0)), lambda t: target, 30)
    assert errors[-1] < 0.01  # m, after 1.5 s
    assert np.linalg.norm(x[3:6]) < 0.05
    assert mpc.n_failures == 0 and mpc.n_fallback_hover == 0
    assert np.all((inputs[:, 0] >= 0.0) & (inputs[:, 0] <= cfg.thrust_max_N + 1e-7))


def test_config_is_frozen():
    cfg = small_config()
    with pytest.raises((dataclasses.FrozenInstanceError, TypeError, ValueError)):
        cfg.horizon_steps = 3


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--models", "knode64"], "--models: unknown value(s) ['knode64']"),
        (["--backends", "acados"], "--backends: unknown back-end 'acados'"),
        (["--backends", "sqp:rti_iterations=0"], "rti_iterations"),
        (["--backends", "sqp:no_such_field=3"], "'no_such_field=3' is not field=value"),
        (["--backends", "ipopt:ipopt_tol=1e-"], "cannot read the value of 'ipopt_tol=1e-'"),
        (["--knode", "no/such/model.json"], "--knode: no such file"),
    ],
)
def test_bench_solver_rejects_bad_options_before_flying(argv, message, capsys):
    from groundstation.cli import main

    assert main(["bench", "solver", *argv]) == 2
    assert message in capsys.readouterr().err


def test_bench_backend_variant_is_the_config_with_those_fields_changed():
    """``sqp:rti_iterations=3`` is full_sqp with three QPs per step, nothing else changed."""
    from groundstation.bench.solver.flight import mpc_for
    from groundstation.control.mpc import load_mpc_config

    assert mpc_for("sqp") == "full_sqp"
    got = mpc_for("sqp:rti_iterations=3:rti_step_tol=1e-6")
    assert (got.rti_iterations, got.rti_step_tol) == (3, 1e-6)
    want = dataclasses.replace(load_mpc_config("full_sqp"), rti_iterations=3, rti_step_tol=1e-6)
    assert got == want
    assert mpc_for("ipopt:ipopt_tol=1e-10").ipopt_tol == 1e-10


def test_solver_flights_reference_rows_are_checked(tmp_path):
    """--reference reuses IPOPT rows only when every flight is there and the IPOPT config is
    the one on disk; otherwise it stops with a message naming the problem."""
    from groundstation.bench.solver import flights as sf

    def row(scenario, trajectory, digest):
        return {
            "controller": "l1_knode_mpc_int",
            "backend": "ipopt",
            "scenario": scenario,
            "trajectory": trajectory,
            "duration_s": 15.0,
            "rmse_m": 0.01,
            "mpc_config_sha256": digest,
        }

    digest = sf.config_digest("ipopt")
    flights = [(s, t) for s in sf.SCENARIOS for t in sf.TRAJECTORIES]
    path = tmp_path / "ref.json"
    path.write_text(json.dumps({"rows": [row(s, t, digest) for s, t in flights]}))
    assert len(sf.reference_rows(str(path), "l1_knode_mpc_int", 15.0)) == len(flights)
    path.write_text(json.dumps({"rows": [row(s, t, digest) for s, t in flights[1:]]}))
    with pytest.raises(
        SystemExit, match=f"no IPOPT row of l1_knode_mpc_int for {'/'.join(flights[0])}"
    ):
        sf.reference_rows(str(path), "l1_knode_mpc_int", 15.0)
    path.write_text(json.dumps({"rows": [row(s, t, "0" * 64) for s, t in flights]}))
    with pytest.raises(SystemExit, match="flown with another IPOPT config"):
        sf.reference_rows(str(path), "l1_knode_mpc_int", 15.0)


def test_solver_flights_takes_other_flights_and_checks_their_names(tmp_path):
    """--scenarios/--trajectories pick another flight set (e.g. held-out flights): reference
    rows are matched to that set, and an unknown name stops with the available ones."""
    from groundstation.bench.solver import flights as sf

    rows = [
        {
            "controller": "l1_knode_mpc_int",
            "backend": "ipopt",
            "scenario": s,
            "trajectory": t,
            "duration_s": 15.0,
            "rmse_m": 0.01,
            "mpc_config_sha256": sf.config_digest("ipopt"),
        }
        for s in ("case2", "case3")
        for t in ("circle_3m_2mps", "circle_6m_1mps")
    ]
    path = tmp_path / "ref.json"
    path.write_text(json.dumps({"rows": rows}))
    got = sf.reference_rows(str(path), "l1_knode_mpc_int", 15.0, ("case3",), ("circle_6m_1mps",))
    assert [(r["scenario"], r["trajectory"]) for r in got] == [("case3", "circle_6m_1mps")]
    sf.check_flights(("case3",), ("circle_6m_1mps",))
    with pytest.raises(SystemExit, match=r"no trajectories config named 'circle_9m'.*available"):
        sf.check_flights(("case2",), ("circle_9m",))


def test_solver_shadow_compares_like_with_like():
    """The shadow bench's IPOPT twin, given the same problems and the same warm starts as an
    IPOPT back-end flying, finds the same first inputs (error 0); the nominal RTI is close to
    it but not equal."""
    from groundstation.bench.solver.shadow import shadow_flight

    same = shadow_flight("mpc", "ipopt", "case2", "circle_3m_1mps", 0.2, 1)
    assert same["compared_steps"] == 10 and same["twin_failures"] == 0
    assert same["u0_error_max"] == 0.0
    rti = shadow_flight("mpc", "rti", "case2", "circle_3m_1mps", 0.2, 2)
    assert rti["compared_steps"] == 5
    assert 0.0 < rti["u0_error_median"] < 0.05
