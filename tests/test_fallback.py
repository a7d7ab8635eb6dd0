"""Deadline and fallback ladder: injected faults give the documented plan, always finite."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation import codegen
from groundstation.control.fallback import FallbackLadder, Plan
from groundstation.control.mpc import FullStateMpc, MpcConfig
from groundstation.models.nominal import NominalParams
from quadcommon.state import hover_state

NOMINAL = NominalParams(mass_kg=0.03, inertia_diag_kgm2=(1.43e-5, 1.43e-5, 2.89e-5))
HOVER = np.array([NOMINAL.mass_kg * NOMINAL.gravity_mps2, 0.0, 0.0, 0.0])
N = 6
DT = 0.05


@pytest.fixture(autouse=True)
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv(codegen.CACHE_ENV_VAR, str(tmp_path / "codegen"))


class FakeClock:
    """Advances by ``tick`` s at every reading, so a solve lasts ``tick`` (or more)."""

    def __init__(self, tick: float = 1e-4) -> None:
        self.t = 0.0
        self.tick = tick

    def __call__(self) -> float:
        self.t += self.tick
        return self.t


def make(backend: str = "rti", clock=None) -> FullStateMpc:
    cfg = MpcConfig(horizon_steps=N, dt_s=DT, backend=backend, budget_s=0.01)
    kw = {} if clock is None else {"clock": clock}
    return FullStateMpc(cfg, NOMINAL, **kw)


def refs(position=(0.3, -0.2, 1.0)):
    return np.tile(hover_state(position), (N + 1, 1)), np.tile(HOVER, (N, 1))


@pytest.fixture(params=["rti", "ipopt"])
def backend(request):
    return request.param


def test_nan_in_the_state_without_history_gives_hover(backend):
    mpc = make(backend, FakeClock())
    x_ref, u_ref = refs()
    x = hover_state((0, 0, 1.0))
    x[4] = np.nan
    sol = mpc.solve(x, x_ref, u_ref)
    assert sol.fallback == "hover" and not sol.success
    np.testing.assert_array_equal(sol.u0, HOVER)
    assert np.all(np.isfinite(sol.u_traj)) and np.all(np.isfinite(sol.x_traj))
    assert (mpc.n_failures, mpc.n_fallback_hover, mpc.n_fallback_shifted) == (1, 1, 0)
    assert mpc.diagnostics.n_nonfinite == 1


def test_nan_after_a_good_step_gives_the_previous_plan_shifted_by_one_step(backend):
    mpc = make(backend, FakeClock())
    x_ref, u_ref = refs()
    good = mpc.solve(hover_state((0, 0, 1.0)), x_ref, u_ref)
    assert good.fallback == "none"
    bad = hover_state((0, 0, 1.0))
    bad[0] = np.inf
    sol = mpc.solve(bad, x_ref, u_ref, elapsed_s=DT)
    assert sol.fallback == "shifted"
    np.testing.assert_allclose(sol.u0, good.u_traj[1])  # the plan's input for "now"
    np.testing.assert_allclose(sol.u_traj[:-1], good.u_traj[1:])
    np.testing.assert_allclose(sol.x_traj[0], good.x_traj[1])
    # A fractional period interpolates (a 50 Hz controller on a 20 Hz grid).
    sol2 = mpc.solve(bad, x_ref, u_ref, elapsed_s=0.02)
    expected = good.u_traj[1] + (0.02 / DT) * (good.u_traj[2] - good.u_traj[1])
    np.testing.assert_allclose(sol2.u0, expected)
    assert mpc.n_fallback_shifted == 2 and mpc.n_failures == 2


def test_solver_exception_is_caught_counted_and_falls_back(backend, monkeypatch):
    mpc = make(backend, FakeClock())
    x_ref, u_ref = refs()
    x0 = hover_state((0, 0, 1.0))
    good = mpc.solve(x0, x_ref, u_ref)

    def boom(*args, **kwargs):
        raise RuntimeError("injected solver crash")

    monkeypatch.setattr(mpc._core.backend, "solve", boom)
    sol = mpc.solve(x0, x_ref, u_ref, elapsed_s=DT)
    assert sol.fallback == "shifted" and sol.status == "exception"
    np.testing.assert_allclose(sol.u0, good.u_traj[1])
    assert mpc.diagnostics.n_exceptions == 1
    assert "injected solver crash" in mpc.diagnostics.last_error


def test_non_finite_solution_is_rejected(monkeypatch):
    mpc = make("rti", FakeClock())
    x_ref, u_ref = refs()
    x0 = hover_state((0, 0, 1.0))
    mpc.solve(x0, x_ref, u_ref)
    real = mpc._core.backend.solve

    def poisoned(*args, **kwargs):
        r = real(*args, **kwargs)
        r.u_traj[2, 1] = np.nan
        return r

    monkeypatch.setattr(mpc._core.backend, "solve", poisoned)
    sol = mpc.solve(x0, x_ref, u_ref)
    assert sol.fallback == "shifted" and sol.status == "nonfinite"
    assert np.all(np.isfinite(sol.u_traj))
    assert mpc.diagnostics.n_nonfinite == 1


def test_forced_overrun_uses_the_previous_plan_and_is_counted(backend):
    clock = FakeClock(tick=1e-4)
    mpc = make(backend, clock)
    x_ref, u_ref = refs()
    x0 = hover_state((0, 0, 1.0))
    good = mpc.solve(x0, x_ref, u_ref)
    assert good.fallback == "none"
    clock.tick = 1.0  # every clock reading now takes 1 s: far over the 10 ms budget
    sol = mpc.solve(x0, x_ref, u_ref, elapsed_s=DT)
    assert sol.fallback == "shifted" and sol.status.startswith("overrun")
    assert sol.solve_time_s > 0.01
    np.testing.assert_allclose(sol.u0, good.u_traj[1])
    assert mpc.n_overruns == 1 and mpc.n_failures == 0


def test_rti_stops_iterating_at_the_deadline():
    """Our own check between QPs: with 50 iterations configured and a clock that passes the
    budget after the first QP, exactly one QP runs."""
    clock = FakeClock(tick=0.004)
    cfg = MpcConfig(horizon_steps=N, backend="rti", budget_s=0.01, rti_iterations=50)
    mpc = FullStateMpc(cfg, NOMINAL, clock=clock)
    x_ref, u_ref = refs()
    sol = mpc.solve(hover_state((0, 0, 1.0)), x_ref, u_ref)
    # Clock readings: ladder start 0.004 (deadline 0.014), then 0.008, 0.012 (go on), 0.016.
    assert sol.iterations == 3
    assert sol.fallback == "hover" and mpc.n_overruns == 1


def test_after_more_than_n_failed_steps_the_ladder_hovers(monkeypatch):
    mpc = make("rti", FakeClock())
    x_ref, u_ref = refs()
    x0 = hover_state((0, 0, 1.0))
    mpc.solve(x0, x_ref, u_ref)
    bad = x0.copy()
    bad[2] = np.nan
    kinds = [mpc.solve(bad, x_ref, u_ref).fallback for _ in range(N + 2)]
    assert kinds == ["shifted"] * N + ["hover"] * 2
    assert mpc.n_fallback_shifted == N and mpc.n_fallback_hover == 2
    # The hover plan holds the last finite state, never the NaN one.
    sol = mpc.solve(bad, x_ref, u_ref)
    np.testing.assert_array_equal(sol.x_traj[0], x0)
    # One good step restores normal operation.
    assert mpc.solve(x0, x_ref, u_ref).fallback == "none"


def test_ladder_unit_failure_status_and_counters():
    clock = FakeClock()
    ladder = FallbackLadder(dt_s=0.1, horizon_steps=3, budget_s=1.0, clock=clock)
    plan = Plan(u_traj=np.arange(3.0)[:, None], x_traj=np.arange(4.0)[:, None])
    hover = Plan(u_traj=np.full((3, 1), 9.0), x_traj=np.zeros((4, 1)))
    p, kind, status, _ = ladder.step(lambda d: (plan, False, "Infeasible"), lambda: hover, 0.1)
    assert kind == "hover" and status == "Infeasible" and ladder.diagnostics.n_failures == 1
    assert "Infeasible" in ladder.diagnostics.last_error
    p, kind, _, _ = ladder.step(lambda d: (plan, True, "ok"), lambda: hover, 0.1)
    assert kind == "none" and p is plan
    p, kind, _, _ = ladder.step(lambda d: (plan, False, "x"), lambda: hover, 0.15)
    assert kind == "shifted"
    np.testing.assert_allclose(p.u_traj[:, 0], [1.5, 2.0, 2.0])
    assert ladder.diagnostics.history == ["hover", "none", "shifted"]
    with pytest.raises(ValueError, match="budget_s"):
        FallbackLadder(dt_s=0.1, horizon_steps=3, budget_s=0.0)
