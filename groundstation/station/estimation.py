"""Velocity from motion capture: a complementary filter (paper Sec. IV-B).

The paper estimates "linear velocities from the Vicon measurements through a combination of
high and low pass filters". The filter here is the standard complementary one: the
finite-difference velocity of the mocap positions (noisy at high frequency, right at low
frequency) through a first-order low-pass, plus the integrated world acceleration (smooth,
but drifting) through the complementary high-pass, both with time constant ``tau_s``::

    v⁻  = v̂(k−1) + a_w(k−1) Δt                         prediction from the acceleration
    v_d = (p(k) − p(k−1)) / Δt                          finite difference
    v̂(k) = α v⁻ + (1 − α) v_d,   α = τ / (τ + Δt)

so that ``v̂ = LP(v_d) + HP(∫ a_w)`` with the same corner ``1/τ``. ``a_w`` is the vehicle's
world acceleration: from the IMU's specific force rotated into the world with the mocap
attitude, ``a_w = R f_b − g e3`` (ENU, z up), or, when no IMU sample is available, the
commanded acceleration setpoint (what the on-board controller is tracking). ``Δt`` is the
difference of the mocap stamps, so jitter and dropped samples are handled; a gap longer
than ``max_gap_s`` restarts the filter at ``v_d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadcommon.rotation import quat_to_rotmat
from quadcommon.state import GRAVITY_MPS2

__all__ = ["VelocityEstimator", "world_acceleration"]


def world_acceleration(
    specific_force_body_mps2: np.ndarray, q_wxyz: np.ndarray, gravity_mps2: float = GRAVITY_MPS2
) -> np.ndarray:
    """Kinematic world acceleration (ENU) from an accelerometer's specific force (body FLU)."""
    a = quat_to_rotmat(q_wxyz) @ np.asarray(specific_force_body_mps2, float)
    a[2] -= gravity_mps2
    return a


@dataclass
class VelocityEstimator:
    """Complementary velocity filter on mocap positions (module docstring)."""

    tau_s: float = 0.05
    """Crossover time constant, s (corner 1/τ rad/s)."""
    max_gap_s: float = 0.1
    """A longer gap between mocap stamps restarts the filter, s."""

    def __post_init__(self) -> None:
        if not (self.tau_s >= 0 and np.isfinite(self.tau_s)):
            raise ValueError(f"tau_s must be finite and ≥ 0, got {self.tau_s}")
        self.reset()

    def reset(self) -> None:
        self._stamp_s: float | None = None
        self._p: np.ndarray | None = None
        self._v = np.zeros(3)

    @property
    def velocity_mps(self) -> np.ndarray:
        return self._v.copy()

    def update(self, stamp_s: float, p_m: np.ndarray, accel_world_mps2: np.ndarray) -> np.ndarray:
        """Add the pose at ``stamp_s``; ``accel_world_mps2`` is the world acceleration over
        the interval that ends here. Returns v̂ (3, world ENU, m/s)."""
        p = np.asarray(p_m, dtype=float)
        if self._stamp_s is None:
            self._stamp_s, self._p = stamp_s, p.copy()
            return self._v.copy()
        dt = stamp_s - self._stamp_s
        if dt <= 0:
            raise ValueError(f"mocap stamps must increase: {stamp_s} after {self._stamp_s}")
        v_diff = (p - self._p) / dt
        if dt > self.max_gap_s:
            self._v = v_diff
        else:
            alpha = self.tau_s / (self.tau_s + dt)
            v_pred = self._v + np.asarray(accel_world_mps2, dtype=float) * dt
            self._v = alpha * v_pred + (1.0 - alpha) * v_diff
        self._stamp_s, self._p = stamp_s, p.copy()
        return self._v.copy()
