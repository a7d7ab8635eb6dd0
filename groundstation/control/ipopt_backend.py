"""Reference back-end: the NLP of eq. (4) solved by IPOPT with exact Hessians."""

from __future__ import annotations

import casadi as ca
import numpy as np

from groundstation.control.ocp import BackendResult, OcpDefinition
from groundstation.control.solver_settings import SolverSettings

__all__ = ["IpoptBackend"]


class IpoptBackend:
    """Reference back-end: the NLP of eq. (4) built once as a CasADi ``nlpsol`` with IPOPT.

    Decision variables ``w = [vec(X) (nx, N+1); vec(U) (nu, N)]``; ``x_0`` is fixed through its
    bounds. Parameters ``[vec(x_ref); vec(u_ref); p]``. Each step only updates these, the
    bounds of ``x_0`` and the primal warm start. The model is SX and expanded, so IPOPT gets
    exact SX Hessians of the network (the paper's solver and formulation).
    """

    def __init__(self, ocp: OcpDefinition, settings: SolverSettings) -> None:
        self.ocp = ocp
        n, nx, nu = ocp.horizon_steps, ocp.nx, ocp.nu
        X = ca.SX.sym("X", nx, n + 1)
        U = ca.SX.sym("U", nu, n)
        Xr = ca.SX.sym("Xr", nx, n + 1)
        Ur = ca.SX.sym("Ur", nu, n)
        P = ca.SX.sym("P", ocp.n_params)
        F = ocp.dynamics.map(n)
        dX = X - Xr
        dU = U - Ur
        cost = ca.sum2(ca.mtimes(ocp.q_diag[None, :], dX[:, :n] ** 2))
        cost += ca.sum2(ca.mtimes(ocp.r_diag[None, :], dU**2))
        cost += ca.mtimes(ocp.p_diag[None, :], dX[:, n] ** 2)
        g = [ca.vec(X[:, 1:] - F(X[:, :n], U, P))]
        lbg = [np.zeros(nx * n)]
        ubg = [np.zeros(nx * n)]
        if ocp.constraint is not None:
            g.append(ca.vec(ocp.constraint.map(n)(U)))
            lbg.append(np.tile(ocp.h_lb, n))
            ubg.append(np.tile(ocp.h_ub, n))
        opts = {
            "ipopt.print_level": int(settings.ipopt_print_level),
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.max_iter": int(settings.ipopt_max_iter),
            "ipopt.tol": float(settings.ipopt_tol),
            "ipopt.hessian_approximation": settings.ipopt_hessian,
            "error_on_fail": False,
        }
        nlp = {
            "x": ca.vertcat(ca.vec(X), ca.vec(U)),
            "p": ca.vertcat(ca.vec(Xr), ca.vec(Ur), P),
            "f": cost,
            "g": ca.vertcat(*g),
        }
        self._solver = ca.nlpsol(f"mpc_{ocp.name}", "ipopt", nlp, opts)
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        inf = np.full((nx, n + 1), np.inf)
        self._x_lb, self._x_ub = -inf, inf.copy()
        self._u_lb = np.tile(ocp.u_lb[:, None], (1, n))
        self._u_ub = np.tile(ocp.u_ub[:, None], (1, n))

    def solve(self, x0, x_ref, u_ref, params, x_guess, u_guess, deadline, clock, **_):
        ocp = self.ocp
        n, nx = ocp.horizon_steps, ocp.nx
        x_lb, x_ub = self._x_lb.copy(), self._x_ub.copy()
        x_lb[:, 0] = x0
        x_ub[:, 0] = x0
        lbx = np.concatenate([x_lb.ravel(order="F"), self._u_lb.ravel(order="F")])
        ubx = np.concatenate([x_ub.ravel(order="F"), self._u_ub.ravel(order="F")])
        w0 = np.concatenate([x_guess.T.ravel(order="F"), u_guess.T.ravel(order="F")])
        w0 = np.clip(w0, lbx, ubx)
        p = np.concatenate([x_ref.T.ravel(order="F"), u_ref.T.ravel(order="F"), params])
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        nxw = nx * (n + 1)
        return BackendResult(
            x_traj=w[:nxw].reshape((n + 1, nx)),
            u_traj=w[nxw:].reshape((n, ocp.nu)),
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            iterations=int(stats.get("iter_count", 0)),
        )

    @property
    def qp_solver_calls(self) -> None:
        """IPOPT solves no QPs."""
        return None
