"""Bounded, columnar history of dashboard frames (pure NumPy, no threads or I/O).

:class:`FrameHistory` is a ring buffer of fixed capacity holding the plotted fields of each
:class:`~groundstation.dashboard.frame.DashboardFrame` as NumPy columns, so that drawing a
plot is a slice, not a walk over thousands of Python objects. :meth:`FrameHistory.window`
returns a time window, oldest first, as a :class:`HistoryWindow`.

Not thread-safe: the dashboard's render thread owns it (the control loop never touches it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.dashboard.frame import DashboardFrame

__all__ = ["MAX_SIGMA_ENTRIES", "FrameHistory", "HistoryWindow", "decimation_indices"]

MAX_SIGMA_ENTRIES = 8
"""Most distinct ``sigma_hat`` names kept: a name per frame would otherwise grow forever."""

_SCALARS = ("t_s", "solve_time_s", "loop_latency_s", "mocap_rate_hz")
_VECTORS = ("p_m", "p_ref_m", "v_mps", "u_l1_mps2", "accel_cmd_mps2")


@dataclass(frozen=True)
class HistoryWindow:
    """Frames in a time window, oldest first; row ``i`` of every array is one frame."""

    t_s: np.ndarray
    """(n,) station time, s."""
    p_m: np.ndarray
    """(n, 3) position, m, world ENU."""
    p_ref_m: np.ndarray
    """(n, 3) reference position, m, world ENU."""
    v_mps: np.ndarray
    """(n, 3) velocity, m/s, world ENU."""
    u_l1_mps2: np.ndarray
    """(n, 3) u_L1, m/s², world."""
    accel_cmd_mps2: np.ndarray
    """(n, 3) commanded acceleration, m/s², world ENU, gravity excluded."""
    solve_time_s: np.ndarray
    """(n,) MPC solve time, s (NaN where unknown)."""
    loop_latency_s: np.ndarray
    """(n,) loop latency, s (NaN where unknown)."""
    mocap_rate_hz: np.ndarray
    """(n,) mocap rate, Hz (NaN where unknown)."""
    sigma_hat: Mapping[str, np.ndarray]
    """Name → (n, k) estimate, in the order first seen; NaN rows where a frame lacked it."""

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def take(self, idx: np.ndarray) -> HistoryWindow:
        """The rows ``idx`` (e.g. :func:`decimation_indices`) of every array."""
        cols = {name: getattr(self, name)[idx] for name in (*_SCALARS, *_VECTORS)}
        sigma = {name: arr[idx] for name, arr in self.sigma_hat.items()}
        return HistoryWindow(**cols, sigma_hat=sigma)


def decimation_indices(n: int, max_points: int) -> np.ndarray:
    """At most ``max_points`` evenly strided indices into ``range(n)``, always including the
    newest (``n − 1``), so a decimated live plot still ends at the latest sample."""
    if max_points < 2:
        raise ValueError(f"max_points must be at least 2, got {max_points}")
    if n <= max_points:
        return np.arange(n)
    stride = math.ceil(n / max_points)
    return np.arange(n - 1, -1, -stride)[::-1]


class FrameHistory:
    """Ring buffer of the last ``capacity`` frames' plotted fields (module docstring).

    A frame older than the newest one (station time jumped back, e.g. a new flight) clears
    the history first, so every window stays sorted by time.
    """

    def __init__(self, capacity: int) -> None:
        if int(capacity) != capacity or capacity < 2:
            raise ValueError(f"capacity must be an integer ≥ 2, got {capacity}")
        self.capacity = int(capacity)
        self._cols: dict[str, np.ndarray] = {
            name: np.full(self.capacity, np.nan) for name in _SCALARS
        }
        self._cols |= {name: np.full((self.capacity, 3), np.nan) for name in _VECTORS}
        self._sigma: dict[str, np.ndarray] = {}
        self._next = 0
        self._count = 0
        self.latest: DashboardFrame | None = None
        """The newest frame appended (the scene and the status text draw from it)."""

    @classmethod
    def from_frames(cls, frames: Sequence[DashboardFrame]) -> FrameHistory:
        """A history holding exactly ``frames``; they must be sorted by ``t_s``."""
        if len(frames) == 0:
            raise ValueError("no frames given")
        t = np.array([f.t_s for f in frames])
        if np.any(np.diff(t) < 0):
            k = int(np.argmax(np.diff(t) < 0))
            raise ValueError(
                f"frames must be sorted by t_s: frame {k + 1} (t = {t[k + 1]} s) comes after "
                f"frame {k} (t = {t[k]} s)"
            )
        hist = cls(max(2, len(frames)))
        for f in frames:
            hist.append(f)
        return hist

    def __len__(self) -> int:
        return self._count

    def clear(self) -> None:
        self._next = 0
        self._count = 0
        self._sigma.clear()
        self.latest = None

    def append(self, frame: DashboardFrame) -> None:
        """Store one frame, dropping the oldest when full. A ``sigma_hat`` entry whose length
        differs from earlier frames', or a ninth distinct name, raises ``ValueError`` before
        anything is stored."""
        if self.latest is not None and frame.t_s < self.latest.t_s:
            self.clear()
        for name, vec in frame.sigma_hat.items():
            col = self._sigma.get(name)
            if col is not None and col.shape[1] != vec.shape[0]:
                raise ValueError(
                    f"sigma_hat[{name!r}] has {vec.shape[0]} components, earlier frames had "
                    f"{col.shape[1]}"
                )
        new = [name for name in frame.sigma_hat if name not in self._sigma]
        if len(self._sigma) + len(new) > MAX_SIGMA_ENTRIES:
            raise ValueError(
                f"more than {MAX_SIGMA_ENTRIES} distinct sigma_hat names: {[*self._sigma, *new]}"
            )
        for name in new:
            self._sigma[name] = np.full((self.capacity, frame.sigma_hat[name].shape[0]), np.nan)
        i = self._next
        for name in _SCALARS:
            self._cols[name][i] = getattr(frame, name)
        for name in _VECTORS:
            self._cols[name][i] = getattr(frame, name)
        for name, col in self._sigma.items():
            vec = frame.sigma_hat.get(name)
            col[i] = np.nan if vec is None else vec
        self._next = (i + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)
        self.latest = frame

    def _order(self) -> np.ndarray:
        start = (self._next - self._count) % self.capacity
        return (start + np.arange(self._count)) % self.capacity

    def window(self, t_end_s: float | None = None, span_s: float = math.inf) -> HistoryWindow:
        """Frames with ``t_end_s − span_s ≤ t_s ≤ t_end_s`` (``t_end_s`` None: the newest)."""
        order = self._order()
        t = self._cols["t_s"][order]
        if t_end_s is None:
            t_end_s = float(t[-1]) if len(t) else 0.0
        lo = int(np.searchsorted(t, t_end_s - span_s, side="left"))
        hi = int(np.searchsorted(t, t_end_s, side="right"))
        rows = order[lo:hi]
        cols = {name: self._cols[name][rows] for name in (*_SCALARS, *_VECTORS)}
        sigma = {name: col[rows] for name, col in self._sigma.items()}
        return HistoryWindow(**cols, sigma_hat=sigma)

    def times_s(self) -> np.ndarray:
        """Every stored ``t_s``, oldest first."""
        return self._cols["t_s"][self._order()]
