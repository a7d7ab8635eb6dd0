"""The condensed QP of one RTI iteration: states eliminated, a dense QP in the inputs (daqp).

Also the SQP machinery of that path: the Lagrangian Hessian's costates, its blocks shifted
and refreshed over the horizon, projected onto the positive semidefinite matrices, and the
adjoint gradient correction of later QPs that keep the first QP's Jacobians.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from groundstation.codegen import bind_buffers
from groundstation.control.fallback import shift_rows
from groundstation.control.ocp import OcpDefinition
from groundstation.control.rti.condensing import condensing_functions
from groundstation.control.rti.qp_solvers import qp_solver_options
from groundstation.control.rti.riccati import riccati_function

__all__ = ["CondensedQp", "project_psd"]


class CondensedQp:
    """States eliminated (full condensing), then a dense QP in the N·nu inputs (daqp).

    With ``X = Γ U + s`` from the linearized dynamics (``s`` the free response)::

        H = 2 (Γᵀ W Γ + R̄),   g = 2 (Γᵀ W (s − X_r) − R̄ U_r)

    Γ comes from a forward recursion and ``Γᵀ W Γ``, ``Γᵀ W e`` from a backward one
    (``V_i = W_i Γ_i + A_iᵀ V_{i+1}``, ``H_j = B_jᵀ V_{j+1}``), O(N² nx² nu) in all. For
    N = 20, nx = 13, nu = 4 the dense QP has 80 variables. Inputs are scaled to O(1) by their
    half range (moments are ~1e-3 N·m) so the QP is well conditioned.

    Each iteration evaluates the compiled stage functions (dynamics, Jacobians, constraint
    linearization) into numpy buffers, then, with ``rti_unconstrained_first``, solves the QP
    without its inequalities by a compiled Riccati recursion (:func:`riccati_function`,
    O(N nx³)). If that solution satisfies every inequality it *is* the QP's optimum (the QP
    is strictly convex, all multipliers zero) and nothing else runs; otherwise the QP is
    condensed (compiled C for the 6-state model, numpy for the 13-state one:
    ``rti_condensing``) and solved by daqp. Compiled functions and the QP are evaluated
    through CasADi function buffers, which read and write numpy arrays in place. CasADi
    reports no solver status through a buffer, so daqp's success is decided here by checking
    the QP's KKT conditions (:meth:`_kkt_ok`), independently of the solver.
    """

    def __init__(
        self,
        ocp: OcpDefinition,
        solver: str,
        lin_map,
        hlin_map,
        compile_structure,
        mode: str = "compiled",
        unconstrained_first: bool = True,
        lag_map=None,
        lin_nodes_map=None,
        lag_part_map=None,
        adj_map=None,
    ) -> None:
        """``lin_map``, ``hlin_map``, ``lag_map``: the (compiled) stage functions mapped over
        the horizon (``lag_map``: None for Gauss–Newton; :func:`lagrangian_backward` with
        ``lin_nodes_map``, the linearization that also returns its nodes, else
        :func:`lagrangian_hessian`); ``compile_structure(functions)`` compiles the Riccati and
        condensing functions. ``lag_part_map``: ``lag_map``'s function mapped over the K
        stages a step evaluates afresh (``rti_hessian_stages``; None: all every step).
        ``adj_map``: the dynamics and the adjoint ``λᵀ∂F/∂(x, u)``, for later QPs that keep
        the first QP's Jacobians (``rti_jacobians = "first_qp"``, see :meth:`iterate`;
        None: every QP re-linearizes)."""
        n, nx, nu, nh = ocp.horizon_steps, ocp.nx, ocp.nu, ocp.nh
        if lag_map is not None and mode != "numpy":
            raise ValueError("rti_hessian = 'lagrangian' needs numpy condensing")
        self.mode = mode
        self.ocp, self.n, self.nx, self.nu, self.nh = ocp, n, nx, nu, nh
        half_range = 0.5 * (ocp.u_ub - ocp.u_lb)
        self.scale = np.tile(np.where(np.isfinite(half_range), half_range, 1.0), n)
        functions = []
        lagrangian = lag_map is not None
        riccati = riccati_function(ocp, lagrangian) if unconstrained_first else None
        if riccati is not None:
            functions.append(riccati)
        # Later QPs with the first QP's Jacobians (and Hessian) reuse its Riccati gains.
        riccati_vec = None
        if riccati is not None and lagrangian and adj_map is not None:
            riccati_vec = riccati_function(ocp, lagrangian, reuse_gains=True)
            functions.append(riccati_vec)
        if mode == "compiled":
            condense, predict = condensing_functions(ocp, self.scale)
            functions += [condense, predict]
        compiled = compile_structure(functions) if functions else {}
        if mode == "compiled":
            condense, predict = compiled[condense.name()], compiled[predict.name()]
            a_sp = condense.sparsity_out(condense.index_out("a"))
        else:
            a_sp = ca.diagcat(*([ca.Sparsity.dense(nh, nu)] * n)) if nh else ca.Sparsity(0, n * nu)
        nz = n * nu
        self._qp = ca.conic(
            f"{ocp.name}_qp_dense",
            solver,
            {"h": ca.Sparsity.dense(nz, nz), "a": a_sp},
            qp_solver_options(solver, n, nx, nu, nh),
        )
        self.n_unconstrained = 0
        """Iterations answered by the unconstrained optimum (no QP solver call)."""
        self.n_qp = 0
        """Iterations that condensed the QP and called the solver."""
        self.n_projected = 0
        """Iterations whose Lagrangian Hessian was projected to keep the QP convex."""
        self.n_adjoint = 0
        """Later QPs that kept the first QP's Jacobians (``rti_jacobians = "first_qp"``)."""
        # Buffers. CasADi is column-major, so a (rows, cols) CasADi matrix is a C-order numpy
        # array of shape (cols, rows).
        self.X_lin, self.U_lin = np.zeros((n, nx)), np.zeros((n, nu))
        self.params = np.zeros(ocp.n_params)
        self.Xr, self.Ur = np.zeros((n + 1, nx)), np.zeros((n, nu))
        self.F, self.A = np.zeros((n, nx)), np.zeros((n * nx, nx))
        self.B = np.zeros((n * nu, nx))
        self.H, self.g = np.zeros((nz, nz)), np.zeros(nz)
        self.s = np.zeros(n * nx)
        self.a_nz = np.zeros(a_sp.nnz())
        self.lba, self.uba = np.zeros(n * nh), np.zeros(n * nh)
        self.lbz = np.tile(ocp.u_lb, n) / self.scale
        self.ubz = np.tile(ocp.u_ub, n) / self.scale
        self.z0, self.z = np.zeros(nz), np.zeros(nz)
        self.lam_a, self.lam_x, self.cost = np.zeros(n * nh), np.zeros(nz), np.zeros(1)
        self.lam_h = np.zeros(n * nh)  # multipliers of h from the last QP, for ∇²(λᵀh)
        self.X_pred = np.zeros((n, nx))
        self.U_free, self.viol = np.zeros((n, nu)), np.zeros(1)
        self._lin = bind_buffers(
            lin_map,
            {"x": self.X_lin, "u": self.U_lin, "p": self.params},
            {"x_next": self.F, "A": self.A, "B": self.B},
        )
        # What the Riccati recursion and the compiled condensing read.
        data = {"F": self.F, "A": self.A, "B": self.B, "Xl": self.X_lin, "Ul": self.U_lin}
        data |= {"Xr": self.Xr, "Ur": self.Ur}
        self._hlin = None
        if nh:
            self.Hk, self.Jk = np.zeros((n, nh)), np.zeros((n * nu, nh))
            self.H_lag = np.zeros((n * nu, nu))
            self._hlin = bind_buffers(
                hlin_map,
                {"u": self.U_lin, "lam": self.lam_h},
                {"h": self.Hk, "J": self.Jk, "H_lag": self.H_lag},
            )
            data |= {"Hk": self.Hk, "Jk": self.Jk, "Hlag": self.H_lag}
        self._lag = self._lin_nodes = None
        nw = nx + nu
        if lagrangian:
            self.lam = np.zeros((n, nx))  # lam[k]: costate of x_{k+1}
            self.L = np.zeros((n * nw, nw))  # rows k·nw…: L_k (symmetric)
            self.Quu = np.zeros((n * nu, nu))
            lag_in = {"u": self.U_lin, "p": self.params, "lam": self.lam}
            if lin_nodes_map is None:
                lag_in["x"] = self.X_lin
            else:
                self.nodes = np.zeros(lin_nodes_map.nnz_out(lin_nodes_map.index_out("nodes")))
                lag_in["nodes"] = self.nodes
                self._lin_nodes = bind_buffers(
                    lin_nodes_map,
                    {"x": self.X_lin, "u": self.U_lin, "p": self.params},
                    {"x_next": self.F, "A": self.A, "B": self.B, "nodes": self.nodes},
                )
            self._lag = bind_buffers(lag_map, lag_in, {"L": self.L})
            self._lag_part = None
            if lag_part_map is not None:
                # Gathered inputs of the stages refreshed this step, and their blocks.
                k = lag_part_map.size2_out(0) // nw  # L is nw × (nw · k)
                self.n_fresh, self._fresh_turn = k, 0
                self._part_in = {
                    name: np.zeros((k, arr.size // n))
                    for name, arr in lag_in.items()
                    if name != "p"
                }
                self.L_part = np.zeros((k, nw, nw))
                self._lag_part = bind_buffers(
                    lag_part_map,
                    {"p": self.params} | self._part_in,
                    {"L": self.L_part},
                )
                self._part_src = {
                    name: arr.reshape(n, -1) for name, arr in lag_in.items() if name != "p"
                }
                self._kept = False  # whether L holds a last step's blocks to shift
        # Gradient correction of the QP, per stage (x, u): zero unless later QPs keep the
        # first QP's Jacobians (adjoint-based SQP, see iterate).
        self.G_corr = np.zeros((n, nx + nu))
        self._adj = None
        if adj_map is not None:
            self.lam_qp = np.zeros((n, nx))  # the last QP's multipliers: lam_qp[k] = λ_{k+1}
            self.Gv = np.zeros((n, nx + nu))
            self._lam_ok = False
            self._adj = bind_buffers(
                adj_map,
                {"x": self.X_lin, "u": self.U_lin, "p": self.params, "lam": self.lam_qp},
                {"x_next": self.F, "g": self.Gv},
            )
        self._riccati = None
        if riccati is not None:
            out = {"U": self.U_free, "X": self.X_pred, "viol": self.viol}
            ric_data = data
            if lagrangian:
                ric_data = data | {"L": self.L, "G": self.G_corr}
                # lam_qp: the multipliers the next (adjoint) QP reads; scratch otherwise.
                lam = self.lam_qp if adj_map is not None else np.zeros((n, nx))
                gains = {"K": np.zeros((n, nx, nu)), "S": np.zeros((n, nx, nx))}
                gains["Minv"] = np.zeros((n, nu, nu))
                out |= {"Quu": self.Quu, "lam": lam} | gains
            self._riccati = bind_buffers(compiled[riccati.name()], ric_data, out)
            self._riccati_vec = None
            if riccati_vec is not None:
                vec_out = {"U": self.U_free, "X": self.X_pred, "viol": self.viol}
                vec_out["lam"] = self.lam_qp
                self._riccati_vec = bind_buffers(
                    compiled[riccati_vec.name()], ric_data | gains, vec_out
                )
        if mode == "compiled":
            self.G = np.zeros(condense.nnz_out(condense.index_out("G")))
            outputs = {"H": self.H, "g": self.g, "G": self.G, "s": self.s, "a": self.a_nz}
            outputs |= {"lba": self.lba, "uba": self.uba}
            self._condense = bind_buffers(condense, data, outputs)
            self._predict = bind_buffers(
                predict, {"z": self.z, "G": self.G, "s": self.s}, {"X": self.X_pred}
            )
        else:
            self.G3 = np.zeros((n, nx, nz))
            self._condense = self._numpy_condense
            self._predict = self._numpy_predict
        qp_in = {"h": self.H, "g": self.g, "a": self.a_nz, "lba": self.lba, "uba": self.uba}
        qp_in |= {"lbx": self.lbz, "ubx": self.ubz, "x0": self.z0}
        qp_out = {"x": self.z, "cost": self.cost, "lam_a": self.lam_a, "lam_x": self.lam_x}
        self._solve_qp = bind_buffers(self._qp, qp_in, qp_out)

    def iterate(self, Xb, Ub, x0, Xr, Ur, params, first=True, shift_stages=None):
        """One QP at the linearization point (Xb, Ub). ``first``: the step's first QP, which
        evaluates the Lagrangian Hessian there (the later ones keep it). ``shift_stages``:
        how far this step's warm start was shifted from the last step's plan (None: not that
        plan), for the kept Hessian.

        With an ``adj_map``, a later QP keeps the first QP's Jacobians Ã, B̃ and evaluates
        only the dynamics F and the adjoint ``J_kᵀλ_{k+1}`` at its point, λ the multipliers
        of the previous QP; the QP's gradient gets ``G_k = (J_k − J̃_k)ᵀ λ_{k+1}``, so that at
        a fixed point (Δw = 0, the same λ) its stationarity is the exact ``∇cost + Jᵀλ = 0``
        (adjoint-based SQP). Without a valid λ (the first QP failed), it re-linearizes.
        """
        n = self.n
        self.X_lin[0] = x0
        self.X_lin[1:] = Xb[:, 1:n].T
        self.U_lin[:] = Ub.T
        self.params[:] = params
        self.Xr[:] = Xr.T
        self.Ur[:] = Ur.T
        hessian = self._lag is not None and first
        adjoint = self._adj is not None and not first and self._lam_ok
        if hessian and self._lin_nodes is not None:
            self._lin_nodes()
        elif adjoint:
            self._adj()  # A and B stay the first QP's
            self._correct_gradient()
            self.n_adjoint += 1
        else:
            self._lin()
        if self._adj is not None and not adjoint:
            self.G_corr[:] = 0.0
        if self._hlin is not None:
            self._hlin()
        projected = False
        if hessian:
            self._costates(Xb[:, n])
            if self._lag_part is None:
                self._lag()
            else:
                self._refresh_lagrangian(shift_stages)
                projected = True  # every block is positive semidefinite already
        if self._riccati is not None:
            if adjoint and self._riccati_vec is not None:
                # A, B and L are the first QP's: so are its gains, which were convex.
                self._riccati_vec()
                projected = True
            else:
                self._riccati()
            if (
                self._lag is not None
                and not projected
                and not _positive_definite(self.Quu.reshape(n, -1, self.nu))
            ):
                # Q_uu of every stage is positive definite iff the condensed QP is convex.
                self._project_lagrangian()
                projected = True
                self._riccati()
            # viol is the largest constraint violation (≤ 0: all satisfied); the sum is a
            # cheap test that no NaN or inf slipped through (C's fmax drops a NaN).
            if self.viol[0] <= 0.0 and np.isfinite(self.U_free.sum() + self.X_pred.sum()):
                self.n_unconstrained += 1
                self.lam_h[:] = 0.0
                if self._adj is not None:
                    self._lam_ok = True  # the Riccati recursion wrote them to lam_qp
                return np.column_stack([x0, self.X_pred.T]), self.U_free.T.copy(), True, "ok"
        self.n_qp += 1
        self._condense()
        if self._lag is not None and not projected and not _positive_definite(self.H[None]):
            self._project_lagrangian()
            self._condense()
        np.clip(self.U_lin.ravel() / self.scale, self.lbz, self.ubz, out=self.z0)
        self.z[:] = np.nan
        self._solve_qp()
        ok, why = self._kkt_ok()
        if ok and self.nh:
            self.lam_h[:] = np.maximum(self.lam_a, 0.0)  # keep the Hessian term PSD
        self._predict()
        U = (self.z * self.scale).reshape(n, self.nu)
        self._qp_multipliers(U, ok)
        return np.column_stack([x0, self.X_pred.T]), U.T, ok, why

    def _correct_gradient(self) -> None:
        """``G_k = J_kᵀλ_{k+1} − [Ã_k B̃_k]ᵀλ_{k+1}``: the adjoint at this QP's point (from
        ``adj_map``) minus what the kept Jacobians make of the same λ."""
        n, nx, nu = self.n, self.nx, self.nu
        At = self.A.reshape(n, nx, nx)  # At[k] = A_kᵀ (CasADi is column-major)
        Bt = self.B.reshape(n, nu, nx)  # Bt[k] = B_kᵀ
        self.G_corr[:, :nx] = self.Gv[:, :nx] - np.einsum("kij,kj->ki", At, self.lam_qp)
        self.G_corr[:, nx:] = self.Gv[:, nx:] - np.einsum("kij,kj->ki", Bt, self.lam_qp)

    def _qp_multipliers(self, U: np.ndarray, ok: bool) -> None:
        """The multipliers of the QP's dynamics at its solution (``U`` (n, nu), ``X_pred``),
        from its stationarity in each x_k (no state constraints): ``λ_N = 2P(x_N − x_r,N)``,
        ``λ_k = 2Q(x_k − x_r,k) + (L_k Δw_k)_x + G_k,x + Ã_kᵀλ_{k+1}``. Only with ``adj_map``."""
        if self._adj is None:
            return
        self._lam_ok = ok and bool(np.isfinite(U).all())
        if not self._lam_ok:
            return
        n, nx = self.n, self.nx
        X, lam = self.X_pred, self.lam_qp  # X[k] = x_{k+1}; lam[k] = λ_{k+1}
        c = 2.0 * self.ocp.q_diag * (X[:-1] - self.Xr[1:n]) + self.G_corr[1:, :nx]
        if self._lag is not None:
            L3 = self.L.reshape(n, nx + self.nu, nx + self.nu)
            dx, du = X[:-1] - self.X_lin[1:], U[1:] - self.U_lin[1:]
            c += np.einsum("kij,kj->ki", L3[1:, :nx, :nx], dx)
            c += np.einsum("kij,kj->ki", L3[1:, :nx, nx:], du)
        At = self.A.reshape(n, nx, nx)
        lam[n - 1] = 2.0 * self.ocp.p_diag * (X[n - 1] - self.Xr[n])
        for k in range(n - 1, 0, -1):
            lam[k - 1] = c[k - 1] + At[k] @ lam[k]

    def _costates(self, x_last: np.ndarray) -> None:
        """Costates at the linearization point, the multipliers of the dynamics there:
        ``λ_N = 2P(x̄_N − x_r,N)``, ``λ_k = 2Q(x̄_k − x_r,k) + A_kᵀλ_{k+1}`` (stationarity in
        x_k; no state constraints), stored as ``lam[k] = λ_{k+1}``."""
        n, lam = self.n, self.lam
        At = self.A.reshape(n, self.nx, self.nx)  # At[k] = A_kᵀ (CasADi is column-major)
        lam[n - 1] = 2.0 * self.ocp.p_diag * (x_last - self.Xr[n])
        q2 = 2.0 * self.ocp.q_diag
        for k in range(n - 2, -1, -1):
            lam[k] = q2 * (self.X_lin[k + 1] - self.Xr[k + 1]) + At[k + 1] @ lam[k + 1]

    def _refresh_lagrangian(self, shift_stages: float | None) -> None:
        """The Hessian's blocks for this step with ``n_fresh`` of them evaluated afresh: the
        last step's blocks shifted as the warm start was (linear interpolation, the last
        held), then the next ``n_fresh`` stages in turn over the horizon evaluated and
        projected onto the positive semidefinite matrices. Without a last step to shift
        from (``shift_stages`` None, or the first step), every stage is evaluated."""
        n, nw = self.n, self.nx + self.nu
        L3 = self.L.reshape(n, nw, nw)
        # L is left as the last step used it: later QPs and the Riccati only read it.
        if shift_stages is None or not self._kept:
            self._lag()
            project_psd(L3)
            self._kept = True
            self.n_projected += 1
            return
        L3[:] = shift_rows(L3, shift_stages)
        idx = (self._fresh_turn + np.arange(self.n_fresh)) % n
        self._fresh_turn = (self._fresh_turn + self.n_fresh) % n
        for name, part in self._part_in.items():
            np.take(self._part_src[name], idx, axis=0, out=part)
        self._lag_part()
        project_psd(self.L_part)
        L3[idx] = self.L_part
        self.n_projected += 1

    def _project_lagrangian(self) -> None:
        """Each stage's L_k onto the positive semidefinite matrices (eigenvalues clipped at
        0): the QP is then convex, and its fixed points do not move (only curvature
        changes). Used only when the exact QP would not be convex, which keeps Newton's fast
        convergence near a solution, where the condensed Hessian is positive definite."""
        nw = self.nx + self.nu
        project_psd(self.L.reshape(self.n, nw, nw))
        self.n_projected += 1

    def _numpy_condense(self) -> None:
        """The same condensing as :func:`condensing_functions`, in numpy.

        Faster than the compiled version for the 13-state model: CasADi's generated matrix
        products are generic sparse loops, while these per-stage products stay small enough
        that OpenBLAS runs them on one thread (a threaded GEMM cost 10x more on the shared
        2-core machine). Only the columns that can be non-zero are multiplied.
        """
        n, nx, nu, nh = self.n, self.nx, self.nu, self.nh
        A3 = self.A.reshape(n, nx, nx).transpose(0, 2, 1)  # A3[k] = ∂x_{k+1}/∂x_k
        B3 = self.B.reshape(n, nu, nx).transpose(0, 2, 1)
        c = self.F - np.einsum("kij,kj->ki", B3, self.U_lin)
        c[1:] -= np.einsum("kij,kj->ki", A3[1:], self.X_lin[1:])
        G, s = self.G3, self.s.reshape(n, nx)
        G[0, :, :nu] = B3[0]
        s[0] = c[0]
        for k in range(1, n):
            m = k * nu
            G[k, :, :m] = A3[k] @ G[k - 1, :, :m]
            G[k, :, m : m + nu] = B3[k]
            s[k] = A3[k] @ s[k - 1] + c[k]
        w = np.vstack([np.tile(self.ocp.q_diag, (n - 1, 1)), self.ocp.p_diag])
        e = s - self.Xr[1:]
        # Backward: V_j = W_j Γ_j + A_jᵀ V_{j+1} (only its first j·nu columns are needed).
        H = self.H
        H[:] = 0.0
        g = np.empty(n * nu)
        V = w[n - 1][:, None] * G[n - 1]
        v = w[n - 1] * e[n - 1]
        for j in range(n - 1, -1, -1):
            m = (j + 1) * nu
            H[j * nu : m, :m] = B3[j].T @ V[:, :m]
            g[j * nu : m] = B3[j].T @ v
            if j >= 1:
                V = w[j - 1][:, None] * G[j - 1, :, : j * nu] + A3[j].T @ V[:, : j * nu]
                v = w[j - 1] * e[j - 1] + A3[j].T @ v
        H[:] = np.tril(H) + np.tril(H, -1).T
        if nh:
            L3 = self.H_lag.reshape(n, nu, nu)  # symmetric: ∇²(λᵀh) at stage k
            for k in range(n):
                # ½ Δuᵀ L Δu with Δu = u − ū: ½ L on the (half) Hessian, −½ L ū on g.
                H[k * nu : (k + 1) * nu, k * nu : (k + 1) * nu] += 0.5 * L3[k]
            g -= 0.5 * np.einsum("kij,kj->ki", L3, self.U_lin).ravel()
        if self._lag is not None:
            self._add_lagrangian(H, g)
        r = np.tile(self.ocp.r_diag, n)
        H[np.diag_indices_from(H)] += r
        g -= r * self.Ur.ravel()
        sig = self.scale
        H *= 2.0 * sig[:, None] * sig[None, :]
        self.g[:] = 2.0 * sig * g
        if nh:
            J3 = self.Jk.reshape(n, nu, nh)  # J3[k] = (∂h/∂u at stage k)ᵀ
            shift = self.Hk - np.einsum("kji,kj->ki", J3, self.U_lin)
            self.a_nz[:] = (J3 * sig.reshape(n, nu)[:, :, None]).ravel()
            self.lba[:] = (self.ocp.h_lb[None, :] - shift).ravel()
            self.uba[:] = (self.ocp.h_ub[None, :] - shift).ravel()

    def _add_lagrangian(self, H: np.ndarray, g: np.ndarray) -> None:
        """``½ Δw_kᵀ L_k Δw_k`` per stage, ``Δw_k = (x_k − x̄_k, u_k − ū_k)`` with
        ``x_k = Γ_{k−1} U + s_{k−1}``: ``½ S_kᵀ L_k S_k`` on the (half) Hessian and
        ``½ S_kᵀ L_k d_k`` on g, with ``S_k = [Γ_{k−1}; E_k]`` and ``d_k`` the affine part."""
        n, nx, nu = self.n, self.nx, self.nu
        L3 = self.L.reshape(n, nx + nu, nx + nu)
        s = self.s.reshape(n, nx)
        for k in range(n):
            Lxx, Lxu, Luu = L3[k, :nx, :nx], L3[k, :nx, nx:], L3[k, nx:, nx:]
            c = slice(k * nu, (k + 1) * nu)
            d_u = -self.U_lin[k]
            H[c, c] += 0.5 * Luu
            g[c] += 0.5 * self.G_corr[k, nx:]  # the gradient correction Gᵀ Δw (zero unless adjoint)
            if k == 0:  # x_0 is the measurement, not a variable
                g[c] += 0.5 * (Luu @ d_u)
                continue
            m = k * nu
            Gk = self.G3[k - 1, :, :m]
            d_x = s[k - 1] - self.X_lin[k]
            cross = 0.5 * (Gk.T @ Lxu)
            H[:m, :m] += 0.5 * (Gk.T @ Lxx @ Gk)
            H[:m, c] += cross
            H[c, :m] += cross.T
            g[:m] += 0.5 * (Gk.T @ (Lxx @ d_x + Lxu @ d_u + self.G_corr[k, :nx]))
            g[c] += 0.5 * (Lxu.T @ d_x + Luu @ d_u)

    def _numpy_predict(self) -> None:
        n, nu = self.n, self.nu
        U = self.z * self.scale
        s = self.s.reshape(n, self.nx)
        for k in range(n):
            m = (k + 1) * nu
            self.X_pred[k] = self.G3[k, :, :m] @ U[:m] + s[k]

    def _kkt_ok(self, tol: float = 1e-6) -> tuple[bool, str]:
        """Stationarity ``H z + g + Aᵀλ_a + λ_x = 0`` and feasibility, relative to the data."""
        z = self.z
        if not np.isfinite(z).all():
            return False, "non-finite QP solution"
        Hz = self.H @ z
        grad = Hz + self.g + self.lam_x
        viol = max(np.max(self.lbz - z), np.max(z - self.ubz), 0.0)
        if self.nh:
            n, nu, nh = self.n, self.nu, self.nh
            J3 = self.a_nz.reshape(n, nu, nh)  # J3[k] = (scaled ∂h/∂u at stage k)ᵀ
            az = np.einsum("kji,kj->ki", J3, z.reshape(n, nu)).ravel()
            grad += np.einsum("kji,ki->kj", J3, self.lam_a.reshape(n, nh)).ravel()
            finite = np.isfinite(self.lba)
            viol = max(viol, np.max(np.where(finite, self.lba - az, 0.0)))
            finite = np.isfinite(self.uba)
            viol = max(viol, np.max(np.where(finite, az - self.uba, 0.0)))
        scale = 1.0 + np.max(np.abs(self.g)) + np.max(np.abs(Hz))
        stat = float(np.max(np.abs(grad))) / scale
        if stat > tol or viol > tol * (1.0 + np.max(np.abs(z))):
            return False, f"KKT check failed (stationarity {stat:.1e}, infeasibility {viol:.1e})"
        return True, "ok"


def project_psd(blocks: np.ndarray) -> None:
    """Each symmetric matrix of the stack ``blocks`` (k, m, m), in place, onto the positive
    semidefinite matrices (eigenvalues clipped at 0)."""
    ev, V = np.linalg.eigh(blocks)
    np.matmul(V * np.maximum(ev, 0.0)[:, None, :], V.transpose(0, 2, 1), out=blocks)


def _positive_definite(blocks: np.ndarray) -> bool:
    """Whether every matrix of the stack ``blocks`` (k, m, m) is positive definite."""
    try:
        np.linalg.cholesky(blocks)
    except np.linalg.LinAlgError:
        return False
    return True
