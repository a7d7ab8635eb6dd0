"""Tracking metrics: the project's ONE definition of position RMSE.

``RMSE = sqrt(mean_k ||p_k − p_ref,k||²)`` over the K samples of a flight (taken at the
control rate), as in the paper's Sec. IV ("root mean squared errors between the true and
reference position vectors"). This is *not* the mean Euclidean error ``mean_k ||e_k||``
that some public code prints under the name RMSE; that one is reported separately as
``mean_error_m`` and is never larger than the RMSE.

The parts add in quadrature: ``rmse² = rmse_x² + rmse_y² + rmse_z²`` and
``rmse² = rmse_horizontal² + rmse_vertical²`` (world ENU: horizontal is x-y, vertical z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["TrackingMetrics", "position_rmse", "recovery_time_s", "tracking_metrics"]


@dataclass(frozen=True)
class TrackingMetrics:
    """Position-tracking errors of one flight, m (world ENU)."""

    rmse_m: float
    """sqrt(mean ||p − p_ref||²), m: the headline number."""
    rmse_x_m: float
    """sqrt(mean (x − x_ref)²), m."""
    rmse_y_m: float
    """sqrt(mean (y − y_ref)²), m."""
    rmse_z_m: float
    """sqrt(mean (z − z_ref)²), m."""
    rmse_horizontal_m: float
    """sqrt(mean ((x − x_ref)² + (y − y_ref)²)), m."""
    rmse_vertical_m: float
    """Same as ``rmse_z_m``, m (named for the horizontal/vertical split)."""
    mean_error_m: float
    """mean ||p − p_ref||, m (NOT the RMSE; for comparison with code that prints this)."""
    max_error_m: float
    """max ||p − p_ref||, m."""
    n_samples: int
    """Number of samples K."""


def _errors(p_m: ArrayLike, p_ref_m: ArrayLike) -> NDArray[np.float64]:
    p = np.asarray(p_m, dtype=float)
    p_ref = np.asarray(p_ref_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"p_m must have shape (K, 3), got {p.shape}")
    if p_ref.shape != p.shape:
        raise ValueError(f"p_ref_m must have the shape of p_m {p.shape}, got {p_ref.shape}")
    if p.shape[0] == 0:
        raise ValueError("tracking metrics need at least one sample (K >= 1)")
    e = p - p_ref
    if not np.all(np.isfinite(e)):
        bad = int(np.argmax(~np.all(np.isfinite(e), axis=1)))
        raise ValueError(f"position or reference is not finite (first at sample {bad})")
    return e


def tracking_metrics(p_m: ArrayLike, p_ref_m: ArrayLike) -> TrackingMetrics:
    """All tracking metrics of positions ``p_m`` (K, 3) against ``p_ref_m`` (K, 3), m."""
    e = _errors(p_m, p_ref_m)
    sq = e * e
    mse_axis = sq.mean(axis=0)
    norms = np.sqrt(sq.sum(axis=1))
    return TrackingMetrics(
        rmse_m=float(np.sqrt(mse_axis.sum())),
        rmse_x_m=float(np.sqrt(mse_axis[0])),
        rmse_y_m=float(np.sqrt(mse_axis[1])),
        rmse_z_m=float(np.sqrt(mse_axis[2])),
        rmse_horizontal_m=float(np.sqrt(mse_axis[0] + mse_axis[1])),
        rmse_vertical_m=float(np.sqrt(mse_axis[2])),
        mean_error_m=float(norms.mean()),
        max_error_m=float(norms.max()),
        n_samples=int(e.shape[0]),
    )


def position_rmse(p_m: ArrayLike, p_ref_m: ArrayLike) -> float:
    """``sqrt(mean_k ||p_k − p_ref,k||²)``, m, of (K, 3) positions; see the module docstring."""
    return tracking_metrics(p_m, p_ref_m).rmse_m


def recovery_time_s(
    t_s: ArrayLike, error_m: ArrayLike, t_event_s: float, band_m: float = 0.05
) -> float:
    """Time from ``t_event_s`` until ``|error|`` stays within ``band_m`` for the rest of the
    record, s: the last sample after the event outside the band, minus the event time (0
    when it never leaves the band; ``inf`` when it is still outside at the end)."""
    t = np.asarray(t_s, dtype=float)
    e = np.abs(np.asarray(error_m, dtype=float))
    if t.shape != e.shape or t.ndim != 1:
        raise ValueError(f"t_s and error_m must be 1-D of one length, got {t.shape}, {e.shape}")
    after = t >= t_event_s
    if not np.any(after):
        raise ValueError(f"no samples after the event at {t_event_s} s")
    outside = after & (e > band_m)
    if not np.any(outside):
        return 0.0
    last = int(np.flatnonzero(outside)[-1])
    if last == t.size - 1:
        return float("inf")
    return float(t[last + 1] - t_event_s)
