"""The optimal-control problem that every MPC back-end solves, and what a back-end returns.

Multiple shooting over ``N = horizon_steps`` intervals of ``dt_s`` (the paper's eq. 4)::

    min  Σ_{i<N} ‖x_i − x_r,i‖²_Q + ‖u_i − u_r,i‖²_R  +  ‖x_N − x_r,N‖²_P
    s.t. x_{i+1} = F(x_i, u_i; p)   (RK4 of the model, ``rk4_substeps`` per interval)
         u_lb ≤ u_i ≤ u_ub,  h_lb ≤ h(u_i) ≤ h_ub,  x_0 = x(k)

The full-state MPC (``groundstation.control.mpc``) and the acceleration MPC
(``groundstation.control.accel_mpc``) each build one :class:`OcpDefinition`; the back-ends
(IPOPT, ``groundstation.control.ipopt_backend``; real-time iteration,
``groundstation.control.rti``) solve it without knowing which.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol

import casadi as ca
import numpy as np

from groundstation.control.solver_settings import SolverSettings

__all__ = ["Backend", "BackendResult", "OcpDefinition", "cached_per_ocp", "rk4_discretize"]


@dataclass(frozen=True)
class OcpDefinition:
    """One optimal-control problem of the form in the module docstring."""

    name: str
    """Identifier (also the prefix of compiled-code file names)."""
    horizon_steps: int
    dt_s: float
    dynamics: ca.Function
    """``F(x[nx], u[nu], p[np]) -> x_next[nx]`` (SX), one interval."""
    q_diag: np.ndarray
    r_diag: np.ndarray
    p_diag: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray
    constraint: ca.Function | None = None
    """Optional stage constraint ``h(u[nu]) -> [nh]`` with ``h_lb ≤ h ≤ h_ub`` (SX)."""
    h_lb: np.ndarray | None = None
    h_ub: np.ndarray | None = None
    xdot: ca.Function | None = None
    """Optional ``f(x, u, p) -> ẋ`` (SX) of which ``dynamics`` is ``rk4_substeps`` RK4 steps;
    given it, the RTI differentiates through the RK4 stages by the chain rule (smaller,
    faster compiled stage code; see ``groundstation.control.rti.rk4_linearization``)."""
    rk4_substeps: int = 1

    @cached_property
    def nx(self) -> int:
        return self.dynamics.size1_in(0)

    @cached_property
    def nu(self) -> int:
        return self.dynamics.size1_in(1)

    @cached_property
    def n_params(self) -> int:
        return self.dynamics.size1_in(2)

    @cached_property
    def nh(self) -> int:
        return 0 if self.constraint is None else self.constraint.size1_out(0)


def rk4_discretize(
    xdot: Callable[[Any, Any], Any], x: ca.SX, u: ca.SX, dt_s: float, substeps: int
) -> ca.SX:
    """``substeps`` classic RK4 steps of ``ẋ = xdot(x, u)`` over ``dt_s`` (u held)."""
    h = dt_s / substeps
    xk = x
    for _ in range(substeps):
        k1 = xdot(xk, u)
        k2 = xdot(xk + h / 2 * k1, u)
        k3 = xdot(xk + h / 2 * k2, u)
        k4 = xdot(xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xk


@dataclass(frozen=True)
class BackendResult:
    """What a back-end returns for one step."""

    x_traj: np.ndarray
    """(N+1, nx)."""
    u_traj: np.ndarray
    """(N, nu)."""
    success: bool
    status: str
    iterations: int


class Backend(Protocol):
    def __init__(self, ocp: OcpDefinition, settings: SolverSettings) -> None: ...

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        params: np.ndarray,
        x_guess: np.ndarray,
        u_guess: np.ndarray,
        deadline: float,
        clock: Callable[[], float],
        *,
        shift_stages: float | None = None,
    ) -> BackendResult:
        """``shift_stages``: how far the warm start was shifted from the previous call's plan,
        in stages (None: it is not that plan, e.g. a cold start)."""
        ...

    @property
    def qp_solver_calls(self) -> int | None:
        """QPs handed to a QP solver since construction (None: the back-end has no such
        counter)."""
        ...


def cached_per_ocp(maxsize: int = 16):
    """Memoise ``fn(ocp, *args, **kwargs)`` per OCP object and hashable arguments, the
    ``maxsize`` most recent. An :class:`OcpDefinition` holds arrays and callables, so it is
    keyed by identity (and held by the cache, so that its id is not reused). A study builds
    a controller per flight from one shared OCP, whose symbolic functions are then built
    once per process (docs/performance.md, "Simulation sweep")."""

    def decorate(fn):
        cache: OrderedDict = OrderedDict()

        @functools.wraps(fn)
        def wrapper(ocp, *args, **kwargs):
            key = (id(ocp), args, tuple(sorted(kwargs.items())))
            hit = cache.get(key)
            if hit is None:
                hit = (ocp, fn(ocp, *args, **kwargs))  # the OCP held: its id stays its own
                cache[key] = hit
                if len(cache) > maxsize:
                    cache.popitem(last=False)
            cache.move_to_end(key)
            return hit[1]

        wrapper.cache_clear = cache.clear
        return wrapper

    return decorate
