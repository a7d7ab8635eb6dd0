"""The dashboard: its pure parts (frame, history, panels); the server without a browser (push
from a 1 kHz thread, bounded history, commands, contained callback errors, replay); and the
page in a real browser, headless Debian Chromium driven by Playwright.

The browser test starts the dashboard on a free port with a few seconds of frames, opens
it, waits for the scene, checks that the WebGL canvas drew something (a screenshot of it is
not one colour), that the σ̂ plot and the status text are on the page and that a click on a
button reaches ``on_command``, and keeps a screenshot in ``test-artifacts/dashboard/``. It
is skipped, with the reason, when Chromium (``apt-get install chromium``) or the
``playwright`` package is missing; ``.ci/run`` installs Chromium when apt is available.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation.dashboard import COMMANDS, Dashboard, DashboardFrame, FrameHistory
from groundstation.dashboard.history import MAX_SIGMA_ENTRIES, decimation_indices
from groundstation.dashboard.panels import (
    FIXED_PLOTS,
    plot_data,
    polyline_segments,
    rotor_offsets_m,
    sigma_plot_spec,
    status_markdown,
)

SIGMA = "σ̂ (m/s², world)"


def make_frame(t_s: float, **overrides) -> DashboardFrame:
    """A vehicle on a 1 m circle at 1 rad/s, 2 cm behind its reference, with σ̂ = sin/cos."""
    p = np.array([math.cos(t_s), math.sin(t_s), 1.0])
    fields = dict(
        t_s=t_s,
        p_m=p,
        v_mps=np.array([-math.sin(t_s), math.cos(t_s), 0.0]),
        q_wxyz=np.array([math.cos(t_s / 4), 0.0, 0.0, math.sin(t_s / 4)]),
        p_ref_m=p + np.array([0.02, 0.0, 0.0]),
        v_ref_mps=np.zeros(3),
        sigma_hat={SIGMA: np.array([0.1 * math.sin(t_s), -0.2, 0.3 * math.cos(t_s)])},
        u_l1_mps2=np.array([-0.1, 0.2, -0.3]),
        accel_cmd_mps2=np.array([0.0, 0.0, 0.1]),
        solve_time_s=0.0005,
        loop_latency_s=0.002,
        mocap_rate_hz=100.0,
        mocap_age_s=0.008,
        heartbeats_seen=12,
        packet_loss_frac=0.01,
        armed=True,
        mode="OFFBOARD",
        controller="l1_mpc",
        fallback_counts={"shifted": 0, "hover": 1},
        payload_attached=True,
        payload_p_m=p - np.array([0.0, 0.0, 0.4]),
        mocap_marker_p_m=p,
    )
    fields.update(overrides)
    return DashboardFrame(**fields)


def wait_for(predicate, timeout_s: float = 5.0, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


# ------------------------------------------------------------------------------- frame


def test_frame_copies_and_freezes_its_arrays():
    p = np.array([1.0, 2.0, 3.0])
    f = make_frame(0.0, p_m=p)
    p[0] = 99.0  # the station reusing its buffer must not change the recorded frame
    assert f.p_m[0] == 1.0
    with pytest.raises(ValueError):
        f.p_m[0] = 5.0  # read-only
    with pytest.raises(TypeError):
        f.sigma_hat["new"] = np.zeros(3)  # read-only mapping


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("p_m", np.zeros(2), "p_m needs shape"),
        ("v_ref_mps", [0.0, math.nan, 0.0], "v_ref_mps must be finite"),
        ("q_wxyz", [1.0, 0.1, 0.0, 0.0], "unit quaternion"),
        ("packet_loss_frac", 1.5, "packet_loss_frac"),
        ("solve_time_s", -1.0, "solve_time_s"),
        ("payload_p_m", [0.0, 0.0], "payload_p_m needs shape"),
        ("sigma_hat", {SIGMA: [0.0, math.inf, 0.0]}, "sigma_hat"),
    ],
)
def test_frame_rejects_bad_input_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        make_frame(0.0, **{field: value})


def test_frame_unknowns_are_nan_by_default():
    f = DashboardFrame(
        t_s=0.0, p_m=np.zeros(3), v_mps=np.zeros(3), q_wxyz=[1, 0, 0, 0],
        p_ref_m=np.zeros(3), v_ref_mps=np.zeros(3),
    )  # fmt: skip
    assert math.isnan(f.solve_time_s) and math.isnan(f.mocap_age_s)
    assert f.payload_p_m is None and dict(f.sigma_hat) == {}
    assert "STALE" in status_markdown(f)  # no mocap age known: flagged, not hidden


# ----------------------------------------------------------------------------- history


def test_history_keeps_the_newest_frames_in_order_after_wrapping():
    hist = FrameHistory(5)
    for k in range(12):
        hist.append(make_frame(0.1 * k))
    w = hist.window()
    assert len(hist) == 5 and len(w) == 5
    np.testing.assert_allclose(w.t_s, 0.1 * np.arange(7, 12))
    np.testing.assert_allclose(w.p_m[:, 0], np.cos(0.1 * np.arange(7, 12)))
    np.testing.assert_allclose(w.sigma_hat[SIGMA][:, 2], 0.3 * np.cos(0.1 * np.arange(7, 12)))
    assert hist.latest.t_s == pytest.approx(1.1)


def test_history_window_selects_the_time_span():
    hist = FrameHistory(100)
    for k in range(10):
        hist.append(make_frame(float(k)))
    np.testing.assert_array_equal(hist.window(7.0, 3.0).t_s, [4.0, 5.0, 6.0, 7.0])
    np.testing.assert_array_equal(hist.window(span_s=1.5).t_s, [8.0, 9.0])


def test_history_fills_missing_sigma_with_nan_and_refuses_a_length_change():
    hist = FrameHistory(10)
    hist.append(make_frame(0.0, sigma_hat={}))
    hist.append(make_frame(1.0, sigma_hat={"m": [1.0, 2.0, 3.0, 4.0]}))
    hist.append(make_frame(2.0, sigma_hat={}))
    m = hist.window().sigma_hat["m"]
    assert m.shape == (3, 4)
    assert np.all(np.isnan(m[0])) and np.all(np.isnan(m[2]))
    np.testing.assert_array_equal(m[1], [1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ValueError, match="has 2 components, earlier frames had 4"):
        hist.append(make_frame(3.0, sigma_hat={"m": [1.0, 2.0]}))
    assert len(hist) == 3  # nothing stored from the refused frame
    many = {f"s{i}": [0.0] for i in range(MAX_SIGMA_ENTRIES)}
    with pytest.raises(ValueError, match="distinct sigma_hat names"):
        hist.append(make_frame(4.0, sigma_hat=many))


def test_history_restarts_when_time_jumps_back():
    hist = FrameHistory(10)
    for t in (5.0, 6.0, 7.0):
        hist.append(make_frame(t))
    hist.append(make_frame(0.0))  # a new flight
    np.testing.assert_array_equal(hist.window().t_s, [0.0])


def test_from_frames_refuses_unsorted_or_empty():
    with pytest.raises(ValueError, match=r"frame 2 .* comes after frame 1"):
        FrameHistory.from_frames([make_frame(0.0), make_frame(2.0), make_frame(1.0)])
    with pytest.raises(ValueError, match="no frames"):
        FrameHistory.from_frames([])


@pytest.mark.parametrize(("n", "max_points"), [(0, 10), (5, 10), (1000, 300), (1001, 2)])
def test_decimation_is_bounded_sorted_and_keeps_the_newest(n, max_points):
    idx = decimation_indices(n, max_points)
    assert len(idx) <= max_points
    assert np.all(np.diff(idx) > 0)
    if n:
        assert idx[-1] == n - 1
    if n <= max_points:
        np.testing.assert_array_equal(idx, np.arange(n))


# ------------------------------------------------------------------------------ panels


def test_plot_data_computes_error_units_and_sigma_components():
    hist = FrameHistory(50)
    for k in range(20):
        hist.append(make_frame(0.05 * k))
    w = hist.window()
    specs = {s.key: s for s in FIXED_PLOTS}
    _, ex, _, _, norm = plot_data(specs["pos_err"], w)
    np.testing.assert_allclose(ex, -0.02)  # p − p_ref, the reference leads by 2 cm in x
    np.testing.assert_allclose(norm, 0.02)
    _, solve_ms, latency_ms = plot_data(specs["timing"], w)
    np.testing.assert_allclose(solve_ms, 0.5)  # seconds in the frame, ms on the plot
    np.testing.assert_allclose(latency_ms, 2.0)
    _, x, x_ref = plot_data(specs["pos_x"], w)
    np.testing.assert_allclose(x_ref - x, 0.02)
    spec = sigma_plot_spec(SIGMA, 3)
    assert spec.labels == (f"{SIGMA} x", f"{SIGMA} y", f"{SIGMA} z")
    data = plot_data(spec, w)
    assert len(data) == len(spec.series()) == 4
    np.testing.assert_allclose(data[1], 0.1 * np.sin(w.t_s))
    assert sigma_plot_spec("σ̂_m (N, N·m)", 4).labels[-1] == "σ̂_m (N, N·m) 3"
    for s in FIXED_PLOTS:  # every panel's data matches its series count
        assert len(plot_data(s, w)) == len(s.series())


def test_status_text_flags_a_bad_link_and_a_stale_pose():
    ok = status_markdown(make_frame(1.0))
    assert "Link**: OK" in ok and "packet loss 1.0 %" in ok and "ARMED" in ok
    assert "OFFBOARD" in ok and "l1_mpc" in ok and "hover 1" in ok and "STALE" not in ok
    bad = status_markdown(make_frame(1.0, packet_loss_frac=0.2, mocap_age_s=0.5, armed=False))
    assert "⚠ CHECK" in bad and "packet loss 20.0 %" in bad and "STALE" in bad
    assert "disarmed" in bad
    assert "waiting" in status_markdown(None)


def test_scene_geometry():
    seg = polyline_segments(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], dtype=float))
    assert seg.shape == (2, 2, 3)
    np.testing.assert_array_equal(seg[1], [[1, 0, 0], [1, 1, 0]])
    assert polyline_segments(np.zeros((1, 3))).shape == (1, 2, 3)
    rotors = rotor_offsets_m(0.1)
    np.testing.assert_allclose(np.linalg.norm(rotors, axis=1), 0.1)
    np.testing.assert_allclose(rotors[0], [0.1 / math.sqrt(2), 0.1 / math.sqrt(2), 0.0])


# ------------------------------------------------------------------------ the server


@pytest.fixture
def dashboard():
    calls: list[tuple[str, str | None]] = []
    dash = Dashboard(port=0, on_command=lambda name, arg: calls.append((name, arg)))
    dash.calls = calls  # type: ignore[attr-defined]
    dash.start()
    yield dash
    dash.stop()


def test_port_zero_reports_the_bound_port_on_loopback(dashboard):
    assert dashboard.port > 0
    assert dashboard.url == f"http://127.0.0.1:{dashboard.port}/"
    import urllib.request

    with urllib.request.urlopen(dashboard.url, timeout=5) as reply:
        assert reply.status == 200 and b"<html" in reply.read(2000).lower()


@pytest.mark.realtime
def test_push_from_a_1khz_thread_never_blocks_and_history_stays_bounded():
    capacity, inbox = 300, 64
    dash = Dashboard(port=0, history_frames=capacity, inbox_frames=inbox).start()
    try:
        durations: list[float] = []
        n_frames = 1000
        frames = [make_frame(0.001 * k) for k in range(n_frames)]  # built before timing

        def producer() -> None:
            start = time.perf_counter()
            for k, f in enumerate(frames):
                t0 = time.perf_counter()
                dash.push(f)
                durations.append(time.perf_counter() - t0)
                delay = start + 0.001 * (k + 1) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)

        th = threading.Thread(target=producer)
        th.start()
        th.join(timeout=10.0)
        assert not th.is_alive()
        assert wait_for(lambda: dash.stats.last_rendered_t_s == pytest.approx(0.999))
        stats = dash.stats
        median_us = 1e6 * float(np.median(durations))
        print(f"push: median {median_us:.1f} µs, max {1e6 * max(durations):.0f} µs; {stats}")
        assert np.median(durations) < 1e-3  # loose: a push is a deque append (~1 µs)
        assert stats.frames_pushed == n_frames
        assert stats.history_frames == capacity  # bounded, and full
        assert len(dash._inbox) <= inbox
        assert stats.renders >= 5  # about 10 in one second at 10 Hz
        assert stats.render_errors == 0
        w = dash._history.window()
        assert len(w) == capacity and np.all(np.diff(w.t_s) > 0)
    finally:
        dash.stop()
    assert not dash.running


def test_push_later_builds_frames_in_the_render_thread_and_contains_bad_builders(dashboard):
    """push_later hands the render thread a builder: its frames reach the history in order,
    built off the caller's thread; None draws nothing and is not an error; a builder that
    raises is counted as rejected and shown, and later frames still come."""
    threads = set()

    def build(t_s):
        threads.add(threading.current_thread().name)
        if t_s == 0.02:
            return None
        if t_s == 0.03:
            raise ValueError("bad builder input")
        return make_frame(t_s)

    for k in range(6):
        dashboard.push_later(build, 0.01 * k)
    assert wait_for(lambda: dashboard.stats.last_rendered_t_s == pytest.approx(0.05))
    stats = dashboard.stats
    assert stats.frames_pushed == 6 and stats.frames_rejected == 1
    assert stats.render_errors == 1 and "bad builder input" in stats.last_error
    np.testing.assert_allclose(dashboard._history.window().t_s, [0.0, 0.01, 0.04, 0.05])
    assert threads == {"dashboard-render"}
    with pytest.raises(TypeError, match="push_later\\(\\) takes a callable"):
        dashboard.push_later(make_frame(0.1))


def test_every_button_reaches_the_callback(dashboard):
    for name in COMMANDS:
        if name != "switch_controller":
            dashboard._buttons[name].value = True  # what a click does, minus the browser
    dashboard.set_controllers(["mpc", "l1_knode_mpc_int"])
    assert wait_for(lambda: dashboard._controller_dropdown.options == ("mpc", "l1_knode_mpc_int"))
    dashboard._controller_dropdown.value = "l1_knode_mpc_int"
    dashboard._buttons["switch_controller"].value = True
    expected = [(n, None) for n in COMMANDS if n != "switch_controller"]
    assert dashboard.calls == [*expected, ("switch_controller", "l1_knode_mpc_int")]
    assert dashboard.last_command.ok


def test_a_failing_callback_is_contained_and_shown():
    def on_command(name, arg):
        raise RuntimeError("not at hover: refusing to switch")

    with Dashboard(port=0, on_command=on_command) as dash:
        result = dash.dispatch("switch_controller", "mpc")
        assert not result.ok and "not at hover" in result.message
        assert "failed" in dash._command_md.content and "not at hover" in dash._command_md.content
        dash._buttons["land"].value = True  # through the GUI path too
        assert dash.last_command.name == "land" and not dash.last_command.ok
        dash.push(make_frame(3.0))  # and the GUI keeps drawing
        assert wait_for(lambda: dash.stats.last_rendered_t_s == 3.0)
        assert dash.running


def test_commands_run_one_at_a_time_and_unknown_names_are_refused():
    active, peak = [0], [0]
    lock = threading.Lock()

    def slow(name, arg):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.02)
        with lock:
            active[0] -= 1
        return "queued"

    dash = Dashboard(port=0, on_command=slow)  # dispatch works before start, too
    threads = [threading.Thread(target=dash.dispatch, args=("arm",)) for _ in range(5)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert peak[0] == 1
    assert dash.last_command.message == "queued"
    with pytest.raises(ValueError, match="unknown command 'fly'"):
        dash.dispatch("fly")
    assert not Dashboard(port=0).dispatch("arm").ok  # no callback: reported, not raised


def test_a_restart_serves_the_same_state_again():
    dash = Dashboard(port=0).start()
    try:
        dash.set_reference_path(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0]]))
        dash.set_controllers(["mpc"])
        dash.push(make_frame(1.0))
        assert wait_for(lambda: dash.stats.last_rendered_t_s == 1.0)
        dash.stop()
        assert not dash.running
        dash.start()
        assert wait_for(
            lambda: dash._ref_path.visible and dash._controller_dropdown.options == ("mpc",)
        )
        np.testing.assert_allclose(dash._ref_path.points[1], [[1, 0, 1], [1, 1, 1]])
        expected = status_markdown(make_frame(1.0))
        assert wait_for(lambda: dash._status_md.content == expected)  # the last state redrawn
    finally:
        dash.stop()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="points_m needs shape"):
        Dashboard(port=0).set_reference_path(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-empty strings"):
        Dashboard(port=0).set_controllers([])
    with pytest.raises(ValueError, match="render_hz"):
        Dashboard(render_hz=0.0)
    with pytest.raises(TypeError, match="DashboardFrame"):
        Dashboard(port=0).push({"t_s": 0.0})


def test_replay_seeks_plays_and_returns_to_live(dashboard):
    frames = [make_frame(0.01 * k) for k in range(201)]  # 2 s at 100 Hz
    dashboard.push(make_frame(50.0))
    assert wait_for(lambda: dashboard.stats.last_rendered_t_s == 50.0)
    with pytest.raises(RuntimeError, match="no replay loaded"):
        dashboard.replay_seek(1.0)
    dashboard.show_replay(frames)
    assert wait_for(lambda: dashboard.stats.mode == "replay")
    assert wait_for(lambda: dashboard.stats.last_rendered_t_s == 0.0)
    dashboard.replay_seek(1.234)  # the frame at or before the time is drawn
    assert wait_for(lambda: dashboard.stats.last_rendered_t_s == pytest.approx(1.23))
    assert dashboard._replay_slider.value == pytest.approx(1.234)
    dashboard.replay_seek(1.5)
    t0 = time.monotonic()
    dashboard.replay_play()
    assert wait_for(lambda: dashboard.replay_time_s > 1.5)
    mid, elapsed = dashboard.replay_time_s, time.monotonic() - t0
    assert mid <= 1.5 + elapsed + 1e-6  # at 1× speed: no faster than wall time
    assert wait_for(lambda: dashboard.replay_time_s == 2.0)  # stops at the end
    assert wait_for(lambda: dashboard.stats.last_rendered_t_s == 2.0)
    dashboard.push(make_frame(60.0))  # pushes are kept during a replay
    dashboard.show_live()
    assert wait_for(lambda: dashboard.stats.last_rendered_t_s == 60.0)
    assert dashboard.stats.mode == "live"
    with pytest.raises(ValueError, match="comes after"):
        dashboard.show_replay([make_frame(1.0), make_frame(0.0)])


# ----------------------------------------------------------------------- the browser

CHROMIUM = os.environ.get("DASHBOARD_CHROMIUM", "/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "dashboard"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # Recent Chromium no longer falls back to SwiftShader WebGL by itself; without these
    # the canvas stays blank with no error (docs/testing.md).
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
]


def _browser_or_skip():
    if not (os.path.exists(CHROMIUM) or shutil.which(CHROMIUM)):
        pytest.skip(
            f"no Chromium at {CHROMIUM}: apt-get install chromium (or set DASHBOARD_CHROMIUM)"
        )
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright package is missing: pip install -e '.[dev]'")
    return sync_playwright


def _colours(png: bytes) -> tuple[int, float]:
    """Distinct colours and the pixel standard deviation of a PNG screenshot."""
    from PIL import Image

    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    flat = pixels.reshape(-1, 3)
    return len(np.unique(flat, axis=0)), float(flat.std())


def _changed_fraction(png_a: bytes, png_b: bytes) -> float:
    from PIL import Image

    a, b = (
        np.asarray(Image.open(io.BytesIO(p)).convert("RGB")).astype(int) for p in (png_a, png_b)
    )
    return float(np.mean(np.abs(a - b).sum(axis=2) > 30))


def test_dashboard_renders_in_headless_chromium():
    sync_playwright = _browser_or_skip()
    calls: list[tuple[str, str | None]] = []
    dash = Dashboard(port=0, on_command=lambda name, arg: calls.append((name, arg)))
    dash.start()
    try:
        theta = np.linspace(0.0, 2.0 * math.pi, 200)
        dash.set_reference_path(np.column_stack([np.cos(theta), np.sin(theta), np.ones(200)]))
        dash.set_controllers(["mpc", "l1_mpc", "l1_knode_mpc_int"])
        for k in range(300):
            dash.push(make_frame(0.01 * k))
        assert wait_for(lambda: dash.stats.last_rendered_t_s == pytest.approx(2.99))

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.goto(dash.url, wait_until="load", timeout=60_000)
                page.get_by_text("heartbeats").first.wait_for(timeout=60_000)
                page.get_by_text(SIGMA).first.wait_for(timeout=30_000)  # the σ̂ plot's title
                # Toasts (e.g. "software WebGL") float over the canvas: keep them out of the
                # pixel checks below.
                page.add_style_tag(content=".mantine-Notifications-root {display: none !important}")
                # Frames keep arriving while the page is open, as in flight.
                for k in range(300, 400):
                    dash.push(make_frame(0.01 * k))
                    time.sleep(0.005)
                page.wait_for_timeout(1500)  # a few render ticks and WebGL frames

                # The 3D scene: the largest canvas is viser's WebGL view.
                canvases = page.locator("canvas")
                sizes = [
                    (box["width"] * box["height"], i)
                    for i in range(canvases.count())
                    if (box := canvases.nth(i).bounding_box())
                ]
                scene = canvases.nth(max(sizes)[1])
                before = scene.screenshot()
                n_colours, spread = _colours(before)
                assert n_colours > 50 and spread > 5.0, (n_colours, spread)  # not blank
                # Live updates reach the WebGL view: move the vehicle half a turn round.
                for k in range(400, 420):
                    dash.push(make_frame(0.01 * k + math.pi))
                assert wait_for(
                    lambda: dash.stats.last_rendered_t_s == pytest.approx(4.19 + math.pi)
                )
                page.wait_for_timeout(1000)
                changed = _changed_fraction(before, scene.screenshot())
                print(f"scene: {n_colours} colours, std {spread:.1f}; moved: {changed:.4f} changed")
                assert changed > 1e-4, changed

                # The σ̂ plot: uPlot draws into its own canvas inside the plot's .u-wrap.
                sigma_plot = page.locator(".uplot", has_text=SIGMA).first
                assert sigma_plot.is_visible()
                n_plot_colours, _ = _colours(sigma_plot.locator("canvas").first.screenshot())
                assert n_plot_colours > 5  # lines in three colours over a white background

                body = page.inner_text("body")
                for text in ("ARMED", "OFFBOARD", "12 heartbeats", "packet loss 1.0 %", "l1_mpc"):
                    assert text in body, text
                assert f"t = {4.19 + math.pi:.2f} s" in body  # the newest frame is shown

                page.get_by_role("button", name="Arm").click()
                assert wait_for(lambda: ("arm", None) in calls), calls
                page.get_by_role("button", name="EMERGENCY LAND").click()
                assert wait_for(lambda: ("emergency_land", None) in calls), calls

                ARTIFACTS.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "dashboard.png"))
                assert not errors, errors
            finally:
                browser.close()
        assert dash.stats.render_errors == 0, dash.stats.last_error
    finally:
        dash.stop()
