"""A simulated motion-capture system (a Vicon stand-in): the true pose, with configurable
noise, latency and dropouts, published over Zenoh as a ROS 2 ``geometry_msgs/msg/PoseStamped``.

Wire format (DESIGN.md, notes/ecosystem.md §3):

* key ``mocap/<body>/pose`` (what zenoh-bridge-ros2dds maps the ROS topic ``/mocap/<body>/pose``
  to), payload CDR little-endian (``00 01 00 00`` header) serialised with ``rosbags``,
  encoding ``application/cdr``;
* pose in world ENU, orientation scalar-last ``(x, y, z, w)`` as ROS has it, body FLU;
* ``header.stamp`` = the *measurement* time on the emulator's simulation clock (seconds since
  the emulator started; in realtime mode it advances with the wall clock), so latency is
  visible as ``receive time − stamp``; ``header.frame_id`` from the config ("world").

Zenoh runs as a loopback-only peer by default: multicast and gossip scouting off, one
explicit ``listen`` (or ``connect``) endpoint on 127.0.0.1.

Transport security (optional): ``mocap.zenoh_config`` names a Zenoh JSON5 config file that
is used as the base (TLS certificates, mutual TLS, user/password, access control); the
endpoint (``mocap.zenoh``, e.g. ``tls/127.0.0.1:7447``), the role and "scouting off" are
still set from this config on top of it. ``configs/zenoh/tls_example.json5`` is a working
example (TLS with client certificates, and an ACL that lets only the ground station's
certificate subscribe to the mocap keys); ``configs/zenoh/README.md`` says how to make the
certificates.

The measurement model (:class:`MocapModel`) is pure and deterministic for a seed: it samples
the true state every ``1/rate_hz`` of simulation time, adds Gaussian position noise
(σ per axis) and a random small rotation (σ per axis, body frame), drops a sample with
probability ``dropout_probability``, and releases each kept sample ``latency_s`` after it was
measured, plus, with ``latency_jitter_s`` > 0, an extra delay uniform in
``[0, latency_jitter_s]`` drawn per sample. Samples stay in order, as on one stream (a
sample is released only after the one before it, so a short delay behind a long one waits).
The emulator releases samples at its plant ticks (2 ms), so delays are rounded up to a tick.
"""

from __future__ import annotations

import json
import struct
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import Field
from pydantic.dataclasses import dataclass as config_dataclass

from firmware_sim import frames
from firmware_sim.config import STRICT
from firmware_sim.rotation import quat_from_axis_angle, quat_multiply
from firmware_sim.state import POS, QUAT

__all__ = [
    "POSE_TYPE",
    "MocapModel",
    "MocapParams",
    "MocapPublisher",
    "PoseSample",
    "decode_pose_stamped",
    "encode_pose_stamped",
    "mocap_key",
    "zenoh_loopback_config",
]

#: ROS 2 type of the payload.
POSE_TYPE = "geometry_msgs/msg/PoseStamped"


@config_dataclass(config=STRICT)
class MocapParams:
    """The simulated mocap system (``[mocap]`` of ``configs/emulator/*.toml``)."""

    body: Annotated[str, Field(pattern=r"^[A-Za-z0-9_]+$")] = "cf1"
    """Rigid-body name; the key is ``mocap/<body>/pose``."""
    rate_hz: Annotated[float, Field(gt=0)] = 100.0
    """Sampling rate on the simulation clock, Hz (the paper's Vicon: 100 Hz)."""
    position_noise_std_m: Annotated[float, Field(ge=0)] = 0.0
    """Standard deviation of the position noise per axis, m."""
    attitude_noise_std_rad: Annotated[float, Field(ge=0)] = 0.0
    """Standard deviation of the attitude noise per body axis, rad."""
    latency_s: Annotated[float, Field(ge=0)] = 0.0
    """Delay from measurement to publication, s."""
    latency_jitter_s: Annotated[float, Field(ge=0)] = 0.0
    """Extra delay of each sample, uniform in ``[0, latency_jitter_s]``, s (order kept)."""
    dropout_probability: Annotated[float, Field(ge=0, lt=1)] = 0.0
    """Probability that a sample is lost."""
    seed: int = 0
    """Seed of the noise and dropout generator."""
    frame_id: str = "world"
    """``header.frame_id`` of the published poses."""
    zenoh: str = "tcp/127.0.0.1:7447"
    """Zenoh endpoint (loopback by default)."""
    zenoh_role: Literal["listen", "connect"] = "listen"
    """Whether the emulator listens on ``zenoh`` (default) or connects to it."""
    zenoh_config: str = ""
    """A Zenoh JSON5 config file to start from (TLS, authentication, access control);
    "" = none. Its endpoints and scouting are replaced by the settings above."""


def mocap_key(body: str) -> str:
    """Zenoh key expression of a body's pose stream."""
    return f"mocap/{body}/pose"


@dataclass(frozen=True)
class PoseSample:
    """One mocap measurement."""

    seq: int
    """Index of the sampling instant (gaps reveal dropouts), counted from 0."""
    stamp_s: float
    """Measurement time, emulator simulation clock, s."""
    position_world_m: np.ndarray
    """Position, world ENU, m."""
    q_wxyz: np.ndarray
    """Attitude body FLU -> world ENU, scalar first."""


class MocapModel:
    """Noise, latency and dropouts of the mocap system, on the simulation clock (pure)."""

    def __init__(self, params: MocapParams) -> None:
        self.params = params
        self.period_s = 1.0 / params.rate_hz
        self._rng = np.random.default_rng(params.seed)
        self._next_k = 0
        self._t0_s: float | None = None
        # A stream of its own, so adding jitter leaves a seed's noise and dropouts unchanged.
        self._jitter_rng = np.random.default_rng(np.random.SeedSequence(params.seed).spawn(1)[0])
        self._queue: deque[tuple[float, PoseSample]] = deque()
        self.dropped = 0
        """Samples lost to dropouts so far."""

    def measure(self, t_s: float, x: np.ndarray) -> PoseSample | None:
        """Take the sample of instant ``t_s`` if one is due (then queue it); else None."""
        if self._t0_s is None:
            self._t0_s = t_s
        due = self._t0_s + self._next_k * self.period_s
        if t_s + 1e-9 < due:
            return None
        k = self._next_k
        # Sampling instants are t0 + k/rate; a late call takes the latest one (no bursts).
        self._next_k = int(np.floor((t_s + 1e-9 - self._t0_s) / self.period_s)) + 1
        p = self.params
        # Every sample draws the same numbers, so a seed gives the same run at any setting.
        draws = self._rng.standard_normal(6)
        lost = self._rng.random() < p.dropout_probability
        delay_s = p.latency_s
        if p.latency_jitter_s > 0:
            delay_s += p.latency_jitter_s * self._jitter_rng.random()
        if lost:
            self.dropped += 1
            return None
        pos = np.array(x[POS], dtype=float)
        q = np.array(x[QUAT], dtype=float)
        if p.position_noise_std_m > 0:
            pos += draws[:3] * p.position_noise_std_m
        if p.attitude_noise_std_rad > 0:
            noise_r = draws[3:] * p.attitude_noise_std_rad
            q = quat_multiply(q, quat_from_axis_angle(noise_r, float(np.linalg.norm(noise_r))))
            q /= np.linalg.norm(q)
        sample = PoseSample(k, t_s, pos, q)
        self._queue.append((t_s + delay_s, sample))
        return sample

    def ready(self, t_s: float) -> list[PoseSample]:
        """Samples whose delay has elapsed by ``t_s``, oldest first (removed from the queue).

        Only the head is tested: a sample never overtakes the one before it."""
        out = []
        while self._queue and self._queue[0][0] <= t_s + 1e-9:
            out.append(self._queue.popleft()[1])
        return out


_TYPESTORE = None


def _typestore():
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
    return _TYPESTORE


def encode_pose_stamped(sample: PoseSample, frame_id: str = "world") -> bytes:
    """CDR bytes of a ``geometry_msgs/msg/PoseStamped`` (ENU, quaternion x y z w)."""
    ts = _typestore()
    T = ts.types
    sec, nanosec = divmod(round(sample.stamp_s * 1e9), 1_000_000_000)  # rounded to 1 ns
    px, py, pz = (float(a) for a in sample.position_world_m)
    qx, qy, qz, qw = (float(a) for a in frames.wxyz_to_xyzw(sample.q_wxyz))
    msg = T[POSE_TYPE](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
        ),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
            orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )
    return bytes(ts.serialize_cdr(msg, POSE_TYPE))


def decode_pose_stamped(payload: bytes) -> tuple[float, np.ndarray, np.ndarray, str]:
    """(stamp_s, position_world_m, q_wxyz, frame_id) from CDR ``PoseStamped`` bytes.

    The message has a fixed layout, so it is read with two ``struct`` calls rather than
    rosbags' generic deserializer (which writes it): 5 µs against 90 µs, measured in the
    ground station's Zenoh callback, on the mocap → setpoint latency path. XCDR1 (the
    encoding ROS 2 and rosbags use): a 4-byte encapsulation header (``00 01``: little
    endian, ``00 00``: big endian), then ``int32 sec``, ``uint32 nanosec``, the frame id as
    ``uint32`` length (with its NUL) and bytes, padding to 8 bytes, seven ``float64``
    (position x y z, orientation x y z w). Anything else raises ``ValueError``; the test
    checks agreement with rosbags.
    """
    if len(payload) < 4 + 16 + 56:
        raise ValueError(f"PoseStamped CDR needs at least 76 bytes, got {len(payload)}")
    kind = payload[:2]
    if kind == b"\x00\x01":
        head, tail = _CDR_HEAD_LE, _CDR_POSE_LE
    elif kind == b"\x00\x00":
        head, tail = _CDR_HEAD_BE, _CDR_POSE_BE
    else:
        raise ValueError(f"not a plain CDR encapsulation: {bytes(kind).hex()}")
    sec, nanosec, n_name = head.unpack_from(payload, 4)
    end_name = 16 + n_name  # body offsets are counted from byte 4
    if end_name + 56 > len(payload):
        raise ValueError(f"frame_id of {n_name} bytes does not fit a {len(payload)}-byte pose")
    if n_name == 0 or payload[end_name - 1] != 0:
        raise ValueError("frame_id is not a NUL-terminated CDR string")
    offset = 4 + ((end_name - 4 + 7) & ~7)
    if len(payload) != offset + 56:
        raise ValueError(f"PoseStamped CDR of {len(payload)} bytes, expected {offset + 56}")
    frame_id = bytes(payload[16 : end_name - 1]).decode()
    px, py, pz, qx, qy, qz, qw = tail.unpack_from(payload, offset)
    return sec + nanosec * 1e-9, np.array([px, py, pz]), np.array([qw, qx, qy, qz]), frame_id


_CDR_HEAD_LE, _CDR_HEAD_BE = struct.Struct("<iII"), struct.Struct(">iII")
_CDR_POSE_LE, _CDR_POSE_BE = struct.Struct("<7d"), struct.Struct(">7d")


def zenoh_loopback_config(
    endpoint: str, role: Literal["listen", "connect"] = "listen", config_file: str = ""
):
    """A ``zenoh.Config`` for a peer with scouting off and one explicit endpoint.

    Nothing else is listened on or connected to, so with a 127.0.0.1 endpoint (the default)
    the session is loopback-only; another address must be asked for explicitly. With
    ``config_file`` (JSON5), that file is the base: its TLS, authentication and access
    control settings apply, while mode, endpoints and scouting are set as above.
    """
    import zenoh

    conf = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": [endpoint] if role == "listen" else []},
        "connect": {"endpoints": [endpoint] if role == "connect" else []},
    }
    if not config_file:
        return zenoh.Config.from_json5(json.dumps(conf))
    try:
        base = zenoh.Config.from_file(config_file)
    except Exception as exc:  # zenoh raises its own ZError with the parser's message
        raise ValueError(f"{config_file}: not a usable Zenoh config ({exc})") from None
    base.insert_json5("mode", json.dumps(conf["mode"]))
    base.insert_json5("scouting/multicast/enabled", "false")
    base.insert_json5("scouting/gossip/enabled", "false")
    base.insert_json5("listen/endpoints", json.dumps(conf["listen"]["endpoints"]))
    base.insert_json5("connect/endpoints", json.dumps(conf["connect"]["endpoints"]))
    return base


class MocapPublisher:
    """Zenoh edge: publishes :class:`PoseSample` s as CDR ``PoseStamped``. No I/O until open()."""

    def __init__(self, params: MocapParams) -> None:
        self.params = params
        self.key = mocap_key(params.body)
        self.published = 0
        self._session = None
        self._pub = None

    def open(self) -> MocapPublisher:
        import zenoh

        p = self.params
        self._session = zenoh.open(zenoh_loopback_config(p.zenoh, p.zenoh_role, p.zenoh_config))
        self._pub = self._session.declare_publisher(
            self.key,
            encoding=zenoh.Encoding.APPLICATION_CDR,
            congestion_control=zenoh.CongestionControl.DROP,  # never block the vehicle loop
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        return self

    @property
    def has_subscriber(self) -> bool:
        """Whether a subscriber somewhere matches the key (Zenoh's matching status)."""
        if self._pub is None:
            raise RuntimeError("MocapPublisher.open() first")
        return bool(self._pub.matching_status.matching)

    def publish(self, sample: PoseSample) -> None:
        if self._pub is None:
            raise RuntimeError("MocapPublisher.open() first")
        self._pub.put(encode_pose_stamped(sample, self.params.frame_id))
        self.published += 1

    def close(self) -> None:
        if self._pub is not None:
            self._pub.undeclare()
            self._pub = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> MocapPublisher:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
