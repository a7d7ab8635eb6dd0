"""Recorded flight data for KNODE training: fixed-period samples, windows and splits.

A sample ``(t_k, x_k, u_k)`` means: state ``x_k`` measured at ``t_k``, and input ``u_k`` held
from ``t_k`` until ``t_{k+1}`` (zero-order hold, as a controller applies it). A window of
``L`` samples is ``L − 1`` transitions, each integrated over its own interval with its own
held input.

:func:`synthetic_flight` makes reproducible test data: the nominal equations with a heavier
"true" mass under a simple geometric controller with input excitation, sampled at a fixed
period; :func:`synthetic_accel_flight` the same for the acceleration model.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from groundstation.models.nominal import NominalParams, quadrotor_xdot
from quadcommon.integrators import dopri5_step
from quadcommon.rotation import quat_to_rotmat, vee
from quadcommon.state import GRAVITY_MPS2

__all__ = [
    "FlightData",
    "WindowBatch",
    "make_windows",
    "split_train_holdout",
    "synthetic_accel_flight",
    "synthetic_flight",
]


@dataclass(frozen=True)
class FlightData:
    """One contiguous recording at a fixed sample period."""

    t_s: np.ndarray
    """Sample times, s, shape (K,), strictly increasing with a constant step."""
    x: np.ndarray
    """Measured states, shape (K, n): [p m, v m/s, q_wxyz, ω_body rad/s] for the full model."""
    u: np.ndarray
    """Inputs held from t_k to t_{k+1}, shape (K, m): [η N, τ N·m] for the full model."""

    def __post_init__(self) -> None:
        t = np.array(self.t_s, dtype=np.float64)
        x = np.array(self.x, dtype=np.float64)
        u = np.array(self.u, dtype=np.float64)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"FlightData needs at least 2 samples in a 1-D t_s, got {t.shape}")
        if x.ndim != 2 or u.ndim != 2 or x.shape[0] != t.size or u.shape[0] != t.size:
            raise ValueError(
                f"FlightData needs x (K, n) and u (K, m) with K = {t.size}, "
                f"got {x.shape} and {u.shape}"
            )
        for name, arr in (("t_s", t), ("x", x), ("u", u)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"FlightData.{name} contains NaN or inf")
        dt = np.diff(t)
        if np.any(dt <= 0):
            raise ValueError("FlightData.t_s must be strictly increasing")
        if np.max(np.abs(dt - dt.mean())) > 1e-6 * dt.mean():
            raise ValueError(
                f"FlightData must have a fixed sample period; steps range from {dt.min():.6g} "
                f"to {dt.max():.6g} s"
            )
        for name, arr in (("t_s", t), ("x", x), ("u", u)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def dt_s(self) -> float:
        """Sample period, s."""
        return float((self.t_s[-1] - self.t_s[0]) / (self.t_s.size - 1))

    @property
    def state_dim(self) -> int:
        return int(self.x.shape[1])

    @property
    def input_dim(self) -> int:
        return int(self.u.shape[1])

    def slice(self, start: int, stop: int) -> FlightData:
        return FlightData(self.t_s[start:stop], self.x[start:stop], self.u[start:stop])

    def content_hash(self) -> str:
        """SHA-256 of the samples' bytes, recorded with a trained model."""
        h = hashlib.sha256()
        for arr in (self.t_s, self.x, self.u):
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        return h.hexdigest()


@dataclass(frozen=True)
class WindowBatch:
    """``B`` windows of ``L`` consecutive samples (``L − 1`` transitions each)."""

    x: np.ndarray
    """States, shape (B, L, n)."""
    u: np.ndarray
    """Held inputs of each transition, shape (B, L − 1, m)."""
    dt_s: np.ndarray
    """Length of each transition, s, shape (B, L − 1)."""
    start_index: np.ndarray
    """Index of each window's first sample in the recording, shape (B,)."""

    def __len__(self) -> int:
        return int(self.x.shape[0])


def make_windows(data: FlightData, window_len: int, stride: int) -> WindowBatch:
    """All windows of ``window_len`` samples starting every ``stride`` samples."""
    if window_len < 2:
        raise ValueError(f"a window needs at least 2 samples, got window_len={window_len}")
    if stride < 1:
        raise ValueError(f"window stride must be at least 1, got {stride}")
    if len(data) < window_len:
        raise ValueError(f"{len(data)} samples are fewer than one window of {window_len}")
    starts = np.arange(0, len(data) - window_len + 1, stride)
    idx = starts[:, None] + np.arange(window_len)[None, :]
    dt = np.diff(data.t_s)[idx[:, :-1]]
    return WindowBatch(data.x[idx], data.u[idx[:, :-1]], dt, starts)


def split_train_holdout(data: FlightData, holdout_fraction: float) -> tuple[FlightData, FlightData]:
    """Split in time: the last ``holdout_fraction`` of the samples is held out.

    A time split, not a random one, so that no held-out transition sits inside a training
    window (windows overlap, and neighbouring samples are nearly the same).
    """
    if not 0.0 < holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
    n_hold = round(holdout_fraction * len(data))
    if n_hold < 2 or len(data) - n_hold < 2:
        raise ValueError(
            f"holdout_fraction={holdout_fraction} of {len(data)} samples leaves a part with "
            "fewer than 2 samples"
        )
    cut = len(data) - n_hold
    return data.slice(0, cut), data.slice(cut, len(data))


# --------------------------------------------------------------------------------------------
# Synthetic data: the mass-mismatch flight of the simulation study, without the MPC
# --------------------------------------------------------------------------------------------


def _circle(t: float, radius_m: float, speed_mps: float, altitude_m: float):
    w = speed_mps / radius_m
    c, s = np.cos(w * t), np.sin(w * t)
    p = np.array([radius_m * c, radius_m * s, altitude_m])
    v = np.array([-radius_m * w * s, radius_m * w * c, 0.0])
    a = np.array([-radius_m * w * w * c, -radius_m * w * w * s, 0.0])
    return p, v, a


def synthetic_flight(
    *,
    duration_s: float = 20.0,
    sample_period_s: float = 0.02,
    true_mass_kg: float = 0.04,
    controller_mass_kg: float = 0.03,
    inertia_diag_kgm2: tuple[float, float, float] = (1.43e-5, 1.43e-5, 2.89e-5),
    radius_m: float = 3.0,
    speed_mps: float = 1.0,
    altitude_m: float = 1.0,
    hover_s: float = 0.0,
    thrust_noise_N: float = 0.03,
    torque_noise_Nm: float = 2e-5,
    substeps: int = 4,
    seed: int = 0,
) -> FlightData:
    """Fly a circle with the nominal equations at ``true_mass_kg``; record at a fixed period.

    The vehicle starts level and at rest at the circle's start point, holds it for
    ``hover_s`` and then follows the circle (radius, speed, altitude as given).

    The controller (a geometric position/attitude controller, Lee et al. 2010, with an
    integral term) believes the mass is ``controller_mass_kg``, runs once per sample and its
    output is held for the sample (zero-order hold); Gaussian excitation is added to η and τ
    so the residual is identifiable. The truth is integrated with ``substeps`` fixed
    Dormand–Prince steps per sample.
    """
    rng = np.random.default_rng(seed)
    truth = NominalParams(mass_kg=true_mass_kg, inertia_diag_kgm2=inertia_diag_kgm2)
    J = np.diag(inertia_diag_kgm2)
    g = GRAVITY_MPS2
    kp, kd, ki = 4.0, 2.8, 1.0  # position loop ≈ 2 rad/s, ζ ≈ 0.7
    w_att = 15.0  # rad/s attitude bandwidth, well inside the 50 Hz sample rate
    k_R, k_w = J * w_att**2, J * (2 * 0.7 * w_att)

    n = round(duration_s / sample_period_s) + 1
    t_s = np.arange(n) * sample_period_s
    xs = np.zeros((n, 13))
    us = np.zeros((n, 4))
    p0, v0, _ = _circle(0.0, radius_m, speed_mps, altitude_m)
    x = np.concatenate([p0, v0 if hover_s <= 0 else np.zeros(3), [1.0, 0, 0, 0], np.zeros(3)])
    e_int = np.zeros(3)
    h = sample_period_s / substeps
    for k in range(n):
        if t_s[k] < hover_s:
            p_r, v_r, a_r = p0, np.zeros(3), np.zeros(3)
        else:
            p_r, v_r, a_r = _circle(t_s[k] - hover_s, radius_m, speed_mps, altitude_m)
        p, v, q, w = x[0:3], x[3:6], x[6:10], x[10:13]
        R = quat_to_rotmat(q)
        e_p = p_r - p
        e_int = np.clip(e_int + e_p * sample_period_s, -1.0, 1.0)
        force = controller_mass_kg * (a_r + kp * e_p + kd * (v_r - v) + ki * e_int + [0, 0, g])
        b3 = force / np.linalg.norm(force)
        b2 = np.cross(b3, [1.0, 0.0, 0.0])
        b2 /= np.linalg.norm(b2)
        R_d = np.column_stack([np.cross(b2, b3), b2, b3])
        e_R = 0.5 * vee(R_d.T @ R - R.T @ R_d)
        tau = -k_R @ e_R - k_w @ w + np.cross(w, J @ w)
        eta = float(force @ R[:, 2])
        u = np.concatenate([[eta + thrust_noise_N * rng.standard_normal()], tau])
        u[1:] += torque_noise_Nm * rng.standard_normal(3)
        u[0] = max(u[0], 0.0)
        xs[k], us[k] = x, u

        def f(_t, y, u=u):
            return quadrotor_xdot(y, u, truth)

        for i in range(substeps):
            x = dopri5_step(f, t_s[k] + i * h, x, h)
    return FlightData(t_s, xs, us)


def synthetic_accel_flight(
    *,
    duration_s: float = 12.0,
    sample_period_s: float = 0.02,
    speed_mps: float = 0.4,
    radius_m: float = 1.0,
    altitude_m: float = 1.0,
    thrust_ratio: float = 0.032 / 0.034,
    dither_mps2: float = 0.8,
    seed: int = 0,
) -> FlightData:
    """The acceleration model's truth with a mass error, on a level circle: test data.

    The vehicle obeys ``v̇ = k (a + g e_z) − g e_z`` with ``k = thrust_ratio`` (the mass
    the firmware believes over the true mass), so the residual of the double integrator is
    ``d_v = (k − 1)(a + g e_z)``. A PD tracker on the circle commands ``a`` (x = [p, v]),
    plus a uniform dither of ±``dither_mps2`` per axis and sample so that ``∂d/∂a`` is
    identifiable (without it ``a`` is a function of the state).
    """
    rng = np.random.default_rng(seed)
    n = round(duration_s / sample_period_s) + 1
    t = np.arange(n) * sample_period_s
    g = np.array([0.0, 0.0, GRAVITY_MPS2])
    state = np.array([radius_m, 0.0, altitude_m, 0.0, speed_mps, 0.0])
    x, a = np.zeros((n, 6)), np.zeros((n, 3))
    for k in range(n):
        p_r, v_r, a_r = _circle(t[k], radius_m, speed_mps, altitude_m)
        cmd = a_r + 4.0 * (p_r - state[:3]) + 3.0 * (v_r - state[3:])
        cmd = cmd + rng.uniform(-dither_mps2, dither_mps2, 3)
        x[k], a[k] = state, cmd

        def f(_t, y, cmd=cmd):
            return np.concatenate([y[3:], thrust_ratio * (cmd + g) - g])

        state = dopri5_step(f, t[k], state, sample_period_s)
    return FlightData(t, x, a)
