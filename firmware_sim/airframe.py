"""Vehicle parameter sets (``configs/vehicles/*.toml``), the physical truth of the plant.

Names carry units. Inertia is a full symmetric 3x3 matrix in the body frame and must be
positive definite. Rotor constants follow ``thrust = k_f ω²`` and ``drag torque = k_m ω²``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import Field, field_validator, model_validator
from pydantic.dataclasses import dataclass

from quadcommon.config import STRICT, ConfigError, find_config, load_toml

Positive = Annotated[float, Field(gt=0)]
Vec3 = tuple[float, float, float]


@dataclass(config=STRICT)
class RotorParams:
    """Per-rotor model of an X-configuration quadrotor."""

    arm_length_m: Positive
    """Distance from the centre of mass to each motor axis, m."""
    k_f_N_per_radps2: Positive
    """Thrust coefficient: thrust = k_f ω², N/(rad/s)²."""
    k_m_Nm_per_radps2: Positive
    """Drag-torque coefficient: torque = k_m ω², N·m/(rad/s)²."""
    omega_min_radps: Annotated[float, Field(ge=0)]
    """Lowest rotor speed while armed, rad/s."""
    omega_max_radps: Positive
    """Highest rotor speed, rad/s."""
    motor_time_constant_s: Positive
    """First-order lag from commanded to actual rotor speed, s."""

    @model_validator(mode="after")
    def _speed_range(self) -> RotorParams:
        if self.omega_min_radps >= self.omega_max_radps:
            raise ValueError("omega_min_radps must be below omega_max_radps")
        return self


@dataclass(config=STRICT)
class VehicleParams:
    """Rigid-body and rotor parameters of one vehicle."""

    name: str
    mass_kg: Positive
    """Total mass, kg."""
    inertia_kgm2: tuple[Vec3, Vec3, Vec3]
    """Inertia about the centre of mass in the body frame, kg·m² (symmetric, positive definite)."""
    rotor: RotorParams

    @field_validator("inertia_kgm2")
    @classmethod
    def _inertia_valid(cls, value: tuple[Vec3, Vec3, Vec3]) -> tuple[Vec3, Vec3, Vec3]:
        J = np.array(value)
        if not np.allclose(J, J.T, rtol=0, atol=1e-12 * np.abs(J).max()):
            raise ValueError("must be symmetric")
        if np.linalg.eigvalsh(J).min() <= 0:
            raise ValueError("must be positive definite (all eigenvalues > 0)")
        return value

    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kgm2, dtype=float)

    @property
    def max_thrust_N(self) -> float:
        return 4 * self.rotor.k_f_N_per_radps2 * self.rotor.omega_max_radps**2


def load_vehicle(name_or_path: str | Path) -> VehicleParams:
    """Load ``configs/vehicles/<name>.toml`` or a TOML file at a path."""
    path = find_config(name_or_path, "vehicles")
    params = load_toml(path, VehicleParams)
    if params.max_thrust_N <= params.mass_kg * 9.81:
        raise ConfigError(f"{path}: key 'rotor': maximum thrust does not exceed the weight")
    return params
