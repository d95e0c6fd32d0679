"""The live telemetry plot of `bikectl monitor` and `bikectl replay` (and `bikectl bench monitor`).

Scrolling strip charts of TELEMETRY channels drawn with blitting: the axes, ticks and labels are drawn
once (and again only when a channel leaves its y range or the window is resized); each frame restores that
background and draws only the lines and the status text. The x axis is "seconds before the newest sample"
(-window .. 0), so it never moves and never forces a full redraw.

    buf = TelemetryBuffer(["phi_deg", "delta_deg"], window_s=10)
    plot = LivePlot(buf)                      # Agg canvas unless interactive=True
    buf.append(msg); plot.draw("status text")
"""
from __future__ import annotations

import math
import os
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from .errors import BikectlError
from .protocol.codec import SCHEMA

TELEMETRY = SCHEMA.message("TELEMETRY")
ENUM_FIELDS = {f.name for f in TELEMETRY.fields if f.enum}
PLOTTABLE = [f.name for f in TELEMETRY.fields if f.name != "time_ms" and not f.enum
             and f.name not in ("rx_rejected", "overruns")]
DEFAULT_CHANNELS = ["phi_deg", "phi_ref_deg", "delta_deg", "delta_ref_deg", "motor_cmd", "critic_r"]
# initial y ranges (grown, never shrunk, when the data leaves them)
Y_RANGE = {"phi_deg": 20.0, "phi_ref_deg": 20.0, "delta_deg": 35.0, "delta_ref_deg": 35.0,
           "gyro_rate_dps": 100.0, "gyro_bias_dps": 5.0, "motor_cmd": 1.0, "critic_r": 0.5}
TELEMETRY_MAX_HZ = 500
FIG_DPI = 80
STATUS_HZ = 4          # status text redraws per second (text costs more to render than 8 lines)


def parse_channels(text: Optional[str]) -> List[str]:
    """'phi_deg,delta_deg' -> list; raises BikectlError naming the unknown ones and listing the choices."""
    if text is None or not text.strip():
        return list(DEFAULT_CHANNELS)
    chans = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in chans if c not in PLOTTABLE]
    if bad:
        hint = " (status, mode and faults are shown by name in the status line)" if set(bad) & ENUM_FIELDS else ""
        raise BikectlError(f"unknown TELEMETRY channel(s) {', '.join(bad)}{hint}; choose from: {', '.join(PLOTTABLE)}")
    if len(set(chans)) != len(chans):
        raise BikectlError(f"channel listed twice in {text!r}")
    return chans


def unit(name: str) -> str:
    f = next(f for f in TELEMETRY.fields if f.name == name)
    return f.unit


class TelemetryBuffer:
    """The last `window_s` seconds of chosen TELEMETRY channels, in a ring of numpy arrays.

    Time is the firmware's (time_ms, the tick's time): the plot shows the bike's timeline, not the
    USB's jitter. A firmware reset (time going back) clears the buffer."""

    def __init__(self, channels: Sequence[str], window_s: float = 10.0, rate_hz: float = TELEMETRY_MAX_HZ):
        if not window_s > 0:
            raise BikectlError(f"the plot window must be > 0 s, got {window_s}")
        self.channels = list(channels)
        self.window_s = float(window_s)
        self.capacity = max(256, int(math.ceil(window_s * rate_hz * 1.25)))
        self.t = np.zeros(self.capacity)
        self.y = np.zeros((len(self.channels), self.capacity))
        self.n = 0          # samples stored (<= capacity)
        self.head = 0       # next write index
        self.count = 0      # samples appended since the start
        self.last = None    # the newest TELEMETRY message

    def clear(self) -> None:
        self.n = self.head = 0

    def append(self, msg) -> None:
        t = msg.fields["time_ms"] * 1e-3
        if self.n and t < self.t[self.head - 1]:
            self.clear()
        i = self.head
        self.t[i] = t
        f = msg.fields
        for k, name in enumerate(self.channels):
            self.y[k, i] = f[name]
        self.head = (i + 1) % self.capacity
        self.n = min(self.n + 1, self.capacity)
        self.count += 1
        self.last = msg

    def window(self):
        """(x, ys): x = t - t_newest (s, <= 0) over the window, ys[k] per channel, oldest first."""
        if self.n == 0:
            return np.zeros(0), np.zeros((len(self.channels), 0))
        if self.n < self.capacity:
            t, y = self.t[:self.n], self.y[:, :self.n]
        else:
            t = np.concatenate((self.t[self.head:], self.t[:self.head]))
            y = np.concatenate((self.y[:, self.head:], self.y[:, :self.head]), axis=1)
        x = t - t[-1]
        first = int(np.searchsorted(x, -self.window_s))
        return x[first:], y[:, first:]


def require_display() -> None:
    """A window needs a display: say so (and what to do) instead of failing inside the GUI toolkit."""
    import matplotlib
    from hil_sim.figures import can_show
    if not can_show():
        raise BikectlError("no display for the live plot (DISPLAY / WAYLAND_DISPLAY unset): use --headless "
                           "(records, prints the status; --png FILE saves the plot), or run on a desktop")
    if matplotlib.get_backend().lower() == "agg":
        try:
            matplotlib.use("TkAgg")
        except ImportError as e:
            raise BikectlError(f"cannot open a plot window on display {os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY')}: "
                               f"{e} (is the display reachable? is python3-tk installed?); or use --headless") from None


def envelope(x, ys, columns: int):
    """At most 2 points per pixel column: each column's min and max (as an oscilloscope draws), so a spike
    never disappears between samples and 8 x 5000 samples draw as 8 x 2 x width points."""
    n = len(x)
    if columns < 1 or n <= 2 * columns:
        return x, ys
    idx = np.linspace(0, n, columns + 1).astype(np.intp)[:-1]
    lo = np.minimum.reduceat(ys, idx, axis=1)
    hi = np.maximum.reduceat(ys, idx, axis=1)
    xe = np.repeat(x[idx], 2)
    xe[1::2] = np.append(x[idx[1:] - 1], x[-1])        # the max at the column's last sample time
    ye = np.empty((ys.shape[0], 2 * columns))
    ye[:, 0::2], ye[:, 1::2] = lo, hi
    return xe, ye


def _strip_keymaps(keys) -> None:
    """Remove our control keys from matplotlib's default shortcuts (r = home, c/left = back ...)."""
    import matplotlib
    for name in [k for k in matplotlib.rcParams if k.startswith("keymap.")]:
        matplotlib.rcParams[name] = [k for k in matplotlib.rcParams[name] if k not in keys]


class LivePlot:
    """One strip chart per channel (a *_ref_* channel shares the axes of its measured twin)."""

    def __init__(self, buffer: TelemetryBuffer, interactive: bool = False, title: str = "bikectl monitor",
                 control_keys: Sequence[str] = ()):
        import matplotlib
        self.buffer = buffer
        self.interactive = interactive
        if interactive:
            require_display()
            _strip_keymaps(set(control_keys))
            import matplotlib.pyplot as plt
            self.fig = plt.figure(figsize=self._figsize(), dpi=FIG_DPI)
            self.fig.canvas.manager.set_window_title(title)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure
            self.fig = Figure(figsize=self._figsize(), dpi=FIG_DPI)
            FigureCanvasAgg(self.fig)
        self.canvas = self.fig.canvas
        groups = self._groups()
        axes = self.fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
        self.fig.subplots_adjust(left=0.08, right=0.98, top=1 - 0.55 / self.fig.get_figheight(), bottom=0.06,
                                 hspace=0.15)
        self.lines = []          # (channel index, Line2D, axes)
        self.axes = list(axes)
        colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
        for ax, group in zip(axes, groups):
            for j, k in enumerate(group):
                name = buffer.channels[k]
                ref = "_ref" in name
                (line,) = ax.plot([], [], lw=1.0, ls="--" if ref else "-",
                                  color="0.4" if ref else colors[k % len(colors)], label=name, animated=True)
                self.lines.append((k, line, ax))
            r = max(Y_RANGE.get(buffer.channels[k], 1.0) for k in group)
            lo = 0.0 if buffer.channels[group[0]] == "loop_load_pct" else -r
            ax.set_ylim(lo, 100.0 if lo == 0.0 else r)
            ax.set_xlim(-buffer.window_s, 0.0)
            ax.set_ylabel(unit(buffer.channels[group[0]]) or "1", fontsize=8)
            ax.legend(loc="upper left", fontsize=7, frameon=False, ncol=len(group))
            ax.grid(True, lw=0.3)
            ax.tick_params(labelsize=7)
        axes[-1].set_xlabel("s before the newest sample (firmware time)", fontsize=8)
        self.status = self.fig.text(0.01, 1 - 0.12 / self.fig.get_figheight(), "", fontsize=8, va="top",
                                    family="monospace", animated=True)
        self._bg = None
        self._status_wanted = ""
        self._need_full = True
        self.frames_drawn = 0
        self.full_redraws = 0
        self.canvas.mpl_connect("draw_event", self._on_draw)
        self.canvas.mpl_connect("resize_event", lambda e: self._invalidate())

    def _figsize(self):
        """10 x at most 9 inches at FIG_DPI (800 x 720 px): fits a laptop screen; fewer pixels to blit."""
        return (10.0, min(1.6 * self._n_axes(), 8.0) + 1.0)

    def _n_axes(self) -> int:
        return len(self._groups())

    def _groups(self) -> List[List[int]]:
        """Channel indices per axes: phi_ref_deg joins phi_deg when both are shown."""
        chans = self.buffer.channels
        groups: Dict[str, List[int]] = {}
        for k, name in enumerate(chans):
            base = name.replace("_ref", "")
            groups.setdefault(base if base in chans else name, []).append(k)
        return list(groups.values())

    def _invalidate(self) -> None:
        self._need_full = True

    def _on_draw(self, event) -> None:
        # two backgrounds: the plot area (restored every frame) and the status strip above it (restored
        # only when the status is redrawn, STATUS_HZ): text is the most expensive thing to render
        from matplotlib.transforms import Bbox
        w, h = self.fig.bbox.width, self.fig.bbox.height
        top = max(ax.bbox.y1 for ax in self.axes) + 1
        self._status_bbox = Bbox.from_extents(0, top, w, h)
        # one background per axes (its inside: the lines are clipped to it), so each frame restores and
        # blits only the data areas, not the ticks and labels between them
        self._boxes = [ax.bbox.expanded(1.0, 1.0).padded(1) for ax in self.axes]
        self._bg = [self.canvas.copy_from_bbox(b) for b in self._boxes]
        self._bg_status = self.canvas.copy_from_bbox(self._status_bbox)
        self._need_full = False
        for _, line, ax in self.lines:
            ax.draw_artist(line)
        self.fig.draw_artist(self.status)
        self._status_t = time.monotonic()

    def _grow_ylim(self, ys) -> None:
        for k, line, ax in self.lines:
            if ys.shape[1] == 0:
                continue
            lo, hi = ax.get_ylim()
            ymin, ymax = float(ys[k].min()), float(ys[k].max())
            if not (math.isfinite(ymin) and math.isfinite(ymax)):
                continue
            if ymin < lo or ymax > hi:
                span = max(hi - lo, ymax - ymin, 1e-9)
                ax.set_ylim(min(lo, ymin - 0.1 * span), max(hi, ymax + 0.1 * span))
                self._need_full = True

    def draw(self, status: str = "", force_status: bool = False) -> None:
        """Draw the newest window: lines and status only, unless a full redraw is due. The status text is
        redrawn at most STATUS_HZ times a second, unless force_status (a last frame)."""
        self._status_wanted = status
        x, ys = self.buffer.window()
        x, ys = envelope(x, ys, int(self.axes[0].bbox.width))
        for k, line, _ in self.lines:
            line.set_data(x, ys[k])
        self._grow_ylim(ys)
        if self._need_full or self._bg is None:
            self.status.set_text(status)
            self.canvas.draw()          # _on_draw saves the backgrounds and draws lines and status on them
            self.full_redraws += 1
            self.canvas.blit(self.fig.bbox)
        else:
            for bg in self._bg:
                self.canvas.restore_region(bg)
            for _, line, ax in self.lines:
                ax.draw_artist(line)
            for box in self._boxes:
                self.canvas.blit(box)
            now = time.monotonic()
            if status != self.status.get_text() and (force_status or now - self._status_t >= 1.0 / STATUS_HZ):
                self.status.set_text(status)
                self.canvas.restore_region(self._bg_status)
                self.fig.draw_artist(self.status)
                self.canvas.blit(self._status_bbox)
                self._status_t = now
        if self.interactive:
            self.canvas.flush_events()
        self.frames_drawn += 1

    def save(self, path, status: Optional[str] = None) -> None:
        """The current picture as a PNG (everything drawn, not only the animated parts)."""
        for _, line, _ax in self.lines:
            line.set_animated(False)
        self.status.set_animated(False)
        self.status.set_text(status if status is not None else self._status_wanted)
        try:
            self.fig.savefig(path, dpi=100)
        except OSError as e:
            raise BikectlError(f"cannot write {path}: {e.strerror}") from None
        finally:
            for _, line, _ax in self.lines:
                line.set_animated(True)
            self.status.set_animated(True)
            self._need_full = True

    @property
    def closed(self) -> bool:
        if not self.interactive:
            return False
        import matplotlib.pyplot as plt
        return not plt.fignum_exists(self.fig.number)
