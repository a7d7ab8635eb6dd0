"""The project's one RMSE definition: closed forms, quadrature identities, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from groundstation.metrics import TrackingMetrics, position_rmse, tracking_metrics


def test_constant_offset_is_its_norm():
    p_ref = np.zeros((50, 3))
    p = p_ref + np.array([3.0, 4.0, 0.0])
    m = tracking_metrics(p, p_ref)
    assert m.rmse_m == pytest.approx(5.0)
    assert m.rmse_x_m == pytest.approx(3.0)
    assert m.rmse_y_m == pytest.approx(4.0)
    assert m.rmse_z_m == 0.0
    assert m.rmse_horizontal_m == pytest.approx(5.0)
    assert m.rmse_vertical_m == 0.0
    assert m.mean_error_m == pytest.approx(5.0)
    assert m.max_error_m == pytest.approx(5.0)
    assert m.n_samples == 50


def test_rmse_is_not_the_mean_error():
    # errors of length 0 and 2: RMSE sqrt((0 + 4) / 2) = sqrt(2), mean error 1
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    m = tracking_metrics(p, np.zeros((2, 3)))
    assert m.rmse_m == pytest.approx(np.sqrt(2.0))
    assert m.mean_error_m == pytest.approx(1.0)
    assert m.rmse_vertical_m == pytest.approx(np.sqrt(2.0))
    assert m.rmse_horizontal_m == 0.0
    assert position_rmse(p, np.zeros((2, 3))) == pytest.approx(np.sqrt(2.0))


def test_sinusoidal_error_over_whole_periods():
    # e = (A sin wt, B cos wt, C) sampled uniformly over whole periods: mean sin² = ½
    t = np.linspace(0.0, 2.0, 400, endpoint=False)
    a, b, c = 0.3, 0.2, 0.05
    e = np.stack([a * np.sin(2 * np.pi * t), b * np.cos(2 * np.pi * t), np.full_like(t, c)], 1)
    p_ref = np.random.default_rng(0).normal(size=e.shape)
    m = tracking_metrics(p_ref + e, p_ref)
    assert m.rmse_x_m == pytest.approx(a / np.sqrt(2), rel=1e-12)
    assert m.rmse_y_m == pytest.approx(b / np.sqrt(2), rel=1e-12)
    assert m.rmse_z_m == pytest.approx(c, rel=1e-12)
    assert m.rmse_m == pytest.approx(np.sqrt(a**2 / 2 + b**2 / 2 + c**2), rel=1e-12)
    assert m.max_error_m == pytest.approx(np.sqrt(a**2 + c**2), rel=1e-6)


finite = st.floats(-100.0, 100.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    p=arrays(np.float64, st.tuples(st.integers(1, 30), st.just(3)), elements=finite),
    shift=arrays(np.float64, (3,), elements=finite),
)
def test_quadrature_identities_and_invariances(p, shift):
    p_ref = np.zeros_like(p) + shift[::-1]
    m = tracking_metrics(p, p_ref)
    assert isinstance(m, TrackingMetrics)
    assert m.rmse_m**2 == pytest.approx(
        m.rmse_x_m**2 + m.rmse_y_m**2 + m.rmse_z_m**2, rel=1e-9, abs=1e-12
    )
    assert m.rmse_m**2 == pytest.approx(
        m.rmse_horizontal_m**2 + m.rmse_vertical_m**2, rel=1e-9, abs=1e-12
    )
    assert m.rmse_vertical_m == m.rmse_z_m
    # power-mean inequality: mean ≤ RMSE ≤ max
    assert m.mean_error_m <= m.rmse_m * (1 + 1e-12) + 1e-12
    assert m.rmse_m <= m.max_error_m * (1 + 1e-12) + 1e-12
    # symmetric, and blind to a common translation of both tracks
    assert tracking_metrics(p_ref, p).rmse_m == pytest.approx(m.rmse_m, rel=1e-12, abs=1e-12)
    moved = tracking_metrics(p + shift, p_ref + shift).rmse_m
    assert moved == pytest.approx(m.rmse_m, rel=1e-9, abs=1e-9)
    # the explicit definition
    direct = np.sqrt(np.mean(np.sum((p - p_ref) ** 2, axis=1)))
    assert position_rmse(p, p_ref) == pytest.approx(direct, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize(
    ("p", "p_ref", "match"),
    [
        (np.zeros((4, 2)), np.zeros((4, 2)), r"shape \(K, 3\)"),
        (np.zeros(3), np.zeros(3), r"shape \(K, 3\)"),
        (np.zeros((4, 3)), np.zeros((5, 3)), "p_ref_m must have the shape"),
        (np.zeros((0, 3)), np.zeros((0, 3)), "at least one sample"),
        (np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]), np.zeros((2, 3)), "sample 1"),
    ],
)
def test_bad_input_is_named(p, p_ref, match):
    with pytest.raises(ValueError, match=match):
        tracking_metrics(p, p_ref)
