"""MAVLink 2 message signing for both ends of the link (the emulator and the ground station).

What signing is (mavlink.io, "Message signing"): a signed frame sets incompat flag 0x01 and
carries a 13-byte trailer ``link_id (1) | timestamp (6) | signature (6)``. The timestamp
counts 10 µs units since 2015-01-01 00:00 UTC. The signature is the first 6 bytes of
``SHA-256(secret_key ‖ header ‖ payload ‖ CRC ‖ link_id ‖ timestamp)``. A receiver keeps
the newest timestamp of every stream ``(link_id, sysid, compid)``.

Rules enforced here, each rejection counted by reason (:class:`SignatureReject`):

* ``UNSIGNED``: any frame without a signature, MAVLink 1 included (no unsigned exceptions,
  unlike PX4's HEARTBEAT/RADIO_STATUS: the emulator takes its GCS from the first valid
  frame, so an unsigned heartbeat must not qualify);
* ``BAD_SIGNATURE``: the signature does not match our key;
* ``REPLAYED``: a timestamp not newer than the newest one of its stream;
* ``STALE_STREAM``: a new stream whose timestamp is more than 1 min behind ours.

The signature is checked **before** any timestamp is read or stored. pymavlink's own
``MAVLink.check_signature`` (2.4.50) stores the stream timestamp first and compares the hash
after, so a forged frame with a huge timestamp and a wrong signature would lock the real
stream out until that time; :meth:`Signing.attach` replaces that method on the objects it
configures. Only a correctly signed frame advances a stream's timestamp.

Key files (:func:`load_key`): one line, either 64 hexadecimal characters (the 32-byte secret
itself; make one with ``firmware-sim keygen FILE``, written with mode 0600) or any other text,
taken as a passphrase and hashed with SHA-256 (what MAVProxy's ``signing setup PASSPHRASE``
does, so a MAVProxy user can share a passphrase). Surrounding whitespace is ignored. The key
is never logged, never put in a repr, and :func:`strip_signature` removes signatures from
frames before they go to a tlog, so a log cannot be used to guess a passphrase offline.

Use on any ``mavlink.MAVLink`` (or a ``mavutil`` connection's ``.mav``)::

    signing = Signing(load_key(path), link_id=1)
    signing.attach(mav)        # signs what mav packs, verifies what it parses
    signing.rejected           # Counter of SignatureReject
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import os
import re
import secrets
import struct
import time
from collections import Counter
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # signing is MAVLink 2 only; before mavutil is imported
from pymavlink import mavutil

mavlink = mavutil.mavlink

__all__ = [
    "KEY_BYTES",
    "MAVLINK_EPOCH_UNIX_S",
    "NEW_STREAM_MAX_AGE",
    "SignatureReject",
    "Signing",
    "SigningError",
    "key_from_passphrase",
    "load_key",
    "strip_signature",
    "timestamp_now",
    "write_key_file",
]

log = logging.getLogger("quadcommon.signing")

#: Length of a MAVLink 2 secret key, bytes.
KEY_BYTES = 32
#: 2015-01-01 00:00:00 UTC as a Unix time, s: the zero of signing timestamps.
MAVLINK_EPOCH_UNIX_S = 1_420_070_400
#: A new stream may start at most this far behind our timestamp, 10 µs units (1 min).
NEW_STREAM_MAX_AGE = 6_000_000

_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")
_TRAILER = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
_INVALID_SIGNATURE = "Invalid signature"  # pymavlink's MAVError text for a refused frame


class SigningError(ValueError):
    """A signing key file is missing, unreadable or malformed; the message says which."""


class SignatureReject(enum.Enum):
    """Why a frame failed signing (each has a counter in :attr:`Signing.rejected`)."""

    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"
    STALE_STREAM = "stale_stream"


def timestamp_now(unix_s: float | None = None) -> int:
    """Signing timestamp of a wall-clock time (default now): 10 µs units since 2015-01-01."""
    t = time.time() if unix_s is None else unix_s
    return int((t - MAVLINK_EPOCH_UNIX_S) * 100_000)


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy derives from a passphrase: SHA-256 of its UTF-8 bytes."""
    if not passphrase:
        raise SigningError("a signing passphrase must not be empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | Path) -> bytes:
    """Read a key file: 64 hex characters (the key) or a one-line passphrase (hashed)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise SigningError(
            f"{p}: no such signing key file (make one with 'firmware-sim keygen {p}')"
        ) from None
    except OSError as exc:
        raise SigningError(f"{p}: cannot read the signing key file ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningError(
            f"{p}: a signing key file must be text: 64 hex characters or a passphrase"
        ) from None
    if not text:
        raise SigningError(f"{p}: the signing key file is empty")
    if "\n" in text or "\r" in text:
        raise SigningError(f"{p}: a signing key file holds one line (hex key or passphrase)")
    if p.stat().st_mode & 0o077:
        log.warning("%s can be read by other users; 'chmod 600' it", p)
    if _HEX_KEY.fullmatch(text):
        return bytes.fromhex(text)
    return key_from_passphrase(text)


def write_key_file(path: str | Path, *, overwrite: bool = False) -> Path:
    """Write a new random key as 64 hex characters to ``path`` (mode 0600); returns the path."""
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise SigningError(f"{p}: exists already; refusing to overwrite a key") from None
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(p, 0o600)  # O_CREAT's mode does not apply to an existing file
    return p


def strip_signature(frame: bytes | bytearray) -> bytes:
    """The same MAVLink 2 frame unsigned (flag cleared, trailer dropped, CRC recomputed).

    Frames that are not signed MAVLink 2 frames of a known message come back unchanged.
    """
    buf = bytes(frame)
    if len(buf) < mavlink.HEADER_LEN_V2 + 2 + _TRAILER or buf[0] != mavlink.PROTOCOL_MARKER_V2:
        return buf
    if not buf[2] & mavlink.MAVLINK_IFLAG_SIGNED:
        return buf
    msg_id = buf[7] | (buf[8] << 8) | (buf[9] << 16)
    msg_type = mavlink.mavlink_map.get(msg_id)
    n = buf[1]
    if msg_type is None or len(buf) != mavlink.HEADER_LEN_V2 + n + 2 + _TRAILER:
        return buf
    header = bytearray(buf[: mavlink.HEADER_LEN_V2])
    header[2] &= ~mavlink.MAVLINK_IFLAG_SIGNED & 0xFF
    payload = buf[mavlink.HEADER_LEN_V2 : mavlink.HEADER_LEN_V2 + n]
    crc = mavutil.x25crc(bytes(header[1:]) + payload)
    crc.accumulate(bytes([msg_type.crc_extra]))
    return bytes(header) + payload + struct.pack("<H", crc.crc)


class Signing:
    """Signing for one end of a link: our key and link id, stream timestamps, counters.

    ``attach`` one or more ``mavlink.MAVLink`` objects (typically the packer and the parser
    of an endpoint); they then share one pymavlink ``MAVLinkSigning`` state, so the newest
    timestamp received also moves our outgoing timestamp forward (as the spec asks).
    """

    def __init__(
        self,
        key: bytes,
        link_id: int = 0,
        *,
        sign_outgoing: bool = True,
        initial_timestamp: int | None = None,
    ) -> None:
        if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
            raise SigningError(f"a MAVLink signing key is {KEY_BYTES} bytes")
        if not 0 <= link_id <= 255:
            raise SigningError(f"link_id must be 0..255, got {link_id}")
        state = mavlink.MAVLinkSigning()
        state.secret_key = bytes(key)
        state.link_id = link_id
        state.sign_outgoing = sign_outgoing
        state.timestamp = timestamp_now() if initial_timestamp is None else int(initial_timestamp)
        state.allow_unsigned_callback = self._unsigned
        self._state = state
        self.rejected: Counter = Counter()
        """Counts of :class:`SignatureReject` reasons."""
        self.accepted = 0
        """Correctly signed, fresh frames accepted."""
        self._refused_signed = False

    def __repr__(self) -> str:  # never the key
        return f"Signing(link_id={self._state.link_id}, accepted={self.accepted})"

    @property
    def link_id(self) -> int:
        return self._state.link_id

    @property
    def timestamp(self) -> int:
        """Our current signing timestamp (outgoing frames use it, then add 1), 10 µs units."""
        return self._state.timestamp

    @property
    def stream_timestamps(self) -> dict[tuple[int, int, int], int]:
        """Newest accepted timestamp per stream (link_id, sysid, compid) (a copy)."""
        return dict(self._state.stream_timestamps)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def attach(self, *mavs) -> None:
        """Sign what each ``mav`` packs and verify what it parses, with the guarded check."""
        for mav in mavs:
            mav.signing = self._state
            # An instance attribute shadows pymavlink's method; decode() calls it by name.
            mav.check_signature = self._check

    def is_signature_error(self, msg) -> bool:
        """Whether a BAD_DATA message is a signing refusal (already counted here)."""
        return msg.get_type() == "BAD_DATA" and getattr(msg, "reason", "") == _INVALID_SIGNATURE

    # ---- the checks pymavlink calls while decoding

    def _check(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        st = self._state
        signed_part = bytes(msgbuf[:-6])
        expected = hashlib.sha256(st.secret_key + signed_part).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return self._refuse(SignatureReject.BAD_SIGNATURE)
        # Only now, with the signature known good, may the timestamp be trusted.
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (link_id, src_system, src_component)
        newest = st.stream_timestamps.get(stream)
        if newest is not None and timestamp <= newest:
            return self._refuse(SignatureReject.REPLAYED)
        if newest is None and timestamp + NEW_STREAM_MAX_AGE < st.timestamp:
            return self._refuse(SignatureReject.STALE_STREAM)
        st.stream_timestamps[stream] = timestamp
        st.timestamp = max(st.timestamp, timestamp)
        self.accepted += 1
        return True

    def _refuse(self, reason: SignatureReject) -> bool:
        self.rejected[reason] += 1
        self._refused_signed = True  # decode() asks _unsigned next; it must not recount
        return False

    def _unsigned(self, _mav, _msg_id: int) -> bool:
        if self._refused_signed:
            self._refused_signed = False
        else:
            self.rejected[SignatureReject.UNSIGNED] += 1
        return False
