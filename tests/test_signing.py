"""MAVLink 2 signing: key files, the guarded verifier, and the vehicle endpoint with signing on."""

from __future__ import annotations

import hashlib
import logging
import os
import socket
import stat
import struct

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

from firmware_sim import cli
from firmware_sim.commander import Commander, CommanderParams
from firmware_sim.vehicle import LinkParams, MavlinkEndpoint
from quadcommon.mavlink_wire import TYPE_MASK_ACCEL
from quadcommon.signing import (
    NEW_STREAM_MAX_AGE,
    SignatureReject,
    Signing,
    SigningError,
    key_from_passphrase,
    load_key,
    strip_signature,
    timestamp_now,
    write_key_file,
)
from quadcommon.state import hover_state

ml = mavutil.mavlink
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
X0 = hover_state((0.0, 0.0, 1.0))


def signed_mav(key=KEY, sysid=255, compid=190, link_id=1, timestamp=None):
    mav = ml.MAVLink(None, sysid, compid)
    mav.robust_parsing = True  # refusals come back as BAD_DATA, as in a mavutil connection
    signing = Signing(key, link_id, initial_timestamp=timestamp)
    signing.attach(mav)
    return mav, signing


def heartbeat(mav) -> bytes:
    return mav.heartbeat_encode(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)


def parse(mav, data: bytes) -> list:
    return mav.parse_buffer(data) or []


def types(msgs) -> list[str]:
    return [m.get_type() for m in msgs]


def with_timestamp(frame: bytes, timestamp: int) -> bytes:
    """A signed frame with its trailer's timestamp replaced (the signature no longer fits)."""
    return frame[:-12] + timestamp.to_bytes(6, "little") + frame[-6:]


# ------------------------------------------------------------------------------ key files


def test_key_file_hex_and_passphrase_forms(tmp_path):
    hex_file = tmp_path / "hex.key"
    hex_file.write_text(KEY.hex().upper() + "\n")
    assert load_key(hex_file) == KEY
    phrase = tmp_path / "phrase.key"
    phrase.write_text("  correct horse battery staple \n")
    assert load_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    assert load_key(phrase) == key_from_passphrase("correct horse battery staple")
    # 63 hex characters is not a key: it is a passphrase (and hashes to 32 bytes).
    short = tmp_path / "short.key"
    short.write_text(KEY.hex()[:-1])
    assert load_key(short) == hashlib.sha256(KEY.hex()[:-1].encode()).digest()


@pytest.mark.parametrize(
    ("content", "match"),
    [(b"", "empty"), (b"   \n", "empty"), (b"one\ntwo\n", "one line"), (b"\xff\xfe", "text")],
)
def test_bad_key_files_are_refused_with_the_reason(tmp_path, content, match):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(SigningError, match=match):
        load_key(path)


def test_missing_key_file_says_how_to_make_one(tmp_path):
    with pytest.raises(SigningError, match="firmware-sim keygen"):
        load_key(tmp_path / "nope.key")


def test_keygen_writes_a_private_random_key_and_never_overwrites(tmp_path, capsys):
    path = tmp_path / "gs.key"
    assert cli.main(["keygen", str(path)]) == 0
    key = load_key(path)
    assert len(key) == 32 and len(path.read_text().strip()) == 64
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert cli.main(["keygen", str(path)]) == 2  # exists
    assert load_key(path) == key
    assert "refusing to overwrite" in capsys.readouterr().err
    write_key_file(path, overwrite=True)
    assert load_key(path) != key  # a new random key


def test_signing_timestamp_units_and_epoch():
    assert timestamp_now(1_420_070_400.0) == 0
    assert timestamp_now(1_420_070_401.5) == 150_000  # 10 µs units


# ---------------------------------------------------------------------------- the verifier


def test_good_unsigned_wrong_key_replayed_and_stale_frames():
    gcs, _ = signed_mav()
    vehicle, vs = signed_mav(sysid=1, compid=1, link_id=0)
    good = heartbeat(gcs)
    assert good[2] & ml.MAVLINK_IFLAG_SIGNED
    assert types(parse(vehicle, good)) == ["HEARTBEAT"]
    assert types(parse(vehicle, good)) == ["BAD_DATA"]  # the same bytes again: a replay

    plain = ml.MAVLink(None, 255, 190)
    assert types(parse(vehicle, heartbeat(plain))) == ["BAD_DATA"]
    v1 = ml.MAVLink(None, 255, 190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    frame_v1 = v1.heartbeat_encode(6, 8, 0, 0, 0).pack(v1, force_mavlink1=True)
    assert frame_v1[0] == ml.PROTOCOL_MARKER_V1
    assert types(parse(vehicle, frame_v1)) == ["BAD_DATA"]  # MAVLink 1 cannot be signed

    forger, _ = signed_mav(key=OTHER_KEY)
    assert types(parse(vehicle, heartbeat(forger))) == ["BAD_DATA"]

    # A new stream (other link id) starting more than a minute behind our clock.
    old, _ = signed_mav(link_id=7, timestamp=vs.timestamp - NEW_STREAM_MAX_AGE - 10)
    assert types(parse(vehicle, heartbeat(old))) == ["BAD_DATA"]
    recent, _ = signed_mav(link_id=8, timestamp=vs.timestamp - NEW_STREAM_MAX_AGE + 10)
    assert types(parse(vehicle, heartbeat(recent))) == ["HEARTBEAT"]

    assert vs.rejected == {
        SignatureReject.REPLAYED: 1,
        SignatureReject.UNSIGNED: 2,
        SignatureReject.BAD_SIGNATURE: 1,
        SignatureReject.STALE_STREAM: 1,
    }
    assert vs.accepted == 2


def test_a_forged_huge_timestamp_does_not_lock_out_the_real_stream():
    gcs, gs = signed_mav()
    vehicle, vs = signed_mav(sysid=1, compid=1, link_id=0)
    assert types(parse(vehicle, heartbeat(gcs))) == ["HEARTBEAT"]
    stored = vs.stream_timestamps
    forged = with_timestamp(heartbeat(gcs), 2**48 - 1)
    assert types(parse(vehicle, forged)) == ["BAD_DATA"]
    assert vs.rejected[SignatureReject.BAD_SIGNATURE] == 1
    assert vs.stream_timestamps == stored  # a bad signature never touches a timestamp
    assert vs.timestamp < timestamp_now() + 100_000  # our clock did not jump either
    for _ in range(3):
        assert types(parse(vehicle, heartbeat(gcs))) == ["HEARTBEAT"]
    assert vs.stream_timestamps[(1, 255, 190)] == gs.timestamp - 1  # the last one sent


def test_pymavlink_alone_is_poisoned_by_a_forged_timestamp():
    """Why Signing.attach replaces check_signature (pymavlink 2.4.50 stores the timestamp
    before it compares the signature). If this starts to skip, upstream fixed it."""
    gcs, _ = signed_mav()
    vehicle = ml.MAVLink(None, 1, 1)
    vehicle.robust_parsing = True
    vehicle.signing.secret_key = KEY
    vehicle.signing.timestamp = timestamp_now()
    assert types(parse(vehicle, heartbeat(gcs))) == ["HEARTBEAT"]
    parse(vehicle, with_timestamp(heartbeat(gcs), 2**48 - 1))
    after = types(parse(vehicle, heartbeat(gcs)))
    if after == ["HEARTBEAT"]:
        pytest.skip("pymavlink now verifies the signature before the timestamp")
    assert after == ["BAD_DATA"]


def test_strip_signature_gives_a_valid_unsigned_frame():
    gcs, _ = signed_mav()
    frame = gcs.set_position_target_local_ned_encode(
        5, 1, 1, ml.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCEL, *[0.0] * 6, 0.5, -0.25, 1.0, 0, 0
    ).pack(gcs)
    bare = strip_signature(frame)
    assert len(bare) == len(frame) - 13 and not bare[2] & ml.MAVLINK_IFLAG_SIGNED
    (m,) = parse(ml.MAVLink(None, 0, 0), bare)  # an unsigned reader: the CRC must hold
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.afx, m.afy, m.afz, m.time_boot_ms) == (0.5, -0.25, 1.0, 5)
    assert strip_signature(bare) == bare
    assert strip_signature(b"\x01\x02") == b"\x01\x02"


def test_repr_and_errors_never_show_the_key():
    s = Signing(KEY, 3)
    assert KEY.hex() not in repr(s) and "link_id=3" in repr(s)
    with pytest.raises(SigningError, match="32 bytes"):
        Signing(KEY[:16])


# ------------------------------------------------------------------------ on the endpoint


class SignedGcs:
    def __init__(self, addr, key=KEY, link_id=1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = addr
        self.mav, self.signing = signed_mav(key, link_id=link_id)
        self.reader, self.reader_signing = signed_mav(key, sysid=255, compid=191, link_id=9)

    def send(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.sock.sendto(data, self.addr)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def recv_all(self, timeout=0.2) -> tuple[list, list[bytes]]:
        msgs, raw = [], []
        self.sock.settimeout(timeout)
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                return msgs, raw
            raw.append(data)
            msgs.extend(self.reader.parse_buffer(data) or [])

    def arm(self, value=1):
        return self.mav.command_long_encode(
            1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, value, 0, 0, 0, 0, 0, 0
        )

    def setpoint(self, az_ned=-1.0):
        return self.mav.set_position_target_local_ned_encode(
            0, 1, 1, ml.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCEL, *[0.0] * 6, 0.0, 0.0, az_ned, 0, 0
        )

    def close(self):
        self.sock.close()


@pytest.fixture
def signed_link(tmp_path):
    key_file = tmp_path / "link.key"
    key_file.write_text(KEY.hex() + "\n")
    key_file.chmod(0o600)
    tlog = tmp_path / "signed.tlog"
    commander = Commander(CommanderParams())
    params = LinkParams(mavlink="udpin:127.0.0.1:0", signing_key_file=str(key_file), tlog=str(tlog))
    ep = MavlinkEndpoint(params, commander).open()
    gcs = SignedGcs(ep.local_address)
    yield ep, commander, gcs, tlog
    gcs.close()
    ep.close()


def pump(ep, n, t_s=0.0):
    for _ in range(n):
        assert ep.wait_readable(1.0), "no datagram reached the vehicle"
        ep.poll_one(t_s, X0)


def test_endpoint_rejects_unsigned_forged_and_replayed_input(signed_link):
    ep, c, gcs, _ = signed_link
    # Unsigned traffic, even a valid arm command, neither arms nor makes its sender the GCS.
    plain = ml.MAVLink(None, 255, 190)
    gcs.send_raw(gcs.arm().pack(plain))
    pump(ep, 1)
    assert not c.armed and ep.gcs_address is None
    gcs.send(gcs.arm())
    sp_frame = gcs.send(gcs.setpoint(-1.0))
    pump(ep, 2, t_s=0.1)
    assert c.armed and ep.gcs_address == gcs.sock.getsockname()
    np.testing.assert_allclose(c.setpoint.acceleration_world_mps2, [0.0, 0.0, 1.0])
    msgs, raw = gcs.recv_all()
    assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [ml.MAV_RESULT_ACCEPTED]
    assert all(d[2] & ml.MAVLINK_IFLAG_SIGNED for d in raw)  # the vehicle signs what it sends
    assert gcs.reader_signing.accepted == len(raw)

    t_valid = c.last_valid_setpoint_t_s
    gcs.send_raw(sp_frame)  # replayed: must not count as proof of life
    gcs.send_raw(gcs.setpoint(-3.0).pack(plain))  # unsigned
    forger, _ = signed_mav(key=OTHER_KEY)
    gcs.send_raw(gcs.setpoint(-3.0).pack(forger))  # wrong key
    gcs.send_raw(gcs.arm(0).pack(forger))  # a wrongly signed disarm
    gcs.send_raw(with_timestamp(gcs.arm(0).pack(gcs.mav), 2**48 - 1))  # forged timestamp
    pump(ep, 5, t_s=0.5)
    assert c.armed and c.last_valid_setpoint_t_s == t_valid
    np.testing.assert_allclose(c.setpoint.acceleration_world_mps2, [0.0, 0.0, 1.0])
    assert ep.signing.rejected == {
        SignatureReject.REPLAYED: 1,
        SignatureReject.UNSIGNED: 2,  # the unsigned arm before, the unsigned setpoint now
        SignatureReject.BAD_SIGNATURE: 3,
    }
    assert ep.malformed_total == 6
    # The real stream goes on after the forged huge timestamp.
    gcs.send(gcs.setpoint(-2.0))
    pump(ep, 1, t_s=0.6)
    assert c.last_valid_setpoint_t_s == 0.6
    np.testing.assert_allclose(c.setpoint.acceleration_world_mps2, [0.0, 0.0, 2.0])


def test_the_key_never_reaches_a_log_or_the_tlog(tmp_path, caplog):
    phrase = "a long passphrase nobody will guess"
    key_file = tmp_path / "phrase.key"
    key_file.write_text(phrase + "\n")
    key_file.chmod(0o600)
    key = key_from_passphrase(phrase)
    tlog = tmp_path / "f.tlog"
    caplog.set_level(logging.DEBUG)
    params = LinkParams(mavlink="udpin:127.0.0.1:0", signing_key_file=str(key_file), tlog=str(tlog))
    ep = MavlinkEndpoint(params, Commander(CommanderParams())).open()
    gcs = SignedGcs(ep.local_address, key=key)
    try:
        gcs.send(gcs.arm())
        for k in range(20):
            gcs.send(gcs.setpoint(-0.1 * k))
        pump(ep, 21)
        ep.send_heartbeat()
        gcs.recv_all(0.1)
        logging.getLogger("firmware_sim").info("link %r params %r", ep.signing, params)
    finally:
        gcs.close()
        ep.close()
    data = tlog.read_bytes()
    text = caplog.text + repr(params) + repr(ep.signing)
    for secret in (key, key.hex().encode(), key.hex().upper().encode(), phrase.encode()):
        assert secret not in data
        assert secret.decode("latin-1") not in text
    # The tlog holds every frame, unsigned, and pymavlink reads it back.
    log = mavutil.mavlink_connection(str(tlog))
    seen = []
    while (m := log.recv_msg()) is not None:
        assert not m.get_msgbuf()[2] & ml.MAVLINK_IFLAG_SIGNED
        seen.append(m.get_type())
    assert seen.count("SET_POSITION_TARGET_LOCAL_NED") == 20
    assert {"COMMAND_LONG", "COMMAND_ACK", "HEARTBEAT"} <= set(seen)
    assert struct.unpack(">Q", data[:8])[0] > 1e15  # µs Unix time


def test_endpoint_refuses_to_open_with_a_missing_key(tmp_path):
    params = LinkParams(mavlink="udpin:127.0.0.1:0", signing_key_file=str(tmp_path / "x.key"))
    with pytest.raises(SigningError, match="no such signing key file"):
        MavlinkEndpoint(params, Commander(CommanderParams())).open()


def test_cli_refuses_a_missing_key_file_with_exit_code_2(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).parent / "firmware-sim")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        zport = s.getsockname()[1]
    missing = tmp_path / "absent.key"
    run = subprocess.run(
        [exe, "--signing-key", str(missing), "--mavlink", "udpin:127.0.0.1:0",
         "--zenoh", f"tcp/127.0.0.1:{zport}", "--duration", "0.01"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2, run.stderr
    assert "absent.key" in run.stderr and "firmware-sim keygen" in run.stderr
