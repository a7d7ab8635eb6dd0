"""Frame conversions between the project's convention and the wire's: the only place they happen.

Inside the project the world frame is ENU and the body frame FLU (docs/conventions.md);
MAVLink speaks NED / FRD. The conversions are MAVROS's (``ftf_frame_conversions.cpp``):

* world vectors (position, velocity, acceleration): ENU ``(x, y, z)`` -> NED ``(y, x, -z)``;
* body vectors (rates, specific force): FLU ``(x, y, z)`` -> FRD ``(x, -y, -z)``;
* attitude: ``q_NED<-FRD = Q_NED_ENU ⊗ q_ENU<-FLU ⊗ Q_FLU_FRD``, with ``Q_NED_ENU`` the
  rotation by π about ``(1, 1, 0)/√2`` (MAVROS's ``rpy(π, 0, π/2)``) and ``Q_FLU_FRD`` the
  rotation by π about body x (``rpy(π, 0, 0)``). Yaw: ``yaw_ned = π/2 − yaw_enu``.

Every map here is its own inverse (the matrices are symmetric rotations by π), so
``ned_to_enu`` is ``enu_to_ned`` under another name, kept for readability at call sites.
Quaternions are scalar first (``wxyz``) unless the name says ``xyzw`` (ROS messages).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from quadcommon.rotation import quat_multiply

__all__ = [
    "ENU_TO_NED",
    "FLU_TO_FRD",
    "enu_to_ned",
    "flu_to_frd",
    "frd_to_flu",
    "ned_to_enu",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

Array = NDArray[np.float64]

#: Matrix taking ENU world components to NED ones (a rotation by π about (1,1,0)/√2).
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Matrix taking FLU body components to FRD ones (a rotation by π about x).
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])

_SQRT_HALF = float(np.sqrt(0.5))
_Q_NED_ENU = np.array([0.0, _SQRT_HALF, _SQRT_HALF, 0.0])
_Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def _vec3(v: ArrayLike, what: str) -> Array:
    a = np.asarray(v, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{what}: expected a 3-vector (last axis 3), got shape {a.shape}")
    return a


def _swap_xy_flip_z(v: ArrayLike, what: str) -> Array:
    if isinstance(v, (list, tuple)) and len(v) == 3:
        # The common case at the MAVLink edge (one vector per message), without np.stack.
        x, y, z = (float(a) for a in v)
        return np.array([y, x, -z])
    a = _vec3(v, what)
    if a.ndim == 1:
        x, y, z = a.tolist()
        return np.array([y, x, -z])
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def _flip_yz(v: ArrayLike, what: str) -> Array:
    a = _vec3(v, what)
    if a.ndim == 1:
        x, y, z = a.tolist()
        return np.array([x, -y, -z])
    return np.stack([a[..., 0], -a[..., 1], -a[..., 2]], axis=-1)


def enu_to_ned(v_enu: ArrayLike) -> Array:
    """World ENU components -> NED ``(y, x, −z)`` (positions, velocities, accelerations)."""
    return _swap_xy_flip_z(v_enu, "enu_to_ned")


def ned_to_enu(v_ned: ArrayLike) -> Array:
    """World NED components -> ENU (the same swap as :func:`enu_to_ned`)."""
    return _swap_xy_flip_z(v_ned, "ned_to_enu")


def flu_to_frd(v_flu: ArrayLike) -> Array:
    """Body FLU components -> FRD ``(x, −y, −z)`` (body rates, specific force)."""
    return _flip_yz(v_flu, "flu_to_frd")


def frd_to_flu(v_frd: ArrayLike) -> Array:
    """Body FRD components -> FLU (the same flip as :func:`flu_to_frd`)."""
    return _flip_yz(v_frd, "frd_to_flu")


def _unit_quat(q: ArrayLike, what: str) -> Array:
    a = np.asarray(q, dtype=float)
    if a.shape != (4,):
        raise ValueError(f"{what}: expected a quaternion of shape (4,), got shape {a.shape}")
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"{what}: quaternion {a} is not finite or has zero norm")
    return a / n


def _canonical(q: Array) -> Array:
    return q if q[0] >= 0 else -q


def quat_enu_flu_to_ned_frd(q_enu_flu_wxyz: ArrayLike) -> Array:
    """Attitude body(FLU)->world(ENU) -> body(FRD)->world(NED), scalar first, w >= 0."""
    q = _unit_quat(q_enu_flu_wxyz, "quat_enu_flu_to_ned_frd")
    return _canonical(quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FLU_FRD))


def quat_ned_frd_to_enu_flu(q_ned_frd_wxyz: ArrayLike) -> Array:
    """Attitude body(FRD)->world(NED) -> body(FLU)->world(ENU), scalar first, w >= 0."""
    q = _unit_quat(q_ned_frd_wxyz, "quat_ned_frd_to_enu_flu")
    # Both fixed rotations are by π, so each is its own inverse (up to sign).
    return _canonical(quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FLU_FRD))


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading about ENU z (0 = east, CCW) -> about NED down (0 = north, CW), wrapped to (−π, π]."""
    return _wrap(np.pi / 2 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Inverse of :func:`yaw_enu_to_ned`."""
    return _wrap(np.pi / 2 - yaw_ned_rad)


def _wrap(angle_rad: float) -> float:
    a = float(np.arctan2(np.sin(angle_rad), np.cos(angle_rad)))
    return np.pi if a == -np.pi else a


def wxyz_to_xyzw(q_wxyz: ArrayLike) -> Array:
    """Scalar-first (MAVLink, project) -> scalar-last (ROS ``geometry_msgs``)."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.array([q[1], q[2], q[3], q[0]])


def xyzw_to_wxyz(q_xyzw: ArrayLike) -> Array:
    """Scalar-last (ROS) -> scalar-first."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.array([q[3], q[0], q[1], q[2]])
