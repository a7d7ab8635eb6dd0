"""Stage linearization of the multiple-shooting problem and the dynamics' Lagrangian Hessian.

The stage function ``(x_next, A, B) = F_lin(x, u, p)`` of one interval, by AD of the
expanded map (:func:`ad_linearization`) or, for models with a network, by the chain rule
through the RK4 stages (:func:`rk4_linearization`), and the dynamics' share of the
Lagrangian Hessian ``∇²_{(x,u)} λᵀF`` (:func:`lagrangian_hessian`), chained the same way
(:func:`lagrangian_backward` on the forward pass's nodes). :func:`stage_linearization`
picks between the two linearizations by the size of the model.
"""

from __future__ import annotations

import casadi as ca

from groundstation.control.ocp import OcpDefinition

__all__ = [
    "CHAIN_RULE_MIN_INSTRUCTIONS",
    "ad_linearization",
    "lagrangian_backward",
    "lagrangian_hessian",
    "rk4_linearization",
    "stage_linearization",
]

#: Models whose one-interval map has at least this many CasADi instructions get their stage
#: Jacobians by the chain rule through RK4 (:func:`rk4_linearization`), smaller ones by AD of
#: the expanded map: the chain rule's dense products lose to AD on the sparse nominal
#: Jacobian and win from the full-state KNODE of 16 units on (timings: docs/performance.md).
CHAIN_RULE_MIN_INSTRUCTIONS = 5000


def ad_linearization(ocp: OcpDefinition) -> ca.Function:
    """``(x_next, A, B) = F_lin(x, u, p)`` by AD of ``ocp.dynamics`` (any discretization)."""
    x = ca.SX.sym("x", ocp.nx)
    u = ca.SX.sym("u", ocp.nu)
    p = ca.SX.sym("p", ocp.n_params)
    xn = ocp.dynamics(x, u, p)
    return ca.Function(
        f"{ocp.name}_lin",
        [x, u, p],
        # Dense outputs, so they can be written straight into numpy buffers.
        [xn, ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, u))],
        ["x", "u", "p"],
        ["x_next", "A", "B"],
    )


def rk4_linearization(ocp: OcpDefinition, with_nodes: bool = False) -> ca.Function:
    """``(x_next, A, B) = F_lin(x, u, p)`` of ``ocp.rk4_substeps`` RK4 steps of ``ocp.xdot``.

    The Jacobians are chained through the RK4 stages by hand: each stage evaluates the
    continuous Jacobian ``[f_x, f_u]`` (one SX function) at its point, and the chain
    ``dk_i = f_x(z_i) dz_i (+ f_u)`` with ``dz_i = dx + c_i h dk_{i-1}`` is dense MX algebra in
    the state space. Same numbers as AD of the expanded RK4 expression (to rounding, tested),
    but the network appears once in the code instead of four times inside one expanded
    Jacobian, and f_x is formed before it is chained (13 × 13 products instead of pushing
    17 directions through the hidden layer). Pays for large networks only; see
    :data:`CHAIN_RULE_MIN_INSTRUCTIONS`; it also compiles at -O3 in seconds where AD of the
    expanded map takes minutes (docs/performance.md).

    ``with_nodes``: a fourth output ``nodes``, what the backward sweep of the Lagrangian
    Hessian (:func:`lagrangian_backward`) needs from this forward pass, so that an SQP step
    does not repeat it: per RK4 stage, its point ``z_i``, ``Z_i = ∂z_i/∂(x, u)`` and
    ``f_x(z_i)``, as ``nx`` rows of :func:`_node_width` columns per stage.
    """
    nx, nu, n_p = ocp.nx, ocp.nu, ocp.n_params
    xs, us, ps = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", n_p)
    f = ocp.xdot(xs, us, ps)
    f_jac = ca.Function(
        f"{ocp.name}_xdot_jac",
        [xs, us, ps],
        [f, ca.jacobian(f, xs), ca.jacobian(f, us)],  # kept sparse: fewer products
    )
    x, u, p = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("p", n_p)
    h = ocp.dt_s / ocp.rk4_substeps
    xk, A, B = x, None, ca.MX.zeros(nx, nu)  # A = None: the identity, not multiplied out
    nodes = []

    def stage(z, dz_x, dz_u):
        fz, f_x, f_u = f_jac(z, u, p)
        if with_nodes:
            Zx = ca.MX.eye(nx) if dz_x is None else dz_x
            nodes.append(ca.densify(ca.horzcat(z, Zx, dz_u, f_x)))
        dk_x = f_x if dz_x is None else ca.mtimes(f_x, dz_x)
        return fz, dk_x, ca.mtimes(f_x, dz_u) + f_u

    def plus(a, c):  # a + c, with a = None the identity
        return ca.MX.eye(nx) + c if a is None else a + c

    for _ in range(ocp.rk4_substeps):
        k1, a1, b1 = stage(xk, A, B)
        k2, a2, b2 = stage(xk + h / 2 * k1, plus(A, h / 2 * a1), B + h / 2 * b1)
        k3, a3, b3 = stage(xk + h / 2 * k2, plus(A, h / 2 * a2), B + h / 2 * b2)
        k4, a4, b4 = stage(xk + h * k3, plus(A, h * a3), B + h * b3)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        A = plus(A, h / 6 * (a1 + 2 * a2 + 2 * a3 + a4))
        B = B + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    outputs = [xk, ca.densify(A), ca.densify(B)]  # dense, written straight into numpy buffers
    names = ["x_next", "A", "B"]
    if with_nodes:
        outputs.append(ca.horzcat(*nodes))
        names.append("nodes")
    return ca.Function(
        f"{ocp.name}_lin_nodes" if with_nodes else f"{ocp.name}_lin",
        [x, u, p],
        outputs,
        ["x", "u", "p"],
        names,
    )


def _node_width(ocp: OcpDefinition) -> int:
    """Columns per RK4 stage in ``rk4_linearization(with_nodes=True)``'s ``nodes``:
    ``z`` (1), ``Z = ∂z/∂(x, u)`` (nx + nu), ``f_x(z)`` (nx)."""
    return 1 + 2 * ocp.nx + ocp.nu


def lagrangian_backward(ocp: OcpDefinition) -> ca.Function:
    """``L = lag_back(nodes, u, p, lam)``: ``∇²_{(x,u)} λᵀF`` of one interval from the nodes
    of its forward pass (:func:`rk4_linearization` with ``with_nodes``); see
    :func:`lagrangian_hessian`. Needs ``ocp.xdot``."""
    nx, nu = ocp.nx, ocp.nu
    nw, width = nx + nu, _node_width(ocp)
    zs, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
    p, mus = ca.SX.sym("p", ocp.n_params), ca.SX.sym("mu", nx)
    f_hess = ca.Function(
        f"{ocp.name}_xdot_hess",
        [zs, u, p, mus],
        [ca.hessian(ca.dot(mus, ocp.xdot(zs, u, p)), ca.vertcat(zs, u))[0]],
    )
    n_stages = 4 * ocp.rk4_substeps
    nodes = ca.MX.sym("nodes", nx, n_stages * width)
    um, pm, lamm = ca.MX.sym("u", nu), ca.MX.sym("p", ocp.n_params), ca.MX.sym("lam", nx)
    h = ocp.dt_s / ocp.rk4_substeps
    sel_u = ca.horzcat(ca.MX.zeros(nu, nx), ca.MX.eye(nu))
    L = ca.MX.zeros(nw, nw)
    xbar = lamm  # adjoint of the substep's end state
    for substep in reversed(range(ocp.rk4_substeps)):
        kbar = [h / 6 * xbar, h / 3 * xbar, h / 3 * xbar, h / 6 * xbar]
        xbar_prev = xbar
        for i in (3, 2, 1, 0):
            c0 = (4 * substep + i) * width
            z = nodes[:, c0]
            Z = nodes[:, c0 + 1 : c0 + 1 + nw]
            f_z = nodes[:, c0 + 1 + nw : c0 + width]
            mu = kbar[i]  # adjoint of k_i
            zbar = ca.mtimes(f_z.T, mu)
            if i > 0:
                kbar[i - 1] = kbar[i - 1] + (h if i == 3 else h / 2) * zbar
            xbar_prev = xbar_prev + zbar
            J = ca.vertcat(Z, sel_u)
            L = L + ca.mtimes([J.T, f_hess(z, um, pm, mu), J])
        xbar = xbar_prev
    L = 0.5 * (L + L.T)
    return ca.Function(
        f"{ocp.name}_lag_back",
        [nodes, um, pm, lamm],
        [ca.densify(L)],
        ["nodes", "u", "p", "lam"],
        ["L"],
    )


def lagrangian_hessian(ocp: OcpDefinition) -> ca.Function:
    """``L = lag_hess(x, u, p, lam)``: the dynamics' share of the Lagrangian Hessian of one
    interval, ``∇²_{(x,u)} λᵀF(x, u, p)`` (nx + nu square, dense), λ the costate of the
    interval's end.

    With ``ocp.xdot`` it is chained through the RK4 stages, as :func:`rk4_linearization`
    chains the Jacobians: the only nonlinear nodes are the stage evaluations
    ``k_i = f(z_i, u)`` (the rest is affine), so ``∇²(λᵀF) = Σ_i J_iᵀ ∇²(μ_iᵀ f)(z_i, u) J_i``
    with ``J_i = ∂(z_i, u)/∂(x, u)`` the stage points' Jacobians and ``μ_i`` the adjoints of
    ``k_i`` (one backward sweep, :func:`lagrangian_backward`, on the forward pass's nodes).
    The same numbers as AD of the expanded map (tested), at a fraction of its code. Without
    ``xdot``: AD of ``ocp.dynamics``.
    """
    nx, nu = ocp.nx, ocp.nu
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    p, lam = ca.SX.sym("p", ocp.n_params), ca.SX.sym("lam", nx)
    if ocp.xdot is None:
        L = ca.hessian(ca.dot(lam, ocp.dynamics(x, u, p)), ca.vertcat(x, u))[0]
        return ca.Function(
            f"{ocp.name}_lag_hess", [x, u, p, lam], [ca.densify(L)], ["x", "u", "p", "lam"], ["L"]
        )
    xm, um = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    pm, lamm = ca.MX.sym("p", ocp.n_params), ca.MX.sym("lam", nx)
    nodes = rk4_linearization(ocp, with_nodes=True)(xm, um, pm)[3]
    L = lagrangian_backward(ocp)(nodes, um, pm, lamm)
    return ca.Function(
        f"{ocp.name}_lag_hess", [xm, um, pm, lamm], [L], ["x", "u", "p", "lam"], ["L"]
    )


def stage_linearization(ocp: OcpDefinition) -> ca.Function:
    """``(x_next, A, B) = F_lin(x, u, p)`` by the chain rule through RK4 for a model with
    ``xdot`` of at least :data:`CHAIN_RULE_MIN_INSTRUCTIONS` instructions, else by AD."""
    big = ocp.dynamics.n_instructions() >= CHAIN_RULE_MIN_INSTRUCTIONS
    return rk4_linearization(ocp) if ocp.xdot is not None and big else ad_linearization(ocp)
