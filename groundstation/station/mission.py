"""The reference a ground-station flight follows: take off, settle, then the trajectory.

Mission time ``τ`` starts at 0 when tracking starts and runs only while the station tracks
(it stops while the station holds, so that a resumed mission continues where it paused
instead of jumping ahead). Segments:

1. ``0 ≤ τ < takeoff_s``: a quintic (minimum-jerk) climb from the start position ``p0``
   (the first mocap pose) to the trajectory's start point ``p_traj(0)``: position, velocity
   and acceleration continuous, velocity and acceleration zero at both ends;
2. ``takeoff_s ≤ τ < takeoff_s + settle_s``: hover at ``p_traj(0)``;
3. after that: the trajectory at ``τ − takeoff_s − settle_s`` (it starts in hover at its
   start point with a smooth speed ramp, see :mod:`groundstation.reference`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from groundstation.reference import Trajectory, sample_flat

__all__ = ["Mission", "min_jerk"]


def min_jerk(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(σ, σ', σ'')`` of ``σ(s) = 10s³ − 15s⁴ + 6s⁵`` on [0, 1], clamped outside."""
    s = np.clip(s, 0.0, 1.0)
    return (
        s**3 * (10 - 15 * s + 6 * s**2),
        30 * s**2 * (1 - s) ** 2,
        60 * s * (1 - s) * (1 - 2 * s),
    )


@dataclass(frozen=True)
class Mission:
    """Take-off from ``start_m`` (world ENU, m) to ``trajectory``'s start, settle, then fly it."""

    trajectory: Trajectory
    start_m: tuple[float, float, float]
    takeoff_s: float = 3.0
    settle_s: float = 1.0
    duration_s: float = 25.0
    """Length of the trajectory segment, s (the flight is ``takeoff_s + settle_s`` longer)."""

    def __post_init__(self) -> None:
        for name in ("takeoff_s", "settle_s", "duration_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"Mission.{name} must be finite and ≥ 0, got {value}")
        if not np.isfinite(self.start_m).all():
            raise ValueError(f"Mission.start_m must be finite, got {self.start_m}")

    @property
    def track_start_s(self) -> float:
        """Mission time at which the trajectory segment starts, s."""
        return self.takeoff_s + self.settle_s

    @property
    def end_s(self) -> float:
        """Mission time at which the flight ends, s."""
        return self.track_start_s + self.duration_s

    def sample(self, tau_s: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(p (K,3) m, v (K,3) m/s, a (K,3) m/s²)`` at mission times ``tau_s`` (K,)."""
        tau = np.atleast_1d(np.asarray(tau_s, dtype=float))
        p0 = np.asarray(self.start_m, dtype=float)
        flat = sample_flat(self.trajectory, np.maximum(tau - self.track_start_s, 0.0))
        p, v, a = flat.position_m.copy(), flat.velocity_mps.copy(), flat.acceleration_mps2.copy()
        climb = tau < self.takeoff_s
        if np.any(climb):
            goal = sample_flat(self.trajectory, np.zeros(1)).position_m[0]
            if self.takeoff_s > 0:
                s, ds, dds = min_jerk(tau[climb] / self.takeoff_s)
                delta = goal - p0
                p[climb] = p0 + s[:, None] * delta
                v[climb] = (ds / self.takeoff_s)[:, None] * delta
                a[climb] = (dds / self.takeoff_s**2)[:, None] * delta
        return p, v, a


class MissionTable:
    """:meth:`Mission.sample` tabulated on a grid of ``step_s`` (the control period).

    The MPC asks for the reference at ``τ + k dt`` every step; with ``τ`` and ``dt`` whole
    multiples of the period those instants are grid points, so a lookup replaces evaluating
    the trajectory 21 times a step (a third of a millisecond). Off-grid or out-of-range
    instants are evaluated directly.

    The table is built in chunks of ``chunk_rows`` rows when a step first needs them, and a
    chunk more than one chunk behind or ahead of the rows asked for is dropped. Tabulating a
    600 s mission at once took 14-20 ms in the step of the first pose, a deadline miss;
    a chunk of 512 rows takes about 0.15 ms, and the station's ``prepare`` (after the
    setpoint is sent) is where a new one is usually built. Memory stays a few chunks
    whatever the mission's length. The rows are bit for bit those of tabulating the whole
    mission at once: ``Mission.sample`` is elementwise and row ``k`` is always sampled at
    ``step_s * k`` (a test checks).
    """

    def __init__(
        self, mission: Mission, step_s: float, margin_s: float = 2.0, chunk_rows: int = 512
    ) -> None:
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be at least 1, got {chunk_rows}")
        self.mission = mission
        self.step_s = step_s
        self.chunk_rows = chunk_rows
        self.n_rows = int(np.ceil((mission.end_s + margin_s) / step_s)) + 1
        self._chunks: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _chunk(self, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = self._chunks.get(c)
        if rows is None:
            k0 = c * self.chunk_rows
            k1 = min(k0 + self.chunk_rows, self.n_rows)
            rows = self._chunks[c] = self.mission.sample(self.step_s * np.arange(k0, k1))
        return rows

    def sample(self, tau_s: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tau = np.atleast_1d(np.asarray(tau_s, dtype=float))
        idx = tau / self.step_s
        k = np.rint(idx).astype(int)
        if not (np.all(np.abs(idx - k) < 1e-6) and k.min() >= 0 and k.max() < self.n_rows):
            return self.mission.sample(tau)
        c0, c1 = int(k.min()) // self.chunk_rows, int(k.max()) // self.chunk_rows
        for c in [c for c in self._chunks if c < c0 - 1 or c > c1 + 1]:
            del self._chunks[c]
        parts = [self._chunk(c) for c in range(c0, c1 + 1)]
        j = k - c0 * self.chunk_rows
        if len(parts) == 1:
            p, v, a = parts[0]
        else:
            p, v, a = (np.concatenate([part[i] for part in parts]) for i in range(3))
        return p[j], v[j], a[j]

    @property
    def chunks_held(self) -> int:
        """How many chunks are in memory now."""
        return len(self._chunks)
