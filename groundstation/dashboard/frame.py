"""What the dashboard shows at one instant: :class:`DashboardFrame`, and the command names.

The station builds one frame per control step and hands it to ``Dashboard.push``. Every
array is copied and made read-only here, so the station may reuse its own buffers and the
dashboard may keep the frame in its history without either side seeing the other's writes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

__all__ = ["COMMANDS", "DashboardFrame"]

COMMANDS = (
    "arm",
    "takeoff",
    "land",
    "start_trajectory",
    "stop_trajectory",
    "switch_controller",
    "emergency_land",
)
"""Names passed to ``on_command(name, arg)``; only ``switch_controller`` has an argument
(the controller's name), the others get ``None``."""

_QUAT_NORM_TOL = 1e-3  # a unit quaternion off by more than this is an upstream bug


def _vector(name: str, value: object, size: int) -> np.ndarray:
    # The station builds a frame every control step, so this is kept to a few µs: the common
    # float64 array is copied directly (the caller may reuse its buffer), and finiteness is
    # checked on Python floats (a sum is finite iff every term is, barring overflow).
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,):
        arr = value.copy()
    else:
        arr = np.array(value, dtype=float)
        if arr.shape != (size,):
            raise ValueError(f"DashboardFrame.{name} needs shape ({size},), got {arr.shape}")
    values = arr.tolist()
    if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
        raise ValueError(f"DashboardFrame.{name} must be finite, got {arr}")
    arr.flags.writeable = False
    return arr


def _optional_vector(name: str, value: object, size: int) -> np.ndarray | None:
    return None if value is None else _vector(name, value, size)


def _scalar(name: str, value: object, *, allow_nan: bool = False, min_value: float = -math.inf):
    x = float(value)  # type: ignore[arg-type]
    if math.isnan(x):
        if allow_nan:
            return x
        raise ValueError(f"DashboardFrame.{name} is NaN")
    if not math.isfinite(x) or x < min_value:
        raise ValueError(f"DashboardFrame.{name} must be finite and ≥ {min_value}, got {x}")
    return x


@dataclass(frozen=True, eq=False)  # arrays: identity, not elementwise, equality
class DashboardFrame:
    """The station's state at time ``t_s``, as the dashboard draws it (SI units)."""

    t_s: float
    """Station time, s (monotonic; the plots' x axis)."""
    p_m: np.ndarray
    """Vehicle position, m, world ENU (3)."""
    v_mps: np.ndarray
    """Vehicle velocity, m/s, world ENU (3)."""
    q_wxyz: np.ndarray
    """Attitude quaternion [qw, qx, qy, qz], body FLU → world ENU (4), unit norm."""
    p_ref_m: np.ndarray
    """Reference position, m, world ENU (3)."""
    v_ref_mps: np.ndarray
    """Reference velocity, m/s, world ENU (3)."""
    sigma_hat: Mapping[str, np.ndarray] = field(default_factory=dict)
    """L1 estimates by name, the name carrying unit and frame, e.g.
    ``{"σ̂ (m/s², world)": array(3)}`` for the translational L1, or matched and unmatched
    parts of the full-state one. One plot per entry; a vector keeps its length."""
    u_l1_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """L1 control acceleration u_L1, m/s², world (3); zeros without L1."""
    accel_cmd_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Commanded kinematic acceleration sent to the vehicle, m/s², world ENU, gravity
    excluded (hover = 0) (3)."""
    solve_time_s: float = math.nan
    """Wall time of this step's MPC solve, s (NaN: no solve this step)."""
    loop_latency_s: float = math.nan
    """Mocap sample to setpoint sent, s (NaN: unknown)."""
    mocap_rate_hz: float = math.nan
    """Rate of mocap samples received, Hz, over the station's own window."""
    mocap_age_s: float = math.nan
    """Age of the newest mocap sample when the frame was made, s."""
    heartbeats_seen: int = 0
    """Vehicle HEARTBEATs received since the link opened."""
    packet_loss_frac: float = 0.0
    """Fraction of MAVLink packets lost (sequence gaps), 0–1."""
    armed: bool = False
    mode: str = ""
    """Vehicle flight mode as reported (e.g. ``"OFFBOARD"``)."""
    controller: str = ""
    """Name of the controller flying (a ``configs/controllers`` name)."""
    fallback_counts: Mapping[str, int] = field(default_factory=dict)
    """MPC fallback counters by kind, e.g. ``{"shifted": 0, "hover": 0, "overruns": 2}``."""
    payload_attached: bool = False
    payload_p_m: np.ndarray | None = None
    """Payload position, m, world ENU (3), if known; drawn with its cable when attached."""
    mocap_marker_p_m: np.ndarray | None = None
    """Raw mocap marker (rigid-body origin) position, m, world ENU (3), if known."""

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: normalise fields once, here
        put(self, "t_s", _scalar("t_s", self.t_s))
        for name in ("p_m", "v_mps", "p_ref_m", "v_ref_mps", "u_l1_mps2", "accel_cmd_mps2"):
            put(self, name, _vector(name, getattr(self, name), 3))
        q = _vector("q_wxyz", self.q_wxyz, 4)
        if abs(math.sqrt(sum(c * c for c in q.tolist())) - 1.0) > _QUAT_NORM_TOL:
            raise ValueError(f"DashboardFrame.q_wxyz must be a unit quaternion, got {q}")
        put(self, "q_wxyz", q)
        sigma = {}
        for key, vec in self.sigma_hat.items():
            n = np.size(vec)
            if n == 0:
                raise ValueError(f"DashboardFrame.sigma_hat[{key!r}] is empty")
            sigma[str(key)] = _vector(f"sigma_hat[{key!r}]", np.reshape(vec, -1), n)
        put(self, "sigma_hat", MappingProxyType(sigma))
        for name in ("solve_time_s", "loop_latency_s", "mocap_rate_hz", "mocap_age_s"):
            put(self, name, _scalar(name, getattr(self, name), allow_nan=True, min_value=0.0))
        put(self, "heartbeats_seen", int(self.heartbeats_seen))
        loss = _scalar("packet_loss_frac", self.packet_loss_frac)
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"DashboardFrame.packet_loss_frac must be in [0, 1], got {loss}")
        put(self, "packet_loss_frac", loss)
        put(self, "fallback_counts", MappingProxyType(dict(self.fallback_counts)))
        put(self, "payload_p_m", _optional_vector("payload_p_m", self.payload_p_m, 3))
        put(
            self,
            "mocap_marker_p_m",
            _optional_vector("mocap_marker_p_m", self.mocap_marker_p_m, 3),
        )
