"""Deadline and fallback ladder around an MPC solve, shared by the full-state and acceleration MPCs.

Every step ends in a finite command. The ladder, in order:

1. ``"none"``: the solver returned in time, reported success and every number is finite:
   use its plan.
2. ``"shifted"``: otherwise, if the last good plan is at most ``horizon_steps`` control steps
   old, use it shifted by its age (the plan it would have predicted for *now*).
3. ``"hover"``: otherwise, the caller's hover plan.

The budget is a wall-clock time per step *checked by us* (``clock`` before and after the
solve), because solver time limits are only checked between iterations. A solve that
overruns is not used for this step's command, since in the real loop its answer arrives
too late. The deadline is passed to the solve function, so an iterative back-end can stop
early. What went wrong is counted in :class:`FallbackDiagnostics`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FallbackDiagnostics", "FallbackLadder", "Plan", "shift_plan"]

FALLBACK_KINDS = ("none", "shifted", "hover")


@dataclass(frozen=True)
class Plan:
    """An input and state trajectory on the MPC grid (node k at time k·dt after its start)."""

    u_traj: np.ndarray
    """Inputs, (N, nu), in the MPC's input units."""
    x_traj: np.ndarray
    """Predicted states, (N+1, nx)."""

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.u_traj).all() and np.isfinite(self.x_traj).all())


@dataclass
class FallbackDiagnostics:
    """Counters of one controller since construction (``reset`` does not clear them)."""

    n_steps: int = 0
    n_failures: int = 0
    """Steps whose solve raised, reported failure or returned non-finite numbers."""
    n_exceptions: int = 0
    """Of the failures, those where the solver (or its input check) raised."""
    n_nonfinite: int = 0
    """Of the failures, those with a NaN/inf in the input state or the solution."""
    n_overruns: int = 0
    """Steps whose solve took longer than the budget (counted apart from failures)."""
    n_fallback_shifted: int = 0
    n_fallback_hover: int = 0
    last_error: str = ""
    """Text of the most recent failure, for logs."""
    history: list[str] = field(default_factory=list, repr=False)
    """Fallback kind of each step, most recent last (kept to the last 1000)."""


def shift_plan(plan: Plan, shift_s: float, dt_s: float) -> Plan:
    """The plan as seen ``shift_s`` later: linear interpolation of the nodes, the last held.

    Works for any shift, not only whole steps, so a controller can run at a period shorter
    than the MPC's ``dt_s``.
    """
    if shift_s < 0 or not math.isfinite(shift_s):
        raise ValueError(f"shift must be a finite non-negative time, got {shift_s} s")
    s = shift_s / dt_s
    return Plan(u_traj=shift_rows(plan.u_traj, s), x_traj=shift_rows(plan.x_traj, s))


def shift_rows(rows: np.ndarray, shift: float) -> np.ndarray:
    """Row ``i`` of the result is row ``i + shift`` of ``rows`` (``shift`` ≥ 0, in rows),
    linearly interpolated; rows past the last are the last (``a + frac (b − a)`` gives it
    exactly). Rows may be arrays of any shape."""
    whole = math.floor(shift)
    frac = shift - whole
    last = rows.shape[0] - 1
    i0 = np.minimum(np.arange(rows.shape[0]) + whole, last)
    a = rows[i0]
    b = rows[np.minimum(i0 + 1, last)]
    return a + frac * (b - a)


@dataclass(frozen=True)
class _Good:
    plan: Plan
    age_s: float
    steps: int


class FallbackLadder:
    """Runs one solve per step under a budget and picks the plan to apply.

    ``clock`` (seconds, monotonic) is injectable so tests can force an overrun.
    """

    def __init__(
        self,
        *,
        dt_s: float,
        horizon_steps: int,
        budget_s: float,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if budget_s <= 0:
            raise ValueError(f"budget_s must be positive, got {budget_s}")
        self.dt_s = dt_s
        self.horizon_steps = horizon_steps
        self.budget_s = budget_s
        self.clock = clock
        self.diagnostics = FallbackDiagnostics()
        self._good: _Good | None = None

    def reset(self) -> None:
        """Forget the last good plan (counters are kept)."""
        self._good = None

    def step(
        self,
        solve: Callable[[float], tuple[Plan, bool, str]],
        hover: Callable[[], Plan],
        elapsed_s: float,
    ) -> tuple[Plan, str, str, float]:
        """One control step.

        ``solve(deadline)`` returns ``(plan, success, status)``; ``deadline`` is in ``clock``
        time. ``elapsed_s`` is the time since the previous step. Returns
        ``(plan, fallback_kind, status, solve_time_s)``.
        """
        d = self.diagnostics
        d.n_steps += 1
        t0 = self.clock()
        plan: Plan | None = None
        try:
            plan, success, status = solve(t0 + self.budget_s)
            if not plan.is_finite():
                d.n_failures += 1
                d.n_nonfinite += 1
                d.last_error = f"non-finite solution (status {status})"
                status = "nonfinite"
                plan = None
            elif not success:
                d.n_failures += 1
                d.last_error = f"solver failed: {status}"
                plan = None
        except Exception as exc:  # any solver error must end in a fallback
            d.n_failures += 1
            d.n_exceptions += 1
            if isinstance(exc, FloatingPointError):
                d.n_nonfinite += 1
            d.last_error = f"{type(exc).__name__}: {exc}"
            status = "exception"
            plan = None
        solve_time_s = self.clock() - t0
        if solve_time_s > self.budget_s:
            d.n_overruns += 1
            if plan is not None:
                status = f"overrun ({status})"
            plan = None

        if self._good is not None:
            self._good = _Good(self._good.plan, self._good.age_s + elapsed_s, self._good.steps + 1)
        if plan is not None:
            self._good = _Good(plan, 0.0, 0)
            kind = "none"
        elif self._good is not None and self._good.steps <= self.horizon_steps:
            plan = shift_plan(self._good.plan, self._good.age_s, self.dt_s)
            kind = "shifted"
            d.n_fallback_shifted += 1
        else:
            plan = hover()
            kind = "hover"
            d.n_fallback_hover += 1
        if not plan.is_finite():  # the hover plan is built from finite config numbers only
            raise AssertionError("fallback produced a non-finite plan")
        d.history.append(kind)
        del d.history[:-1000]
        return plan, kind, status, solve_time_s
