"""Replay a recorded station run: re-feed its inputs to a fresh core, compare the setpoints.

The core is rebuilt from the run directory alone: the station config in the manifest and
the KNODE model copied beside the logs. The MPC gets a frozen wall clock, so no overrun
can fire in replay (an overrun in the recorded run, a wall-clock event, therefore shows as
a divergence at that step). A run whose online learner trained in a background thread
(realtime ``knode_mpc_online``) is not deterministic and is refused by ``--check``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation.station.config import station_config_from_dict
from groundstation.station.core import StationCore, StepRecord, build_station_core
from groundstation.station.recording import INPUTS_TOPIC, MODEL_FILE, STEP_TOPIC, inputs_from_json

__all__ = ["Divergence", "ReplayError", "ReplayResult", "load_replay", "replay_run"]


class ReplayError(ValueError):
    """The run directory cannot be replayed (and why)."""


@dataclass(frozen=True)
class Divergence:
    step: int
    t_s: float
    recorded: np.ndarray | None
    replayed: np.ndarray | None
    max_abs_diff: float

    def text(self) -> str:
        return (
            f"step {self.step} (t = {self.t_s:.6f} s): recorded setpoint {self.recorded}, "
            f"replayed {self.replayed} (max |diff| {self.max_abs_diff:.3e})"
        )


@dataclass
class ReplayResult:
    steps: int
    divergences: list[Divergence] = field(default_factory=list)
    records: list[StepRecord] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def first(self) -> Divergence | None:
        return self.divergences[0] if self.divergences else None


def load_replay(run_dir: str | Path):
    """(station config, core, [(inputs, recorded step dict)], reader) of a run directory."""
    from groundstation.logbook.run import open_run

    reader = open_run(run_dir)
    extra = reader.manifest.get("extra") or {}
    if "station_config" not in extra:
        raise ReplayError(f"{run_dir}: not a station run (no station_config in the manifest)")
    try:
        config = station_config_from_dict(extra["station_config"])
    except (TypeError, ValueError) as e:
        raise ReplayError(f"{run_dir}: the manifest's station_config is not valid: {e}") from None
    model = Path(run_dir) / MODEL_FILE
    if model.is_file():
        config = dataclasses.replace(config, knode_model=str(model))
    inputs = reader.records.get(INPUTS_TOPIC, [])
    steps = reader.records.get(STEP_TOPIC, [])
    n = min(len(inputs), len(steps))
    pairs = [(inputs_from_json(inputs[i].data), steps[i].data) for i in range(n)]
    return config, extra, pairs, reader


def _setpoint(value) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=float)


def replay_run(
    run_dir: str | Path, *, check: bool = False, tolerance: float = 1e-9, on_step=None
) -> ReplayResult:
    """Re-run the core on the recorded inputs; with ``check``, compare every setpoint."""
    config, extra, pairs, reader = load_replay(run_dir)
    online = False
    from groundstation.control.controllers import load_controller_config

    online = load_controller_config(config.controller).model == "online"
    if check and online and not extra.get("online_synchronous", False):
        raise ReplayError(
            f"{run_dir}: the online learner trained in a background thread during this run, "
            "so its weights depended on thread timing; it cannot be replayed bit for bit"
        )
    core: StationCore = build_station_core(config, online_synchronous=True, mpc_clock=lambda: 0.0)
    result = ReplayResult(steps=len(pairs), problems=list(reader.problems))
    try:
        for k, (inp, recorded) in enumerate(pairs):
            rec = core.step(inp)
            result.records.append(rec)
            if on_step is not None:
                on_step(inp, rec)
            if not check:
                continue
            a, b = _setpoint(recorded.get("setpoint_mps2")), rec.setpoint_mps2
            if (a is None) != (b is None):
                result.divergences.append(Divergence(k, inp.t_s, a, b, math.inf))
            elif a is not None:
                diff = float(np.max(np.abs(a - b))) if np.isfinite(b).all() else math.inf
                if not diff <= tolerance:
                    result.divergences.append(Divergence(k, inp.t_s, a, b, diff))
    finally:
        core.controller.close()
    return result
