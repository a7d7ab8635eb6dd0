"""What each dashboard panel shows, as pure functions of frames and history windows.

Plots are :class:`PlotSpec` (title, series labels) plus :func:`plot_data`, which turns a
:class:`~groundstation.dashboard.history.HistoryWindow` into the ``(x, y1, y2, …)`` tuple
uPlot takes. :func:`status_markdown` is the status text. :func:`polyline_segments` and
:func:`rotor_offsets_m` feed the 3D scene. No viser here, so all of it is testable alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from groundstation.dashboard.frame import DashboardFrame
from groundstation.dashboard.history import HistoryWindow

__all__ = [
    "FIXED_PLOTS",
    "TABS",
    "PlotSpec",
    "plot_data",
    "polyline_segments",
    "rotor_offsets_m",
    "sigma_plot_spec",
    "status_markdown",
]

AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")  # x red, y green, z blue, as the scene's axes
EXTRA_COLORS = ("#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")
TABS = ("σ̂ & u_L1", "Position", "Command", "Loop")
"""Plot tabs, in display order: the estimates first, the reason this dashboard exists."""
PACKET_LOSS_WARN_FRAC = 0.05
"""Above 5 % lost packets the link is flagged: at a 100 Hz setpoint stream that is a gap of
several periods every second, which the vehicle's failsafe timer starts to notice."""
MOCAP_AGE_WARN_S = 0.05
"""A pose older than 5 mocap periods (100 Hz) is flagged stale."""


@dataclass(frozen=True)
class PlotSpec:
    """One uPlot panel: ``key`` is stable across frames, labels carry the units."""

    key: str
    title: str
    labels: tuple[str, ...]
    """One label per y series."""
    colors: tuple[str, ...]
    dashed: tuple[bool, ...]
    tab: str
    """The GUI tab holding the plot (one of :data:`TABS`)."""

    def series(self) -> tuple[dict, ...]:
        """uPlot ``series``: the x series (time, s) then one per label."""
        out: list[dict] = [{"label": "t (s)"}]
        for label, color, dashed in zip(self.labels, self.colors, self.dashed, strict=True):
            s = {"label": label, "stroke": color, "width": 1.5}
            if dashed:
                s["dash"] = (6.0, 4.0)
            out.append(s)
        return tuple(out)


def _axis_spec(axis: int) -> PlotSpec:
    name = "xyz"[axis]
    return PlotSpec(
        key=f"pos_{name}",
        title=f"{name} position vs reference (m, world ENU)",
        labels=(f"{name} (m)", f"{name}_ref (m)"),
        colors=(AXIS_COLORS[axis], "#444444"),
        dashed=(False, True),
        tab="Position",
    )


FIXED_PLOTS: tuple[PlotSpec, ...] = (
    _axis_spec(0),
    _axis_spec(1),
    _axis_spec(2),
    PlotSpec(
        "pos_err",
        "position error p − p_ref (m, world ENU)",
        ("e_x (m)", "e_y (m)", "e_z (m)", "‖e‖ (m)"),
        (*AXIS_COLORS, "#000000"),
        (False, False, False, False),
        "Position",
    ),
    PlotSpec(
        "u_l1",
        "u_L1 (m/s², world)",
        ("u_L1 x (m/s²)", "u_L1 y (m/s²)", "u_L1 z (m/s²)"),
        AXIS_COLORS,
        (False, False, False),
        "σ̂ & u_L1",
    ),
    PlotSpec(
        "accel",
        "commanded acceleration (m/s², world ENU, gravity excluded)",
        ("a_x (m/s²)", "a_y (m/s²)", "a_z (m/s²)"),
        AXIS_COLORS,
        (False, False, False),
        "Command",
    ),
    PlotSpec(
        "timing",
        "MPC solve time and loop latency (ms)",
        ("solve (ms)", "loop latency (ms)"),
        ("#1f77b4", "#ff7f0e"),
        (False, False),
        "Loop",
    ),
    PlotSpec("mocap", "mocap rate (Hz)", ("mocap rate (Hz)",), ("#9467bd",), (False,), "Loop"),
)


def sigma_plot_spec(name: str, n_components: int) -> PlotSpec:
    """The plot of one ``sigma_hat`` entry; ``name`` carries its unit and frame, e.g.
    ``"σ̂ (m/s², world)"``. Three components are labelled x, y, z, others by index."""
    if n_components < 1:
        raise ValueError(f"sigma_hat[{name!r}] needs at least one component")
    comps = "xyz" if n_components == 3 else [str(i) for i in range(n_components)]
    colors = AXIS_COLORS if n_components == 3 else EXTRA_COLORS
    return PlotSpec(
        key=f"sigma:{name}",
        title=name,
        labels=tuple(f"{name} {c}" for c in comps),
        colors=tuple(colors[i % len(colors)] for i in range(n_components)),
        dashed=(False,) * n_components,
        tab=TABS[0],
    )


def plot_data(spec: PlotSpec, w: HistoryWindow) -> tuple[np.ndarray, ...]:
    """``(t_s, y1, …)`` for ``spec`` over the window ``w``; every array has ``len(w)`` rows."""
    t = w.t_s
    key = spec.key
    if key.startswith("pos_"):
        if key == "pos_err":
            e = w.p_m - w.p_ref_m
            return (t, e[:, 0], e[:, 1], e[:, 2], np.linalg.norm(e, axis=1))
        axis = "xyz".index(key[-1])
        return (t, w.p_m[:, axis], w.p_ref_m[:, axis])
    if key == "u_l1":
        return (t, *w.u_l1_mps2.T)
    if key == "accel":
        return (t, *w.accel_cmd_mps2.T)
    if key == "timing":
        return (t, 1e3 * w.solve_time_s, 1e3 * w.loop_latency_s)
    if key == "mocap":
        return (t, w.mocap_rate_hz)
    if key.startswith("sigma:"):
        name = key.removeprefix("sigma:")
        values = w.sigma_hat.get(name)
        if values is None:
            values = np.full((len(t), len(spec.labels)), np.nan)
        return (t, *values.T)
    raise KeyError(f"no plot named {key!r}")


def _ms(x_s: float) -> str:
    return "–" if math.isnan(x_s) else f"{1e3 * x_s:.1f} ms"


def status_markdown(frame: DashboardFrame | None, *, source: str = "live") -> str:
    """The status panel's text for ``frame`` (``None``: nothing received yet)."""
    if frame is None:
        return f"**{source}**: waiting for the first frame"
    loss_pct = 100.0 * frame.packet_loss_frac
    link_ok = frame.heartbeats_seen > 0 and frame.packet_loss_frac <= PACKET_LOSS_WARN_FRAC
    stale = math.isnan(frame.mocap_age_s) or frame.mocap_age_s > MOCAP_AGE_WARN_S
    rate = "–" if math.isnan(frame.mocap_rate_hz) else f"{frame.mocap_rate_hz:.1f} Hz"
    fallbacks = ", ".join(f"{k} {v}" for k, v in frame.fallback_counts.items()) or "none"
    payload = "attached" if frame.payload_attached else "none"
    lines = [
        f"**{source}** · t = {frame.t_s:.2f} s",
        f"**Link**: {'OK' if link_ok else '⚠ CHECK'} · {frame.heartbeats_seen} heartbeats · "
        f"packet loss {loss_pct:.1f} %",
        f"**Mocap**: {rate} · age {_ms(frame.mocap_age_s)}{' ⚠ STALE' if stale else ''}",
        f"**Vehicle**: {'ARMED' if frame.armed else 'disarmed'} · mode {frame.mode or '–'}",
        f"**Controller**: {frame.controller or '–'}",
        f"**Fallbacks**: {fallbacks}",
        f"**Loop**: solve {_ms(frame.solve_time_s)} · latency {_ms(frame.loop_latency_s)}",
        f"**Payload**: {payload}",
    ]
    return "  \n".join(lines)  # markdown hard line breaks


def polyline_segments(points_m: np.ndarray) -> np.ndarray:
    """(N, 3) points → (N − 1, 2, 3) segments joining consecutive points (viser's
    ``add_line_segments`` layout); fewer than two points give one zero-length segment, since
    viser needs at least one."""
    pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if len(pts) < 2:
        p = pts[0] if len(pts) else np.zeros(3)
        return np.stack([p, p])[None]
    return np.stack([pts[:-1], pts[1:]], axis=1)


def rotor_offsets_m(arm_m: float) -> np.ndarray:
    """(4, 3) rotor centres in the body FLU frame of an X quadrotor (arms at ±45° from body x,
    the Crazyflie's layout), ``arm_m`` from the centre."""
    angles = np.deg2rad([45.0, 135.0, 225.0, 315.0])
    return arm_m * np.column_stack([np.cos(angles), np.sin(angles), np.zeros(4)])
