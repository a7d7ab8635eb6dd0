"""The nominal quadrotor model ``ẋ = f(x, u)`` of the paper's eq. (1)/(3), written once.

The same expression serves CasADi (MPC predictor, code generation), PyTorch (KNODE training
through torchdiffeq) and NumPy (the L1 state predictor): it is written with scalar
components and an ``ops`` backend that only knows how to pick component ``i`` and stack a
list back into a vector. Inertia is diagonal in the nominal model.

State ``x = [p, v, q_wxyz, ω_body]`` (13), input ``u = [η, τx, τy, τz]`` (4); see
``quadcommon.state``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np

from quadcommon.state import GRAVITY_MPS2, INPUT_DIM, STATE_DIM

__all__ = [
    "CASADI",
    "NUMPY",
    "NominalParams",
    "nominal_casadi_function",
    "quadrotor_xdot",
    "thrust_direction_world",
]


class Ops(Protocol):
    def get(self, x: Any, i: int) -> Any: ...
    def stack(self, parts: list[Any]) -> Any: ...


class _CasadiOps:
    def get(self, x, i):
        return x[i]

    def stack(self, parts):
        return ca.vertcat(*parts)


class _ArrayOps:
    """NumPy arrays (and anything indexable along the last axis), batched over leading axes."""

    def __init__(self, stack_fn):
        self._stack = stack_fn

    def get(self, x, i):
        return x[..., i]

    def stack(self, parts):
        return self._stack(parts)


CASADI = _CasadiOps()
NUMPY = _ArrayOps(lambda parts: np.stack(np.broadcast_arrays(*parts), axis=-1))


def torch_ops():
    """Backend for torch tensors (imported lazily so the MPC does not need torch)."""
    import torch

    return _ArrayOps(lambda parts: torch.stack(torch.broadcast_tensors(*parts), dim=-1))


@dataclass(frozen=True)
class NominalParams:
    """What the nominal model knows of the vehicle."""

    mass_kg: float
    inertia_diag_kgm2: tuple[float, float, float]
    gravity_mps2: float = GRAVITY_MPS2


def thrust_direction_world(x, ops: Ops = NUMPY):
    """``R(q) e3``: the body z axis in world coordinates, as a list of three components."""
    qw, qx, qy, qz = (ops.get(x, i) for i in range(6, 10))
    return [
        2 * (qx * qz + qw * qy),
        2 * (qy * qz - qw * qx),
        1 - 2 * (qx * qx + qy * qy),
    ]


def quadrotor_xdot(x, u, params: NominalParams, ops: Ops = NUMPY):
    """Eq. (1): ṗ = v, m v̇ = −m g + R e3 η, q̇ = ½ Ω q, J ω̇ = τ − ω × J ω."""
    vx, vy, vz = (ops.get(x, i) for i in range(3, 6))
    qw, qx, qy, qz = (ops.get(x, i) for i in range(6, 10))
    wx, wy, wz = (ops.get(x, i) for i in range(10, 13))
    eta, tx, ty, tz = (ops.get(u, i) for i in range(4))
    jx, jy, jz = params.inertia_diag_kgm2
    m, g = params.mass_kg, params.gravity_mps2

    bx, by, bz = thrust_direction_world(x, ops)
    a = eta / m
    return ops.stack(
        [
            vx,
            vy,
            vz,
            a * bx,
            a * by,
            a * bz - g,
            0.5 * (-wx * qx - wy * qy - wz * qz),
            0.5 * (wx * qw + wz * qy - wy * qz),
            0.5 * (wy * qw - wz * qx + wx * qz),
            0.5 * (wz * qw + wy * qx - wx * qy),
            (tx - (jz - jy) * wy * wz) / jx,
            (ty - (jx - jz) * wz * wx) / jy,
            (tz - (jy - jx) * wx * wy) / jz,
        ]
    )


def nominal_casadi_function(params: NominalParams) -> ca.Function:
    """``f_nominal(x[13], u[4]) -> xdot[13]`` as a CasADi SX function."""
    x = ca.SX.sym("x", STATE_DIM)
    u = ca.SX.sym("u", INPUT_DIM)
    return ca.Function(
        "f_nominal", [x, u], [quadrotor_xdot(x, u, params, CASADI)], ["x", "u"], ["xdot"]
    )
