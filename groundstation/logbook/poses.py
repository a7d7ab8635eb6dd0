"""Mocap poses as ROS 2 ``geometry_msgs/msg/PoseStamped`` in CDR, exact to the nanosecond.

The same type, typestore (rosbags, ROS 2 Humble) and conventions as the mocap stream
(:mod:`firmware_sim.mocap`): position world ENU in m, orientation body FLU -> world ENU,
scalar-last ``(x, y, z, w)`` on the wire as ROS has it, scalar-first ``q_wxyz`` in Python.
The stamp is kept as integer nanoseconds (``sec``, ``nanosec``) rather than float seconds,
so that a Unix-time stamp survives the round trip exactly. Pure: no files.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = [
    "POSE_TYPE",
    "PoseStamped",
    "decode_pose",
    "encode_pose",
    "pose_msgdef",
    "prepare_codec",
]

#: ROS 2 type name of the payload (as in ``firmware_sim.mocap.POSE_TYPE``).
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
_NS_PER_S = 1_000_000_000


@cache
def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@cache
def pose_msgdef() -> str:
    """The ``ros2msg`` schema text: the ``.msg`` with its dependencies, as rosbag2 writes it."""
    text, _md5 = _typestore().generate_msgdef(POSE_TYPE, ros_version=2)
    return text


@dataclass(frozen=True, eq=False)
class PoseStamped:
    """One logged mocap pose. Equality is bitwise (so ``-0.0 != 0.0`` and NaN == NaN)."""

    stamp_ns: int
    """``header.stamp`` in ns (the measurement time on the sender's clock)."""
    p_m: np.ndarray
    """Position, world ENU, m (3)."""
    q_wxyz: np.ndarray
    """Orientation body FLU -> world ENU, scalar first (4)."""
    frame_id: str
    """``header.frame_id``."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PoseStamped):
            return NotImplemented
        return (
            self.stamp_ns == other.stamp_ns
            and self.frame_id == other.frame_id
            and np.asarray(self.p_m, float).tobytes() == np.asarray(other.p_m, float).tobytes()
            and np.asarray(self.q_wxyz, float).tobytes()
            == np.asarray(other.q_wxyz, float).tobytes()
        )

    __hash__ = None  # mutable arrays inside


def _vector(name: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


def encode_pose(stamp_ns: int, p_m, q_wxyz, frame_id: str = "world") -> bytes:
    """CDR bytes of a ``PoseStamped``; ``stamp_ns`` must fit ROS's int32 seconds."""
    if not isinstance(stamp_ns, int | np.integer) or isinstance(stamp_ns, bool):
        raise TypeError(f"stamp_ns must be an int count of ns, got {type(stamp_ns).__name__}")
    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp_ns={stamp_ns} does not fit ROS Time's int32 seconds")
    if not isinstance(frame_id, str):
        raise TypeError(f"frame_id must be a str, got {type(frame_id).__name__}")
    px, py, pz = (float(a) for a in _vector("p_m", p_m, 3))
    qw, qx, qy, qz = (float(a) for a in _vector("q_wxyz", q_wxyz, 4))
    ts = _typestore()
    T = ts.types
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


def prepare_codec() -> None:
    """Build the typestore and the CDR encoder and decoder now, not on first use.

    rosbags generates them the first time a pose is encoded: 70 ms here, which a realtime
    loop would otherwise spend in the step that logs its first pose.
    """
    decode_pose(encode_pose(0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])))
    pose_msgdef()


def decode_pose(payload: bytes) -> PoseStamped:
    """The :class:`PoseStamped` in CDR ``payload``; raises ``ValueError`` if it is not one."""
    try:
        msg = _typestore().deserialize_cdr(bytes(payload), POSE_TYPE)
    except Exception as e:  # rosbags raises struct, index and its own errors
        raise ValueError(f"not a CDR {POSE_TYPE} ({len(payload)} bytes): {e}") from e
    p, o = msg.pose.position, msg.pose.orientation
    return PoseStamped(
        stamp_ns=msg.header.stamp.sec * _NS_PER_S + msg.header.stamp.nanosec,
        p_m=np.array([p.x, p.y, p.z]),
        q_wxyz=np.array([o.w, o.x, o.y, o.z]),
        frame_id=msg.header.frame_id,
    )
