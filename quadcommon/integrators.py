"""Fixed-step explicit Runge–Kutta integrators.

:func:`dopri5_step` is the 5th-order solution of the Dormand–Prince pair (the "RK45" the
paper uses for its plant at 2 ms and for the L1 state predictor), taken at a fixed step with
no error control, since a real-time loop needs a fixed cost per step.

:func:`dopri5_step_floats` is the same step on plain Python floats (lists), for the plant's
13-19 numbers, where NumPy's per-call overhead dominates. It performs the same IEEE-754
operations in the same order as :func:`dopri5_step` (``y + (h a_ij) k_j`` term by term, zero
coefficients skipped), so the two agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache

import numpy as np

__all__ = ["DP5_NODES", "LinearDopri5", "dopri5_step", "dopri5_step_floats", "rk4_step"]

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

DP5_NODES = _C
"""Stage times of one Dormand–Prince step, as fractions of the step."""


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


class LinearDopri5:
    """:func:`dopri5_step` for ``y' = r(t) + a ⊙ y`` with a constant diagonal ``a``, in closed form.

    Every stage of the step is affine in ``y_0`` and in the forcing values ``r_i`` at the
    stage times ``t + c_i h``, so the step is ``y_1 = φ ⊙ y_0 + Σ_i w_i ⊙ r_i``, with ``φ``
    and ``w_i`` computed once from the tableau, ``a`` and ``h``. With ``k_i = α_i y_0 +
    Σ_j β_ij r_j``: ``α_i = a (1 + h Σ_j a_ij α_j)``, ``β_i = e_i + a h Σ_j a_ij β_j``,
    ``φ = 1 + h Σ_i b_i α_i``, ``w_j = h Σ_i b_i β_ij``. The same polynomial in ``a h`` as
    the stage-by-stage step, evaluated in another order (agreement to rounding is tested);
    about ten times cheaper than six right-hand-side calls, for the L1 predictor on the
    ground station's latency path.
    """

    def __init__(self, a_diag: np.ndarray, h: float) -> None:
        a = np.asarray(a_diag, dtype=float)
        n_st = len(_C)
        alpha = np.zeros((n_st, a.size))
        beta = np.zeros((n_st, n_st, a.size))  # beta[i, j]: weight of r_j in k_i
        for i, row in enumerate(_A):
            acc_a = np.ones(a.size)
            acc_b = np.zeros((n_st, a.size))
            for j, aij in enumerate(row):
                acc_a = acc_a + h * aij * alpha[j]
                acc_b = acc_b + h * aij * beta[j]
            alpha[i] = a * acc_a
            beta[i] = a * acc_b
            beta[i, i] += 1.0
        b = np.asarray(_B)
        self.phi = 1.0 + h * np.einsum("i,id->d", b, alpha)
        """Weight of ``y_0`` (per component)."""
        self.weights = h * np.einsum("i,ijd->jd", b, beta)
        """``w_j`` (stages, components): weight of the forcing at stage time ``c_j h``."""
        self.forcing_sum = self.weights.sum(axis=0)
        """``Σ_j w_j``: the weight of a forcing constant over the step."""

    def step(self, y0: np.ndarray, forcing: np.ndarray) -> np.ndarray:
        """``y_1`` from ``y_0`` and the forcing at the stage times, ``(stages, components)``."""
        return self.phi * y0 + np.einsum("jd,jd->d", self.weights, forcing)

    def step_constant(self, y0: np.ndarray, forcing: np.ndarray) -> np.ndarray:
        """``y_1`` for a forcing constant over the step (components)."""
        return self.phi * y0 + self.forcing_sum * forcing


FloatDerivative = Callable[[float, list[float]], Sequence[float]]


@lru_cache(maxsize=8)
def _scaled_tableau(h: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """(c_i h, the non-zero h a_ij flattened row by row, the non-zero h b_i) for one h."""
    ch = tuple(c * h for c in _C)
    ha = tuple(h * aij for row in _A for aij in row)
    hb = tuple(h * b for b in _B)
    if any(aij == 0.0 for row in _A for aij in row) or _B[1] != 0.0 or 0.0 in _B[2:]:
        raise AssertionError("the unrolled stages below assume this tableau's zero pattern")
    return ch, ha, hb


def dopri5_step_floats(f: FloatDerivative, t: float, y: list[float], h: float) -> list[float]:
    """:func:`dopri5_step` on lists of floats (``f(t, y)`` takes and returns sequences)."""
    (_, c2, c3, c4, c5, c6), a, (b1, _, b3, b4, b5, b6) = _scaled_tableau(h)
    k1 = f(t, y)
    k2 = f(t + c2, [p + a[0] * q1 for p, q1 in zip(y, k1, strict=True)])
    k3 = f(t + c3, [p + a[1] * q1 + a[2] * q2 for p, q1, q2 in zip(y, k1, k2, strict=True)])
    k4 = f(
        t + c4,
        [
            p + a[3] * q1 + a[4] * q2 + a[5] * q3
            for p, q1, q2, q3 in zip(y, k1, k2, k3, strict=True)
        ],
    )
    k5 = f(
        t + c5,
        [
            p + a[6] * q1 + a[7] * q2 + a[8] * q3 + a[9] * q4
            for p, q1, q2, q3, q4 in zip(y, k1, k2, k3, k4, strict=True)
        ],
    )
    k6 = f(
        t + c6,
        [
            p + a[10] * q1 + a[11] * q2 + a[12] * q3 + a[13] * q4 + a[14] * q5
            for p, q1, q2, q3, q4, q5 in zip(y, k1, k2, k3, k4, k5, strict=True)
        ],
    )
    # b2 = 0 is skipped, as dopri5_step skips it.
    return [
        p + b1 * q1 + b3 * q3 + b4 * q4 + b5 * q5 + b6 * q6
        for p, q1, q3, q4, q5, q6 in zip(y, k1, k3, k4, k5, k6, strict=True)
    ]


def rk4_step(f: Derivative, t: float, y: np.ndarray, h: float) -> np.ndarray:
    """Classic 4th-order Runge–Kutta step."""
    k1 = f(t, y)
    k2 = f(t + h / 2, y + (h / 2) * k1)
    k3 = f(t + h / 2, y + (h / 2) * k2)
    k4 = f(t + h, y + h * k3)
    return y + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
