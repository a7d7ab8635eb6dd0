"""The emulator's two clocks: realtime and lockstep.

Both measure simulation time ``t_s`` (seconds since the emulator started, advanced only by
plant steps). The clock decides how the loop waits between steps:

* :class:`RealtimeClock`: simulation time follows the wall clock. ``sleep_until(t_s)`` sleeps
  until the wall time ``wall0 + t_s`` (absolute deadlines, so rates do not drift and a late
  step is followed by a shorter wait, not a longer run).
* :class:`LockstepClock`: never waits; the emulator advances one control period only when
  the ground station's setpoint for that period has arrived (see ``firmware_sim.emulator``),
  so a run is deterministic and as fast as the computer allows.
"""

from __future__ import annotations

import time
from typing import Protocol

__all__ = ["CLOCKS", "Clock", "LockstepClock", "RealtimeClock"]


class Clock(Protocol):
    lockstep: bool

    def start(self, t_s: float = 0.0) -> None: ...

    def sleep_until(self, t_s: float) -> float: ...


class RealtimeClock:
    """Simulation time = wall time since :meth:`start` (plus the starting ``t_s``)."""

    lockstep = False

    def __init__(self, monotonic=time.monotonic, sleep=time.sleep) -> None:
        self._monotonic = monotonic
        self._sleep = sleep
        self._wall0: float | None = None
        self.late_s = 0.0
        """The largest lateness seen by :meth:`sleep_until`, s."""

    def start(self, t_s: float = 0.0) -> None:
        self._wall0 = self._monotonic() - t_s

    def sleep_until(self, t_s: float) -> float:
        """Sleep until simulation time ``t_s`` is due on the wall clock; returns how late it was."""
        if self._wall0 is None:
            self.start(t_s)
        delay = self._wall0 + t_s - self._monotonic()
        if delay > 0:
            self._sleep(delay)
            return 0.0
        self.late_s = max(self.late_s, -delay)
        return -delay


class LockstepClock:
    """Never waits: time advances when the loop steps (driven by setpoints)."""

    lockstep = True

    def start(self, t_s: float = 0.0) -> None:
        pass

    def sleep_until(self, t_s: float) -> float:
        return 0.0


#: Registry of clocks by name.
CLOCKS: dict[str, type] = {"realtime": RealtimeClock, "lockstep": LockstepClock}
