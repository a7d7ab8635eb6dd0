"""Attitude and body-rate loops with the Crazyflie's cascaded structure (``controller_pid.c``),
both at 500 Hz.

Attitude loop (P + I on the rotation-vector error, body frame)::

    q_e = q̄ ⊗ q_des,  e_R = 2 atan2(|q_e,v|, q_e,w) q_e,v / |q_e,v|   (w >= 0: shortest way)
    ω_sp = clamp(Kp_att ∘ e_R + Ki_att ∘ ∫ e_R, ±ω_max)

Rate loop (P + I on the rate error, D on the measurement to avoid a setpoint kick)::

    α = Kp_rate ∘ (ω_sp − ω) + Ki_rate ∘ ∫ (ω_sp − ω) − Kd_rate ∘ ω̇
    τ = clamp(Ĵ α + ω × Ĵ ω, ±τ_max)     (Ĵ: the firmware's inertia estimate; eq. (1)'s J ω̇)

The Crazyflie expresses these gains in motor-command units; here they are angular
accelerations, and the firmware's own inertia estimate turns them into N·m, so a wrong
inertia estimate gives a realistic loop-gain error. Default rate gains (50 1/s on roll and
pitch) leave about 45° of phase margin against the 12.5 ms motor lag and the one-tick
(2 ms) computation delay: crossover ≈ 50 rad/s, lag phase atan(50·0.0125) ≈ 32°, delay
≈ 50·0.003 rad ≈ 9°.

Pure math: the loops' memory is an explicit :class:`AttitudeState`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_sim.firmware.mellinger import clip3, cross3
from firmware_sim.firmware.params import AttitudeGains, RateGains
from quadcommon.rotation import quat_conjugate, quat_multiply
from quadcommon.state import OMEGA, QUAT

__all__ = ["AttitudeState", "attitude_error_body", "attitude_update", "rate_update"]


@dataclass(frozen=True)
class AttitudeState:
    """Memory of the attitude and rate loops."""

    attitude_error_integral_rads: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """∫ e_R dt, body FLU, rad·s."""
    rate_error_integral_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """∫ (ω_sp − ω) dt, body FLU, rad."""
    omega_prev_body_radps: np.ndarray | None = None
    """Body rates at the previous tick (for the derivative term), rad/s; None before the first."""


def attitude_error_body(q_wxyz: np.ndarray, q_des_wxyz: np.ndarray) -> np.ndarray:
    """Rotation vector (body FLU, rad) that takes the current attitude to the desired one."""
    q_e = quat_multiply(quat_conjugate(q_wxyz), q_des_wxyz)
    if q_e[0] < 0:
        q_e = -q_e
    v = q_e[1:]
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return 2.0 * v  # small-angle limit of 2 atan2(s, w) v / s with w -> 1
    return (2.0 * np.arctan2(s, q_e[0]) / s) * v


def attitude_update(
    x: np.ndarray,
    q_des_wxyz: np.ndarray,
    state: AttitudeState,
    gains: AttitudeGains,
    dt_s: float,
) -> tuple[np.ndarray, AttitudeState]:
    """Body-rate setpoint (body FLU, rad/s) from the attitude error; returns the new state."""
    e_r = attitude_error_body(x[QUAT], q_des_wxyz)
    lim = gains.i_limit_rads
    integral = clip3(state.attitude_error_integral_rads + e_r * dt_s, lim)
    omega_sp = np.asarray(gains.kp_per_s) * e_r + np.asarray(gains.ki_per_s2) * integral
    max_rate = np.asarray(gains.max_rate_radps)
    omega_sp = clip3(omega_sp, max_rate)
    return omega_sp, AttitudeState(
        integral, state.rate_error_integral_rad, state.omega_prev_body_radps
    )


def rate_update(
    x: np.ndarray,
    omega_sp_body_radps: np.ndarray,
    state: AttitudeState,
    gains: RateGains,
    inertia_diag_kgm2: tuple[float, float, float],
    dt_s: float,
) -> tuple[np.ndarray, AttitudeState]:
    """Body moment (body FLU, N·m) that drives the rates to ``omega_sp``; returns the new state."""
    omega = x[OMEGA]
    e_w = omega_sp_body_radps - omega
    lim = gains.i_limit_radps
    integral = clip3(state.rate_error_integral_rad + e_w * dt_s, lim)
    prev = omega if state.omega_prev_body_radps is None else state.omega_prev_body_radps
    omega_dot = (omega - prev) / dt_s
    alpha = (
        np.asarray(gains.kp_per_s) * e_w
        + np.asarray(gains.ki_per_s2) * integral
        - np.asarray(gains.kd) * omega_dot
    )
    J = np.asarray(inertia_diag_kgm2)
    torque = J * alpha + cross3(omega, J * omega)
    max_torque = np.asarray(gains.max_torque_Nm)
    torque = clip3(torque, max_torque)
    return torque, AttitudeState(state.attitude_error_integral_rads, integral, omega.copy())
