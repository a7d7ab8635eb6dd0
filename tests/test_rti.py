"""RTI back-end: agreement with IPOPT, closed-loop tracking, compiled-code cache."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from groundstation import codegen
from groundstation.control.mpc import FullStateMpc, MpcConfig, _shared_full_state_ocp
from groundstation.control.rti.backend import _stage_functions
from groundstation.control.rti.riccati import riccati_function
from groundstation.models.knode_layout import KnodeLayout, pack_theta, unpack_theta
from groundstation.models.nominal import NominalParams, quadrotor_xdot
from groundstation.reference import Circle, reference_horizon
from quadcommon.integrators import rk4_step
from quadcommon.state import hover_state

NOMINAL = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
TRUE = NominalParams(mass_kg=0.04, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
HOVER_N = NOMINAL.mass_kg * NOMINAL.gravity_mps2


@pytest.fixture(autouse=True)
def tmp_cache(tmp_path, monkeypatch):
    """Compiled artefacts of these tests go to a temporary cache."""
    monkeypatch.setenv(codegen.CACHE_ENV_VAR, str(tmp_path / "codegen"))
    return tmp_path / "codegen"


def forget_process_memos() -> None:
    """What a new process starts without: the shared OCPs, stage, Riccati and loaded libraries."""
    _shared_full_state_ocp.cache_clear()
    _stage_functions.cache_clear()
    riccati_function.cache_clear()
    codegen._LOADED.clear()


def random_theta(layout: KnodeLayout, seed: int = 0) -> np.ndarray:
    """A random network shaped like a trained residual: accelerations only, of the size of
    the paper's mass mismatch (about 1 m/s² on v̇, 10 rad/s² on ω̇), nothing on ṗ and q̇."""
    rng = np.random.default_rng(seed)
    blocks = unpack_theta(layout, rng.normal(0.0, 0.5, layout.n_params))
    blocks["in_mean"][:] = 0.0
    blocks["in_std"][:] = np.abs(blocks["in_std"]) + 0.5
    scale = np.zeros(13)
    scale[3:6] = 1.0
    scale[10:13] = 10.0
    blocks["out_scale"][:] = scale
    return pack_theta(layout, blocks)


def cfg(backend: str, **kw) -> MpcConfig:
    base = dict(horizon_steps=8, backend=backend, budget_s=30.0)
    base.update(kw)
    return MpcConfig(**base)


def fixed_problems():
    """Three fixed problems: a step, a tilted spinning start, a climb that saturates thrust."""
    n = 8
    out = []
    x_ref = np.tile(hover_state((0.4, -0.2, 1.1)), (n + 1, 1))
    u_ref = np.tile([HOVER_N, 0.0, 0.0, 0.0], (n, 1))
    out.append((hover_state((0.0, 0.0, 1.0)), x_ref, u_ref))
    x0 = hover_state((0.1, 0.1, 1.0), yaw_rad=0.5)
    x0[6:10] = [0.98, 0.12, -0.1, 0.1]
    x0[6:10] /= np.linalg.norm(x0[6:10])
    x0[3:6] = [0.5, -0.3, 0.2]
    x0[10:13] = [1.0, -2.0, 0.5]
    out.append((x0, x_ref, u_ref))
    x_ref2 = np.tile(hover_state((0.0, 0.0, 2.0)), (n + 1, 1))
    out.append((hover_state((0.0, 0.0, 1.0)), x_ref2, u_ref))
    return out


# --- converged RTI equals IPOPT ---------------------------------------------------------------
@pytest.mark.parametrize("qp_solver", ["daqp/numpy", "daqp/compiled", "hpipm"])
@pytest.mark.parametrize("model", ["nominal", "knode_l1"])
def test_rti_iterated_to_convergence_matches_ipopt(qp_solver, model):
    """A fixed point of Gauss–Newton SQP is a KKT point of eq. (4): the converged first input
    must equal IPOPT's to 1e-5 of the input range (tolerance of the two solvers' stopping)."""
    layout = KnodeLayout(hidden=4) if model == "knode_l1" else None
    kw = {}
    if layout is not None:
        kw = dict(theta=random_theta(layout), d_hat=np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0]))
    with_l1 = layout is not None
    ipopt = FullStateMpc(cfg("ipopt"), NOMINAL, layout, with_l1)
    solver, _, condensing = qp_solver.partition("/")
    rti = FullStateMpc(
        cfg(
            "rti",
            qp_solver=solver,
            rti_condensing=condensing or "auto",
            rti_iterations=150,
            rti_step_tol=1e-11,
            rti_step_damping=0.5,
        ),
        NOMINAL,
        layout,
        with_l1,
    )
    u_range = np.array([0.575, 6e-3, 6e-3, 1.5e-3])
    for x0, x_ref, u_ref in fixed_problems():
        ipopt.reset()
        rti.reset()
        a = ipopt.solve(x0, x_ref, u_ref, **kw)
        b = rti.solve(x0, x_ref, u_ref, **kw)
        assert a.success and b.success, (a.status, b.status)
        assert b.status == "converged" and b.iterations > 1
        np.testing.assert_allclose(b.u0 / u_range, a.u0 / u_range, atol=1e-5)
        np.testing.assert_allclose(b.x_traj[:, :3], a.x_traj[:, :3], atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("hidden", [0, 4])
def test_one_rti_iteration_per_step_tracks_like_ipopt_on_a_circle(hidden):
    """Closed loop on a 1 m circle at 1 m/s, true mass 0.04 kg vs nominal 0.03 kg (the
    paper's mismatch): nominal model (2 s, N = 20) or KNODE (1.5 s, N = 12, to keep IPOPT
    short). The RTI's position RMSE is within 3 % of IPOPT's."""
    layout = KnodeLayout(hidden=hidden) if hidden else None
    kw = {"theta": random_theta(layout)} if layout else {}
    traj = Circle(radius_m=1.0, speed_mps=1.0, height_m=1.0, ramp_s=0.5)
    J = np.diag(NOMINAL.inertia_diag_kgm2)
    n, steps = (20, 40) if layout is None else (12, 30)  # IPOPT is slow with the network
    rmse = {}
    for backend in ("ipopt", "rti"):
        mpc = FullStateMpc(cfg(backend, horizon_steps=n), NOMINAL, layout)
        x = reference_horizon(traj, 0.0, 0.05, n, NOMINAL.mass_kg, J)[0][0].copy()
        errs = []
        for k in range(steps):
            x_ref, u_ref = reference_horizon(traj, k * 0.05, 0.05, n, NOMINAL.mass_kg, J)
            sol = mpc.solve(x, x_ref, u_ref, **kw)
            assert sol.fallback == "none"
            for _ in range(25):
                x = rk4_step(lambda t, y, u=sol.u0: quadrotor_xdot(y, u, TRUE), 0.0, x, 0.002)
            p_ref = reference_horizon(traj, (k + 1) * 0.05, 0.05, 1, NOMINAL.mass_kg, J)[0][0]
            errs.append(np.sum((x[:3] - p_ref[:3]) ** 2))
        rmse[backend] = float(np.sqrt(np.mean(errs)))
    assert rmse["ipopt"] > 0.01  # the mass mismatch makes a visible error to compare
    assert rmse["rti"] <= 1.03 * rmse["ipopt"], rmse


# --- compiled-code cache -----------------------------------------------------------------------
def test_cache_is_reused_and_theta_is_a_parameter(tmp_cache):
    layout = KnodeLayout(hidden=3)
    c = cfg("rti")
    before = codegen.STATS.compiled
    first = FullStateMpc(c, NOMINAL, layout)
    # Two libraries: the stage functions (the model) and the structure (Riccati, condensing).
    assert codegen.STATS.compiled == before + 2
    libs = sorted(tmp_cache.glob("*.so"))
    assert len(libs) == 2
    mtimes = [lib.stat().st_mtime_ns for lib in libs]
    # In the same process the second construction shares the first one's functions.
    second = FullStateMpc(c, NOMINAL, layout)
    assert codegen.STATS.compiled == before + 2, "second construction recompiled"
    assert second.ocp is first.ocp
    assert second._core.backend.stage_functions is first._core.backend.stage_functions
    # A new process (the in-process memos cleared) loads both libraries from the cache.
    forget_process_memos()
    loaded = codegen.STATS.loaded_from_cache
    second = FullStateMpc(c, NOMINAL, layout)
    assert codegen.STATS.compiled == before + 2, "a new process recompiled"
    assert codegen.STATS.loaded_from_cache == loaded + 2
    assert second._core.backend.stage_functions is not first._core.backend.stage_functions
    assert [lib.stat().st_mtime_ns for lib in libs] == mtimes
    # New weights are a parameter: a different answer, still nothing compiled.
    x_ref = np.tile(hover_state((0.3, 0.0, 1.0)), (9, 1))
    u_ref = np.tile([HOVER_N, 0, 0, 0], (8, 1))
    a = first.solve(hover_state((0, 0, 1.0)), x_ref, u_ref, theta=random_theta(layout, 1))
    b = second.solve(hover_state((0, 0, 1.0)), x_ref, u_ref, theta=random_theta(layout, 2))
    assert not np.allclose(a.u0, b.u0)
    assert codegen.STATS.compiled == before + 2


@pytest.mark.slow
def test_cache_is_invalidated_when_the_network_layout_changes(tmp_cache):
    before = codegen.STATS.compiled
    FullStateMpc(cfg("rti"), NOMINAL, KnodeLayout(hidden=1))
    FullStateMpc(cfg("rti"), NOMINAL, KnodeLayout(hidden=2))
    # The second layout recompiles the stage functions; the structure library is shared.
    assert codegen.STATS.compiled == before + 3
    assert len(list(tmp_cache.glob("*.so"))) == 3
    # The nominal mass is baked into the code: changing it must not reuse the library.
    other = NominalParams(mass_kg=0.031, inertia_diag_kgm2=NOMINAL.inertia_diag_kgm2)
    FullStateMpc(cfg("rti"), other, KnodeLayout(hidden=1))
    assert codegen.STATS.compiled == before + 4
    # A different horizon changes the structure too.
    FullStateMpc(cfg("rti", horizon_steps=6), NOMINAL, KnodeLayout(hidden=1))
    assert codegen.STATS.compiled == before + 6


def test_without_a_compiler_the_uncompiled_path_gives_the_same_answer(monkeypatch):
    x0, x_ref, u_ref = fixed_problems()[0]
    compiled = FullStateMpc(cfg("rti"), NOMINAL).solve(x0, x_ref, u_ref)
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    monkeypatch.setattr(codegen, "_warned_no_compiler", False)
    before = codegen.STATS.compiled
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mpc = FullStateMpc(cfg("rti"), NOMINAL)
    assert any(issubclass(w.category, codegen.CodegenUnavailableWarning) for w in caught)
    assert "no C compiler" in str(caught[0].message)
    assert codegen.STATS.compiled == before
    plain = mpc.solve(x0, x_ref, u_ref)
    np.testing.assert_allclose(plain.u_traj, compiled.u_traj, rtol=1e-9, atol=1e-12)


def test_a_failing_compiler_is_a_clear_error(monkeypatch, tmp_path):
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\necho 'fakecc: broken' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(codegen, "find_compiler", lambda: str(fake))
    with pytest.raises(codegen.CodegenError, match="fakecc: broken"):
        FullStateMpc(cfg("rti"), NOMINAL, KnodeLayout(hidden=1))


def test_default_cache_dir_is_the_users_xdg_cache(monkeypatch, tmp_path):
    """No env override: ``$XDG_CACHE_HOME/l1-knode-mpc/codegen``, else under ``~/.cache``;
    ``L1KNODE_CACHE_DIR`` wins over both."""
    monkeypatch.delenv(codegen.CACHE_ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert codegen.cache_dir() == tmp_path / "l1-knode-mpc" / "codegen"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert codegen.cache_dir() == tmp_path / "home" / ".cache" / "l1-knode-mpc" / "codegen"
    monkeypatch.setenv(codegen.CACHE_ENV_VAR, str(tmp_path / "override"))
    assert codegen.cache_dir() == tmp_path / "override"


@pytest.mark.parametrize("condensing", ["numpy", "compiled"])
def test_unconstrained_first_matches_the_qp_path_with_and_without_active_bounds(condensing):
    """The full-state model: the Riccati shortcut's plan equals the condensed daqp plan on
    the fixed problems (the climb saturates thrust, so there the QP must run), to 1e-9 of the
    input range."""
    layout = KnodeLayout(hidden=4)
    kw = dict(theta=random_theta(layout), d_hat=np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0]))
    mpcs = {
        first: FullStateMpc(
            cfg("rti", rti_unconstrained_first=first, rti_condensing=condensing),
            NOMINAL,
            layout,
            True,
        )
        for first in (True, False)
    }
    u_range = np.array([0.575, 6e-3, 6e-3, 1.5e-3])
    paths = []
    for x0, x_ref, u_ref in fixed_problems():
        sols = {}
        for first, mpc in mpcs.items():
            mpc.reset()
            qp = mpc._core.backend.qp
            before = qp.n_unconstrained
            sols[first] = mpc.solve(x0, x_ref, u_ref, **kw)
            if first:
                paths.append("riccati" if qp.n_unconstrained > before else "qp")
        np.testing.assert_allclose(
            sols[True].u_traj / u_range, sols[False].u_traj / u_range, rtol=0, atol=1e-9
        )
        np.testing.assert_allclose(sols[True].x_traj, sols[False].x_traj, rtol=0, atol=1e-9)
    assert paths[2] == "qp", paths  # thrust saturated
    assert "riccati" in paths, paths


@pytest.mark.parametrize("substeps", [1, 2])
def test_chain_rule_rk4_linearization_matches_ad_of_the_expanded_rk4(substeps):
    """rk4_linearization chains the continuous Jacobian through the RK4 stages by hand; the
    result must equal CasADi's AD of the expanded discrete map, for the full-state KNODE
    model (with σ̂) and for the ground station's acceleration model."""
    from groundstation.control.rti import ad_linearization, rk4_linearization

    for ocp, x, u, p in _chain_rule_cases(substeps, np.random.default_rng(3)):
        want = [np.array(v) for v in ad_linearization(ocp)(x, u, p)]
        got = [np.array(v) for v in rk4_linearization(ocp)(x, u, p)]
        assert got[1].shape == (ocp.nx, ocp.nx) and got[2].shape == (ocp.nx, ocp.nu)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12 * np.max(np.abs(w)))
        # and the Jacobians are not trivially equal: they differ from the identity/zero
        assert np.max(np.abs(want[1] - np.eye(ocp.nx))) > 1e-3 and np.max(np.abs(want[2])) > 1e-3
        # The SQP's variant with the nodes for the Hessian gives the same linearization.
        with_nodes = [np.array(v) for v in rk4_linearization(ocp, with_nodes=True)(x, u, p)]
        for g, w in zip(with_nodes[:3], got, strict=True):
            np.testing.assert_array_equal(g, w)


def _chain_rule_cases(substeps: int, rng: np.random.Generator):
    """(ocp, x, u, p) at a tilted, spinning, moving state: the full-state KNODE model with σ̂,
    and the ground station's acceleration model, both with ``substeps`` RK4 steps."""
    from groundstation.control.accel_mpc import AccelMpcConfig, build_accel_ocp
    from groundstation.control.mpc import build_full_state_ocp

    full_layout = KnodeLayout(hidden=6)
    full = build_full_state_ocp(cfg("rti", rk4_substeps=substeps), NOMINAL, full_layout)
    x_full = hover_state((0.2, -0.1, 1.0), yaw_rad=0.3)
    x_full[3:6] = [0.5, -0.3, 0.2]
    x_full[6:10] = [0.97, 0.15, -0.12, 0.1]
    x_full[6:10] /= np.linalg.norm(x_full[6:10])
    x_full[10:13] = [2.0, -1.5, 0.7]
    p_full = np.concatenate([random_theta(full_layout, 1), [0.3, -0.2, 0.5, 8.0, -5.0, 2.0]])
    accel_layout = KnodeLayout(hidden=4, n_in=9, n_out=6)
    accel = build_accel_ocp(AccelMpcConfig(rk4_substeps=substeps), accel_layout)
    p_accel = np.concatenate([rng.normal(0, 0.5, accel_layout.n_params), [0.1, -0.2, 0.3]])
    return [
        (full, x_full, [HOVER_N * 1.2, 1e-3, -2e-3, 5e-4], p_full),
        (accel, rng.normal(0, 1, 6), [0.5, -1.0, 0.3], p_accel),
    ]


# --- SQP with the exact Lagrangian Hessian ------------------------------------------------------
@pytest.mark.parametrize("substeps", [1, 2])
def test_chain_rule_lagrangian_hessian_matches_ad_of_the_expanded_rk4(substeps):
    """lagrangian_hessian chains ∇²(λᵀF) through the RK4 stages by a backward sweep; it must
    equal CasADi's AD Hessian of the expanded discrete map (full-state KNODE with σ̂, and the
    acceleration model), and be far from the first-order term dt ∇²(λᵀf) alone."""
    import dataclasses

    import casadi as ca

    from groundstation.control.rti import lagrangian_hessian

    rng = np.random.default_rng(4)
    for ocp, x, u, p in _chain_rule_cases(substeps, rng):
        lam = rng.normal(0, 1, ocp.nx)
        got = np.array(lagrangian_hessian(ocp)(x, u, p, lam))
        want = np.array(lagrangian_hessian(dataclasses.replace(ocp, xdot=None))(x, u, p, lam))
        assert got.shape == (ocp.nx + ocp.nu,) * 2
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))
        xs, us = ca.SX.sym("x", ocp.nx), ca.SX.sym("u", ocp.nu)
        first = ca.hessian(ca.dot(lam, ocp.xdot(xs, us, p)), ca.vertcat(xs, us))[0]
        first = ocp.dt_s * np.array(ca.Function("h", [xs, us], [first])(x, u))
        assert np.max(np.abs(first - want)) > 1e-2 * np.max(np.abs(want))


@pytest.mark.slow
def test_sqp_with_the_lagrangian_hessian_converges_quadratically_to_ipopt():
    """From IPOPT's optimum with the inputs perturbed by 1 % of their range, one QP per call
    with the Lagrangian Hessian (Newton's method) is within 1e-4 of IPOPT's plan after two
    QPs and within IPOPT's own tolerance (1e-5) after three, on every fixed problem. Gauss–
    Newton from the same starts does not settle on this network: after six QPs it is still
    1e-4 or more away on some problem (the divergence that motivates the Hessian)."""
    import time

    layout = KnodeLayout(hidden=4)
    theta, d_hat = random_theta(layout), np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0])
    ipopt = FullStateMpc(cfg("ipopt"), NOMINAL, layout, True)
    u_range = np.array([0.575, 6e-3, 6e-3, 1.5e-3])
    far = time.perf_counter() + 1e9
    worst = {}
    for hessian in ("gauss_newton", "lagrangian"):
        rti = FullStateMpc(
            cfg("rti", rti_hessian=hessian, rti_condensing="numpy"), NOMINAL, layout, True
        )
        backend, params = rti._core.backend, rti._params(theta, d_hat)
        errors = []
        for x0, x_ref, u_ref in fixed_problems():
            ipopt.reset()
            opt = ipopt.solve(x0, x_ref, u_ref, theta=theta, d_hat=d_hat)
            assert opt.success
            rng = np.random.default_rng(0)
            X, U = opt.x_traj.copy(), opt.u_traj + 1e-2 * u_range * rng.normal(size=(8, 4))
            errs = []
            half_range = 0.5 * (backend.ocp.u_ub - backend.ocp.u_lb)
            for _ in range(6):
                r = backend.solve(x0, x_ref, u_ref, params, X, U, far, time.perf_counter)
                assert r.success, r.status
                # the diagnostic of the step's (one) QP: its change of the first input
                u0_prev = np.clip(U[0], backend.ocp.u_lb, backend.ocp.u_ub)
                u0_step = np.max(np.abs(r.u_traj[0] - u0_prev) / half_range)
                np.testing.assert_allclose(backend.last_u0_steps, [u0_step], rtol=1e-12)
                X, U = r.x_traj, r.u_traj
                errs.append(float(np.max(np.abs(U - opt.u_traj) / u_range)))
            errors.append(errs)
        worst[hessian] = np.max(errors, axis=0)
    assert worst["lagrangian"][1] < 1e-4 and worst["lagrangian"][2] < 1e-5, worst
    assert worst["gauss_newton"][5] > 1e-4, worst


@pytest.mark.parametrize("cheap", [False, True])
def test_lagrangian_riccati_shortcut_matches_the_condensed_qp(cheap):
    """With the Lagrangian Hessian, the Riccati shortcut (stage blocks L_k in the recursion)
    and the condensed daqp QP (L_k condensed by hand) give the same plan, to 1e-9 of the
    input range, including when the Hessian had to be projected to keep the QP convex;
    ``cheap``: also with the adjoint-corrected later QPs (a gradient term in both paths) and
    part of the Hessian per step."""
    extra = dict(rti_jacobians="first_qp", rti_hessian_stages=3) if cheap else {}
    layout = KnodeLayout(hidden=4)
    kw = dict(theta=random_theta(layout), d_hat=np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0]))
    mpcs = {
        first: FullStateMpc(
            cfg(
                "rti",
                rti_hessian="lagrangian",
                rti_condensing="numpy",
                rti_unconstrained_first=first,
                rti_iterations=3,
                **extra,
            ),
            NOMINAL,
            layout,
            True,
        )
        for first in (True, False)
    }
    u_range = np.array([0.575, 6e-3, 6e-3, 1.5e-3])
    qps = [mpc._core.backend.qp for mpc in mpcs.values()]
    for bend in (False, True):
        for qp in qps:
            qp._lag = _with_negative_curvature(qp, bend)
        for x0, x_ref, u_ref in fixed_problems():
            sols = {}
            for first, mpc in mpcs.items():
                mpc.reset()
                # a cold step, then a warm one (which shifts the kept Hessian)
                sols[first] = [mpc.solve(x0, x_ref, u_ref, **kw) for _ in range(2)]
                assert all(sol.fallback == "none" for sol in sols[first])
            for a, b in zip(sols[True], sols[False], strict=True):
                np.testing.assert_allclose(a.u_traj / u_range, b.u_traj / u_range, atol=1e-9)
    assert qps[0].n_unconstrained > 0  # the shortcut was taken
    assert qps[0].n_projected == qps[1].n_projected > 0  # same decisions, both paths tested
    assert qps[0].n_adjoint == qps[1].n_adjoint == (24 if cheap else 0)


def _with_negative_curvature(qp, bend: bool):
    """``qp``'s Lagrangian-Hessian evaluator, with (``bend``) a large negative curvature added
    on the thrust of every stage, which makes the QP non-convex unless projected."""
    evaluate = getattr(qp._lag, "original", qp._lag)

    def bent():
        evaluate()
        if bend:
            nw = qp.nx + qp.nu
            qp.L.reshape(qp.n, nw, nw)[:, qp.nx, qp.nx] -= 1e3

    bent.original = evaluate
    return bent


def test_lagrangian_hessian_needs_the_condensed_numpy_path():
    """The Hessian is built into the numpy condensing and the Riccati shortcut only; other
    QP paths are a clear configuration error, not a silent Gauss–Newton."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="needs qp_solver = 'daqp' and numpy condensing"):
        cfg("rti", rti_hessian="lagrangian", qp_solver="hpipm")
    with pytest.raises(ValidationError, match="numpy condensing"):
        cfg("rti", rti_hessian="lagrangian", rti_condensing="compiled")


# --- cheaper SQP steps: part of the Hessian per step, the first QP's Jacobians ------------------
def _cheap_sqp(**kw) -> FullStateMpc:
    layout = KnodeLayout(hidden=4)
    config = dict(
        rti_hessian="lagrangian", rti_condensing="numpy", rti_hessian_stages=2, rti_iterations=3
    )
    return FullStateMpc(cfg("rti", **(config | kw)), NOMINAL, layout, True)


@pytest.mark.slow
def test_partial_hessian_and_first_qp_jacobians_converge_to_ipopt_over_steps():
    """Steps that re-evaluate 2 of the 8 stages' Hessian blocks and keep the first QP's
    Jacobians for their later QPs still have IPOPT's optimum as their fixed point: stepped on
    a fixed problem (the warm start the previous plan, unshifted) from IPOPT's optimum with
    the inputs perturbed by 1 % of their range, they return to it within IPOPT's own
    tolerance (1e-5 of the input range) on every fixed problem."""
    import time

    layout = KnodeLayout(hidden=4)
    theta, d_hat = random_theta(layout), np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0])
    ipopt = FullStateMpc(cfg("ipopt"), NOMINAL, layout, True)
    mpc = _cheap_sqp(rti_jacobians="first_qp")
    backend, params = mpc._core.backend, mpc._params(theta, d_hat)
    assert backend.qp.n_fresh == 2
    u_range = np.array([0.575, 6e-3, 6e-3, 1.5e-3])
    far = time.perf_counter() + 1e9
    for x0, x_ref, u_ref in fixed_problems():
        ipopt.reset()
        opt = ipopt.solve(x0, x_ref, u_ref, theta=theta, d_hat=d_hat)
        assert opt.success
        rng = np.random.default_rng(1)
        X, U = opt.x_traj.copy(), opt.u_traj + 1e-2 * u_range * rng.normal(size=(8, 4))
        for step in range(12):
            shift = None if step == 0 else 0.0
            r = backend.solve(
                x0, x_ref, u_ref, params, X, U, far, time.perf_counter, shift_stages=shift
            )
            assert r.success, r.status
            X, U = r.x_traj, r.u_traj
        np.testing.assert_allclose(U / u_range, opt.u_traj / u_range, rtol=0, atol=1e-5)
    assert backend.qp.n_adjoint == 3 * 12 * 2  # every later QP kept the first's Jacobians


def test_partial_hessian_shifts_the_kept_blocks_and_refreshes_stages_in_turn():
    """The kept Hessian is last step's, shifted as the warm start was (here by one stage, the
    last held); the refreshed stages take turns over the horizon; every block is the
    projection onto the PSD matrices of a block the full sweep computes."""
    from groundstation.control.rti import project_psd

    mpc = _cheap_sqp()
    qp = mpc._core.backend.qp
    layout = KnodeLayout(hidden=4)
    params = mpc._params(random_theta(layout), np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0]))
    x0, x_ref, u_ref = fixed_problems()[1]
    U = np.tile([HOVER_N, 1e-3, -1e-3, 2e-4], (8, 1)).T
    X = np.tile(x0, (9, 1)).T
    n, nw = qp.n, qp.nx + qp.nu

    def full_projected():
        kept = qp.L.copy()  # the blocks the next step shifts
        qp._lag()  # the full sweep at the current linearization point
        blocks = qp.L.reshape(n, nw, nw).copy()
        qp.L[:] = kept
        project_psd(blocks)
        return blocks

    qp.iterate(X, U, x0, x_ref.T, u_ref.T, params, first=True, shift_stages=None)
    first = qp.L.reshape(n, nw, nw).copy()
    np.testing.assert_allclose(first, full_projected(), rtol=0, atol=1e-9 * np.abs(first).max())
    turns = []
    for _ in range(4):
        before = qp.L.reshape(n, nw, nw).copy()
        turn = qp._fresh_turn
        qp.iterate(X, U, x0, x_ref.T, u_ref.T, params, first=True, shift_stages=1.0)
        fresh = [(turn + i) % n for i in range(2)]
        turns += fresh
        kept = qp.L.reshape(n, nw, nw)
        want = full_projected()
        for k in range(n):
            if k in fresh:
                np.testing.assert_allclose(kept[k], want[k], atol=1e-9 * np.abs(want[k]).max())
            else:
                np.testing.assert_array_equal(kept[k], before[min(k + 1, n - 1)])
        assert np.linalg.eigvalsh(kept).min() >= -1e-9 * np.abs(kept).max()
    assert sorted(turns) == list(range(n))  # every stage once in four steps of two


@pytest.mark.slow
def test_first_qp_jacobians_keep_a_and_b_and_evaluate_the_dynamics_at_the_new_point():
    """With ``rti_jacobians = "first_qp"`` a later QP of the step keeps the first QP's A and
    B, and its F is the dynamics at its own linearization point (what ``every_qp`` gets
    there too)."""
    layout = KnodeLayout(hidden=4)
    params = None
    qps = {}
    for jac in ("first_qp", "every_qp"):
        mpc = _cheap_sqp(rti_jacobians=jac)
        params = mpc._params(random_theta(layout), np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0]))
        qps[jac] = mpc._core.backend.qp
    x0, x_ref, u_ref = fixed_problems()[1]
    U1 = np.tile([HOVER_N, 1e-3, -1e-3, 2e-4], (8, 1)).T
    X1 = np.tile(x0, (9, 1)).T
    X2, U2 = X1 + 0.05, U1 * 1.1
    for qp in qps.values():
        qp.iterate(X1, U1, x0, x_ref.T, u_ref.T, params, first=True)
    A1, B1 = qps["first_qp"].A.copy(), qps["first_qp"].B.copy()
    for qp in qps.values():
        qp.iterate(X2, U2, x0, x_ref.T, u_ref.T, params, first=False)
    a, b = qps["first_qp"], qps["every_qp"]
    np.testing.assert_array_equal(a.A, A1)
    np.testing.assert_array_equal(a.B, B1)
    assert np.abs(b.A - A1).max() > 1e-6  # the point moved enough to change the Jacobians
    np.testing.assert_allclose(a.F, b.F, rtol=1e-12, atol=1e-12)


def test_reused_riccati_gains_and_multipliers_agree_with_the_full_recursion():
    """A later (adjoint) QP runs only the Riccati's vector recursion with the first QP's
    gains; the full recursion on the same data gives the same plan, and the multipliers the
    recursion returns (``λ = ∇V``) equal those from the QP's stationarity in each x_k."""
    layout = KnodeLayout(hidden=4)
    mpc = _cheap_sqp(rti_jacobians="first_qp")
    qp = mpc._core.backend.qp
    params = mpc._params(random_theta(layout), np.array([0.2, -0.1, 0.6, 3.0, -2.0, 1.0]))
    x0, x_ref, u_ref = fixed_problems()[0]
    U1 = np.tile([HOVER_N, 1e-4, -1e-4, 2e-5], (8, 1)).T
    X1 = np.tile(x0, (9, 1)).T
    X2, U2, ok, _ = qp.iterate(X1, U1, x0, x_ref.T, u_ref.T, params, first=True)
    assert ok and qp.n_unconstrained == 1
    qp.iterate(X2, U2, x0, x_ref.T, u_ref.T, params, first=False)
    assert qp.n_adjoint == 1 and qp.n_unconstrained == 2  # the vector recursion's answer
    assert np.abs(qp.G_corr).max() > 0  # the gradient correction is in play
    vec = qp.U_free.copy(), qp.X_pred.copy(), qp.lam_qp.copy()
    qp._riccati()
    for got, want in zip(vec, (qp.U_free, qp.X_pred, qp.lam_qp), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    qp._qp_multipliers(qp.U_free, True)
    np.testing.assert_allclose(vec[2], qp.lam_qp, rtol=1e-7, atol=1e-9 * np.abs(vec[2]).max())


def test_the_mpc_tells_the_backend_how_far_the_warm_start_was_shifted():
    """None on a cold start (and after a reset), elapsed / dt afterwards."""
    mpc = _cheap_sqp()
    backend = mpc._core.backend
    real, seen = backend.solve, []

    def recording(*args, **kw):
        seen.append(kw["shift_stages"])
        return real(*args, **kw)

    backend.solve = recording
    layout = KnodeLayout(hidden=4)
    kw = dict(theta=random_theta(layout), d_hat=np.zeros(6))
    x0, x_ref, u_ref = fixed_problems()[0]
    mpc.solve(x0, x_ref, u_ref, **kw)
    mpc.solve(x0, x_ref, u_ref, **kw, elapsed_s=0.02)
    mpc.solve(x0, x_ref, u_ref, **kw, elapsed_s=0.1)
    mpc.reset()
    mpc.solve(x0, x_ref, u_ref, **kw)
    assert seen[0] is None and seen[3] is None
    assert seen[1] == pytest.approx(0.4) and seen[2] == pytest.approx(2.0)


def test_cheap_sqp_options_are_checked():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="rti_hessian_stages needs rti_hessian"):
        cfg("rti", rti_hessian_stages=2)
    with pytest.raises(ValidationError, match="more than the 8 stages"):
        cfg("rti", rti_hessian="lagrangian", rti_hessian_stages=9)
    with pytest.raises(ValidationError, match="first_qp' needs rti_hessian = 'lagrangian'"):
        cfg("rti", rti_jacobians="first_qp")
