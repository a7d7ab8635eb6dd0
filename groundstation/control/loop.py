"""The L1-KNODE-MPC step, written once: the paper's Algorithms 1 and 2 over a *level*.

A level (:mod:`groundstation.control.levels`) is what differs between the simulation study's
full-state loop (thrust and moments, z = [v, ω]) and the ground station's acceleration loop
(a 3D acceleration setpoint, z = v): its MPC, its L1 module, its limits and how it turns a
reference into the MPC's horizon. The step below is the same for both levels and for all six
controllers; a controller's config (``configs/controllers/*.toml``) picks the model
(nominal | knode | online, :class:`ResidualWeights`) and the L1 mode (none | direct | int).

At step k (docs/controllers.md):

1. the L1 module propagates its predictor (eq. 6) over ``[k−1, k]`` with the command applied
   then (its learned residual at the baseline part ``u_b = ū − u_L1``, where the MPC's model
   evaluates it) and the new measurement, giving ``σ̂(k)`` (eq. 9) and ``u_L1(k)`` (eq. 13);
2. Int: the L1 module's own estimate (``mpc_d_hat``: ``G σ̂`` of eq. 10, or its filtered
   variant) becomes a parameter of the MPC's model (eq. 11);
3. the MPC is solved from ``x(k)`` toward the reference (eq. 4);
4. Direct: ``ū = u*_0 + u_L1`` (Algorithm 1, last line). A collection flight adds its
   excitation here (docs/learning.md). The command is limited to what the level can
   deliver, and that limited command is what the L1 predictor and the online learner are
   told was applied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from groundstation.control.mpc import MpcSolution

__all__ = ["ControlStep", "Controller", "L1Module", "Learner", "Level", "ResidualWeights"]


@dataclass(frozen=True)
class ControlStep:
    """One control step's command and what was computed for it, in the level's units
    (full state: input [η N, τx, τy, τz N·m]; acceleration: world ENU m/s², gravity excluded)."""

    u: np.ndarray
    """Command to hold until the next step, limited (the level's input)."""
    mpc_u0: np.ndarray
    """The MPC's first input u*_0, before u_L1 and the limits."""
    sigma_hat: np.ndarray
    """σ̂(k) of the L1 module (full state: [σ_m: η N, τ N·m ×3; σ_um: body x, y force N];
    acceleration: world m/s² (3)); zeros without L1."""
    z_hat: np.ndarray
    """L1 predictor state ẑ(k) (full state: [v world m/s, ω body rad/s]; acceleration: v̂
    world m/s); zeros without L1."""
    u_l1: np.ndarray
    """u_L1(k) = −F σ̂_m added to u*_0 (Direct); zeros otherwise."""
    x_plan: np.ndarray
    """The MPC's predicted states over the horizon, (N+1, nx)."""
    solve_time_s: float
    solver_status: str
    fallback: str
    """``"none"``, ``"shifted"`` or ``"hover"``: the fallback ladder's rung."""
    model_version: int = 0
    """Version of the learned weights in use (online learning increments it)."""
    dither: np.ndarray | None = None
    """Excitation added to the command before the limits (collection flights); None: none."""


class L1Module(Protocol):
    """The verbs the loop uses of :class:`~groundstation.control.l1.L1Adaptive` and
    :class:`~groundstation.control.l1.L1Translational`."""

    def uninitialized_state(self) -> Any: ...

    def step(
        self, state: Any, x: np.ndarray, u_applied: np.ndarray, *, u_baseline: np.ndarray
    ) -> Any: ...

    def mpc_d_hat(self, state: Any, x: np.ndarray) -> np.ndarray: ...


class Level(Protocol):
    """What differs between the two levels (implementations in :mod:`.levels`)."""

    name: str
    mpc: Any
    """The level's MPC (``reset()``, ``config`` with ``horizon_steps`` and ``dt_s``)."""
    l1: L1Module | None
    sigma_dim: int
    z_dim: int
    input_dim: int

    def hover_input(self) -> np.ndarray:
        """The command assumed applied before the first step."""
        ...

    def measurement(self, x: np.ndarray) -> np.ndarray:
        """``x`` checked and as float (raises ValueError on a wrong shape)."""
        ...

    def solve(
        self,
        t_s: float,
        x: np.ndarray,
        reference: Any,
        theta: np.ndarray | None,
        d_hat: np.ndarray | None,
        elapsed_s: float,
    ) -> MpcSolution:
        """The MPC from ``x`` toward the level's reference at ``t_s``, with the learned weights
        ``theta`` and the Int estimate ``d_hat`` (None: not Int) in its model."""
        ...

    def limit(self, u: np.ndarray) -> np.ndarray:
        """The command within what the vehicle can deliver."""
        ...


class Learner(Protocol):
    """What the loop uses of :class:`~groundstation.learning.online.OnlineLearner`."""

    @property
    def version(self) -> int: ...

    def latest_theta(self) -> np.ndarray: ...

    def add_sample(self, t_s: float, x: np.ndarray, u: np.ndarray) -> None: ...

    def stop(self) -> None: ...


@dataclass
class ResidualWeights:
    """The learned residual's weights the MPC uses: none (nominal model), fixed (an offline
    KNODE) or the newest of an online learner, which is also fed the deployment data."""

    theta: np.ndarray | None = None
    learner: Learner | None = None

    def current(self) -> tuple[np.ndarray | None, int]:
        """(θ, version) to use in this step."""
        if self.learner is not None:
            return self.learner.latest_theta(), self.learner.version
        return self.theta, 0

    def observe(self, t_s: float, x: np.ndarray, u: np.ndarray) -> None:
        """Deployment data: the state measured at ``t_s`` and the command applied from then."""
        if self.learner is not None:
            self.learner.add_sample(t_s, x, u)

    def close(self) -> None:
        if self.learner is not None:
            self.learner.stop()


class Controller:
    """One of the paper's six controllers at one level: the step of the module docstring.

    ``l1_mode`` is ``"none"``, ``"direct"`` (Algorithm 1) or ``"int"`` (Algorithm 2); the level
    carries an L1 module exactly when it is not ``"none"``.
    """

    def __init__(
        self,
        name: str,
        period_s: float,
        level: Level,
        weights: ResidualWeights,
        l1_mode: str,
    ) -> None:
        if l1_mode not in ("none", "direct", "int"):
            raise ValueError(f"unknown L1 mode {l1_mode!r}; known: none, direct, int")
        if (level.l1 is None) != (l1_mode == "none"):
            raise ValueError(f"L1 mode {l1_mode!r} and the level's L1 module do not agree")
        self.name = name
        self.period_s = float(period_s)
        self.level = level
        self.weights = weights
        self.l1_mode = l1_mode
        self.reset()

    @property
    def mpc(self) -> Any:
        return self.level.mpc

    @property
    def l1(self) -> L1Module | None:
        return self.level.l1

    @property
    def horizon(self) -> tuple[int, float]:
        """(N, dt_s) of the MPC."""
        return self.mpc.config.horizon_steps, self.mpc.config.dt_s

    def reset(self) -> None:
        """Forget the MPC's warm start and the L1 state: the next update starts afresh, with
        ẑ ← z from its own measurement (Algorithms 1-2, line 1)."""
        self.mpc.reset()
        self._u_applied = self.level.hover_input()
        self._u_baseline = self._u_applied
        self._l1_state = None if self.l1 is None else self.l1.uninitialized_state()

    def update(
        self,
        t_s: float,
        x: np.ndarray,
        reference: Any,
        elapsed_s: float | None = None,
        dither: np.ndarray | None = None,
    ) -> ControlStep:
        """One step from the measurement ``x`` toward ``reference`` (the level's kind: a
        trajectory at the full-state level, a horizon at the acceleration level);
        ``elapsed_s`` since the previous step (default: the period); ``dither``: an
        excitation in the level's input units added before the limits (None: none)."""
        level = self.level
        x = level.measurement(x)
        theta, version = self.weights.current()
        sigma_hat, z_hat = np.zeros(level.sigma_dim), np.zeros(level.z_dim)
        u_l1, d_hat = np.zeros(level.input_dim), None
        if self.l1 is not None:
            state = self.l1.step(self._l1_state, x, self._u_applied, u_baseline=self._u_baseline)
            self._l1_state = state
            sigma_hat, z_hat = state.sigma_hat, state.z_hat
            if self.l1_mode == "direct":
                u_l1 = state.u_l1
            else:  # "int": the estimate enters the MPC's model (eqs. 10-12)
                d_hat = self.l1.mpc_d_hat(state, x)
        elapsed = self.period_s if elapsed_s is None else elapsed_s
        sol = level.solve(t_s, x, reference, theta, d_hat, elapsed)
        u = sol.u0 + u_l1 if dither is None else sol.u0 + u_l1 + np.asarray(dither, float)
        u = level.limit(u)
        self._u_applied = u
        self._u_baseline = u - u_l1  # u_b, the MPC's part of what was applied
        self.weights.observe(t_s, x, u)
        return ControlStep(
            u=u,
            mpc_u0=np.array(sol.u0),
            sigma_hat=np.array(sigma_hat),
            z_hat=np.array(z_hat),
            u_l1=np.array(u_l1),
            x_plan=np.array(sol.x_traj),
            solve_time_s=sol.solve_time_s,
            solver_status=sol.status,
            fallback=sol.fallback,
            model_version=version,
            dither=None if dither is None else np.array(dither, dtype=float),
        )

    def close(self) -> None:
        """Stop the online learner's thread, if any."""
        self.weights.close()
