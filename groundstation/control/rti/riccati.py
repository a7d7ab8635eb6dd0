"""Code generation of the Riccati recursion: the linearized QP's optimum without its
inequalities, for the condensed path's unconstrained shortcut and its SQP variants."""

from __future__ import annotations

import casadi as ca
import numpy as np

from groundstation.control.ocp import OcpDefinition, cached_per_ocp
from groundstation.control.rti.structure import stage_data_symbols, structure_tag

__all__ = ["riccati_function"]


@cached_per_ocp()
def riccati_function(
    ocp: OcpDefinition, lagrangian: bool = False, reuse_gains: bool = False
) -> ca.Function:
    """``riccati(F, A, B, Xl, Ul, Xr, Ur[, Hk, Jk, Hlag][, L, G]) -> (U, X, viol[, Quu, lam,
    K, S, Minv])``: the optimum of the linearized QP without its inequalities, by a backward
    Riccati recursion and a forward rollout, and the largest violation of the inequalities
    there (≤ 0: all hold).

    Value function ``V_k(x) = xᵀ S_k x + 2 s_kᵀ x``, from ``S_N = P``, ``s_N = −P x_r,N``.
    With ``x_{k+1} = A x + B u + c``, ``c = F − A x̄ − B ū`` and the input cost
    ``uᵀ R̃ u − 2 r̃ᵀ u`` (``R̃ = R + ½ L``, ``r̃ = R u_r + ½ L ū``, ``L = ∇²(λᵀh)``)::

        w = S c + s,  Q_uu = R̃ + Bᵀ S B,  Q_ux = Bᵀ S A,  q_u = Bᵀ w − r̃
        u = K x + k,  K = −Q_uu⁻¹ Q_ux,  k = −Q_uu⁻¹ q_u
        S ← Q + Aᵀ S A + Q_uxᵀ K,  s ← Aᵀ w − Q x_r + Q_uxᵀ k

    With ``lagrangian``, the dynamics' curvature ``½ Δwᵀ L_k Δw`` (``Δw = (x − x̄, u − ū)``,
    ``L_k`` the input ``L``) and a gradient term ``G_kᵀ Δw`` join the stage cost:
    ``Q̃ = Q + ½L_xx``, ``R̃ += ½L_uu``, ``Q_ux += ½L_xuᵀ``, ``q̃ = Q x_r + ½(L_xx x̄ + L_xu ū
    − G_x)``, ``r̃ += ½(L_ux x̄ − G_u)``. It also returns each stage's ``Q_uu`` (all positive
    definite iff the condensed QP is convex), the multipliers of the dynamics at the solution,
    ``lam`` (column k: ``λ_{k+1} = ∇V_{k+1}(x_{k+1}) = 2(S_{k+1} x_{k+1} + s_{k+1})``), and
    what a QP with the same A, B and L can reuse: ``K``, ``S`` (column block k: S_{k+1}) and
    ``Minv = −Q_uu⁻¹``. ``reuse_gains``: the function that takes those three as inputs and
    runs only the vector recursion (s, k) and the rollout, O(N nx²) instead of O(N nx³).
    """
    n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
    nw = nx + nu
    sym = stage_data_symbols(ocp)
    if lagrangian:
        sym["L"] = ca.MX.sym("L", nw, nw * n)
        sym["G"] = ca.MX.sym("G", nw, n)
    if reuse_gains:
        if not lagrangian:
            raise ValueError("reuse_gains needs lagrangian")
        sym["K"] = ca.MX.sym("K", nu, nx * n)
        sym["S"] = ca.MX.sym("S", nx, nx * n)
        sym["Minv"] = ca.MX.sym("Minv", nu, nu * n)
    F, A, B, Xl, Ul, Xr, Ur = (sym[k] for k in ("F", "A", "B", "Xl", "Ul", "Xr", "Ur"))
    Q, R, P = (ca.DM(np.diag(d)) for d in (ocp.q_diag, ocp.r_diag, ocp.p_diag))
    # Q_uu is small (nu × nu) and positive definite: solved symbolically, inlined. With
    # lagrangian the right-hand side also has the identity, for Minv.
    M = ca.SX.sym("M", nu, nu)
    rhs = ca.SX.sym("rhs", nu, nx + 1 + (nu if lagrangian else 0))
    small_solve = ca.Function(
        f"{structure_tag(ocp)}_small_solve{rhs.size2()}", [M, rhs], [ca.solve(M, rhs)]
    )
    As = [A[:, k * nx : (k + 1) * nx] for k in range(n)]
    Bs = [B[:, k * nu : (k + 1) * nu] for k in range(n)]
    cs = [F[:, k] - ca.mtimes(As[k], Xl[:, k]) - ca.mtimes(Bs[k], Ul[:, k]) for k in range(n)]
    S, s = ca.MX(P), -ca.mtimes(P, Xr[:, n])
    gains, Quus, values, minvs = [None] * n, [None] * n, [None] * n, [None] * n
    for k in range(n - 1, -1, -1):
        Rt, rt = ca.MX(R), ca.mtimes(R, Ur[:, k])
        Qt, qt = ca.MX(Q), ca.mtimes(Q, Xr[:, k])
        if nh:
            L = sym["Hlag"][:, k * nu : (k + 1) * nu]
            Rt, rt = Rt + 0.5 * L, rt + 0.5 * ca.mtimes(L, Ul[:, k])
        Nt = None
        if lagrangian:
            Lk = sym["L"][:, k * nw : (k + 1) * nw]
            Lxx, Lxu, Luu = Lk[:nx, :nx], Lk[:nx, nx:], Lk[nx:, nx:]
            Rt = Rt + 0.5 * Luu
            rt = rt + 0.5 * (ca.mtimes(Lxu.T, Xl[:, k]) + ca.mtimes(Luu, Ul[:, k]))
            Qt = Qt + 0.5 * Lxx
            qt = qt + 0.5 * (ca.mtimes(Lxx, Xl[:, k]) + ca.mtimes(Lxu, Ul[:, k]))
            Nt = 0.5 * Lxu.T
            # The gradient term Gᵀ Δw (adjoint-based SQP; zero otherwise).
            qt = qt - 0.5 * sym["G"][:nx, k]
            rt = rt - 0.5 * sym["G"][nx:, k]
        if reuse_gains:
            S = sym["S"][:, k * nx : (k + 1) * nx]  # S_{k+1}, from the QP that made the gains
        values[k] = (S, s)
        w = ca.mtimes(S, cs[k]) + s
        SB = ca.mtimes(S, Bs[k])
        Qux = ca.mtimes(SB.T, As[k])
        if Nt is not None:
            Qux = Qux + Nt
        qu = ca.mtimes(Bs[k].T, w) - rt
        if reuse_gains:
            K = sym["K"][:, k * nx : (k + 1) * nx]
            kff = ca.mtimes(sym["Minv"][:, k * nu : (k + 1) * nu], qu)
        else:
            Quu = Rt + ca.mtimes(Bs[k].T, SB)
            Quus[k] = Quu
            parts = [Qux, qu] + ([ca.MX.eye(nu)] if lagrangian else [])
            sol = small_solve(Quu, ca.horzcat(*parts))
            K, kff = -sol[:, :nx], -sol[:, nx]
            minvs[k] = -sol[:, nx + 1 :] if lagrangian else None
        gains[k] = (K, kff)
        if k > 0:
            if not reuse_gains:
                S = Qt + ca.mtimes([As[k].T, S, As[k]]) + ca.mtimes(Qux.T, K)
                S = 0.5 * (S + S.T)
            s = ca.mtimes(As[k].T, w) - qt + ca.mtimes(Qux.T, kff)
    x = Xl[:, 0]
    us, xs = [], []
    for k in range(n):
        K, kff = gains[k]
        u = ca.mtimes(K, x) + kff
        x = ca.mtimes(As[k], x) + ca.mtimes(Bs[k], u) + cs[k]
        us.append(u)
        xs.append(x)
    U, X = ca.horzcat(*us), ca.horzcat(*xs)
    # Violations of the finite bounds only (an infinite bound can not be violated).
    viol = [ca.MX(-1.0)]
    for i in range(nu):
        if np.isfinite(ocp.u_lb[i]):
            viol.append(ocp.u_lb[i] - U[i, :].T)
        if np.isfinite(ocp.u_ub[i]):
            viol.append(U[i, :].T - ocp.u_ub[i])
    if nh:
        Hk, Jk = sym["Hk"], sym["Jk"]
        h_lin = ca.horzcat(
            *[
                Hk[:, k] + ca.mtimes(Jk[:, k * nu : (k + 1) * nu], us[k] - Ul[:, k])
                for k in range(n)
            ]
        )
        for i in range(nh):
            if np.isfinite(ocp.h_lb[i]):
                viol.append(ocp.h_lb[i] - h_lin[i, :].T)
            if np.isfinite(ocp.h_ub[i]):
                viol.append(h_lin[i, :].T - ocp.h_ub[i])
    outputs, names = [U, X, ca.mmax(ca.vertcat(*viol))], ["U", "X", "viol"]
    if lagrangian:
        lam = [2.0 * (ca.mtimes(values[k][0], xs[k]) + values[k][1]) for k in range(n)]
        outputs, names = [*outputs, ca.horzcat(*lam)], [*names, "lam"]
    if lagrangian and not reuse_gains:
        reuse = [ca.horzcat(*Quus), ca.horzcat(*(g[0] for g in gains))]
        reuse += [ca.horzcat(*(v[0] for v in values)), ca.horzcat(*minvs)]
        outputs, names = [*outputs, *reuse], [*names, "Quu", "K", "S", "Minv"]
    suffix = ("_lag" if lagrangian else "") + ("_vec" if reuse_gains else "")
    return ca.Function(
        f"{structure_tag(ocp)}_riccati{suffix}", list(sym.values()), outputs, list(sym), names
    )
