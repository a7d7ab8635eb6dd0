"""Mocap: CDR PoseStamped layout, the noise/latency/dropout model, and the 100 Hz Zenoh stream."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest

from firmware_sim.emulator import Emulator, EmulatorConfig
from firmware_sim.mocap import MocapModel, MocapParams, PoseSample, encode_pose_stamped
from firmware_sim.vehicle import LinkParams
from quadcommon.pose_cdr import decode_pose_stamped
from quadcommon.rotation import quat_from_axis_angle
from quadcommon.state import hover_state
from quadcommon.zenoh_wire import mocap_key, zenoh_loopback_config


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cdr_pose_stamped_byte_layout():
    q = quat_from_axis_angle([0.0, 1.0, 0.0], 0.3)
    sample = PoseSample(7, 12.25, np.array([1.0, -2.0, 3.5]), q)
    buf = encode_pose_stamped(sample, "world")
    assert buf[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
    assert len(buf) == 84
    # Hand-decoded: int32 sec, uint32 nanosec, uint32 len + "world\0", pad to 8, 7 doubles.
    sec, nsec, n = struct.unpack_from("<iII", buf, 4)
    assert (sec, nsec, n) == (12, 250_000_000, 6)
    assert buf[16:22] == b"world\x00"
    values = struct.unpack_from("<7d", buf, 4 + 24)
    np.testing.assert_array_equal(values[:3], [1.0, -2.0, 3.5])
    np.testing.assert_array_equal(values[3:], [q[1], q[2], q[3], q[0]])  # ROS x, y, z, w
    stamp, p, q_back, frame = decode_pose_stamped(buf)
    assert stamp == 12.25 and frame == "world"
    np.testing.assert_array_equal(p, sample.position_world_m)
    np.testing.assert_array_equal(q_back, q)


def test_model_samples_at_rate_on_sim_time():
    m = MocapModel(MocapParams())
    x = hover_state((0, 0, 1))
    taken = [m.measure(k * 0.002, x) for k in range(500)]  # 1 s of plant ticks
    got = [s for s in taken if s is not None]
    assert len(got) == 100
    np.testing.assert_allclose([s.stamp_s for s in got], 0.01 * np.arange(100), atol=1e-12)
    assert [s.seq for s in got] == list(range(100))


def test_model_noise_dropouts_and_latency_statistics():
    p = MocapParams(
        position_noise_std_m=0.002,
        attitude_noise_std_rad=0.01,
        dropout_probability=0.1,
        latency_s=0.02,
        seed=3,
    )
    m = MocapModel(p)
    x = hover_state((1.0, 2.0, 3.0))
    n = 5000
    released = []
    for k in range(n):
        t = k * 0.01
        m.measure(t, x)
        out = m.ready(t)
        released.extend((t, s) for s in out)
    samples = [s for _, s in released]
    # Dropouts: binomial(5000, 0.1) -> 500 ± 3σ (σ ≈ 21).
    assert abs(m.dropped - 500) < 64
    assert len(samples) + m.dropped == n - 2  # the last two are still in flight (20 ms)
    err = np.array([s.position_world_m - x[0:3] for s in samples])
    assert np.std(err, axis=0) == pytest.approx([0.002] * 3, rel=0.06)
    assert np.abs(np.mean(err, axis=0)).max() < 4 * 0.002 / np.sqrt(len(samples))
    angles = [2 * np.arccos(min(1.0, abs(s.q_wxyz[0]))) for s in samples]
    # |rotation| of a 3D Gaussian rotation vector: Maxwell, mean 2σ sqrt(2/π).
    assert np.mean(angles) == pytest.approx(0.01 * 2 * np.sqrt(2 / np.pi), rel=0.05)
    # Latency: each sample leaves exactly 20 ms after it was measured.
    np.testing.assert_allclose([t - s.stamp_s for t, s in released], 0.02, atol=1e-9)
    gaps = np.diff([s.seq for s in samples])
    assert np.all(gaps >= 1) and np.sum(gaps - 1) == m.dropped


def test_model_latency_jitter_keeps_order_bounds_and_the_seed_s_noise():
    """Jitter: each sample leaves at max(the one before's release, its stamp + L + J·u) rounded
    up to a tick, u ~ U(0, 1) from the jitter's own stream; so a seed's noise and dropouts are
    those without jitter. J above the period makes samples wait for the one before."""
    base = dict(position_noise_std_m=0.002, dropout_probability=0.05, latency_s=0.005, seed=4)
    tick_s, n_ticks, jitter_s = 0.002, 50_000, 0.025
    runs = {}
    for j in (0.0, jitter_s):
        m = MocapModel(MocapParams(**base, latency_jitter_s=j))
        x = hover_state((0.0, 0.0, 1.0))
        released = []
        for k in range(n_ticks):
            t = k * tick_s
            m.measure(t, x)
            released.extend((k, s) for s in m.ready(t))
        runs[j] = (m.dropped, released)
    dropped0, rel0 = runs[0.0]
    dropped, rel = runs[jitter_s]
    assert dropped == dropped0
    seqs = [s.seq for _, s in rel]
    assert seqs == [s.seq for _, s in rel0][: len(seqs)]  # same samples, in order
    for (_, a), (_, b) in zip(rel, rel0[: len(rel)], strict=True):
        np.testing.assert_array_equal(a.position_world_m, b.position_world_m)
    # The release tick by the rule above (one draw per sampling instant, dropped or not).
    u = np.random.default_rng(np.random.SeedSequence(4).spawn(1)[0]).random(n_ticks // 5)
    expected, prev = [], 0
    for _, s in rel:
        due = s.stamp_s + 0.005 + jitter_s * u[s.seq]
        prev = max(prev, int(np.ceil(due / tick_s - 1e-6)))
        expected.append(prev)
    assert [k for k, _ in rel] == expected
    delay = np.array([k * tick_s - s.stamp_s for k, s in rel])
    assert delay.min() >= 0.005 - 1e-9 and delay.max() <= 0.005 + jitter_s + tick_s + 1e-9
    assert np.sum(np.diff(expected) == 0) > 100  # some did wait: two leave in one tick
    assert np.all(np.diff([s.stamp_s for _, s in rel]) > 0)


@pytest.mark.realtime
def test_realtime_mocap_rate_is_100hz_over_10s():
    """100 Hz over 10 s, received over Zenoh, ± 10 %: 97.07 and 94.18 Hz measured at load
    12 and 17 on 2 cores beside a busy loop (docs/testing.md). A rate bug (50 or 200 Hz, a
    publisher that stops) is still caught."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = EmulatorConfig(
        vehicle="crazyflie_hil",
        initial_position_m=(0.0, 0.0, 0.0),
        link=LinkParams(mavlink="udpin:127.0.0.1:0"),
        mocap=MocapParams(zenoh=endpoint, body="cf7"),
    )
    arrivals: list[float] = []
    stamps: list[float] = []
    lock = threading.Lock()

    def on_sample(sample):
        now = time.monotonic()
        stamp, *_ = decode_pose_stamped(sample.payload.to_bytes())
        assert str(sample.encoding).startswith("application/cdr")
        with lock:
            arrivals.append(now)
            stamps.append(stamp)

    with Emulator(cfg) as emu:
        session = zenoh.open(zenoh_loopback_config(endpoint, "connect"))
        sub = session.declare_subscriber(mocap_key("cf7"), on_sample)
        th, stop = emu.start_thread()
        try:
            time.sleep(0.5)  # connection and start-up
            t0 = time.monotonic()
            time.sleep(10.0)
            t1 = time.monotonic()
        finally:
            stop.set()
            th.join(5.0)
            sub.undeclare()
            session.close()
    with lock:
        a = np.array(arrivals)
        s = np.array(stamps)
    in_window = (a >= t0) & (a < t1)
    rate = in_window.sum() / (t1 - t0)
    print(
        f"mocap rate over {t1 - t0:.2f} s: {rate:.2f} Hz, clock lateness {emu.clock.late_s:.4f} s"
    )
    assert rate == pytest.approx(100.0, rel=0.10)
    # Stamps stay on the 10 ms grid and in order. With the default config nothing is dropped,
    # but a stall of this VM (up to 172 ms, docs/reliability.md) can cost a sample or two in a
    # realtime window (once in a fresh-clone run beside other work: one 30 ms step in 997).
    periods = np.diff(s[in_window]) / 0.01
    np.testing.assert_allclose(periods, np.round(periods), atol=1e-4)
    assert np.round(periods).min() >= 1
    missing = int(np.sum(np.round(periods) - 1))
    assert missing <= 0.02 * periods.size, f"{missing} samples missing of {periods.size}"


def _rosbags_pose(stamp_s, p, q_xyzw, frame_id, little_endian=True) -> bytes:
    from quadcommon.pose_cdr import POSE_TYPE, _typestore

    ts = _typestore()
    T = ts.types
    sec, nanosec = divmod(round(stamp_s * 1e9), 1_000_000_000)
    msg = T[POSE_TYPE](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
        ),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2], w=q_xyzw[3]
            ),
        ),
    )
    return bytes(ts.serialize_cdr(msg, POSE_TYPE, little_endian=little_endian))


@pytest.mark.parametrize("little_endian", [True, False])
def test_struct_decoder_agrees_with_rosbags(little_endian):
    """The fixed-layout decoder against rosbags' generic one: frame ids of every length
    (each padding), both byte orders, negative and huge values; truncation is an error."""
    from quadcommon.pose_cdr import POSE_TYPE, _typestore

    rng = np.random.default_rng(3)
    ts = _typestore()
    for n in range(0, 19):
        frame = "".join(rng.choice(list("abcxyz_/é"), n)) if n else ""
        p = rng.normal(0, 100, 3)
        q = rng.normal(0, 1, 4)
        stamp = float(rng.integers(0, 2**31 - 1)) + 1e-9 * float(rng.integers(0, 10**9))
        buf = _rosbags_pose(stamp, p, q, frame, little_endian)
        ref = ts.deserialize_cdr(buf, POSE_TYPE)
        got_stamp, got_p, got_q, got_frame = decode_pose_stamped(buf)
        assert got_frame == ref.header.frame_id == frame
        assert got_stamp == ref.header.stamp.sec + ref.header.stamp.nanosec * 1e-9
        np.testing.assert_array_equal(got_p, [ref.pose.position.x, ref.pose.position.y,
                                              ref.pose.position.z])  # fmt: skip
        o = ref.pose.orientation
        np.testing.assert_array_equal(got_q, [o.w, o.x, o.y, o.z])
        for cut in (0, 3, 4, 10, 16, len(buf) - 8, len(buf) - 1):
            with pytest.raises(ValueError):
                decode_pose_stamped(buf[:cut])
        with pytest.raises(ValueError):
            decode_pose_stamped(buf + b"\x00" * 8)
