"""Reference trajectories: flat outputs of the built-in shapes, their configs and loaders.

A trajectory is anything with ``flat(t_s) -> FlatOutput``: position and its first four
derivatives plus yaw and its first two, all world ENU and SI. The built-in shapes are a
horizontal circle, a horizontal Gerono lemniscate (figure eight) and a hover point
(:data:`TRAJECTORIES`). ``groundstation.reference.flatness`` turns flat outputs into full
reference states and feed-forward wrenches.

Shapes (horizontal plane at ``height_m``; ``s`` is the phase in rad)

* **Circle**: ``p(s) = c + R [cos s, sin s]``; start point ``c + (R, 0)``, counter-clockwise.
  After the ramp its speed is exactly ``speed_mps``.
* **Lemniscate of Gerono**: ``p(s) = c + R [sin s, ½ sin 2s]``: ``radius_m`` is the half
  width along x (the figure spans ``[-R, R] × [-R/2, R/2]``), the start point is the
  crossing at the centre ``c``, first heading north-east. The phase rate is constant after
  the ramp and chosen so that the *mean* speed over a period (perimeter / period) equals
  ``speed_mps``; the instantaneous speed ``∝ |f'(s)| = R sqrt(cos² s + cos² 2s)`` varies
  between ``0.68`` (near the lobes' ends, cos² s = 3/8) and ``1.46`` (the centre crossing)
  times ``speed_mps``.

Speed ramp (both shapes): the phase rate is ``ṡ(t) = ṡ₀ σ(t / T)`` with ``T = ramp_s`` and
the degree-7 "smootherstep" ``σ(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷`` on ``[0, 1]`` (0 before,
1 after). σ', σ'' and σ''' vanish at both ends, so velocity, acceleration, jerk and snap are
continuous everywhere and all zero at ``t = 0``: the vehicle starts in hover at the start
point. For ``t ≤ 0`` the reference holds that hover. The phase is the closed-form integral
``s(t) = ṡ₀ T Σ(τ)``, ``Σ(τ) = 7τ⁵ − 14τ⁶ + 10τ⁷ − 2.5τ⁸`` (``Σ(1) = ½``), so after the
ramp ``s(t) = ṡ₀ (t − T/2)``: the vehicle lags a ramp-free reference by half the ramp time.
``ramp_s = 0`` means no ramp: ``s = ṡ₀ t`` for every ``t`` (already moving at ``t = 0``).

Yaw is constant (``yaw_rad``, default 0: body x pointing east; the authors' MPC cost pulls
q to identity, i.e. yaw 0), so every yaw derivative is zero; the flatness map itself handles
any yaw trajectory.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass as config_dataclass

from groundstation.reference.checks import check_finite, check_positive, check_vector
from quadcommon.config import STRICT, find_config, load_toml

__all__ = [
    "DEFAULT_DURATION_S",
    "DEFAULT_RAMP_S",
    "GERONO_UNIT_PERIMETER",
    "TRAJECTORIES",
    "Circle",
    "FlatOutput",
    "FlatSamples",
    "Hover",
    "Lemniscate",
    "Trajectory",
    "TrajectoryConfig",
    "load_trajectory",
    "load_trajectory_config",
    "make_trajectory",
    "sample_flat",
    "smootherstep7",
]

Array = NDArray[np.float64]

DEFAULT_RAMP_S = 2.0

#: Default flight duration of the paper's simulation study, s (Sec. IV-A: "15 seconds").
DEFAULT_DURATION_S = 15.0


# --------------------------------------------------------------------------------------
# Flat outputs
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlatOutput:
    """The flat output of a quadrotor and its derivatives at one instant (world ENU, SI)."""

    position_m: Array
    """Position p, m, world ENU, shape (3,)."""
    velocity_mps: Array
    """ṗ, m/s, world ENU, (3,)."""
    acceleration_mps2: Array
    """p̈ (kinematic, gravity excluded: hover is 0), m/s², world ENU, (3,)."""
    jerk_mps3: Array
    """p⃛, m/s³, world ENU, (3,)."""
    snap_mps4: Array
    """p⁽⁴⁾, m/s⁴, world ENU, (3,)."""
    yaw_rad: float
    """Yaw ψ, rad: angle from world x (east) to the body x axis projected on the horizontal."""
    yaw_rate_radps: float = 0.0
    """ψ̇, rad/s."""
    yaw_accel_radps2: float = 0.0
    """ψ̈, rad/s²."""


@dataclass(frozen=True)
class FlatSamples:
    """Flat outputs at K instants: the fields of :class:`FlatOutput` with a leading axis K."""

    t_s: Array
    """Sample times, s, (K,)."""
    position_m: Array
    """m, world ENU, (K, 3)."""
    velocity_mps: Array
    """m/s, world ENU, (K, 3)."""
    acceleration_mps2: Array
    """m/s², world ENU, gravity excluded, (K, 3)."""
    jerk_mps3: Array
    """m/s³, world ENU, (K, 3)."""
    snap_mps4: Array
    """m/s⁴, world ENU, (K, 3)."""
    yaw_rad: Array
    """rad, (K,)."""
    yaw_rate_radps: Array
    """rad/s, (K,)."""
    yaw_accel_radps2: Array
    """rad/s², (K,)."""

    def __len__(self) -> int:
        return self.t_s.shape[0]

    def at(self, k: int) -> FlatOutput:
        """Sample ``k`` as a :class:`FlatOutput`."""
        return FlatOutput(
            position_m=self.position_m[k].copy(),
            velocity_mps=self.velocity_mps[k].copy(),
            acceleration_mps2=self.acceleration_mps2[k].copy(),
            jerk_mps3=self.jerk_mps3[k].copy(),
            snap_mps4=self.snap_mps4[k].copy(),
            yaw_rad=float(self.yaw_rad[k]),
            yaw_rate_radps=float(self.yaw_rate_radps[k]),
            yaw_accel_radps2=float(self.yaw_accel_radps2[k]),
        )

    @staticmethod
    def stack(t_s: ArrayLike, outputs: list[FlatOutput]) -> FlatSamples:
        """Stack single flat outputs (for trajectories without a vectorised ``flat_batch``)."""
        return FlatSamples(
            t_s=np.asarray(t_s, dtype=float).reshape(-1),
            position_m=np.array([o.position_m for o in outputs], dtype=float).reshape(-1, 3),
            velocity_mps=np.array([o.velocity_mps for o in outputs], dtype=float).reshape(-1, 3),
            acceleration_mps2=np.array([o.acceleration_mps2 for o in outputs], dtype=float).reshape(
                -1, 3
            ),
            jerk_mps3=np.array([o.jerk_mps3 for o in outputs], dtype=float).reshape(-1, 3),
            snap_mps4=np.array([o.snap_mps4 for o in outputs], dtype=float).reshape(-1, 3),
            yaw_rad=np.array([o.yaw_rad for o in outputs], dtype=float),
            yaw_rate_radps=np.array([o.yaw_rate_radps for o in outputs], dtype=float),
            yaw_accel_radps2=np.array([o.yaw_accel_radps2 for o in outputs], dtype=float),
        )


@runtime_checkable
class Trajectory(Protocol):
    """The interface of a reference: one verb, ``flat(t_s)``.

    Built-in trajectories also have ``duration_hint_s`` (the intended flight length, s) and
    a vectorised ``flat_batch(t_s: (K,)) -> FlatSamples`` that :func:`sample_flat` uses.
    """

    def flat(self, t_s: float) -> FlatOutput: ...


def sample_flat(traj: Trajectory, t_s: ArrayLike) -> FlatSamples:
    """Flat outputs of ``traj`` at the times ``t_s`` (K,), vectorised when ``traj`` allows."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    if not np.all(np.isfinite(t)):
        raise ValueError("sample times must be finite")
    batch = getattr(traj, "flat_batch", None)
    if batch is not None:
        return batch(t)
    return FlatSamples.stack(t, [traj.flat(float(tk)) for tk in t])


# --------------------------------------------------------------------------------------
# Speed ramp and phase
# --------------------------------------------------------------------------------------


def smootherstep7(tau: ArrayLike) -> tuple[Array, Array, Array, Array, Array]:
    """Degree-7 smootherstep on ``[0, 1]`` (clamped outside) with its integral and derivatives.

    Returns ``(Σ, σ, σ', σ'', σ''')`` where ``σ(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷`` and
    ``Σ(τ) = ∫₀^τ σ = 7τ⁵ − 14τ⁶ + 10τ⁷ − 2.5τ⁸``; for ``τ > 1``, ``Σ = ½ + (τ − 1)``.
    """
    tau = np.asarray(tau, dtype=float)
    c = np.clip(tau, 0.0, 1.0)
    c2 = c * c
    c3 = c2 * c
    c4 = c2 * c2
    integral = c4 * c * (7.0 + c * (-14.0 + c * (10.0 - 2.5 * c))) + np.maximum(tau - 1.0, 0.0)
    sigma = c4 * (35.0 + c * (-84.0 + c * (70.0 - 20.0 * c)))
    d1 = c3 * (140.0 + c * (-420.0 + c * (420.0 - 140.0 * c)))
    d2 = c2 * (420.0 + c * (-1680.0 + c * (2100.0 - 840.0 * c)))
    d3 = c * (840.0 + c * (-5040.0 + c * (8400.0 - 4200.0 * c)))
    return integral, sigma, d1, d2, d3


def _phase(t_s: Array, rate_radps: float, ramp_s: float) -> tuple[Array, ...]:
    """Phase ``s`` and its first four time derivatives under the smootherstep ramp."""
    if ramp_s == 0.0:
        zero = np.zeros_like(t_s)
        return rate_radps * t_s, np.full_like(t_s, rate_radps), zero, zero, zero
    integral, sigma, d1, d2, d3 = smootherstep7(t_s / ramp_s)
    return (
        rate_radps * ramp_s * integral,
        rate_radps * sigma,
        rate_radps * d1 / ramp_s,
        rate_radps * d2 / ramp_s**2,
        rate_radps * d3 / ramp_s**3,
    )


def _chain_rule(f: tuple[Array, ...], s: tuple[Array, ...]) -> tuple[Array, ...]:
    """Time derivatives 0..4 of ``f(s(t))`` (Faà di Bruno) from ``f⁽ᵏ⁾(s)`` (K, n) and ``s⁽ᵏ⁾``."""
    f0, f1, f2, f3, f4 = f
    _, s1, s2, s3, s4 = (sk[:, None] for sk in s)
    return (
        f0,
        f1 * s1,
        f2 * s1**2 + f1 * s2,
        f3 * s1**3 + 3.0 * f2 * s1 * s2 + f1 * s3,
        f4 * s1**4 + 6.0 * f3 * s1**2 * s2 + f2 * (3.0 * s2**2 + 4.0 * s1 * s3) + f1 * s4,
    )


def _planar_samples(
    t_s: Array,
    curve: tuple[Array, ...],
    phase: tuple[Array, ...],
    center_m: tuple[float, float],
    height_m: float,
    yaw_rad: float,
) -> FlatSamples:
    derivs = _chain_rule(curve, phase)
    k = t_s.shape[0]
    out = []
    for order, d in enumerate(derivs):
        full = np.zeros((k, 3))
        full[:, :2] = d
        if order == 0:
            full[:, 0] += center_m[0]
            full[:, 1] += center_m[1]
            full[:, 2] = height_m
        out.append(full)
    zero = np.zeros(k)
    return FlatSamples(t_s, *out, np.full(k, yaw_rad), zero, zero.copy())


def _single(samples: FlatSamples) -> FlatOutput:
    return samples.at(0)


# --------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------


def _gerono_unit_perimeter(n: int = 4096) -> float:
    """Perimeter of ``[sin s, ½ sin 2s]``: ``∫₀^{2π} sqrt(cos² s + cos² 2s) ds``.

    The integrand is smooth, periodic and never zero, so the trapezoid rule on a uniform
    grid converges geometrically; 4096 nodes give machine precision.
    """
    s = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return float(2.0 * np.pi * np.mean(np.sqrt(np.cos(s) ** 2 + np.cos(2.0 * s) ** 2)))


#: Perimeter of the unit-radius Gerono lemniscate (≈ 6.0972), m per m of radius.
GERONO_UNIT_PERIMETER = _gerono_unit_perimeter()


@dataclass(frozen=True)
class _PlanarShape(ABC):
    """A closed curve in a horizontal plane, flown at a ramped phase rate."""

    radius_m: float
    """Circle radius / lemniscate half width along x, m."""
    speed_mps: float
    """Nominal speed after the ramp, m/s (lemniscate: mean over a period)."""
    height_m: float = 1.0
    """Constant height z, m, world ENU."""
    center_m: tuple[float, float] = (0.0, 0.0)
    """Centre (x, y), m, world ENU."""
    ramp_s: float = DEFAULT_RAMP_S
    """Duration of the smootherstep speed ramp from hover, s (0: no ramp)."""
    yaw_rad: float = 0.0
    """Constant yaw, rad (0: body x east)."""
    duration_hint_s: float = DEFAULT_DURATION_S
    """Intended flight duration, s (used by studies; the reference is defined for all t)."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        object.__setattr__(self, "radius_m", check_positive(f"{name}.radius_m", self.radius_m))
        object.__setattr__(self, "speed_mps", check_positive(f"{name}.speed_mps", self.speed_mps))
        object.__setattr__(self, "height_m", check_finite(f"{name}.height_m", self.height_m))
        object.__setattr__(self, "yaw_rad", check_finite(f"{name}.yaw_rad", self.yaw_rad))
        object.__setattr__(self, "center_m", check_vector(f"{name}.center_m", self.center_m, 2))
        ramp = float(self.ramp_s)
        if not (math.isfinite(ramp) and ramp >= 0.0):
            raise ValueError(f"{name}.ramp_s must be finite and >= 0, got {self.ramp_s!r}")
        object.__setattr__(self, "ramp_s", ramp)
        object.__setattr__(
            self,
            "duration_hint_s",
            check_positive(f"{name}.duration_hint_s", self.duration_hint_s),
        )

    @property
    @abstractmethod
    def phase_rate_radps(self) -> float:
        """Phase rate ``ṡ₀`` after the ramp, rad/s."""

    @abstractmethod
    def _curve(self, s: Array) -> tuple[Array, ...]:
        """The planar curve ``f(s)`` (K, 2) and its derivatives 1..4 in the phase ``s``."""

    def flat_batch(self, t_s: ArrayLike) -> FlatSamples:
        """Flat outputs at the times ``t_s`` (K,), s."""
        t = np.asarray(t_s, dtype=float).reshape(-1)
        phase = _phase(t, self.phase_rate_radps, self.ramp_s)
        return _planar_samples(
            t, self._curve(phase[0]), phase, self.center_m, self.height_m, self.yaw_rad
        )

    def flat(self, t_s: float) -> FlatOutput:
        """Flat output at time ``t_s``, s."""
        return _single(self.flat_batch(np.array([float(t_s)])))

    @classmethod
    def from_config(cls, cfg: TrajectoryConfig) -> _PlanarShape:
        assert cfg.radius_m is not None and cfg.speed_mps is not None  # checked by the schema
        return cls(
            radius_m=cfg.radius_m,
            speed_mps=cfg.speed_mps,
            height_m=cfg.height_m,
            center_m=cfg.center_m,
            ramp_s=cfg.ramp_s,
            yaw_rad=cfg.yaw_rad,
            duration_hint_s=cfg.duration_s,
        )


@dataclass(frozen=True)
class Circle(_PlanarShape):
    """Horizontal circle ``c + R [cos s, sin s]`` at constant speed after the ramp."""

    @property
    def phase_rate_radps(self) -> float:
        return self.speed_mps / self.radius_m

    @property
    def period_s(self) -> float:
        """Time per lap after the ramp, s."""
        return 2.0 * np.pi / self.phase_rate_radps

    def _curve(self, s: Array) -> tuple[Array, ...]:
        # d^k/ds^k [cos s, sin s] = [cos(s + kπ/2), sin(s + kπ/2)]
        c, sn = np.cos(s), np.sin(s)
        r = self.radius_m
        rows = ((c, sn), (-sn, c), (-c, -sn), (sn, -c), (c, sn))
        return tuple(r * np.stack(row, axis=-1) for row in rows)


@dataclass(frozen=True)
class Lemniscate(_PlanarShape):
    """Horizontal lemniscate of Gerono ``c + R [sin s, ½ sin 2s]`` (figure eight).

    Constant phase rate after the ramp, chosen so that the mean speed over a period equals
    ``speed_mps`` (see the module docstring).
    """

    @property
    def phase_rate_radps(self) -> float:
        return 2.0 * np.pi * self.speed_mps / (self.radius_m * GERONO_UNIT_PERIMETER)

    @property
    def period_s(self) -> float:
        """Time per figure eight after the ramp, s."""
        return 2.0 * np.pi / self.phase_rate_radps

    def _curve(self, s: Array) -> tuple[Array, ...]:
        # x = R sin s, y = (R/2) sin 2s; d^k/ds^k sin(ns) = n^k sin(ns + kπ/2)
        r = self.radius_m
        s1, c1 = np.sin(s), np.cos(s)
        s2, c2 = np.sin(2.0 * s), np.cos(2.0 * s)
        xs = (s1, c1, -s1, -c1, s1)
        ys = (0.5 * s2, c2, -2.0 * s2, -4.0 * c2, 8.0 * s2)
        return tuple(r * np.stack((x, y), axis=-1) for x, y in zip(xs, ys, strict=True))


@dataclass(frozen=True)
class Hover:
    """Hold ``position_m`` (world ENU, m) with constant yaw; every derivative is zero."""

    position_m: tuple[float, float, float] = field(default=(0.0, 0.0, 1.0))
    """Hover point, m, world ENU."""
    yaw_rad: float = 0.0
    """Constant yaw, rad."""
    duration_hint_s: float = DEFAULT_DURATION_S
    """Intended flight duration, s."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", check_vector("Hover.position_m", self.position_m, 3))
        object.__setattr__(self, "yaw_rad", check_finite("Hover.yaw_rad", self.yaw_rad))
        object.__setattr__(
            self, "duration_hint_s", check_positive("Hover.duration_hint_s", self.duration_hint_s)
        )

    def flat_batch(self, t_s: ArrayLike) -> FlatSamples:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        k = t.shape[0]
        zero3 = np.zeros((k, 3))
        zero = np.zeros(k)
        pos = np.tile(np.array(self.position_m), (k, 1))
        return FlatSamples(
            t, pos, zero3, zero3.copy(), zero3.copy(), zero3.copy(), np.full(k, self.yaw_rad),
            zero, zero.copy(),
        )  # fmt: skip

    def flat(self, t_s: float) -> FlatOutput:
        return _single(self.flat_batch(np.array([float(t_s)])))

    @classmethod
    def from_config(cls, cfg: TrajectoryConfig) -> Hover:
        return cls(
            position_m=(cfg.center_m[0], cfg.center_m[1], cfg.height_m),
            yaw_rad=cfg.yaw_rad,
            duration_hint_s=cfg.duration_s,
        )


#: Registry of trajectory shapes: a new shape is a new entry with ``from_config``.
TRAJECTORIES: dict[str, type] = {"circle": Circle, "lemniscate": Lemniscate, "hover": Hover}


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------

PositiveFloat = Annotated[float, Field(gt=0)]


@config_dataclass(config=STRICT)
class TrajectoryConfig:
    """A reference trajectory as written in ``configs/trajectories/*.toml`` (top-level keys)."""

    shape: Literal["circle", "lemniscate", "hover"]
    """Key of :data:`TRAJECTORIES`."""
    height_m: float
    """Flight height z, m, world ENU (hover: the hover point's z)."""
    radius_m: PositiveFloat | None = None
    """Circle radius / lemniscate half width, m; required for circle and lemniscate."""
    speed_mps: PositiveFloat | None = None
    """Nominal speed after the ramp, m/s (lemniscate: mean over a period); required likewise."""
    ramp_s: Annotated[float, Field(ge=0)] = DEFAULT_RAMP_S
    """Smootherstep speed-ramp duration from hover, s."""
    center_m: tuple[float, float] = (0.0, 0.0)
    """Centre (x, y) of the shape / hover point, m, world ENU."""
    yaw_rad: float = 0.0
    """Constant yaw, rad."""
    duration_s: PositiveFloat = DEFAULT_DURATION_S
    """Intended flight duration, s."""

    @model_validator(mode="after")
    def _shape_keys(self) -> TrajectoryConfig:
        if self.shape == "hover":
            extra = [k for k in ("radius_m", "speed_mps") if getattr(self, k) is not None]
            if extra:
                raise ValueError(f"shape 'hover' takes no {' or '.join(extra)}")
        else:
            missing = [k for k in ("radius_m", "speed_mps") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"shape '{self.shape}' needs {' and '.join(missing)}")
        return self


def make_trajectory(cfg: TrajectoryConfig) -> Trajectory:
    """Build the trajectory a config describes (through :data:`TRAJECTORIES`)."""
    try:
        cls = TRAJECTORIES[cfg.shape]
    except KeyError:
        raise ValueError(
            f"unknown trajectory shape '{cfg.shape}'; known: {', '.join(sorted(TRAJECTORIES))}"
        ) from None
    return cls.from_config(cfg)


def load_trajectory_config(name_or_path: str | Path) -> TrajectoryConfig:
    """Read ``configs/trajectories/<name>.toml`` (or a TOML file at a path)."""
    return load_toml(find_config(name_or_path, "trajectories"), TrajectoryConfig)


def load_trajectory(name_or_path: str | Path) -> Trajectory:
    """Load and build a trajectory by config name (``"circle_3m_1mps"``) or path."""
    return make_trajectory(load_trajectory_config(name_or_path))
