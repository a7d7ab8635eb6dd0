"""The vehicle's MAVLink side: offboard rules and failsafes (pure), a telemetry scheduler (pure),
and a PX4-dialect MAVLink 2 endpoint over UDP (the I/O edge).

Offboard rules (:class:`Commander`, no I/O, time passed in)
------------------------------------------------------------
* A setpoint is *valid* when every used field is finite and within the configured ranges;
  invalid ones are counted (:class:`Reject`) and never applied. Valid setpoints are the
  "proof of life" of the stream, even while disarmed.
* A disarmed vehicle never applies setpoints (they are counted as ``DISARMED``); after
  arming, only setpoints received while armed are tracked.
* OFFBOARD can be entered only while the stream is alive (a valid setpoint within
  ``offboard_loss_timeout_s``). Until the first armed setpoint arrives it holds position.
* Offboard loss: when no valid setpoint has arrived for longer than
  ``offboard_loss_timeout_s`` (default 0.5 s, the Crazyflie commander watchdog; PX4's
  COM_OF_LOSS_T is 1 s) the vehicle levels and holds the height it had (mode FAILSAFE_HOLD,
  shown as PX4 ALTCTL), then after ``land_after_s`` more it lands (LAND, shown as PX4
  AUTO.LAND) and disarms on touchdown. It stays there until a client commands a mode again
  (like PX4, a resumed stream alone does not re-enter OFFBOARD).
* Re-engaging after an offboard loss: until OFFBOARD has been entered again, switching to it
  also needs the current setpoint stream (valid setpoints with no gap longer than
  ``offboard_loss_timeout_s``) to have run for ``reengage_stream_s`` (default 1 s, PX4's
  advice for entering offboard); earlier requests get TEMPORARILY_REJECTED and are counted
  as ``REENGAGE_TOO_EARLY``. A ground station that died and came back must prove a steady
  stream before it flies the vehicle again.

MAVLink endpoint (:class:`MavlinkEndpoint`)
-------------------------------------------
PX4 dialect: sysid 1 / compid 1, HEARTBEAT at 1 Hz as MAV_TYPE_QUADROTOR + MAV_AUTOPILOT_PX4,
custom mode ``main << 16 | sub << 24`` (OFFBOARD = main 6). Every COMMAND_LONG (and
COMMAND_INT) addressed to us is answered with a COMMAND_ACK. SET_POSITION_TARGET_LOCAL_NED is
accepted in MAV_FRAME_LOCAL_NED with type_mask 3135 (acceleration) or 3072 (position +
velocity + acceleration); NED -> ENU happens here and only here (through ``frames``).

The endpoint owns a plain UDP socket and feeds pymavlink's parser one datagram at a time
(the parser is reset between datagrams, so a garbage datagram cannot swallow the next one).
It does *not* use ``mavutil``'s ``udpin``, which adds every sender to its client list: here
telemetry goes only to the authorised GCS address (the first source that sends a valid
MAVLink frame, or a configured one), and datagrams from any other address are counted as
``FOREIGN_SOURCE`` and dropped. Bad CRC, bad framing, unknown message ids, wrong target ids,
unsupported frames or masks and non-finite fields are counted and never applied; a datagram
that does not start with a MAVLink start byte is rejected whole without parsing (senders put
whole frames in a datagram), so floods of garbage stay cheap. Every datagram ends in a
counter: ``received`` (by message type) or a reject reason.

With ``[link] signing_key_file`` set (``firmware_sim.signing``), every frame must be MAVLink 2,
correctly signed with the shared key, fresh and not replayed; refusals are counted by reason
in ``endpoint.signing.rejected``, only a signed frame can make its sender the GCS, everything
sent is signed, and the tlog holds the frames with their signatures stripped.

Telemetry (sim time, so lockstep runs give the same stream): ATTITUDE_QUATERNION, HIGHRES_IMU
(body specific force and rates, FRD), LOCAL_POSITION_NED, SYS_STATUS, EXTENDED_SYS_STATE, at
the configured rates, changeable by MAV_CMD_SET_MESSAGE_INTERVAL. HEARTBEAT runs on the wall
clock, so that a client discovers a lockstep vehicle before its first step.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import select
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from pydantic import Field
from pydantic.dataclasses import dataclass as config_dataclass

from firmware_sim import frames
from firmware_sim.config import STRICT
from firmware_sim.firmware.mellinger import PositionSetpoint
from firmware_sim.rotation import quat_to_rotmat
from firmware_sim.signing import Signing, load_key, strip_signature
from firmware_sim.state import OMEGA, POS, QUAT, VEL

os.environ["MAVLINK20"] = "1"  # before pymavlink.mavutil is imported (MAVLink 2 framing)
from pymavlink import mavutil

mavlink = mavutil.mavlink
log = logging.getLogger("firmware_sim")

__all__ = [
    "TYPE_MASK_ACCEL",
    "TYPE_MASK_POS_VEL_ACCEL",
    "Commander",
    "CommanderParams",
    "FlightMode",
    "LinkParams",
    "MavlinkEndpoint",
    "OffboardSetpoint",
    "Reject",
    "TelemetryRates",
    "TelemetryScheduler",
    "VehicleSnapshot",
    "Verdict",
    "parse_address",
    "parse_datagram",
    "setpoint_from_mavlink",
    "specific_force_body",
]

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]

#: Acceleration only: position, velocity, yaw and yaw rate ignored (what MAVSDK sends).
TYPE_MASK_ACCEL = 3135
#: Position + velocity + acceleration feed-forward; yaw and yaw rate ignored.
TYPE_MASK_POS_VEL_ACCEL = 3072

# PX4 custom main modes and AUTO sub modes (px4_custom_mode.h).
_PX4_MAIN_ALTCTL, _PX4_MAIN_AUTO, _PX4_MAIN_OFFBOARD = 2, 4, 6
_PX4_AUTO_TAKEOFF, _PX4_AUTO_LOITER, _PX4_AUTO_LAND = 2, 3, 6


# --------------------------------------------------------------------------- pure: rules


class Reject(enum.Enum):
    """Why an input was not applied (each has a counter)."""

    BAD_FRAME = "bad_frame"  # bad CRC, bad prefix, bad flags, truncated frame
    UNKNOWN_MESSAGE = "unknown_message"  # a message id the dialect does not know
    FOREIGN_SOURCE = "foreign_source"  # a datagram from an address that is not the GCS
    WRONG_TARGET = "wrong_target"  # addressed to another system / component
    UNSUPPORTED_FRAME = "unsupported_frame"  # setpoint not in MAV_FRAME_LOCAL_NED
    UNSUPPORTED_TYPE_MASK = "unsupported_type_mask"  # not 3135 or 3072
    NON_FINITE = "non_finite"  # NaN or inf in a used field
    OUT_OF_RANGE = "out_of_range"  # beyond the configured limits
    DISARMED = "disarmed"  # a valid setpoint while disarmed (seen, not applied)
    UNSUPPORTED_COMMAND = "unsupported_command"  # a COMMAND_LONG we do not implement
    REENGAGE_TOO_EARLY = "reengage_too_early"  # OFFBOARD after a loss, stream not long enough


class Verdict(enum.Enum):
    """Outcome of a command (mapped to MAV_RESULT at the edge)."""

    ACCEPTED = "accepted"
    TEMPORARILY_REJECTED = "temporarily_rejected"
    DENIED = "denied"
    UNSUPPORTED = "unsupported"


class FlightMode(enum.Enum):
    """Flight modes with their PX4 (main, sub) custom mode."""

    HOLD = (_PX4_MAIN_AUTO, _PX4_AUTO_LOITER)
    TAKEOFF = (_PX4_MAIN_AUTO, _PX4_AUTO_TAKEOFF)
    LAND = (_PX4_MAIN_AUTO, _PX4_AUTO_LAND)
    OFFBOARD = (_PX4_MAIN_OFFBOARD, 0)
    FAILSAFE_HOLD = (_PX4_MAIN_ALTCTL, 0)  # level and hold height after offboard loss

    @property
    def px4_custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)


@config_dataclass(config=STRICT)
class CommanderParams:
    """Offboard rules and failsafe timings (``[commander]`` of ``configs/emulator/*.toml``)."""

    offboard_loss_timeout_s: Positive = 0.5
    """No valid setpoint for longer than this -> level and hold height, s (Crazyflie 0.5 s)."""
    land_after_s: NonNegative = 1.5
    """Time in the level-and-hold failsafe before landing, s (Crazyflie cuts motors at 2 s)."""
    land_speed_mps: Positive = 0.5
    """Descent speed when landing, m/s."""
    takeoff_height_m: Positive = 1.0
    """Height above ground for NAV_TAKEOFF when param7 is not a usable number, m."""
    ground_z_m: float = 0.0
    """Height of the ground in world ENU z, m."""
    landed_height_m: Positive = 0.03
    """Below ``ground_z_m`` + this while landing counts as touchdown (then disarm), m."""
    max_acceleration_mps2: Positive = 20.0
    """Largest accepted |acceleration setpoint| per axis, m/s²."""
    max_velocity_mps: Positive = 10.0
    """Largest accepted |velocity setpoint| per axis, m/s."""
    max_position_m: Positive = 100.0
    """Largest accepted |position setpoint| per axis, m."""
    reengage_stream_s: NonNegative = 1.0
    """After an offboard-loss failsafe, OFFBOARD is entered again only once the setpoint
    stream has run this long, s (PX4 docs: stream for more than 1 s before switching)."""


@dataclass(frozen=True)
class OffboardSetpoint:
    """An offboard setpoint in the project's frames (world ENU), as received."""

    acceleration_world_mps2: np.ndarray
    """Kinematic acceleration, world ENU, m/s², gravity excluded (hover = 0)."""
    position_world_m: np.ndarray | None = None
    """Position, world ENU, m; None = not commanded (type_mask 3135)."""
    velocity_world_mps: np.ndarray | None = None
    """Velocity, world ENU, m/s; None = not commanded."""
    yaw_rad: float | None = None
    """Heading about ENU z, rad; None = keep the current heading setpoint."""


@dataclass
class Commander:
    """Arming, modes, offboard watchdog and failsafes; turns them into a firmware setpoint.

    Every method takes the simulation time ``t_s`` and, where the rule needs it, the true
    state ``x`` (13,) the firmware also uses (the on-board estimate is assumed exact).
    """

    params: CommanderParams = field(default_factory=CommanderParams)
    armed: bool = False
    mode: FlightMode = FlightMode.HOLD
    rejected: Counter = field(default_factory=Counter)
    """Counts of :class:`Reject` reasons for setpoints and commands."""
    last_valid_setpoint_t_s: float = -math.inf
    stream_since_t_s: float = -math.inf
    """When the current setpoint stream began (its first valid setpoint after a gap longer
    than ``offboard_loss_timeout_s``), s."""
    reengage_guard: bool = False
    """Set by an offboard-loss failsafe; cleared when OFFBOARD is entered again."""
    setpoint: OffboardSetpoint | None = None
    """The latest valid setpoint received while armed (None: none yet)."""
    mode_since_t_s: float = 0.0
    hold_position_world_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_sp_rad: float = 0.0
    mode_log: list[tuple[float, FlightMode]] = field(default_factory=list)
    """(time, mode) for every mode change, for tests and logs."""
    _cache: tuple | None = field(default=None, repr=False, compare=False)

    # ---- inputs

    def stream_alive(self, t_s: float) -> bool:
        return t_s - self.last_valid_setpoint_t_s <= self.params.offboard_loss_timeout_s

    def validate(self, sp: OffboardSetpoint) -> Reject | None:
        """Why ``sp`` must not be applied, or None if it is fine."""
        p = self.params
        parts = [(sp.acceleration_world_mps2, p.max_acceleration_mps2)]
        if sp.position_world_m is not None:
            parts.append((sp.position_world_m, p.max_position_m))
        if sp.velocity_world_mps is not None:
            parts.append((sp.velocity_world_mps, p.max_velocity_mps))
        values = []
        for v, lim in parts:
            a = np.asarray(v, dtype=float)
            if a.shape != (3,):
                return Reject.NON_FINITE
            xs = a.tolist()  # plain floats: this runs for every setpoint, 100+ times a second
            if not all(map(math.isfinite, xs)):
                return Reject.NON_FINITE
            values.append((xs, lim))
        if sp.yaw_rad is not None and not math.isfinite(sp.yaw_rad):
            return Reject.NON_FINITE
        if any(abs(x) > lim for xs, lim in values for x in xs):
            return Reject.OUT_OF_RANGE
        return None

    def submit_setpoint(self, t_s: float, sp: OffboardSetpoint) -> Reject | None:
        """Take a setpoint; returns why it was not applied (counted), or None."""
        reason = self.validate(sp)
        if reason is None:
            if not self.stream_alive(t_s):
                self.stream_since_t_s = t_s  # a gap: a new stream starts here
            self.last_valid_setpoint_t_s = t_s
            if not self.armed:
                reason = Reject.DISARMED
            else:
                self.setpoint = sp
                if sp.yaw_rad is not None:
                    self.yaw_sp_rad = float(sp.yaw_rad)
        if reason is not None:
            self.rejected[reason] += 1
        return reason

    def arm(self, t_s: float, x: np.ndarray) -> Verdict:
        if not self.armed:
            self.armed = True
            self.setpoint = None
            self.yaw_sp_rad = _yaw_of(x)
            if self.mode is not FlightMode.OFFBOARD or not self.stream_alive(t_s):
                self._enter(FlightMode.HOLD, t_s, x)
            # Until the first armed setpoint, OFFBOARD (and HOLD) keep the vehicle here.
            self.hold_position_world_m = np.array(x[POS], dtype=float)
        return Verdict.ACCEPTED

    def disarm(self, t_s: float, x: np.ndarray) -> Verdict:
        self.armed = False
        self.setpoint = None
        if self.mode is not FlightMode.HOLD:
            self._enter(FlightMode.HOLD, t_s, x)
        return Verdict.ACCEPTED

    def set_mode(self, mode: FlightMode, t_s: float, x: np.ndarray) -> Verdict:
        if mode is FlightMode.FAILSAFE_HOLD:
            return Verdict.DENIED  # a failsafe is entered, never commanded
        if mode is FlightMode.OFFBOARD:
            if not self.stream_alive(t_s):
                return Verdict.TEMPORARILY_REJECTED
            if (
                self.reengage_guard
                and t_s - self.stream_since_t_s < self.params.reengage_stream_s - 1e-9
            ):
                self.rejected[Reject.REENGAGE_TOO_EARLY] += 1
                return Verdict.TEMPORARILY_REJECTED
            self.reengage_guard = False
        if mode in (FlightMode.TAKEOFF, FlightMode.LAND) and not self.armed:
            return Verdict.DENIED
        if mode is not self.mode or mode is FlightMode.HOLD:
            self._enter(mode, t_s, x)
        return Verdict.ACCEPTED

    def takeoff(self, t_s: float, x: np.ndarray, height_m: float | None = None) -> Verdict:
        if not self.armed:
            return Verdict.DENIED
        h = height_m if height_m is not None and math.isfinite(height_m) and height_m > 0 else None
        self._enter(FlightMode.TAKEOFF, t_s, x)
        self.hold_position_world_m = np.array(
            [x[0], x[1], self.params.ground_z_m + (h or self.params.takeoff_height_m)]
        )
        return Verdict.ACCEPTED

    # ---- the rule that runs every tick

    def update(self, t_s: float, x: np.ndarray) -> PositionSetpoint | None:
        """Apply the watchdog and mode logic; the setpoint for the firmware (None: motors off)."""
        if not self.armed:
            return None
        p = self.params
        if self.mode is FlightMode.OFFBOARD and not self.stream_alive(t_s):
            self._enter(FlightMode.FAILSAFE_HOLD, t_s, x)
            self.reengage_guard = True
        if self.mode is FlightMode.FAILSAFE_HOLD and t_s - self.mode_since_t_s > p.land_after_s:
            self._enter(FlightMode.LAND, t_s, x)
            # A failsafe landing stays level (no horizontal position to fly back to).
            self.hold_position_world_m[0:2] = np.nan
        if self.mode is FlightMode.LAND and x[2] <= p.ground_z_m + p.landed_height_m:
            self.disarm(t_s, x)  # touchdown
            return None

        if self.mode is FlightMode.TAKEOFF and abs(x[2] - self.hold_position_world_m[2]) < 0.05:
            target = self.hold_position_world_m.copy()
            self._enter(FlightMode.HOLD, t_s, x)
            self.hold_position_world_m = target
        # The firmware setpoint changes only with these; rebuilding it every tick is wasted work.
        key = (
            self.mode,
            self.setpoint,
            self.yaw_sp_rad,
            tuple(self.hold_position_world_m.tolist()),
        )
        c = self._cache
        if c is not None and c[0] is key[0] and c[1] is key[1] and c[2:4] == key[2:4]:
            return c[4]
        sp = self._firmware_setpoint()
        self._cache = (*key, sp)
        return sp

    def _firmware_setpoint(self) -> PositionSetpoint:
        nan3 = np.full(3, np.nan)
        yaw = self.yaw_sp_rad
        if self.mode is FlightMode.OFFBOARD and self.setpoint is not None:
            sp = self.setpoint
            return PositionSetpoint(
                acceleration_world_mps2=np.asarray(sp.acceleration_world_mps2, dtype=float),
                position_world_m=nan3 if sp.position_world_m is None else sp.position_world_m,
                velocity_world_mps=nan3 if sp.velocity_world_mps is None else sp.velocity_world_mps,
                yaw_rad=yaw,
            )
        if self.mode is FlightMode.FAILSAFE_HOLD:
            # Level (no horizontal force) and hold the height it had.
            z = self.hold_position_world_m[2]
            return PositionSetpoint(
                position_world_m=np.array([np.nan, np.nan, z]),
                velocity_world_mps=np.array([np.nan, np.nan, 0.0]),
                yaw_rad=yaw,
            )
        if self.mode is FlightMode.LAND:
            hold = self.hold_position_world_m
            return PositionSetpoint(
                position_world_m=np.array([hold[0], hold[1], np.nan]),
                velocity_world_mps=np.array([0.0, 0.0, -self.params.land_speed_mps]),
                yaw_rad=yaw,
            )
        # HOLD, TAKEOFF, and OFFBOARD before its first armed setpoint: hold a position.
        return PositionSetpoint(
            position_world_m=self.hold_position_world_m.copy(),
            velocity_world_mps=np.zeros(3),
            yaw_rad=yaw,
        )

    def landed(self, x: np.ndarray) -> bool:
        return (not self.armed) or x[2] <= self.params.ground_z_m + self.params.landed_height_m

    def _enter(self, mode: FlightMode, t_s: float, x: np.ndarray) -> None:
        self.mode = mode
        self.mode_since_t_s = t_s
        self.hold_position_world_m = np.array(x[POS], dtype=float)
        self.mode_log.append((t_s, mode))


def _yaw_of(x: np.ndarray) -> float:
    qw, qx, qy, qz = x[QUAT]
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


# --------------------------------------------------------------------------- pure: telemetry


@config_dataclass(config=STRICT)
class TelemetryRates:
    """Default stream rates, Hz (``[telemetry]``); 0 disables a stream."""

    heartbeat_hz: Positive = 1.0
    attitude_quaternion_hz: NonNegative = 50.0
    highres_imu_hz: NonNegative = 100.0
    local_position_ned_hz: NonNegative = 50.0
    sys_status_hz: NonNegative = 1.0
    extended_sys_state_hz: NonNegative = 5.0

    def by_message_id(self) -> dict[int, float]:
        return {
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.attitude_quaternion_hz,
            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: self.highres_imu_hz,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned_hz,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status_hz,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state_hz,
        }


class TelemetryScheduler:
    """Which streams are due at a time; intervals settable as MAV_CMD_SET_MESSAGE_INTERVAL does.

    A stream of interval T fires at t0, t0 + T, t0 + 2T, ... (no drift: the next deadline is
    the previous one plus T; after a long gap it restarts from now rather than bursting).
    """

    def __init__(self, rates: TelemetryRates) -> None:
        self._default = {
            mid: (1.0 / hz if hz > 0 else None) for mid, hz in rates.by_message_id().items()
        }
        self._interval = dict(self._default)
        self._next: dict[int, float] = {}
        self._earliest: float | None = None  # min over the next deadlines; None = recompute

    def streams(self) -> frozenset[int]:
        return frozenset(self._default)

    def interval_s(self, msg_id: int) -> float | None:
        return self._interval.get(msg_id)

    def set_interval_us(self, msg_id: int, interval_us: float) -> Verdict:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: −1 disables, 0 restores the default."""
        if msg_id not in self._default or not math.isfinite(interval_us):
            return Verdict.UNSUPPORTED
        if interval_us == -1:
            self._interval[msg_id] = None
        elif interval_us == 0:
            self._interval[msg_id] = self._default[msg_id]
        elif interval_us > 0:
            self._interval[msg_id] = interval_us * 1e-6
        else:
            return Verdict.DENIED
        self._next.pop(msg_id, None)
        self._earliest = None
        return Verdict.ACCEPTED

    def any_due(self, t_s: float) -> bool:
        """Whether :meth:`due` would return something at ``t_s`` (changes nothing)."""
        if self._earliest is None:  # asked every plant tick: keep the answer cheap
            active = [mid for mid, iv in self._interval.items() if iv is not None]
            if any(mid not in self._next for mid in active):
                return bool(active)  # a stream that never fired is due at once
            self._earliest = min((self._next[mid] for mid in active), default=math.inf)
        return t_s + 1e-9 >= self._earliest

    def due(self, t_s: float) -> list[int]:
        out = []
        eps = 1e-9  # sim times are sums of 2 ms steps; do not miss a deadline by rounding
        for mid, interval in self._interval.items():
            if interval is None:
                continue
            nxt = self._next.get(mid, t_s)
            if t_s + eps >= nxt:
                out.append(mid)
                nxt += interval
                self._next[mid] = nxt if nxt + eps > t_s else t_s + interval
        self._earliest = None
        return out


@dataclass(frozen=True)
class VehicleSnapshot:
    """What telemetry reports at one instant (project frames)."""

    t_s: float
    """Simulation time since boot, s."""
    x: np.ndarray
    """True state (13,): [p ENU m, v ENU m/s, q_wxyz FLU->ENU, ω FLU rad/s]."""
    specific_force_body_mps2: np.ndarray
    """What an accelerometer reads, body FLU, m/s² (+9.81 on z at rest)."""


# --------------------------------------------------------------------------- the wire


def parse_address(spec: str) -> tuple[str, str, int]:
    """``'udpin:HOST:PORT'`` or ``'udpout:HOST:PORT'`` -> (kind, host, port)."""
    try:
        kind, host, port_text = spec.split(":")
        port = int(port_text)
    except ValueError:
        raise ValueError(
            f"MAVLink address {spec!r}: expected 'udpin:HOST:PORT' or 'udpout:HOST:PORT'"
        ) from None
    if kind not in ("udpin", "udpout") or not 0 <= port < 65536:
        raise ValueError(
            f"MAVLink address {spec!r}: expected 'udpin:HOST:PORT' or 'udpout:HOST:PORT'"
        )
    return kind, host, port


def parse_datagram(parser, data: bytes) -> list:
    """The frames of one UDP datagram (None for each bad or truncated one), with ``parser``
    (a ``mavlink.MAVLink``) reset afterwards: a sender puts whole frames in a datagram, so
    leftovers must never swallow the next datagram. Both ends of the link parse this way."""
    if not data or (
        data[0] != mavlink.PROTOCOL_MARKER_V2 and data[0] != mavlink.PROTOCOL_MARKER_V1
    ):
        # A datagram that does not start with a frame is garbage; rejecting it here spares
        # pymavlink's byte-by-byte resynchronisation.
        return [None]
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        msgs = [None]
    if parser.buf_len() > 0:
        msgs.append(None)  # a truncated frame at the end of the datagram
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    return msgs


def setpoint_from_mavlink(msg) -> OffboardSetpoint | Reject:
    """SET_POSITION_TARGET_LOCAL_NED -> an ENU :class:`OffboardSetpoint` (or why not)."""
    if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
        return Reject.UNSUPPORTED_FRAME
    if msg.type_mask not in (TYPE_MASK_ACCEL, TYPE_MASK_POS_VEL_ACCEL):
        return Reject.UNSUPPORTED_TYPE_MASK
    acc = frames.ned_to_enu([msg.afx, msg.afy, msg.afz])
    if msg.type_mask == TYPE_MASK_ACCEL:
        return OffboardSetpoint(acc)
    return OffboardSetpoint(
        acc,
        position_world_m=frames.ned_to_enu([msg.x, msg.y, msg.z]),
        velocity_world_mps=frames.ned_to_enu([msg.vx, msg.vy, msg.vz]),
    )


@config_dataclass(config=STRICT)
class LinkParams:
    """The MAVLink endpoint (``[link]``)."""

    mavlink: str = "udpin:127.0.0.1:14540"
    """``udpin:HOST:PORT`` (listen; reply to the authorised GCS) or ``udpout:HOST:PORT``."""
    gcs: str = "first"
    """Authorised GCS: ``"first"`` (first source of a valid frame) or ``"HOST:PORT"``."""
    gcs_timeout_s: NonNegative = 0.0
    """With ``gcs = "first"``: once the GCS has sent no valid frame for this long (wall
    clock, s), the next source of a valid (with signing: correctly signed) frame becomes
    the GCS, so a restarted ground station on a new port can take over. 0 = never: the
    first GCS stays the only one (a restarted one must reuse its address)."""
    system_id: Annotated[int, Field(ge=1, le=255)] = 1
    component_id: Annotated[int, Field(ge=1, le=255)] = 1
    tlog: str = ""
    """Path of a .tlog ("" = none): every packet sent, and every valid packet received from
    the GCS (8-byte big-endian µs Unix time + raw packet; garbage is counted, not logged).
    With signing on, packets are logged with their signatures stripped."""
    signing_key_file: str = ""
    """MAVLink 2 signing key file ("" = signing off): 64 hex characters or a passphrase, see
    ``firmware_sim.signing``; make one with ``firmware-sim keygen FILE``. When set, every
    frame must be correctly signed, fresh and not replayed, and everything sent is signed."""


_MAV_RESULT = {
    Verdict.ACCEPTED: mavlink.MAV_RESULT_ACCEPTED,
    Verdict.TEMPORARILY_REJECTED: mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
    Verdict.DENIED: mavlink.MAV_RESULT_DENIED,
    Verdict.UNSUPPORTED: mavlink.MAV_RESULT_UNSUPPORTED,
}

_COMMAND_MESSAGES = ("COMMAND_LONG", "COMMAND_INT")
# Refusals of well-formed input by the rules (not malformed, not counted in SYS_STATUS errors).
_NOT_MALFORMED = (Reject.DISARMED, Reject.REENGAGE_TOO_EARLY)
# Messages a GCS sends that need no action (not malformed, just nothing to do).
_QUIET = ("HEARTBEAT", "PING", "SYSTEM_TIME", "TIMESYNC", "PARAM_REQUEST_LIST", "COMMAND_ACK")


class MavlinkEndpoint:
    """The vehicle's MAVLink 2 UDP endpoint. No I/O until :meth:`open`.

    ``commander`` receives the decoded commands and setpoints. :meth:`poll` reads pending
    datagrams; :meth:`send_telemetry` sends the streams due at a snapshot's time;
    :meth:`send_heartbeat_if_due` keeps the 1 Hz heartbeat on the wall clock.
    """

    def __init__(
        self,
        params: LinkParams,
        commander: Commander,
        rates: TelemetryRates | None = None,
    ) -> None:
        self.params = params
        self.commander = commander
        self.scheduler = TelemetryScheduler(rates or TelemetryRates())
        self._heartbeat_period_s = 1.0 / (rates or TelemetryRates()).heartbeat_hz
        self.counters: Counter = Counter()
        """Counts of :class:`Reject` reasons seen at the link (the commander counts its own)."""
        self.received: Counter = Counter()
        """Counts of valid messages received, by type name."""
        self.sent: Counter = Counter()
        self.datagrams = 0
        self.gcs_changes = 0
        """Times a silent GCS was replaced by a new source (``gcs_timeout_s``)."""
        self._gcs_heard_wall_s = -math.inf
        """Datagrams received (every one ends in a counter: received, or a reject reason)."""
        self.gcs_address: tuple[str, int] | None = None
        self._sock: socket.socket | None = None
        self._poller = None
        self._tlog = None
        self.on_packet: Callable[[bytes], object] | None = None
        """Called with every packet sent and every valid packet received (signatures
        stripped), e.g. a run log's ``write_mavlink``; ``link.tlog`` adds a plain tlog."""
        self._next_heartbeat_wall_s = 0.0
        self._parser = mavlink.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self._out = mavlink.MAVLink(None, params.system_id, params.component_id)
        self.signing: Signing | None = None
        """MAVLink 2 signing (after :meth:`open`, when a key file is configured)."""
        kind, host, port = parse_address(params.mavlink)
        self._kind, self._host, self._port = kind, host, port
        if kind == "udpout":
            self.gcs_address = (host, port)
        elif params.gcs != "first":
            h, _, p = params.gcs.rpartition(":")
            try:
                self.gcs_address = (h, int(p))
            except ValueError:
                raise ValueError(
                    f"link.gcs {params.gcs!r}: expected 'first' or 'HOST:PORT'"
                ) from None

    # ---- lifecycle

    def open(self) -> MavlinkEndpoint:
        if self.params.signing_key_file and self.signing is None:
            self.signing = Signing(load_key(self.params.signing_key_file))
            self.signing.attach(self._parser, self._out)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Room for a burst of setpoints (lockstep clients may queue many periods at once).
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self._kind == "udpin":
            sock.bind((self._host, self._port))
        else:
            sock.bind(("127.0.0.1" if self._host in ("127.0.0.1", "localhost") else "", 0))
        sock.setblocking(False)
        self._sock = sock
        self._poller = select.poll()  # made once: the lockstep loop waits on it every period
        self._poller.register(sock, select.POLLIN)
        if self.params.tlog:
            from groundstation.logbook.tlog import TlogWriter  # the one tlog writer

            self._tlog = TlogWriter(self.params.tlog).open()
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._poller = None
            self._sock.close()
            self._sock = None
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def __enter__(self) -> MavlinkEndpoint:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("MavlinkEndpoint.open() first")
        return self._sock.getsockname()

    @property
    def malformed_total(self) -> int:
        """Every input counted as not applied, at the link and by the commander."""
        signing = self.signing.rejected_total if self.signing is not None else 0
        return (
            sum(self.counters.values())
            + signing
            + sum(n for r, n in self.commander.rejected.items() if r not in _NOT_MALFORMED)
        )

    # ---- input

    def wait_readable(self, timeout_s: float) -> bool:
        """Block until a datagram is pending (or the timeout)."""
        if self._poller is None:
            return False
        return bool(self._poller.poll(max(timeout_s, 0.0) * 1000.0))

    def poll(self, t_s: float, x: np.ndarray, max_datagrams: int = 1000) -> int:
        """Handle pending datagrams at sim time ``t_s``; returns how many setpoint messages came."""
        n_setpoints = 0
        for _ in range(max_datagrams):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
                continue
            n_setpoints += self.handle_datagram(data, addr, t_s, x)
        return n_setpoints

    def poll_one(self, t_s: float, x: np.ndarray) -> int:
        """Handle at most one pending datagram; returns how many setpoint messages it held."""
        return self.poll(t_s, x, max_datagrams=1)

    def handle_datagram(self, data: bytes, addr: tuple[str, int], t_s: float, x: np.ndarray) -> int:
        """Parse one datagram and apply what is valid; returns the number of setpoint messages."""
        self.datagrams += 1
        takeover = False
        if self.gcs_address is not None and addr != self.gcs_address:
            if not self._gcs_released():
                self.counters[Reject.FOREIGN_SOURCE] += 1
                return 0
            takeover = True
        if not data:
            self.counters[Reject.BAD_FRAME] += 1  # an empty datagram holds no frame
            return 0
        msgs = self._parse(data)
        valid = any(m is not None and _is_valid(m) for m in msgs)
        if self.gcs_address is None or takeover:
            if not valid:
                self._count_invalid(msgs)
                return 0
            if takeover:
                self.gcs_changes += 1
                log.warning(
                    "GCS %s:%d silent for over %.1f s: %s:%d takes over",
                    *self.gcs_address, self.params.gcs_timeout_s, *addr,
                )  # fmt: skip
            self.gcs_address = addr  # the first valid frame's source becomes the GCS
        if valid:
            self._gcs_heard_wall_s = time.monotonic()
        if self._tlog is not None or self.on_packet is not None:
            for m in msgs:
                if m is not None and _is_valid(m):
                    self._log_packet(m.get_msgbuf())
        n = 0
        for m in msgs:
            if m is None or not _is_valid(m):
                self._count_invalid([m])
                continue
            try:
                n += self._dispatch(m, t_s, x)
            except Exception:  # a field pymavlink decoded but we cannot use: never crash
                self.counters[Reject.BAD_FRAME] += 1
        return n

    def _gcs_released(self) -> bool:
        """Whether a silent GCS may be replaced (``gcs_timeout_s`` > 0, ``gcs = "first"``)."""
        p = self.params
        return (
            p.gcs_timeout_s > 0
            and self._kind == "udpin"
            and p.gcs == "first"
            and time.monotonic() - self._gcs_heard_wall_s > p.gcs_timeout_s
        )

    def _parse(self, data: bytes) -> list:
        return parse_datagram(self._parser, data)

    def _log_packet(self, frame: bytes) -> None:
        frame = self._loggable(frame)
        if self._tlog is not None:
            self._tlog.write(frame)
        if self.on_packet is not None:
            self.on_packet(frame)

    def _loggable(self, frame: bytes) -> bytes:
        return strip_signature(frame) if self.signing is not None else frame

    def _count_invalid(self, msgs: list) -> None:
        for m in msgs:
            if m is not None and self.signing is not None and self.signing.is_signature_error(m):
                continue  # counted by reason in self.signing.rejected
            if m is None or m.get_type() == "BAD_DATA":
                self.counters[Reject.BAD_FRAME] += 1
            elif not _is_valid(m):
                self.counters[Reject.UNKNOWN_MESSAGE] += 1

    def _for_us(self, m) -> bool:
        ok = m.target_system in (0, self.params.system_id) and m.target_component in (
            0,
            self.params.component_id,
        )
        if not ok:
            self.counters[Reject.WRONG_TARGET] += 1
        return ok

    def _dispatch(self, m, t_s: float, x: np.ndarray) -> int:
        kind = m.get_type()
        self.received[kind] += 1
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_us(m):
                return 0  # another vehicle's setpoint: not ours, not a lockstep period either
            sp = setpoint_from_mavlink(m)
            if isinstance(sp, Reject):
                self.commander.rejected[sp] += 1
            else:
                self.commander.submit_setpoint(t_s, sp)
            return 1
        if kind in _COMMAND_MESSAGES:
            if self._for_us(m):
                self._handle_command(m, t_s, x)
            return 0
        if (
            kind not in _QUIET
            and hasattr(m, "target_system")
            and m.target_system not in (0, self.params.system_id)
        ):
            self.counters[Reject.WRONG_TARGET] += 1
        return 0

    def _handle_command(self, m, t_s: float, x: np.ndarray) -> None:
        c = self.commander
        cmd = m.command
        p = [m.param1, m.param2, m.param3, m.param4]
        after = None
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                verdict = c.arm(t_s, x)
            elif p[0] == 0:
                verdict = c.disarm(t_s, x)
            else:
                verdict = Verdict.DENIED
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            verdict = self._set_mode(p[0], p[1], p[2], t_s, x)
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            z = m.param7 if m.get_type() == "COMMAND_LONG" else m.z
            verdict = c.takeoff(
                t_s, x, float(z) - c.params.ground_z_m if math.isfinite(z) else None
            )
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            verdict = c.set_mode(FlightMode.LAND, t_s, x)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(p[0]) if math.isfinite(p[0]) else -99
            verdict = self.scheduler.set_interval_us(mid, p[1])
        elif (
            cmd == mavlink.MAV_CMD_REQUEST_MESSAGE
            and p[0] == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        ):
            verdict, after = Verdict.ACCEPTED, self._autopilot_version
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            verdict, after = Verdict.ACCEPTED, self._autopilot_version
        else:
            c.rejected[Reject.UNSUPPORTED_COMMAND] += 1
            verdict = Verdict.UNSUPPORTED
        self._send(
            self._out.command_ack_encode(
                cmd, _MAV_RESULT[verdict], 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
        )
        if after is not None:
            after()

    def _set_mode(self, base: float, main: float, sub: float, t_s: float, x: np.ndarray) -> Verdict:
        if not all(math.isfinite(v) and 0 <= v < 256 for v in (base, main, sub)):
            return Verdict.DENIED
        if not (int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return Verdict.UNSUPPORTED
        wanted = (int(main), int(sub))
        if wanted[0] == _PX4_MAIN_OFFBOARD:
            wanted = (_PX4_MAIN_OFFBOARD, 0)
        for mode in FlightMode:
            if mode.value == wanted:
                return self.commander.set_mode(mode, t_s, x)
        return Verdict.UNSUPPORTED

    # ---- output

    def _send(self, msg) -> None:
        buf = msg.pack(self._out)
        self.sent[msg.get_type()] += 1
        if self._tlog is not None or self.on_packet is not None:
            self._log_packet(buf)
        if self._sock is not None and self.gcs_address is not None:
            try:
                self._sock.sendto(buf, self.gcs_address)
            except OSError:
                pass  # a GCS that went away must not stop the vehicle

    def _autopilot_version(self) -> None:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        )
        zeros8 = [0] * 8
        self._send(
            self._out.autopilot_version_encode(caps, 0, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, 0)
        )

    def send_heartbeat_if_due(self, wall_s: float | None = None) -> bool:
        now = time.monotonic() if wall_s is None else wall_s
        if now < self._next_heartbeat_wall_s:
            return False
        self._next_heartbeat_wall_s = now + self._heartbeat_period_s
        self.send_heartbeat()
        return True

    def send_heartbeat(self) -> None:
        c = self.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if c.mode is FlightMode.FAILSAFE_HOLD:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        self._send(
            self._out.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_PX4,
                base,
                c.mode.px4_custom_mode,
                status,
                3,
            )
        )

    def send_telemetry(self, snap: VehicleSnapshot) -> list[int]:
        """Send the streams due at ``snap.t_s``; returns their message ids."""
        due = self.scheduler.due(snap.t_s)
        for mid in due:
            self._send(self._telemetry_message(mid, snap))
        return due

    def _telemetry_message(self, mid: int, s: VehicleSnapshot):
        o, x = self._out, s.x
        t_ms = int(s.t_s * 1000) & 0xFFFFFFFF
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = frames.quat_enu_flu_to_ned_frd(x[QUAT])
            w = frames.flu_to_frd(x[OMEGA])
            return o.attitude_quaternion_encode(t_ms, *map(float, q), *map(float, w))
        if mid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            a = frames.flu_to_frd(s.specific_force_body_mps2)
            w = frames.flu_to_frd(x[OMEGA])
            return o.highres_imu_encode(
                int(s.t_s * 1e6), *map(float, a), *map(float, w), 0.0, 0.0, 0.0,
                1013.25, 0.0, float(x[2]), 25.0, 0b111111, 0,
            )  # fmt: skip
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = frames.enu_to_ned(x[POS]), frames.enu_to_ned(x[VEL])
            return o.local_position_ned_encode(t_ms, *map(float, p), *map(float, v))
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (
                mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            )
            errors = min(self.malformed_total, 0xFFFF)
            return o.sys_status_encode(
                sensors, sensors, sensors, 0, 4000, -1, -1, 0, errors, 0, 0, 0, 0
            )
        if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            c = self.commander
            if c.landed(x):
                landed = mavlink.MAV_LANDED_STATE_ON_GROUND
            elif c.mode is FlightMode.TAKEOFF:
                landed = mavlink.MAV_LANDED_STATE_TAKEOFF
            elif c.mode is FlightMode.LAND:
                landed = mavlink.MAV_LANDED_STATE_LANDING
            else:
                landed = mavlink.MAV_LANDED_STATE_IN_AIR
            return o.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)
        raise ValueError(f"no telemetry for message id {mid}")


def _is_valid(m) -> bool:
    """A decoded message of the dialect (not BAD_DATA, not UNKNOWN_<id>)."""
    return m.get_msgId() >= 0


def specific_force_body(
    x: np.ndarray, accel_world_mps2: np.ndarray, gravity_mps2: float
) -> np.ndarray:
    """Accelerometer reading ``Rᵀ (v̇ + g e3)``, body FLU, m/s² (+g on z at rest)."""
    R = quat_to_rotmat(x[QUAT])
    return R.T @ (np.asarray(accel_world_mps2) + np.array([0.0, 0.0, gravity_mps2]))
