"""Fixed-step explicit Runge–Kutta integrators.

:func:`dopri5_step` is the 5th-order solution of the Dormand–Prince pair (the "RK45" the
paper uses for its plant at 2 ms and for the L1 state predictor), taken at a fixed step with
no error control, since a real-time loop needs a fixed cost per step.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["dopri5_step", "rk4_step"]

# Dormand & Prince (1980) tableau; the 5th-order weights B equal the last row of A (FSAL).
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
)
_B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)

Derivative = Callable[[float, np.ndarray], np.ndarray]


def dopri5_step(f: Derivative, t: float, y: np.ndarray, h: float) -> np.ndarray:
    """Advance ``y' = f(t, y)`` by one step ``h`` with the 5th-order Dormand–Prince solution."""
    k: list[np.ndarray] = []
    for c, a in zip(_C, _A, strict=True):
        yi = y
        for aij, kj in zip(a, k, strict=False):
            if aij != 0.0:
                yi = yi + (h * aij) * kj
        k.append(f(t + c * h, yi))
    out = y
    for b, ki in zip(_B, k, strict=True):
        if b != 0.0:
            out = out + (h * b) * ki
    return out


def rk4_step(f: Derivative, t: float, y: np.ndarray, h: float) -> np.ndarray:
    """Classic 4th-order Runge–Kutta step."""
    k1 = f(t, y)
    k2 = f(t + h / 2, y + (h / 2) * k1)
    k3 = f(t + h / 2, y + (h / 2) * k2)
    k4 = f(t + h, y + h * k3)
    return y + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
