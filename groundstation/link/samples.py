"""What the link delivers to the station: timestamped mocap poses and IMU readings, in the
project's frames (world ENU, body FLU, scalar-first quaternions)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ImuSample", "PoseSample"]


@dataclass(frozen=True)
class PoseSample:
    """A validated mocap pose (world ENU, body → world quaternion)."""

    stamp_s: float
    """The sample's own time stamp (mocap clock = simulation clock in SITL), s."""
    p_m: np.ndarray
    q_wxyz: np.ndarray


@dataclass(frozen=True)
class ImuSample:
    """A HIGHRES_IMU reading converted to FLU."""

    stamp_s: float
    """Station-clock time it arrived, s."""
    specific_force_body_mps2: np.ndarray
    gyro_body_radps: np.ndarray
