"""Viser web dashboard (docs/station.md): live state, σ̂ and loop health in the browser, and replay.

Interface: the station builds a :class:`DashboardFrame` per control step and calls
``Dashboard.push(frame)`` (O(1), never blocks); a render thread draws the newest state at
≥ 10 Hz. Buttons call ``on_command(name, arg)`` with a name from :data:`COMMANDS`.
``show_replay(frames)`` shows a recording with a time slider and play/pause.

* ``frame``: :class:`DashboardFrame` and :data:`COMMANDS` (pure data).
* ``history``: the bounded columnar history (pure NumPy).
* ``panels``: plot specs and data, status text, scene geometry (pure).
* ``server``: :class:`Dashboard`, the viser server and its threads (the I/O edge).
"""

from groundstation.dashboard.frame import COMMANDS, DashboardFrame
from groundstation.dashboard.history import FrameHistory, HistoryWindow
from groundstation.dashboard.server import CommandResult, Dashboard, DashboardStats

__all__ = [
    "COMMANDS",
    "CommandResult",
    "Dashboard",
    "DashboardFrame",
    "DashboardStats",
    "FrameHistory",
    "HistoryWindow",
]
