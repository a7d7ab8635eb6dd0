"""Rotor model of an X-configuration quadrotor, for the firmware emulator.

Geometry (body FLU, seen from above, Crazyflie numbering and spin directions)::

            front (+x)
      M4 (CCW)    M1 (CW)
             \\  /
              \\/        +y (left) is to the left of the page
              /\\
             /  \\
      M3 (CW)     M2 (CCW)
             back

- M1 front-right at ( +a, −a), clockwise seen from above;
- M2 back-right  at ( −a, −a), counter-clockwise;
- M3 back-left   at ( −a, +a), clockwise;
- M4 front-left  at ( +a, +a), counter-clockwise;

with ``a = arm_length / √2`` (motors at ±45° from the x axis).

Per rotor: thrust ``f_i = k_f ω_i²`` along body +z and drag torque ``k_m ω_i²`` opposing
the propeller's spin; the reaction on the body is along +z (counter-clockwise, positive yaw)
for a clockwise rotor. Summed over rotors (``r_i × f_i e3`` for the moments)::

    η  =      f1 + f2 + f3 + f4
    τx = a (−f1 − f2 + f3 + f4)          right rotors roll the vehicle left-side-down
    τy = a (−f1 + f2 + f3 − f4)          front rotors pitch it nose-up (τy < 0)
    τz = κ ( f1 − f2 + f3 − f4),  κ = k_m / k_f

The motors are a first-order lag on rotor speed, ``ω̇ = (ω_cmd − ω) / τ_m``, with the
command saturated to ``[ω_min, ω_max]`` (:class:`MotorBank`). Rotor gyroscopic moments and
rotor drag in forward flight are neglected (the disturbance sources can add drag).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from firmware_sim.airframe import RotorParams

__all__ = [
    "SPIN_CLOCKWISE",
    "MotorBank",
    "allocate",
    "mixer_matrix",
    "rotor_positions_body_m",
    "rotor_wrench",
]

#: True where the rotor spins clockwise seen from above (M1..M4).
SPIN_CLOCKWISE = (True, False, True, False)
_XY_SIGNS = ((1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0), (1.0, 1.0))  # (x, y) of M1..M4


def rotor_positions_body_m(rotor: RotorParams) -> np.ndarray:
    """(4, 3) rotor hub positions M1..M4 relative to the centre of mass, body FLU, m."""
    a = rotor.arm_length_m / math.sqrt(2.0)
    return np.array([[sx * a, sy * a, 0.0] for sx, sy in _XY_SIGNS])


def mixer_matrix(rotor: RotorParams) -> np.ndarray:
    """(4, 4) matrix B with ``[η, τx, τy, τz] = B @ [f1, f2, f3, f4]`` (rotor thrusts, N)."""
    r = rotor_positions_body_m(rotor)
    kappa = rotor.k_m_Nm_per_radps2 / rotor.k_f_N_per_radps2
    yaw = [kappa if cw else -kappa for cw in SPIN_CLOCKWISE]
    # τ = Σ r_i × (0, 0, f_i) = Σ (y_i f_i, −x_i f_i, 0).
    return np.array([[1.0, 1.0, 1.0, 1.0], r[:, 1], -r[:, 0], yaw])


def rotor_wrench(omega_radps: ArrayLike, rotor: RotorParams) -> np.ndarray:
    """``[η N, τx, τy, τz N·m]`` from the four rotor speeds (rad/s)."""
    w = np.asarray(omega_radps, dtype=float)
    return mixer_matrix(rotor) @ (rotor.k_f_N_per_radps2 * w * w)


def allocate(u: ArrayLike, rotor: RotorParams) -> np.ndarray:
    """Rotor speeds (rad/s, M1..M4) that produce the wrench ``u = [η, τx, τy, τz]``.

    The exact inverse of the mixer, then each rotor's thrust is clipped to what its speed
    range allows (``k_f ω_min² .. k_f ω_max²``). Clipping is per rotor, so a saturated
    command loses some of every axis rather than a chosen one.
    """
    u = np.asarray(u, dtype=float)
    if u.shape != (4,) or not np.all(np.isfinite(u)):
        raise ValueError(f"u must be 4 finite numbers [eta, tau_x, tau_y, tau_z], got {u}")
    f = np.linalg.solve(mixer_matrix(rotor), u)
    k = rotor.k_f_N_per_radps2
    f = np.clip(f, k * rotor.omega_min_radps**2, k * rotor.omega_max_radps**2)
    return np.sqrt(f / k)


class MotorBank:
    """Rotor speeds of four motors with a first-order lag, discretised exactly.

    Over a step ``h`` with the (saturated) command ``c`` held, ``ω(s) = c + (ω0 − c) e^{−s/τ}``.
    :meth:`step` returns the exact time average of ``ω²`` over the step, so the thrust the
    plant holds over the step is the true mean thrust of the lagging motors.
    """

    def __init__(self, rotor: RotorParams, omega0_radps: ArrayLike | None = None) -> None:
        self.rotor = rotor
        self._omega = [0.0, 0.0, 0.0, 0.0]
        self.reset(np.zeros(4) if omega0_radps is None else omega0_radps)

    def reset(self, omega_radps: ArrayLike) -> None:
        w = np.asarray(omega_radps, dtype=float)
        if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"rotor speeds must be 4 finite non-negative numbers, got {w}")
        lo, hi = self.rotor.omega_min_radps, self.rotor.omega_max_radps
        self._omega = [min(max(a, lo), hi) for a in w.tolist()]

    @property
    def omega_radps(self) -> np.ndarray:
        """(4,) current rotor speeds M1..M4, rad/s (a copy)."""
        return np.array(self._omega)

    def saturate(self, omega_cmd_radps: ArrayLike) -> np.ndarray:
        w = np.asarray(omega_cmd_radps, dtype=float)
        if w.shape != (4,) or not np.all(np.isfinite(w)):
            raise ValueError(f"omega_cmd_radps must be 4 finite numbers, got {w}")
        return np.clip(w, self.rotor.omega_min_radps, self.rotor.omega_max_radps)

    def step(self, omega_cmd_radps: ArrayLike, dt_s: float) -> np.ndarray:
        """Advance by ``dt_s`` with the command held; return the mean of ω² over the step."""
        w = np.asarray(omega_cmd_radps, dtype=float)
        if w.shape != (4,):
            raise ValueError(f"omega_cmd_radps must be 4 finite numbers, got {w}")
        return np.array(self.step_floats(w.tolist(), dt_s))

    def step_floats(self, omega_cmd_radps: list[float], dt_s: float) -> list[float]:
        """:meth:`step` on a list of 4 floats (plain floats are faster on 4 numbers; the
        operations and their order are those of the array formula, so the bits agree)."""
        if len(omega_cmd_radps) != 4 or not all(map(math.isfinite, omega_cmd_radps)):
            raise ValueError(f"omega_cmd_radps must be 4 finite numbers, got {omega_cmd_radps}")
        lo, hi = self.rotor.omega_min_radps, self.rotor.omega_max_radps
        tau = self.rotor.motor_time_constant_s
        a = math.exp(-dt_s / tau)
        r = tau / dt_s
        one_a, half_r, one_aa = 1.0 - a, 0.5 * r, 1.0 - a * a
        mean_sq = []
        omega = []
        for w0, cmd in zip(self._omega, omega_cmd_radps, strict=True):
            c = min(max(cmd, lo), hi)
            d = w0 - c
            # ∫ (c + d e^{−s/τ})² ds / h, term by term.
            mean_sq.append(c * c + 2.0 * c * d * r * one_a + d * d * half_r * one_aa)
            omega.append(c + d * a)
        self._omega = omega
        return mean_sq
