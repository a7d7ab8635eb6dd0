"""Suite-wide settings: Hypothesis is derandomised, so a property test that fails once fails
again on the next run and on another machine (docs/testing.md)."""

from __future__ import annotations

from hypothesis import settings

# derandomize: examples come from a fixed seed per test (its name), not from the clock.
# deadline=None: a per-example time limit would fail on a loaded machine, not on a bug.
settings.register_profile("repeatable", derandomize=True, deadline=None, print_blob=True)
settings.load_profile("repeatable")
