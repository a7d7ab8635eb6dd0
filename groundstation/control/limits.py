"""Limits on the acceleration setpoint: magnitude and tilt (docs/station.md).

The vehicle's thrust direction for a kinematic acceleration setpoint ``a`` (gravity
excluded) is ``a + g e3``; its tilt from vertical is ``atan(‖a_xy‖ / (a_z + g))``.
:func:`limit_acceleration` returns the setpoint closest in spirit to ``a`` that respects:

1. a floor on the vertical thrust component, ``a_z + g ≥ min_vertical_mps2`` (never ask
   for thrust pointing down: the rotors can't deliver it);
2. the tilt limit: the horizontal part is scaled down to ``‖a_xy‖ ≤ tan(tilt) (a_z + g)``;
3. the magnitude limit ``‖a‖ ≤ a_max``, by radial scaling.

Every step only shrinks components, so the result of a finite input is finite. A
non-finite input is refused (callers turn it into the fallback ladder's hover).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["limit_acceleration", "tilt_rad"]


def tilt_rad(accel_mps2: ArrayLike, gravity_mps2: float) -> float:
    """Tilt of the thrust direction ``a + g e3`` from vertical, rad."""
    a = np.asarray(accel_mps2, dtype=float)
    return math.atan2(math.hypot(a[0], a[1]), a[2] + gravity_mps2)


def limit_acceleration(
    accel_mps2: ArrayLike,
    accel_max_mps2: float,
    tilt_max_rad: float,
    gravity_mps2: float,
    min_vertical_mps2: float = 0.5,
) -> np.ndarray:
    """The acceleration setpoint within the magnitude and tilt limits (module docstring)."""
    a = np.array(accel_mps2, dtype=float).reshape(3)
    if not np.isfinite(a).all():
        raise ValueError(f"acceleration setpoint is not finite: {a}")
    a[2] = max(a[2], min_vertical_mps2 - gravity_mps2)
    horizontal_max = math.tan(tilt_max_rad) * (a[2] + gravity_mps2)
    h = math.hypot(a[0], a[1])
    if h > horizontal_max:
        a[:2] *= horizontal_max / h
    norm = float(np.linalg.norm(a))
    if norm > accel_max_mps2:
        a *= accel_max_mps2 / norm
    return a
