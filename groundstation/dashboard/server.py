"""The Viser web dashboard: a 3D scene, uPlot panels, status text and flight controls.

Threads (why the control loop is never slowed by a browser):

* the **caller** (the control loop, 100 Hz) only calls :meth:`Dashboard.push`, which appends
  the frame to a bounded ``collections.deque`` (thread-safe, O(1), no lock) and returns;
* the dashboard's **render thread** wakes at ``render_hz`` (≥ 10 Hz), drains that inbox into
  a columnar :class:`~groundstation.dashboard.history.FrameHistory` and sends the scene,
  plot and status updates to viser in one ``server.atomic()`` block, only when something
  changed;
* **viser's** event loop thread serves HTTP and websockets, and its thread pool runs the
  button callbacks, which call ``on_command(name, arg)`` one at a time (a lock), with any
  exception caught and shown in the browser.

Every viser handle is written by the render thread, apart from the command feedback that
the callbacks write. Replay (:meth:`Dashboard.show_replay`) is the same drawing fed from a
recorded sequence at the time a slider selects.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import viser

from groundstation.dashboard.frame import COMMANDS, DashboardFrame
from groundstation.dashboard.history import FrameHistory, HistoryWindow, decimation_indices
from groundstation.dashboard.panels import (
    FIXED_PLOTS,
    TABS,
    PlotSpec,
    plot_data,
    polyline_segments,
    rotor_offsets_m,
    sigma_plot_spec,
    status_markdown,
)

__all__ = ["CommandResult", "Dashboard", "DashboardStats"]

log = logging.getLogger(__name__)

CommandCallback = Callable[[str, str | None], object]

_LAST_ORDER = 1e12  # viser orders GUI elements by a global counter; this sorts after any

_BUTTONS = (  # (command, label, colour): switch_controller has its own row
    ("arm", "Arm", None),
    ("takeoff", "Take off", None),
    ("land", "Land", None),
    ("start_trajectory", "Start trajectory", "green"),
    ("stop_trajectory", "Stop trajectory", "yellow"),
    ("emergency_land", "EMERGENCY LAND", "red"),
)


@dataclass(frozen=True)
class CommandResult:
    """What became of one command: ``ok`` is False when the callback raised (or none is set)."""

    name: str
    arg: str | None
    ok: bool
    message: str


@dataclass(frozen=True)
class DashboardStats:
    """Counters since :meth:`Dashboard.start` (read without locks: a consistent-enough view)."""

    mode: str
    """``"live"`` or ``"replay"``."""
    frames_pushed: int
    frames_dropped: int
    """Frames pushed but never drawn because the inbox overflowed (render thread stalled)."""
    frames_rejected: int
    """Frames the history refused (e.g. a sigma_hat entry changing length)."""
    history_frames: int
    renders: int
    """Redraws sent to viser (a tick with nothing new sends nothing)."""
    render_errors: int
    last_error: str
    mean_render_s: float
    max_render_s: float
    last_rendered_t_s: float
    """``t_s`` of the frame drawn last (NaN before the first)."""


@dataclass
class _Replay:
    frames: Sequence[DashboardFrame]
    history: FrameHistory
    times_s: np.ndarray
    t_s: float
    playing: bool = False
    speed: float = 1.0
    wall_s: float = 0.0
    """Monotonic wall time of the last play step, s."""
    dirty: bool = True

    def frame_at(self, t_s: float) -> DashboardFrame:
        k = int(np.searchsorted(self.times_s, t_s, side="right")) - 1
        return self.frames[max(k, 0)]


class Dashboard:
    """Web dashboard for the station (module docstring). Nothing listens until :meth:`start`.

    Parameters
    ----------
    host, port:
        Where viser serves HTTP and websockets; loopback by default, another host only
        when asked. ``port=0`` takes a free port; :attr:`port` tells the one bound (viser
        also moves up from a busy port).
    on_command:
        ``on_command(name, arg)`` for the buttons (names in
        :data:`~groundstation.dashboard.frame.COMMANDS`), called from a viser worker
        thread, never two at once. A returned string is shown to the user; an exception
        is caught and shown. The station decides whether a command is allowed (e.g. a
        controller switch only at hover).
    history_frames:
        Frames kept for the plots and the trail (bounded memory): 2000 is 20 s at 100 Hz.
    plot_window_s, trail_s:
        Time spans shown by the plots and by the trail in the scene, s.
    render_hz:
        Redraw rate of the render thread, Hz (≥ 10 Hz is the goal, docs/station.md).
    max_plot_points:
        Points per plot series sent to the browser; longer windows are strided.
    vehicle_arm_m:
        Arm length of the drawn vehicle, m; larger than a Crazyflie's 0.046 m so it is
        visible at room scale.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        on_command: CommandCallback | None = None,
        *,
        history_frames: int = 2000,
        plot_window_s: float = 20.0,
        trail_s: float = 10.0,
        render_hz: float = 10.0,
        max_plot_points: int = 400,
        vehicle_arm_m: float = 0.12,
        inbox_frames: int = 1024,
        label: str = "L1-KNODE-MPC ground station",
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        for name, value in (
            ("plot_window_s", plot_window_s),
            ("trail_s", trail_s),
            ("render_hz", render_hz),
            ("vehicle_arm_m", vehicle_arm_m),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if max_plot_points < 2:
            raise ValueError(f"max_plot_points must be at least 2, got {max_plot_points}")
        if inbox_frames < 1:
            raise ValueError(f"inbox_frames must be at least 1, got {inbox_frames}")
        if on_command is not None and not callable(on_command):
            raise TypeError(f"on_command must be callable or None, got {on_command!r}")
        self.host = host
        self._requested_port = int(port)
        self._on_command = on_command
        self._plot_window_s = float(plot_window_s)
        self._trail_s = float(trail_s)
        self._render_period_s = 1.0 / float(render_hz)
        self._max_plot_points = int(max_plot_points)
        self._arm_m = float(vehicle_arm_m)
        self._label = label

        # The push path: a bounded deque (append/popleft are atomic) and a counter.
        # Frames, or (builder, args) from push_later.
        self._inbox: deque = deque(maxlen=int(inbox_frames))
        self._push_counter = itertools.count(1)
        self._n_pushed = 0
        self._n_consumed = 0
        self._n_rejected = 0
        self._history = FrameHistory(history_frames)

        # Requests from other threads, applied by the render thread (plain attribute swaps).
        self._pending_path: np.ndarray | None = None
        self._ref_points: np.ndarray | None = None
        self._pending_controllers: tuple[str, ...] | None = None
        self._controllers: tuple[str, ...] = ()
        self._replay: _Replay | None = None
        self._replay_lock = threading.Lock()
        self._mode = "live"
        self._mode_changed = True

        self._command_lock = threading.Lock()
        self._last_command: CommandResult | None = None

        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._renders = 0
        self._render_errors = 0
        self._last_error = ""
        self._render_time_sum_s = 0.0
        self._render_time_max_s = 0.0
        self._last_rendered_t_s = math.nan
        self._plots: dict[str, tuple[PlotSpec, object]] = {}
        self._buttons: dict[str, viser.GuiButtonHandle] = {}

    # ----------------------------------------------------------------- lifecycle
    @property
    def port(self) -> int:
        """The port bound once started (the requested one before)."""
        return self._requested_port if self._server is None else self._server.get_port()

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}/"

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Dashboard:
        """Bind the server, build the scene and GUI, start the render thread."""
        if self._server is not None:
            raise RuntimeError("the dashboard is already started")
        self._server = viser.ViserServer(
            host=self.host, port=self._requested_port, label=self._label, verbose=False
        )
        # A restart builds new handles: re-send what the old server had been told.
        self._plots, self._buttons = {}, {}
        if self._ref_points is not None:
            self._pending_path = self._ref_points
        if self._controllers and self._pending_controllers is None:
            self._pending_controllers = self._controllers
        self._mode_changed = True
        try:
            self._build_scene(self._server)
            self._build_gui(self._server)
        except BaseException:
            self._server.stop()
            self._server = None
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="dashboard-render", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the render thread and the server (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------- the caller's side
    def push(self, frame: DashboardFrame) -> None:
        """Hand the newest frame to the dashboard: O(1), takes no lock, never blocks. When
        the render thread falls behind, the oldest undrawn frames are dropped."""
        if not isinstance(frame, DashboardFrame):
            raise TypeError(f"push() takes a DashboardFrame, got {type(frame).__name__}")
        self._inbox.append(frame)
        self._n_pushed = next(self._push_counter)

    def push_later(self, build: Callable[..., DashboardFrame | None], *args) -> None:
        """Like :meth:`push`, but the render thread builds the frame: ``build(*args)``
        returns it, or None for nothing to draw. The caller pays one append; the frame's
        construction and checks run beside the loop, not in its step (building a
        :class:`DashboardFrame` in a 100 Hz loop cost it about 0.1 ms a step on this
        machine: ``groundstation/bench/dashboard.py``). ``args`` must not be changed afterwards. A
        builder
        that raises counts as a rejected frame and is shown as a render error."""
        if not callable(build):
            raise TypeError(f"push_later() takes a callable, got {type(build).__name__}")
        self._inbox.append((build, args))
        self._n_pushed = next(self._push_counter)

    def set_reference_path(self, points_m: np.ndarray) -> None:
        """The reference path drawn in the scene: (N, 3) points, m, world ENU, N ≥ 2."""
        pts = np.array(points_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise ValueError(f"points_m needs shape (N, 3) with N ≥ 2, got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points_m contains NaN or inf")
        self._ref_points = pts
        self._pending_path = pts

    def set_controllers(self, names: Sequence[str]) -> None:
        """The controller names offered by the 'switch controller' dropdown."""
        names = tuple(names)
        if not names or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"names must be non-empty strings, got {names!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"controller names repeat: {names!r}")
        self._pending_controllers = names

    # ------------------------------------------------------------------ replay
    def show_replay(self, frames: Sequence[DashboardFrame], *, speed: float = 1.0) -> None:
        """Show recorded ``frames`` (sorted by ``t_s``) instead of the live stream: a time
        slider and play/pause over them, the same panels. Pushes are still received and
        kept, and shown again after :meth:`show_live`."""
        if not all(isinstance(f, DashboardFrame) for f in frames):
            raise TypeError("show_replay() takes a sequence of DashboardFrame")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed}")
        history = FrameHistory.from_frames(frames)  # checks non-empty and sorted
        times = history.times_s()
        with self._replay_lock:
            self._replay = _Replay(
                frames=list(frames),
                history=history,
                times_s=times,
                t_s=float(times[0]),
                speed=float(speed),
            )
            self._mode = "replay"
            self._mode_changed = True

    def show_live(self) -> None:
        """Back to the live stream."""
        with self._replay_lock:
            self._mode = "live"
            self._mode_changed = True

    def replay_seek(self, t_s: float) -> None:
        """Show the replay at time ``t_s`` (clipped to the recording)."""
        with self._replay_lock:
            r = self._require_replay()
            r.t_s = float(np.clip(t_s, r.times_s[0], r.times_s[-1]))
            r.dirty = True

    def replay_play(self) -> None:
        with self._replay_lock:
            r = self._require_replay()
            if r.t_s >= r.times_s[-1]:
                r.t_s = float(r.times_s[0])  # play again from the start
            r.playing = True
            r.wall_s = time.monotonic()
            r.dirty = True

    def replay_pause(self) -> None:
        with self._replay_lock:
            self._require_replay().playing = False

    @property
    def replay_time_s(self) -> float:
        """The replay's current time, s (NaN when no replay is loaded)."""
        r = self._replay
        return math.nan if r is None else r.t_s

    def _require_replay(self) -> _Replay:
        if self._replay is None:
            raise RuntimeError("no replay loaded: call show_replay(frames) first")
        return self._replay

    # ---------------------------------------------------------------- commands
    def dispatch(self, name: str, arg: str | None = None) -> CommandResult:
        """Run ``on_command(name, arg)`` as a button would: serialised, exceptions caught and
        reported in the result (and in the browser), never raised."""
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r}; known: {', '.join(COMMANDS)}")
        if self._on_command is None:
            result = CommandResult(name, arg, False, "no station attached (on_command is None)")
        else:
            with self._command_lock:
                try:
                    reply = self._on_command(name, arg)
                except Exception as exc:  # the GUI must outlive any station error
                    log.exception("dashboard command %s(%r) failed", name, arg)
                    result = CommandResult(name, arg, False, f"{type(exc).__name__}: {exc}")
                else:
                    result = CommandResult(name, arg, True, "" if reply is None else str(reply))
        self._last_command = result
        self._show_command_result(result)
        return result

    @property
    def last_command(self) -> CommandResult | None:
        return self._last_command

    # -------------------------------------------------------------------- stats
    @property
    def stats(self) -> DashboardStats:
        renders = self._renders
        return DashboardStats(
            mode=self._mode,
            frames_pushed=self._n_pushed,
            frames_dropped=max(0, self._n_pushed - self._n_consumed - len(self._inbox)),
            frames_rejected=self._n_rejected,
            history_frames=len(self._history),
            renders=renders,
            render_errors=self._render_errors,
            last_error=self._last_error,
            mean_render_s=self._render_time_sum_s / renders if renders else math.nan,
            max_render_s=self._render_time_max_s,
            last_rendered_t_s=self._last_rendered_t_s,
        )

    # ------------------------------------------------------------ scene and GUI
    def _build_scene(self, server: viser.ViserServer) -> None:
        scene = server.scene
        scene.set_up_direction("+z")  # world ENU, z up
        server.initial_camera.position = (-2.5, -3.0, 2.5)
        server.initial_camera.look_at = (0.0, 0.0, 0.8)
        scene.add_grid("/grid", width=10.0, height=10.0, plane="xy", cell_size=0.5)
        scene.add_frame("/world", axes_length=0.3, axes_radius=0.008)
        arm = self._arm_m
        self._vehicle = scene.add_frame(
            "/vehicle", axes_length=1.6 * arm, axes_radius=0.06 * arm, position=(0, 0, 0)
        )
        # An X airframe: two crossed bars, four rotor discs, a body box (body FLU frame).
        for k, yaw_deg in enumerate((45.0, -45.0)):
            half = math.radians(yaw_deg) / 2
            scene.add_box(
                f"/vehicle/arm{k}",
                color=(60, 60, 60),
                dimensions=(2 * arm, 0.12 * arm, 0.08 * arm),
                wxyz=(math.cos(half), 0.0, 0.0, math.sin(half)),
            )
        scene.add_box(
            "/vehicle/body", color=(30, 30, 30), dimensions=(0.5 * arm,) * 2 + (0.25 * arm,)
        )
        for k, offset in enumerate(rotor_offsets_m(arm)):
            scene.add_cylinder(
                f"/vehicle/rotor{k}",
                radius=0.45 * arm,
                height=0.03 * arm,
                color=(230, 120, 40) if k in (0, 3) else (120, 120, 120),  # front rotors
                opacity=0.8,
                position=tuple(offset + np.array([0.0, 0.0, 0.06 * arm])),
            )
        self._trail = scene.add_line_segments(
            "/trail", polyline_segments(np.zeros((1, 3))), colors=(31, 119, 180), thickness=0.01
        )
        self._ref_path = scene.add_line_segments(
            "/reference_path",
            polyline_segments(np.zeros((1, 3))),
            colors=(60, 60, 60),
            thickness=0.006,
            visible=False,
        )
        self._ref_point = scene.add_icosphere(
            "/reference_point", radius=0.03, color=(40, 170, 40), position=(0, 0, 0)
        )
        self._marker = scene.add_icosphere(
            "/mocap_marker", radius=0.02, color=(255, 140, 0), visible=False
        )
        self._payload = scene.add_icosphere(
            "/payload", radius=0.035, color=(150, 60, 200), visible=False
        )
        self._cable = scene.add_line_segments(
            "/cable",
            polyline_segments(np.zeros((2, 3))),
            colors=(20, 20, 20),
            thickness=0.004,
            visible=False,
        )

    def _build_gui(self, server: viser.ViserServer) -> None:
        gui = server.gui
        with gui.add_folder("Status"):
            self._status_md = gui.add_markdown(status_markdown(None))
            self._error_md = gui.add_markdown("", visible=False)
        with gui.add_folder("Controls"):
            for command, label, color in _BUTTONS:
                self._buttons[command] = gui.add_button(label, color=color)
                self._buttons[command].on_click(self._button_callback(command))
            self._controller_dropdown = gui.add_dropdown(
                "Controller", options=("(none offered)",), initial_value="(none offered)"
            )
            self._buttons["switch_controller"] = gui.add_button("Switch controller")
            self._buttons["switch_controller"].on_click(self._switch_callback)
            self._command_md = gui.add_markdown("_no command sent yet_")
        self._replay_folder = gui.add_folder("Replay", visible=False)
        with self._replay_folder:
            self._replay_slider = gui.add_slider(
                "t (s)", min=0.0, max=1.0, step=0.01, initial_value=0.0
            )
            self._replay_slider.on_update(self._slider_callback)
            play = gui.add_button("Play")
            play.on_click(lambda _event: self.replay_play())
            pause = gui.add_button("Pause")
            pause.on_click(lambda _event: self.replay_pause())
            live = gui.add_button("Back to live")
            live.on_click(lambda _event: self.show_live())
        tab_group = gui.add_tab_group()
        self._tabs = {name: tab_group.add_tab(name) for name in TABS}
        for spec in FIXED_PLOTS:
            # u_L1 goes below the σ̂ plots, which are added when their names first arrive.
            order = _LAST_ORDER if spec.key == "u_l1" else None
            with self._tabs[spec.tab]:
                self._plots[spec.key] = (spec, self._add_plot(gui, spec, order))

    def _add_plot(self, gui, spec: PlotSpec, order: float | None = None):
        empty = tuple(np.zeros(0) for _ in range(len(spec.labels) + 1))
        return gui.add_uplot(
            data=empty,
            series=spec.series(),
            title=spec.title,
            scales={"x": {"time": False}},  # x is station time in s, not a Unix date
            aspect=1.6,
            order=order,
        )

    def _button_callback(self, command: str):
        def on_click(_event) -> None:
            self.dispatch(command)

        return on_click

    def _switch_callback(self, _event) -> None:
        choice = self._controller_dropdown.value
        if choice not in self._controllers:
            self._show_command_result(
                CommandResult("switch_controller", choice, False, "no controller chosen")
            )
            return
        self.dispatch("switch_controller", choice)

    def _slider_callback(self, event) -> None:
        if event.client is None:  # our own assignment while playing
            return
        if self._replay is not None:
            self.replay_seek(float(self._replay_slider.value))

    def _show_command_result(self, result: CommandResult) -> None:
        if self._server is None:
            return
        call = result.name if result.arg is None else f"{result.name}({result.arg})"
        if result.ok:
            text = f"**last command**: `{call}` ✓ {result.message}"
        else:
            text = f"**last command**: `{call}` ✗ **failed**: {result.message}"
            for client in self._server.get_clients().values():
                client.add_notification(
                    f"{call} failed", result.message, color="red", auto_close_seconds=8.0
                )
        self._command_md.content = text

    # ------------------------------------------------------------- render thread
    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                drew = self._render_once()
            except Exception as exc:  # keep rendering; show what went wrong
                drew = False
                self._record_error(exc)
            if drew:
                dt = time.perf_counter() - t0
                self._renders += 1
                self._render_time_sum_s += dt
                self._render_time_max_s = max(self._render_time_max_s, dt)
            next_s += self._render_period_s
            now = time.monotonic()
            if next_s < now:  # fell behind: skip the missed ticks rather than burst
                next_s = now
            self._stop.wait(next_s - now)

    def _record_error(self, exc: Exception) -> None:
        self._render_errors += 1
        self._last_error = f"{type(exc).__name__}: {exc}"
        log.warning("dashboard render error: %s", self._last_error)
        try:
            self._error_md.content = (
                f"⚠ **render error** ({self._render_errors}): {self._last_error}"
            )
            self._error_md.visible = True
        except Exception:  # the server may be stopping
            pass

    def _render_once(self) -> bool:
        """One tick of the render thread; True when something was sent."""
        forced = self._apply_requests()
        new = self._drain_inbox()  # also during a replay, so live history keeps growing
        if self._mode == "replay":
            return self._render_replay(forced)
        frame = self._history.latest
        if frame is None or not (new or forced):
            return False
        self._draw(frame, self._history.window(span_s=self._plot_window_s), "live")
        return True

    def _drain_inbox(self) -> int:
        n = 0
        while True:
            try:
                item = self._inbox.popleft()
            except IndexError:
                return n
            self._n_consumed += 1
            try:
                frame = item if isinstance(item, DashboardFrame) else item[0](*item[1])
                if frame is None:
                    continue
                self._history.append(frame)
                n += 1
            except Exception as exc:  # a bad frame or builder: count it, keep rendering
                self._n_rejected += 1
                self._record_error(exc)

    def _apply_requests(self) -> bool:
        forced = False
        path = self._pending_path
        if path is not None:
            self._pending_path = None
            self._ref_path.points = polyline_segments(path)
            self._ref_path.visible = True
        names = self._pending_controllers
        if names is not None:
            self._pending_controllers = None
            self._controllers = names
            self._controller_dropdown.options = names
            current = self._history.latest.controller if self._history.latest else ""
            self._controller_dropdown.value = current if current in names else names[0]
        with self._replay_lock:
            if self._mode_changed:
                self._mode_changed = False
                forced = True
                replay = self._mode == "replay" and self._replay is not None
                self._replay_folder.visible = replay
                if replay:
                    t = self._replay.times_s
                    span = float(t[-1] - t[0])
                    self._replay_slider.min = float(t[0])
                    self._replay_slider.max = float(t[0]) + max(span, 1e-3)
                    self._replay_slider.step = max(span / 1000.0, 1e-3)
        return forced

    def _render_replay(self, forced: bool) -> bool:
        with self._replay_lock:
            r = self._replay
            if r is None:
                return False
            if r.playing:
                now = time.monotonic()
                r.t_s = min(r.t_s + r.speed * (now - r.wall_s), float(r.times_s[-1]))
                r.wall_s = now
                r.playing = r.t_s < r.times_s[-1]
                r.dirty = True
            if not (r.dirty or forced):
                return False
            r.dirty = False
            t_s = r.t_s
        frame = r.frame_at(t_s)
        self._replay_slider.value = t_s
        self._draw(frame, r.history.window(t_s, self._plot_window_s), "replay")
        return True

    def _draw(self, frame: DashboardFrame, window: HistoryWindow, source: str) -> None:
        assert self._server is not None
        trail = window.p_m[window.t_s >= frame.t_s - self._trail_s]
        trail = trail[decimation_indices(len(trail), self._max_plot_points)]
        plotted = window.take(decimation_indices(len(window), self._max_plot_points))
        with self._server.atomic():
            self._vehicle.position = frame.p_m
            self._vehicle.wxyz = frame.q_wxyz
            self._trail.points = polyline_segments(trail if len(trail) else frame.p_m[None])
            self._ref_point.position = frame.p_ref_m
            if frame.mocap_marker_p_m is not None:
                self._marker.position = frame.mocap_marker_p_m
            self._marker.visible = frame.mocap_marker_p_m is not None
            show_payload = frame.payload_attached and frame.payload_p_m is not None
            if show_payload:
                self._payload.position = frame.payload_p_m
                self._cable.points = polyline_segments(np.stack([frame.p_m, frame.payload_p_m]))
            self._payload.visible = show_payload
            self._cable.visible = show_payload
            self._ensure_sigma_plots(plotted)
            for spec, handle in self._plots.values():
                handle.data = plot_data(spec, plotted)
            self._status_md.content = status_markdown(frame, source=source)
        self._last_rendered_t_s = frame.t_s

    def _ensure_sigma_plots(self, window: HistoryWindow) -> None:
        for name, values in window.sigma_hat.items():
            key = f"sigma:{name}"
            if key not in self._plots:
                spec = sigma_plot_spec(name, values.shape[1])
                with self._tabs[spec.tab]:
                    self._plots[key] = (spec, self._add_plot(self._server.gui, spec))
