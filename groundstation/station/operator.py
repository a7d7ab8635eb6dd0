"""The operator that ``demo``, ``fly`` and the station bench stand in for (docs/station.md)."""

from __future__ import annotations

import sys


class BlipResumer:
    """The operator ``demo`` and ``fly`` stand in for: resumes a hold that a mocap *blip* caused.

    The station holds on any pose older than 30 ms and resumes only on a command (the core's
    rule, docs/station.md). On a 2-core machine running the emulator, the station and the
    dashboard, a 30–80 ms gap happens now and then; a person at the dashboard would press
    "start trajectory" again. This does it when the hold began with a stale pose (not an
    operator's "stop"), and mocap came back within ``max_blip_s``; a longer outage still
    waits for an explicit command (or lands). Each resume is said on stderr.
    ``--strict-hold`` turns it off.
    """

    def __init__(self, station, inner=None, max_blip_s: float = 0.25) -> None:
        self.station = station
        self.inner = inner
        self.max_blip_s = max_blip_s
        self.resumed = 0
        self._stale_events = 0
        self._blip_hold_since: float | None = None
        """``_hold_since_s`` of the hold a stale pose began (the one it may resume)."""

    def __call__(self) -> str | None:
        cmd = self.inner() if self.inner is not None else None
        st = self.station
        wd = st.watchdog
        caused_by_staleness = wd.stale_events > self._stale_events
        self._stale_events = wd.stale_events
        if st.phase != "hold":
            self._blip_hold_since = None
            return cmd
        if caused_by_staleness and st._hold_since_s == st._last_t_s:
            self._blip_hold_since = st._hold_since_s  # this hold began with a stale pose
        if cmd is not None or self._blip_hold_since != st._hold_since_s:
            return cmd
        now = st._last_t_s
        fresh = wd.age_s(now) <= wd.stale_after_s
        if fresh and now - st._hold_since_s <= self.max_blip_s:
            self.resumed += 1
            self._blip_hold_since = None
            print(
                f"groundstation: mocap blip ({1e3 * (now - st._hold_since_s):.0f} ms): resuming",
                file=sys.stderr,
            )
            return "resume"
        return None
