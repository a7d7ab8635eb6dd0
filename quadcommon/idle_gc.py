"""Garbage collection where a realtime loop puts it (the station's and the emulator's)."""

from __future__ import annotations

import gc

__all__ = ["IdleGc"]


class IdleGc:
    """Garbage collection in the loop's idle time, never between a pose and its setpoint.

    For the realtime loops of the station and the emulator. CPython collects on allocation
    counts, wherever the program is; measured in the station, a full (generation 2)
    collection of a long flight's objects took up to 112 ms, eleven periods, and a
    generation-1 one up to 4 ms. Inside the ``with`` block (a realtime flight) the
    automatic collector is off, the objects of the set-up are frozen out of later
    collections (``gc.freeze``), and :meth:`step`, called after each step's setpoint and
    logging, collects the young generation and every ``gen1_every`` steps generation 1.
    Full collections wait until the flight ends; objects in reference cycles that outlive
    generation 1 are kept until then (the soak benchmark checks that memory stays flat).
    """

    def __init__(self, gen1_every: int = 10) -> None:
        self.gen1_every = gen1_every
        self._steps = 0
        self._was_enabled = False

    def __enter__(self) -> IdleGc:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def step(self) -> None:
        """Call once per control period, after its output is sent."""
        self._steps += 1
        gc.collect(1 if self._steps % self.gen1_every == 0 else 0)

    def __exit__(self, *exc) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
