"""Code generation of the condensing: the states eliminated from the linearized QP, as
compiled C (the 6-state model's path; the 13-state one condenses in numpy,
:meth:`~groundstation.control.rti.condensed_qp.CondensedQp._numpy_condense`)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from groundstation.control.ocp import OcpDefinition
from groundstation.control.rti.blocks import block_row
from groundstation.control.rti.structure import stage_data_symbols, structure_tag

__all__ = ["condensing_functions"]


def condensing_functions(ocp: OcpDefinition, scale: np.ndarray):
    """``condense(F, A, B, Xl, Ul, Xr, Ur[, Hk, Jk, Hlag]) -> (H, g, G, s, a, lba, uba)`` and
    ``predict(z, G, s) -> X``, in scaled inputs ``z = U / scale`` (see :class:`CondensedQp`)."""
    n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
    nz = n * nu
    sym = stage_data_symbols(ocp)
    F, A, B, Xl, Ul, Xr, Ur = (sym[k] for k in ("F", "A", "B", "Xl", "Ul", "Xr", "Ur"))
    As = [A[:, k * nx : (k + 1) * nx] for k in range(n)]
    Bs = [B[:, k * nu : (k + 1) * nu] for k in range(n)]
    W = [ca.DM(ca.Sparsity.diag(nx), ocp.q_diag)] * (n - 1) + [
        ca.DM(ca.Sparsity.diag(nx), ocp.p_diag)
    ]
    # Forward: x_{k+1} = G[k] U + s[k]; G[k] has structural zeros right of stage k.
    G, s = [], []
    for k in range(n):
        c = F[:, k] - ca.mtimes(Bs[k], Ul[:, k])
        placed = block_row([Bs[k]], nx, k * nu, (k + 1) * nu, nz)
        if k == 0:
            G.append(placed)
            s.append(c)
        else:
            c = c - ca.mtimes(As[k], Xl[:, k])
            G.append(ca.mtimes(As[k], G[-1]) + placed)
            s.append(ca.mtimes(As[k], s[-1]) + c)
    # Backward: V = Σ_{i>j} Φᵀ W Γ, v = Σ_{i>j} Φᵀ W e;  H_j = B_jᵀ V_{j+1}, g_j = B_jᵀ v_{j+1}.
    V = ca.mtimes(W[n - 1], G[n - 1])
    v = ca.mtimes(W[n - 1], s[n - 1] - Xr[:, n])
    H_rows, g_rows = [None] * n, [None] * n
    for j in range(n - 1, -1, -1):
        H_rows[j] = ca.mtimes(Bs[j].T, V)
        g_rows[j] = ca.mtimes(Bs[j].T, v)
        if j >= 1:
            V = ca.mtimes(W[j - 1], G[j - 1]) + ca.mtimes(As[j].T, V)
            v = ca.mtimes(W[j - 1], s[j - 1] - Xr[:, j]) + ca.mtimes(As[j].T, v)
    r = np.tile(ocp.r_diag, n)
    Hc = ca.vertcat(*H_rows)
    Hc = 0.5 * (Hc + Hc.T) + ca.DM(ca.Sparsity.diag(nz), r)
    gc = ca.vertcat(*g_rows) - r * ca.vec(Ur)
    if nh:
        # ½ Δuᵀ L Δu with Δu = u − ū: ½ L on the (half) Hessian, −½ L ū on g.
        Hk, Jk, Hlag = sym["Hk"], sym["Jk"], sym["Hlag"]
        Ls = [Hlag[:, k * nu : (k + 1) * nu] for k in range(n)]
        Hc = Hc + 0.5 * ca.diagcat(*Ls)
        gc = gc - 0.5 * ca.vertcat(*[ca.mtimes(Ls[k], Ul[:, k]) for k in range(n)])
    S = ca.DM(ca.Sparsity.diag(nz), scale)
    H_out = ca.densify(2.0 * ca.mtimes(ca.mtimes(S, Hc), S))
    g_out = 2.0 * scale * gc
    outputs = [H_out, g_out, ca.vertcat(*G), ca.vertcat(*s)]
    if nh:
        blocks, lba, uba = [], [], []
        for k in range(n):
            J = Jk[:, k * nu : (k + 1) * nu]
            shift = Hk[:, k] - ca.mtimes(J, Ul[:, k])
            blocks.append(ca.mtimes(J, ca.diag(ca.DM(scale[k * nu : (k + 1) * nu]))))
            lba.append(ocp.h_lb - shift)
            uba.append(ocp.h_ub - shift)
        outputs += [ca.diagcat(*blocks), ca.vertcat(*lba), ca.vertcat(*uba)]
    else:
        outputs += [ca.MX(0, nz), ca.MX(0, 1), ca.MX(0, 1)]
    condense = ca.Function(
        f"{structure_tag(ocp)}_condense",
        list(sym.values()),
        outputs,
        list(sym.keys()),
        ["H", "g", "G", "s", "a", "lba", "uba"],
    )
    z = ca.MX.sym("z", nz)
    Gs = ca.MX.sym("G", condense.sparsity_out(2))
    ss = ca.MX.sym("s", n * nx)
    X = ca.reshape(ca.mtimes(Gs, scale * z) + ss, nx, n)
    name = f"{structure_tag(ocp)}_predict"
    predict = ca.Function(name, [z, Gs, ss], [X], ["z", "G", "s"], ["X"])
    return condense, predict
