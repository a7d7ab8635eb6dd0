"""IdleGc: the realtime loops' garbage collection happens where they put it, and only there."""

from __future__ import annotations

import gc

from quadcommon.idle_gc import IdleGc


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_inside_no_automatic_collection_and_step_collects_cycles():
    assert gc.isenabled()
    runs: list[int] = []

    def count(phase, info):
        if phase == "start":
            runs.append(info["generation"])

    gc.callbacks.append(count)
    try:
        with IdleGc(gen1_every=3) as idle:
            assert not gc.isenabled()
            runs.clear()
            for _ in range(20_000):  # far above the generation-0 threshold
                _Cycle()
            assert runs == [], "the collector ran on its own inside the block"
            before = len(gc.garbage)
            idle.step()
            idle.step()
            idle.step()
            assert runs == [0, 0, 1]
            assert len(gc.garbage) == before
            # The young cycles were freed by step(): none is left to find.
            assert gc.collect() == 0
        assert gc.isenabled()
        assert gc.get_freeze_count() == 0
    finally:
        gc.callbacks.remove(count)
