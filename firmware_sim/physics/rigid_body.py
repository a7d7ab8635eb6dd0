"""The true rigid-body quadrotor: the paper's eq. (1)-(2) plus an external wrench.

With ``x = [p, v, q_wxyz, ω_body]`` and ``u = [η, τx, τy, τz]`` (``quadcommon.state``)::

    ṗ = v
    m v̇ = −m g e3 + R(q) e3 η + F_world          eq. (1), plus the external force
    q̇ = ½ Ω(ω) q                                 eq. (1)-(2)
    J ω̇ = τ + M_body − ω × J ω                   eq. (1), plus the external moment

``J`` is the full symmetric 3x3 inertia about the centre of mass in the body frame (the
nominal model in ``groundstation.models.nominal`` keeps only its diagonal). The external
force is in the world frame (ENU) and acts at the centre of mass; the external moment is in
the body frame (FLU).

Two implementations of the same equations live here:

- :func:`rigid_body_xdot`: plain NumPy, written with ``quat_to_rotmat`` / ``omega_matrix``
  so it reads like the paper; the reference that tests compare against.
- :class:`RigidBody`: the same equations in plain-float arithmetic with ``J⁻¹`` precomputed,
  for the plant's inner loop (on 13-element vectors Python floats beat NumPy's per-call
  overhead several times over; see ``groundstation/bench/plant.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from quadcommon.rotation import omega_matrix, quat_to_rotmat
from quadcommon.state import GRAVITY_MPS2, INPUT_DIM, STATE_DIM

__all__ = ["RigidBody", "check_inertia", "rigid_body_xdot"]


def check_inertia(inertia_kgm2: ArrayLike) -> np.ndarray:
    """Return ``inertia_kgm2`` as a (3, 3) float array; raise ``ValueError`` unless it is a
    finite, symmetric, positive-definite matrix."""
    J = np.asarray(inertia_kgm2, dtype=float)
    if J.shape != (3, 3):
        raise ValueError(f"inertia_kgm2 must be a 3x3 matrix, got shape {J.shape}")
    if not np.all(np.isfinite(J)):
        raise ValueError("inertia_kgm2 must be finite")
    if not np.allclose(J, J.T, rtol=0.0, atol=1e-12 * max(np.abs(J).max(), 1e-300)):
        raise ValueError("inertia_kgm2 must be symmetric")
    if np.linalg.eigvalsh(J).min() <= 0.0:
        raise ValueError("inertia_kgm2 must be positive definite")
    return J


def _check_mass(mass_kg: float) -> float:
    mass_kg = float(mass_kg)
    if not (np.isfinite(mass_kg) and mass_kg > 0.0):
        raise ValueError(f"mass_kg must be a positive finite number, got {mass_kg}")
    return mass_kg


def rigid_body_xdot(
    x: ArrayLike,
    u: ArrayLike,
    mass_kg: float,
    inertia_kgm2: ArrayLike,
    force_world_N: ArrayLike | None = None,
    moment_body_Nm: ArrayLike | None = None,
    gravity_mps2: float = GRAVITY_MPS2,
) -> np.ndarray:
    """ẋ of eq. (1) with an external wrench and a full 3x3 inertia (NumPy reference).

    Parameters
    ----------
    x : (13,) state ``[p m, v m/s (world ENU), q_wxyz (body->world), ω rad/s (body FLU)]``.
    u : (4,) input ``[η N along body z, τ N·m body]``.
    mass_kg : true mass, kg.
    inertia_kgm2 : (3, 3) inertia about the centre of mass, body frame, kg·m².
    force_world_N : (3,) external force at the centre of mass, world frame, N (default 0).
    moment_body_Nm : (3,) external moment, body frame, N·m (default 0).
    gravity_mps2 : magnitude of gravity along −z world, m/s².
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.shape != (STATE_DIM,) or u.shape != (INPUT_DIM,):
        raise ValueError(f"x must have shape (13,) and u (4,), got {x.shape} and {u.shape}")
    m = _check_mass(mass_kg)
    J = check_inertia(inertia_kgm2)
    F = np.zeros(3) if force_world_N is None else np.asarray(force_world_N, dtype=float)
    M = np.zeros(3) if moment_body_Nm is None else np.asarray(moment_body_Nm, dtype=float)
    v, q, w = x[3:6], x[6:10], x[10:13]
    R = quat_to_rotmat(q)
    e3 = np.array([0.0, 0.0, 1.0])
    vdot = -gravity_mps2 * e3 + (R @ e3 * u[0] + F) / m
    qdot = 0.5 * omega_matrix(w) @ q  # eq. (2)
    wdot = np.linalg.solve(J, u[1:4] + M - np.cross(w, J @ w))
    return np.concatenate([v, vdot, qdot, wdot])


class RigidBody:
    """Eq. (1) in plain floats, for the plant's inner loop; same maths as
    :func:`rigid_body_xdot`.

    Parameters
    ----------
    mass_kg : true mass, kg.
    inertia_kgm2 : (3, 3) symmetric positive-definite inertia, body frame, kg·m².
    gravity_mps2 : magnitude of gravity along −z world, m/s².
    """

    __slots__ = ("_J", "_Jinv", "gravity_mps2", "inertia_kgm2", "mass_kg")

    def __init__(
        self, mass_kg: float, inertia_kgm2: ArrayLike, gravity_mps2: float = GRAVITY_MPS2
    ) -> None:
        self.mass_kg = _check_mass(mass_kg)
        J = check_inertia(inertia_kgm2)
        self.inertia_kgm2 = J.copy()
        self.gravity_mps2 = float(gravity_mps2)
        self._J = tuple(float(a) for a in J.ravel())
        self._Jinv = tuple(float(a) for a in np.linalg.inv(J).ravel())

    def xdot(
        self,
        s: Sequence[float],
        eta_N: float,
        tau_x: float,
        tau_y: float,
        tau_z: float,
        f_x: float = 0.0,
        f_y: float = 0.0,
        f_z: float = 0.0,
        m_x: float = 0.0,
        m_y: float = 0.0,
        m_z: float = 0.0,
    ) -> list[float]:
        """ẋ as a list of 13 floats; ``s`` holds at least the 13 state numbers (floats).

        ``f_*`` is the external force (world, N), ``m_*`` the external moment (body, N·m).
        """
        vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = s[3:13]
        inv_m = 1.0 / self.mass_kg
        # R(q) e3, the body z axis in the world frame (third column of quat_to_rotmat).
        a = eta_N * inv_m
        ax = a * 2.0 * (qx * qz + qw * qy) + f_x * inv_m
        ay = a * 2.0 * (qy * qz - qw * qx) + f_y * inv_m
        az = a * (1.0 - 2.0 * (qx * qx + qy * qy)) + f_z * inv_m - self.gravity_mps2
        j00, j01, j02, j10, j11, j12, j20, j21, j22 = self._J
        hx = j00 * wx + j01 * wy + j02 * wz  # J ω, body angular momentum
        hy = j10 * wx + j11 * wy + j12 * wz
        hz = j20 * wx + j21 * wy + j22 * wz
        bx = tau_x + m_x - (wy * hz - wz * hy)  # τ + M − ω × J ω
        by = tau_y + m_y - (wz * hx - wx * hz)
        bz = tau_z + m_z - (wx * hy - wy * hx)
        i00, i01, i02, i10, i11, i12, i20, i21, i22 = self._Jinv
        return [
            vx,
            vy,
            vz,
            ax,
            ay,
            az,
            # q̇ = ½ Ω(ω) q, eq. (2), row by row
            0.5 * (-wx * qx - wy * qy - wz * qz),
            0.5 * (wx * qw + wz * qy - wy * qz),
            0.5 * (wy * qw - wz * qx + wx * qz),
            0.5 * (wz * qw + wy * qx - wx * qy),
            i00 * bx + i01 * by + i02 * bz,
            i10 * bx + i11 * by + i12 * bz,
            i20 * bx + i21 * by + i22 * bz,
        ]

    def __call__(
        self,
        x: ArrayLike,
        u: ArrayLike,
        force_world_N: ArrayLike | None = None,
        moment_body_Nm: ArrayLike | None = None,
    ) -> np.ndarray:
        """ẋ as a (13,) array, with the signature of :func:`rigid_body_xdot`."""
        f = (0.0, 0.0, 0.0) if force_world_N is None else np.asarray(force_world_N, float)
        mo = (0.0, 0.0, 0.0) if moment_body_Nm is None else np.asarray(moment_body_Nm, float)
        s = np.asarray(x, dtype=float).tolist()
        e, tx, ty, tz = np.asarray(u, dtype=float).tolist()
        return np.array(self.xdot(s, e, tx, ty, tz, *map(float, f), *map(float, mo)))
