"""Mocap staleness, on our own clock (Zenoh's lease takes ~10 s to notice a dead peer).

A pose is *stale* when the newest accepted sample arrived more than ``stale_after_s`` ago
(station clock). The station then commands hover; if mocap has not come back within
``land_after_s`` of going stale it lands (docs/station.md). Separately, a jump of
the sample stamps by more than 1.5 nominal periods is a *sequence gap* (samples lost on the
way), counted but not by itself stale. With the station stepping at least every control
period, staleness is detected within ``stale_after_s`` plus one period: 30 + 10 ms < 50 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MocapWatchdog"]


@dataclass
class MocapWatchdog:
    stale_after_s: float = 0.03
    land_after_s: float = 0.5
    nominal_period_s: float = 0.01

    def __post_init__(self) -> None:
        self.last_arrival_s: float | None = None
        self.last_stamp_s: float | None = None
        self.stale_since_s: float | None = None
        self.gaps = 0
        """Sequence gaps seen (stamp jumps beyond 1.5 periods)."""
        self.stale_events = 0

    def sample(self, arrival_s: float, stamp_s: float) -> None:
        """An accepted pose stamped ``stamp_s`` arrived at ``arrival_s`` (station clock)."""
        if (
            self.last_stamp_s is not None
            and stamp_s - self.last_stamp_s > 1.5 * self.nominal_period_s
        ):
            self.gaps += 1
        self.last_arrival_s, self.last_stamp_s = arrival_s, stamp_s
        self.stale_since_s = None

    def age_s(self, now_s: float) -> float:
        """Time since the newest pose arrived, s (inf before the first)."""
        return float("inf") if self.last_arrival_s is None else now_s - self.last_arrival_s

    def stale(self, now_s: float) -> bool:
        is_stale = self.age_s(now_s) > self.stale_after_s
        if is_stale and self.stale_since_s is None:
            self.stale_since_s = now_s
            self.stale_events += 1
        return is_stale

    def should_land(self, now_s: float) -> bool:
        """Stale for longer than ``land_after_s``."""
        return self.stale(now_s) and now_s - self.stale_since_s >= self.land_after_s
