"""External disturbances on the true vehicle: composable sources of force and moment.

Every source has one verb, ``wrench(t_s, x) -> Wrench``: the force on the centre of mass in
the **world** frame (ENU, N) and the moment in the **body** frame (FLU, N·m), at time
``t_s`` (s, the plant's clock) and state ``x`` (13, ``quadcommon.state``). A source that is
naturally written in the body frame (side force, drag) rotates its force into the world frame
with the state's quaternion, so the sum of any sources is just the sum of their wrenches.
The plant calls the faster ``components(t_s, s)``, the same wrench as six plain floats. The
built-in sources write it once for any arithmetic: ``components(t_s, s, ops)`` takes its
``sin`` and ``cos`` from ``ops`` (``math`` by default; ``casadi`` gives symbolic expressions,
which the simulation study compiles into its plant step, docs/performance.md).

The paper's simulation cases (Sec. IV-A) are sums of the registered sources below:

- Case 1, eq. (roll_dist): ``d_Mx(t) = 5e-4 sin(0.75 t) + 6e-4`` N·m about body x
  (:class:`RollMoment`).
- Case 2, eq. (side_force_dist): Case 1 plus ``d_Fy(t) = 0.025 (sin t + 0.5 cos 1.5t + 0.1 t)``
  N along body y (:class:`SideForce`).
- Case 3, eq. (3d_force_dist): Case 2 plus ``d_F(x) = −(C_d/m) sign(v_b) v_b²``
  (:class:`QuadraticDrag`). We read the paper's ``(C_d/m)`` as saying that ``d_F`` enters
  ``v̇`` as an acceleration (a force per unit mass, like every other residual of ẋ in the
  paper), so the *force* is ``−C_d ⊙ sign(v_b) ⊙ v_b²`` in body axes, with ``C_d`` in
  N/(m/s)² = kg/m and ``m`` the true mass. The paper gives no ``C_d``; the default
  :data:`CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M` is explained there.

New sources are new entries in :data:`DISTURBANCES`; a new case is a scenario TOML, not code.
Every source is a STRICT pydantic dataclass, so it doubles as its own config schema.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import Field
from pydantic.dataclasses import dataclass as config_dataclass

from quadcommon.config import STRICT

__all__ = [
    "CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M",
    "DISTURBANCES",
    "ConstantForce",
    "ConstantMoment",
    "Disturbance",
    "DisturbanceSum",
    "QuadraticDrag",
    "RollMoment",
    "SideForce",
    "Wrench",
    "components_function",
    "register_disturbance",
]

Vec3 = tuple[float, float, float]
NonNegative = Annotated[float, Field(ge=0)]
Frame = Literal["body", "world"]
Components = tuple[float, float, float, float, float, float]
"""``(Fx, Fy, Fz)`` world N, then ``(Mx, My, Mz)`` body N·m."""

#: Case 3's ``C_d`` (body x, y, z), kg/m = N/(m/s)². The paper gives none. A Crazyflie's
#: measured aerodynamic drag is dominated by rotor drag, linear in speed:
#: ``F = −k_d (Σ ω_i) v`` with ``k_d = 10.2506e-7`` kg/rad (x, y) and ``k_z = 7.553e-7``
#: kg/rad (z), Förster's identification of the Crazyflie 2.0 (ETH 2015) as quoted in RotorPy's
#: ``crazyflie_params.py``. At hover of the 0.04 kg vehicle (k_f = 2.3e-8, ω = 2065 rad/s per
#: rotor, Σω = 8261 rad/s) that is 8.5e-3 N/(m/s) (x, y) and 6.2e-3 N/(m/s) (z). We take the
#: quadratic coefficient that gives the same drag at 1 m/s, the paper's training speed, so the
#: drag is 2 mN at 0.5 m/s and 34 mN at 2 m/s (vs. a 0.39 N weight). A flat-plate estimate of
#: the frame alone (½ ρ C_D A with A ≈ 1e-3..3e-3 m², C_D ≈ 1.1) gives 0.7e-3..2e-3 kg/m, so
#: this value is the stronger, rotor-inclusive end of the plausible range.
CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M: Vec3 = (8.5e-3, 8.5e-3, 6.2e-3)


@dataclass(frozen=True)
class Wrench:
    """A force on the centre of mass and a moment about it."""

    force_world_N: np.ndarray
    """(3,) force, world frame (ENU), N."""
    moment_body_Nm: np.ndarray
    """(3,) moment, body frame (FLU), N·m."""

    @staticmethod
    def zero() -> Wrench:
        return Wrench(np.zeros(3), np.zeros(3))

    @staticmethod
    def from_components(c: Sequence[float]) -> Wrench:
        return Wrench(np.array(c[0:3], dtype=float), np.array(c[3:6], dtype=float))

    def __add__(self, other: Wrench) -> Wrench:
        return Wrench(
            self.force_world_N + other.force_world_N, self.moment_body_Nm + other.moment_body_Nm
        )


@runtime_checkable
class Disturbance(Protocol):
    """Anything with ``wrench(t_s, x)``; each source documents its own frame."""

    def wrench(self, t_s: float, x: np.ndarray) -> Wrench: ...


def _body_to_world(s: Sequence[float], bx: float, by: float, bz: float) -> Vec3:
    """``R(q) b`` for the quaternion ``s[6:10]`` (same matrix as ``quat_to_rotmat``)."""
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
    r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
    r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
    return (
        r00 * bx + r01 * by + r02 * bz,
        r10 * bx + r11 * by + r12 * bz,
        r20 * bx + r21 * by + r22 * bz,
    )


class _Source:
    """Mixin: ``wrench`` from ``components``."""

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        raise NotImplementedError

    def wrench(self, t_s: float, x: np.ndarray) -> Wrench:
        return Wrench.from_components(self.components(float(t_s), np.asarray(x, float).tolist()))


def _force_in(frame: str, s: Sequence[float], f: Vec3) -> Vec3:
    return _body_to_world(s, *f) if frame == "body" else f


@config_dataclass(config=STRICT)
class RollMoment(_Source):
    """Eq. (roll_dist): ``d_Mx(t) = amplitude sin(frequency t) + offset`` about body x.

    Defaults are the paper's Case 1.
    """

    kind: Literal["roll_moment"] = "roll_moment"
    amplitude_Nm: float = 5e-4
    """Amplitude of the sinusoid, N·m."""
    frequency_radps: float = 0.75
    """Angular frequency of the sinusoid, rad/s."""
    offset_Nm: float = 6e-4
    """Constant part, N·m."""

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        mx = self.amplitude_Nm * ops.sin(self.frequency_radps * t_s) + self.offset_Nm
        return (0.0, 0.0, 0.0, mx, 0.0, 0.0)


@config_dataclass(config=STRICT)
class SideForce(_Source):
    """Eq. (side_force_dist):
    ``d_Fy(t) = gain (sin(ω1 t) + cos_weight cos(ω2 t) + ramp t)`` along the y axis of
    ``frame`` (default body y, as the issue reads the paper). Defaults are the paper's Case 2.
    """

    kind: Literal["side_force"] = "side_force"
    gain_N: float = 0.025
    """Overall scale, N."""
    sin_frequency_radps: float = 1.0
    """ω1, rad/s."""
    cos_weight: float = 0.5
    """Weight of the cosine term (dimensionless)."""
    cos_frequency_radps: float = 1.5
    """ω2, rad/s."""
    ramp_per_s: float = 0.1
    """Slope of the linear term, 1/s."""
    frame: Frame = "body"
    """Frame whose y axis the force acts along: ``"body"`` (FLU) or ``"world"`` (ENU)."""

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        fy = self.gain_N * (
            ops.sin(self.sin_frequency_radps * t_s)
            + self.cos_weight * ops.cos(self.cos_frequency_radps * t_s)
            + self.ramp_per_s * t_s
        )
        return (*_force_in(self.frame, s, (0.0, fy, 0.0)), 0.0, 0.0, 0.0)


@config_dataclass(config=STRICT)
class QuadraticDrag(_Source):
    """Eq. (3d_force_dist) read as a force: ``F_b = −C_d ⊙ sign(v_b) ⊙ v_b²`` in body axes,
    ``v_b = Rᵀ v`` (still air), rotated into the world frame. ``C_d`` defaults to
    :data:`CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M` (see there for the reasoning).
    """

    kind: Literal["quadratic_drag"] = "quadratic_drag"
    drag_coefficient_kg_per_m: tuple[NonNegative, NonNegative, NonNegative] = (
        CRAZYFLIE_DRAG_COEFFICIENT_KG_PER_M
    )
    """``C_d`` along body x, y, z, kg/m = N/(m/s)²."""

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        vx, vy, vz, qw, qx, qy, qz = s[3:10]
        # v_b = Rᵀ v: rows of Rᵀ are the columns of R.
        ub = (
            (1 - 2 * (qy * qy + qz * qz)) * vx
            + 2 * (qx * qy + qw * qz) * vy
            + 2 * (qx * qz - qw * qy) * vz
        )
        vb = (
            2 * (qx * qy - qw * qz) * vx
            + (1 - 2 * (qx * qx + qz * qz)) * vy
            + 2 * (qy * qz + qw * qx) * vz
        )
        wb = (
            2 * (qx * qz + qw * qy) * vx
            + 2 * (qy * qz - qw * qx) * vy
            + (1 - 2 * (qx * qx + qy * qy)) * vz
        )
        cx, cy, cz = self.drag_coefficient_kg_per_m
        # −C sign(v) v² written as −C v |v|.
        fx, fy, fz = _body_to_world(s, -cx * ub * abs(ub), -cy * vb * abs(vb), -cz * wb * abs(wb))
        return (fx, fy, fz, 0.0, 0.0, 0.0)


@config_dataclass(config=STRICT)
class ConstantForce(_Source):
    """A constant force ``force_N`` at the centre of mass, in ``frame`` (body or world)."""

    kind: Literal["constant_force"] = "constant_force"
    force_N: Vec3 = (0.0, 0.0, 0.0)
    """Force components in ``frame``, N."""
    frame: Frame = "world"
    """``"world"`` (ENU, fixed in space) or ``"body"`` (FLU, turns with the vehicle)."""

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        return (*_force_in(self.frame, s, self.force_N), 0.0, 0.0, 0.0)


@config_dataclass(config=STRICT)
class ConstantMoment(_Source):
    """A constant moment ``moment_body_Nm`` in the body frame."""

    kind: Literal["constant_moment"] = "constant_moment"
    moment_body_Nm: Vec3 = (0.0, 0.0, 0.0)
    """Moment in the body frame (FLU), N·m."""

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        return (0.0, 0.0, 0.0, *self.moment_body_Nm)


#: Registry of disturbance sources by the ``kind`` a scenario file names them with.
DISTURBANCES: dict[str, type] = {}


def register_disturbance(kind: str, cls: type) -> type:
    """Add a source class (a STRICT config dataclass with ``components`` or ``wrench``)."""
    if kind in DISTURBANCES:
        raise ValueError(f"disturbance kind '{kind}' is already registered")
    DISTURBANCES[kind] = cls
    return cls


for _kind, _cls in (
    ("roll_moment", RollMoment),
    ("side_force", SideForce),
    ("quadratic_drag", QuadraticDrag),
    ("constant_force", ConstantForce),
    ("constant_moment", ConstantMoment),
):
    register_disturbance(_kind, _cls)


def components_function(d: Disturbance) -> Callable[[float, Sequence[float]], Components]:
    """``(t_s, s) -> 6 floats`` for any disturbance: its ``components`` if it has one, else
    its ``wrench`` converted (slower, but any object with ``wrench`` works)."""
    fast = getattr(d, "components", None)
    if fast is not None:
        return fast

    def slow(t_s: float, s: Sequence[float]) -> Components:
        w = d.wrench(t_s, np.asarray(s[:13], dtype=float))
        return (*map(float, w.force_world_N), *map(float, w.moment_body_Nm))  # type: ignore[return-value]

    return slow


_NO_OPS: dict = {}  # the plant's float path passes nothing more (read-only)


@dataclass(frozen=True)
class DisturbanceSum:
    """The sum of several sources (no sources: no disturbance, the null object)."""

    sources: tuple[Disturbance, ...] = field(default=())

    def __post_init__(self) -> None:
        object.__setattr__(self, "_fns", tuple(components_function(d) for d in self.sources))

    def components(self, t_s: float, s: Sequence[float], ops=math) -> Components:
        """The sources' components summed in order; with ``ops`` other than ``math`` (e.g.
        ``casadi``: SX expressions of the symbols ``t_s`` and ``s``) each source computes
        in its arithmetic, and one that takes no ``ops`` (a ``wrench``-only source) raises
        TypeError."""
        fns = self._fns  # type: ignore[attr-defined]
        if not fns:
            return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        kw = _NO_OPS if ops is math else {"ops": ops}
        if len(fns) == 1:
            return fns[0](t_s, s, **kw)
        acc = [0.0] * 6
        for fn in fns:
            c = fn(t_s, s, **kw)
            for i in range(6):
                acc[i] += c[i]
        return tuple(acc)  # type: ignore[return-value]

    def wrench(self, t_s: float, x: np.ndarray) -> Wrench:
        return Wrench.from_components(self.components(float(t_s), np.asarray(x, float).tolist()))

    @property
    def is_null(self) -> bool:
        return not self.sources
