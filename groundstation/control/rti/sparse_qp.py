"""The sparse multiple-shooting QP of one RTI iteration, for hpipm, osqp and qrqp.

Assembled by one CasADi MX function; hpipm gets the OCP stage structure (``N``, ``nx``,
``nu``, ``ng``). Slower per step than the condensed path here (docs/performance.md), hence
not the default QP solver; hpipm is the full-state configs' backup when daqp fails.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from groundstation.control.ocp import OcpDefinition
from groundstation.control.rti.blocks import block_row
from groundstation.control.rti.qp_solvers import qp_solver_options

__all__ = ["SparseQp"]


class SparseQp:
    """The multiple-shooting QP, handed whole to a sparse solver (hpipm, osqp, qrqp).

    Assembly is one MX function; the QP is called apart so its status can be read.
    """

    def __init__(self, ocp: OcpDefinition, solver: str, lin_map, hlin_map) -> None:
        """``lin_map``, ``hlin_map``: the (compiled) stage functions mapped over the horizon."""
        n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
        # --- one QP iteration as an MX function ----------------------------------------------
        # x_0 is the measurement, not a QP variable: z = [u_0, x_1, u_1, …, x_N] (nx_0 = 0 in
        # HPIPM's terms; an IPM handles a fixed variable x_0 = x(k) poorly).
        Xb = ca.MX.sym("Xb", nx, n + 1)
        Ub = ca.MX.sym("Ub", nu, n)
        x0 = ca.MX.sym("x0", nx)
        Xr = ca.MX.sym("Xr", nx, n + 1)
        Ur = ca.MX.sym("Ur", nu, n)
        P = ca.MX.sym("P", ocp.n_params)
        X_lin = ca.horzcat(x0, Xb[:, 1:n])  # stage 0 is linearized at the measured state
        Fk, Ak, Bk = lin_map(X_lin, Ub, P)
        if hlin_map is not None:
            Hk, Jk, _ = hlin_map(Ub, ca.MX.zeros(nh, n))
        eye = ca.MX.eye(nx)
        stride = nx + nu
        n_z = stride * n
        rows, lba, uba = [], [], []
        for k in range(n):
            A = Ak[:, k * nx : (k + 1) * nx]
            B = Bk[:, k * nu : (k + 1) * nu]
            c = Fk[:, k] - ca.mtimes(B, Ub[:, k])
            if k == 0:
                start, blocks = 0, [-B, eye]
            else:
                c = c - ca.mtimes(A, X_lin[:, k])
                start, blocks = k * stride - nx, [-A, -B, eye]
            end = (k + 1) * stride
            rows.append(block_row(blocks, nx, start, end, n_z))
            lba.append(c)
            uba.append(c)
            if hlin_map is not None:
                J = Jk[:, k * nu : (k + 1) * nu]
                shift = Hk[:, k] - ca.mtimes(J, Ub[:, k])
                rows.append(block_row([J], nh, k * stride, k * stride + nu, n_z))
                lba.append(ocp.h_lb - shift)
                uba.append(ocp.h_ub - shift)
        A_qp = ca.vertcat(*rows)
        weights = np.concatenate(
            [ocp.r_diag, np.tile(np.r_[ocp.q_diag, ocp.r_diag], n - 1), ocp.p_diag]
        )
        H = ca.DM(ca.Sparsity.diag(n_z), 2.0 * weights)
        g = -2.0 * weights * _stagewise(Xr, Ur, n)
        inf_x = np.full(nx, np.inf)
        lbz = np.concatenate([ocp.u_lb, *([-inf_x, ocp.u_lb] * (n - 1)), -inf_x])
        ubz = np.concatenate([ocp.u_ub, *([inf_x, ocp.u_ub] * (n - 1)), inf_x])

        opts = qp_solver_options(solver, n, nx, nu, nh)
        self._qp = ca.conic(
            f"{ocp.name}_qp", solver, {"h": H.sparsity(), "a": A_qp.sparsity()}, opts
        )
        self._assemble = ca.Function(
            f"{ocp.name}_rti_assemble",
            [Xb, Ub, x0, Xr, Ur, P],
            [g, A_qp, ca.vertcat(*lba), ca.vertcat(*uba), _stagewise(Xb, Ub, n)],
            ["Xb", "Ub", "x_init", "Xr", "Ur", "P"],
            ["g", "a", "lba", "uba", "z0"],
        )
        self._H = H
        self._lbz, self._ubz = ca.DM(lbz), ca.DM(ubz)
        z = ca.MX.sym("z", n_z)
        self._unstack = ca.Function(
            f"{ocp.name}_rti_unstack", [z, x0], list(_unstack(z, x0, nx, nu, n))
        )

    def iterate(self, Xb, Ub, x0, Xr, Ur, params, first=True, shift_stages=None):  # Gauss–Newton
        g, a, lba, uba, z0 = self._assemble(Xb, Ub, x0, Xr, Ur, params)
        sol = self._qp(h=self._H, g=g, a=a, lba=lba, uba=uba, lbx=self._lbz, ubx=self._ubz, x0=z0)
        stats = self._qp.stats()
        Xn, Un = self._unstack(sol["x"], x0)
        return (
            np.asarray(Xn),
            np.asarray(Un),
            bool(stats.get("success", True)),
            str(stats.get("return_status", "")),
        )


def _stagewise(X, U, n: int):
    """``[u_0, x_1, u_1, …, x_N]`` from the columns of X (nx, N+1) and U (nu, N)."""
    parts = [U[:, 0]]
    for k in range(1, n):
        parts += [X[:, k], U[:, k]]
    parts.append(X[:, n])
    return ca.vertcat(*parts)


def _unstack(z, x0, nx: int, nu: int, n: int):
    stride = nx + nu
    xs, us = [x0], [z[0:nu]]
    for k in range(1, n + 1):
        xs.append(z[k * stride - nx : k * stride])
        if k < n:
            us.append(z[k * stride : k * stride + nu])
    return ca.horzcat(*xs), ca.horzcat(*us)
