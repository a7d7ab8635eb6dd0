"""Excitation of the acceleration setpoint for collection flights (docs/learning.md).

A closed-loop flight without excitation sends a setpoint that is almost a deterministic
function of the state: the dependence of the residual on the input cannot be identified
from such data. A collection flight therefore adds a dither ``δ(τ)`` to the controller's
setpoint before the station's magnitude and tilt limits, and the limited sum is what is
sent, recorded and given to L1 as applied.

The dither is an amplitude-modulated pseudo-random binary sequence (APRBS), the usual
excitation for nonlinear identification: on each axis independently, a level drawn
uniformly from ``[−A_i, A_i]`` is held for a duration drawn uniformly from
``[hold_min_s, hold_max_s]``, then the next. The holds set the band (about
``1 / (2 hold_max_s)`` to ``1 / hold_min_s`` Hz); the random levels cover the input range
(a binary PRBS would visit only ``±A``). It is a pure function of the mission time ``τ``
and the seed, zero before the trajectory segment starts (``τ < start_s``), so replay
reproduces it.

Bounds: each amplitude is at most ``MAX_AMPLITUDE_MPS2``, and the worst-case dither alone
(full horizontal amplitude at the lowest vertical one) tilts the thrust by at most
``max_tilt_rad``; the sum with the controller's setpoint still passes through the station's
limits (:mod:`.limits`).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from quadcommon.config import STRICT
from quadcommon.state import GRAVITY_MPS2

__all__ = ["MAX_AMPLITUDE_MPS2", "Excitation", "ExcitationConfig"]

MAX_AMPLITUDE_MPS2 = 2.0
"""Largest dither amplitude per axis, m/s² (a fifth of g)."""

NonNegAmplitude = Annotated[float, Field(ge=0, le=MAX_AMPLITUDE_MPS2)]
PositiveFloat = Annotated[float, Field(gt=0)]


@dataclass(config=STRICT)
class ExcitationConfig:
    """Dither on the acceleration setpoint (``[excitation]`` of a station config)."""

    kind: Literal["none", "aprbs"] = "none"
    """``none``: no dither (every ordinary flight); ``aprbs``: see the module docstring."""
    amplitude_mps2: tuple[NonNegAmplitude, NonNegAmplitude, NonNegAmplitude] = (0.6, 0.6, 1.2)
    """Largest |δ| per world ENU axis (x, y, z), m/s²."""
    hold_min_s: PositiveFloat = 0.05
    """Shortest hold of one level, s."""
    hold_max_s: PositiveFloat = 0.3
    """Longest hold of one level, s."""
    seed: int = 0
    """Seed of the levels and holds."""
    max_tilt_rad: Annotated[float, Field(gt=0, le=math.pi / 4)] = math.radians(15.0)
    """Largest thrust tilt the dither alone may cause, rad (checked against the amplitudes)."""

    @model_validator(mode="after")
    def _check(self) -> ExcitationConfig:
        if self.hold_max_s < self.hold_min_s:
            raise ValueError(f"hold_max_s {self.hold_max_s} < hold_min_s {self.hold_min_s}")
        ax, ay, az = self.amplitude_mps2
        tilt = math.atan2(math.hypot(ax, ay), GRAVITY_MPS2 - az)
        if tilt > self.max_tilt_rad:
            raise ValueError(
                f"amplitudes {self.amplitude_mps2} tilt the thrust by up to "
                f"{math.degrees(tilt):.1f} deg, above max_tilt_rad "
                f"({math.degrees(self.max_tilt_rad):.1f} deg)"
            )
        return self


class Excitation:
    """The dither ``δ(τ)`` (3, world ENU, m/s²) of ``config`` from ``start_s`` to ``end_s``."""

    def __init__(self, config: ExcitationConfig, start_s: float, end_s: float) -> None:
        self.config = config
        self.start_s = float(start_s)
        self.end_s = float(end_s)
        self._switch_s: list[np.ndarray] = []
        self._level: list[np.ndarray] = []
        if config.kind == "none":
            return
        rng = np.random.default_rng(config.seed)
        span = max(self.end_s - self.start_s, 0.0)
        n = math.ceil(span / config.hold_min_s) + 1  # enough holds to cover the span
        for amplitude in config.amplitude_mps2:
            holds = rng.uniform(config.hold_min_s, config.hold_max_s, n)
            self._switch_s.append(self.start_s + np.concatenate([[0.0], np.cumsum(holds)]))
            self._level.append(rng.uniform(-amplitude, amplitude, n + 1))

    @property
    def active(self) -> bool:
        return self.config.kind != "none"

    def __call__(self, tau_s: float) -> np.ndarray:
        """δ at mission time ``tau_s`` (zero outside ``[start_s, end_s)`` and for ``none``)."""
        out = np.zeros(3)
        if not self.active or not self.start_s <= tau_s < self.end_s:
            return out
        for i in range(3):
            k = int(np.searchsorted(self._switch_s[i], tau_s, side="right")) - 1
            out[i] = self._level[i][k]
        return out
