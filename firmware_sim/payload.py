"""A slung payload: a point mass on a massless cable hanging from the vehicle's centre of mass.

This is part of the true dynamics, not a prescribed force: the payload has its own position
and velocity (world ENU), integrated in the same Dormand–Prince step as the rigid body, and
the cable pulls the vehicle and the payload towards each other along the cable.

Model (the paper's physical experiments, Sec. IV-B: "not attached to the quadrotor rigidly
and is allowed to move in the x and y axes"):

- **Cable**: a stiff, damped, taut-only spring of rest length ``L``. With
  ``r = p_payload − p_vehicle``, ``d = |r|``, ``e = r / d`` and ``ḋ = e · (v_payload − v_vehicle)``,
  the tension is ``T = max(0, k (d − L) + c ḋ)`` when ``d > L`` and 0 otherwise (a slack cable
  cannot push). The vehicle feels ``+T e`` at its centre of mass (so no moment), the payload
  ``−T e``; the pair's total momentum changes only through gravity and thrust.
  A spring rather than a hard constraint keeps the model an ODE that explicit RK handles
  directly, allows slack, and stays stable at the fixed 2 ms step: the defaults
  (k = 100 N/m, c = 0.2 N·s/m) give an axial mode of sqrt(k/μ) ≈ 320 rad/s for the lightest
  1 g piece (μ the reduced mass), h·|λ| ≈ 0.65 at h = 2 ms, where the step damps the mode
  (|R(hλ)| ≤ 0.96 per step for 1 to 5 g); damping ratios are 0.32 (1 g) to 0.15 (5 g). The static
  stretch ``m g / k`` is 0.2 mm for 2 g, so the pendulum length is ``L`` to 0.1 %.
  :func:`cable_mode_amplification` lets the plant refuse a cable its step cannot integrate.
- **Cable length**: ``L = 0.2 m`` by default, our choice: the paper gives none. It is a
  plausible short string for a hand-hooked payload under a 92 mm Crazyflie, about twice the
  vehicle's size, and swings with a 0.90 s period (2π sqrt(L/g)), slow enough for the
  controllers to feel it as a moving, not a constant, disturbance. Scenario files may set it.
- **Attaching**: pieces join at scheduled times. The first piece appears hanging still
  directly below the vehicle, at ``p − (L + m g / k) e3`` with the vehicle's velocity (the
  statically stretched cable, so it does not drop onto the cable). Each later piece joins
  the hanging mass with that mass's velocity (a hand-over): the lumped mass grows, its
  momentum is the sum of both parts' (conserved), and the extra weight stretches the cable.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass as config_dataclass

from quadcommon.config import STRICT
from quadcommon.integrators import dopri5_step
from quadcommon.state import GRAVITY_MPS2

__all__ = [
    "PayloadPiece",
    "PayloadSchedule",
    "PayloadState",
    "attach_piece",
    "cable_mode_amplification",
    "cable_tension_N",
    "pendulum_period_s",
]

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


@config_dataclass(config=STRICT)
class PayloadPiece:
    """One piece of payload and when it is attached."""

    attach_time_s: NonNegative
    """Plant time at which the piece joins, s."""
    mass_kg: Positive
    """Mass of the piece, kg."""


@config_dataclass(config=STRICT)
class PayloadSchedule:
    """The cable and the pieces hung on it, in order of attachment."""

    pieces: tuple[PayloadPiece, ...]
    """Pieces in order of ``attach_time_s`` (at least one)."""
    cable_length_m: Positive = 0.2
    """Rest length L of the cable, m (chosen, not from the paper; see module docstring)."""
    cable_stiffness_N_per_m: Positive = 100.0
    """Axial stiffness k of the taut cable, N/m."""
    cable_damping_Ns_per_m: NonNegative = 0.2
    """Axial damping c of the taut cable, N·s/m."""

    @model_validator(mode="after")
    def _ordered(self) -> PayloadSchedule:
        if not self.pieces:
            raise ValueError("pieces: at least one piece is needed")
        times = [p.attach_time_s for p in self.pieces]
        if any(b < a for a, b in itertools.pairwise(times)):
            raise ValueError("pieces: attach_time_s must not decrease")
        return self

    @property
    def total_mass_kg(self) -> float:
        return sum(p.mass_kg for p in self.pieces)

    def mass_at(self, t_s: float) -> float:
        """Hanging mass after every piece due by ``t_s`` has joined, kg."""
        return sum(p.mass_kg for p in self.pieces if p.attach_time_s <= t_s)


@dataclass(frozen=True)
class PayloadState:
    """The slung payload now."""

    position_m: np.ndarray
    """(3,) position of the point mass, world frame (ENU), m."""
    velocity_mps: np.ndarray
    """(3,) velocity of the point mass, world frame (ENU), m/s."""
    mass_kg: float
    """Hanging mass, kg (0 before the first piece)."""
    attached: bool
    """True once the first piece has joined."""


def cable_tension_N(
    schedule: PayloadSchedule, rel_pos_m: Sequence[float], rel_vel_mps: Sequence[float]
) -> tuple[float, float, float, float]:
    """Tension T ≥ 0 and the unit vector e from vehicle to payload, as ``(T, ex, ey, ez)``.

    ``rel_pos_m = p_payload − p_vehicle`` and ``rel_vel_mps = v_payload − v_vehicle``, world.
    The force on the vehicle is ``T e``; on the payload ``−T e``.
    """
    rx, ry, rz = rel_pos_m
    d = math.sqrt(rx * rx + ry * ry + rz * rz)
    stretch = d - schedule.cable_length_m
    if stretch <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    ex, ey, ez = rx / d, ry / d, rz / d
    ddot = ex * rel_vel_mps[0] + ey * rel_vel_mps[1] + ez * rel_vel_mps[2]
    tension = schedule.cable_stiffness_N_per_m * stretch + schedule.cable_damping_Ns_per_m * ddot
    return max(tension, 0.0), ex, ey, ez


def attach_piece(
    schedule: PayloadSchedule,
    current: PayloadState | None,
    piece: PayloadPiece,
    vehicle_position_m: Sequence[float],
    vehicle_velocity_mps: Sequence[float],
    gravity_mps2: float = GRAVITY_MPS2,
) -> PayloadState:
    """The payload after ``piece`` joins (see the module docstring for the rule)."""
    if current is None or not current.attached:
        stretch = piece.mass_kg * gravity_mps2 / schedule.cable_stiffness_N_per_m
        pos = np.asarray(vehicle_position_m, dtype=float) - np.array(
            [0.0, 0.0, schedule.cable_length_m + stretch]
        )
        return PayloadState(pos, np.array(vehicle_velocity_mps, dtype=float), piece.mass_kg, True)
    # The piece arrives moving with the hanging mass: momentum m1 v + m2 v = (m1 + m2) v.
    mass = current.mass_kg + piece.mass_kg
    return PayloadState(current.position_m.copy(), current.velocity_mps.copy(), mass, True)


def cable_mode_amplification(
    schedule: PayloadSchedule, vehicle_mass_kg: float, dt_s: float
) -> float:
    """Largest per-step amplification ``|R(h λ)|`` of the cable's axial mode under the
    fixed-step Dormand–Prince method, over every hanging mass of the schedule.

    The taut cable between the vehicle (M) and the payload (m) is a spring-damper on the
    reduced mass ``μ = m M / (m + M)``: ``μ s² + c s + k = 0``. ``R`` is the method's
    stability function, obtained by taking one ``dopri5_step`` of ``y' = λ y``. Above 1 the
    cable's bounce grows without bound: the plant refuses such a scenario. (Undamped, the
    method is marginal on the imaginary axis, |R| ≈ 1 + 1e-6 at h ω = 1 and 1.03 at h ω = 2;
    a little damping makes it stable, hence the default ``c``.)
    """
    k, c = schedule.cable_stiffness_N_per_m, schedule.cable_damping_Ns_per_m
    worst = 0.0
    mass = 0.0
    for piece in schedule.pieces:
        mass += piece.mass_kg
        mu = mass * vehicle_mass_kg / (mass + vehicle_mass_kg)
        for lam in np.roots([mu, c, k]):
            y1 = dopri5_step(lambda t, y, lam=lam: lam * y, 0.0, np.array([1.0 + 0j]), dt_s)
            worst = max(worst, float(abs(y1[0])))
    return worst


def pendulum_period_s(
    cable_length_m: float,
    payload_mass_kg: float = 0.0,
    vehicle_mass_kg: float = math.inf,
    gravity_mps2: float = GRAVITY_MPS2,
) -> float:
    """Small-swing period ``2π sqrt(L / g)`` from a fixed point; with a vehicle of finite mass
    that is free to move sideways under constant thrust, the pair swings about their common
    centre of mass, which shortens the period to ``2π sqrt(L M / (g (M + m)))``."""
    ratio = (
        1.0
        if math.isinf(vehicle_mass_kg)
        else vehicle_mass_kg / (vehicle_mass_kg + payload_mass_kg)
    )
    return 2.0 * math.pi * math.sqrt(cable_length_m * ratio / gravity_mps2)
