"""What a live session shows while it runs: rates, tracking, keyframes, loops, latency, drops.

:class:`LiveStatus` is a sink (:mod:`iloco.sinks`): it counts on the SLAM loop's thread
(cheap: a few integers and a short window of latencies) and is drawn elsewhere, a few times a
second by rich's ``Live`` on a terminal, or as one plain log line every few seconds when
stdout is not a terminal (a log file, CI, a pipe). :meth:`snapshot` is the data both show, so
that it is tested without a terminal.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from iloco.phone.stats import RateMeter
from iloco.publish.common import keyframe_count, loop_count
from iloco.sinks import Finished, Update
from iloco.types import RgbdFrame

#: Latencies kept for the status' percentiles (the last few seconds at 30 frames/s).
LATENCY_WINDOW = 90


class LiveStatus:
    """The live status of one session, as a sink; ``live``: the session's source (its
    :class:`iloco.phone.live.LiveSession`, for arrival rates and drops), when there is one."""

    def __init__(
        self,
        name: str,
        live=None,
        console=None,
        say: Callable[[str], None] | None = None,
        interval: float = 2.0,
        refresh_per_second: float = 4.0,
    ) -> None:
        self.name = name
        self.live = live
        self.console = console
        self.say = say
        self.interval = interval
        self.refresh_per_second = refresh_per_second
        self.frames = 0
        self.imu = 0
        self.estimates = 0
        self.state = "waiting"
        self.phase = ""
        self.keyframes = 0
        self.loops = 0
        self.t0: float | None = None
        self.t: float | None = None
        self.position: np.ndarray | None = None
        self.frame_rate = RateMeter()
        self.pose_rate = RateMeter()
        self._latency: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._lock = threading.Lock()
        self._rich = None
        self._next_line = time.monotonic() + interval
        self.finished = False
        self._stopped = False

    # --- the sink ------------------------------------------------------------------------
    def update(self, update: Update) -> None:
        event, estimate = update.event, update.estimate
        if self.t0 is None:
            self.t0 = event.t
        self.t = event.t
        if isinstance(event, RgbdFrame):
            self.frames += 1
            self.frame_rate.tick()
        else:
            self.imu += 1
        if estimate is not None:
            self.estimates += 1
            self.pose_rate.tick()
            self.state = estimate.state.value
            self.phase = str(estimate.info.get("phase", ""))
            self.position = estimate.T_world_from_cam[:3, 3]
            if update.latency_s is not None and isinstance(event, RgbdFrame):
                with self._lock:
                    self._latency.append(update.latency_s)
            keyframes = keyframe_count(update.view)
            self.keyframes = self.keyframes if keyframes is None else keyframes
            self.loops = loop_count(update.view)
        if self._rich is None and self.say is not None:
            now = time.monotonic()
            if now >= self._next_line:
                self._next_line = now + self.interval
                self.say(self.line())

    def finish(self, finished: Finished) -> None:
        self.finished = True
        self.stop()

    # --- what it shows -------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Everything the status shows, as plain numbers."""
        with self._lock:
            lat = np.array(self._latency) * 1e3
        live = self.live
        stats = getattr(live, "stats", None)
        frames_in = getattr(live, "frames_in", self.frames)
        dropped = getattr(live, "dropped_frames", 0)
        return {
            "session": self.name,
            "t_s": 0.0 if self.t is None or self.t0 is None else self.t - self.t0,
            "pictures_in_hz": stats.picture_rate.rate() if stats is not None else None,
            "imu_in_hz": stats.imu_rate.rate() if stats is not None else None,
            "frames_processed_hz": self.frame_rate.rate(),
            "poses_hz": self.pose_rate.rate(),
            "frames": self.frames,
            "imu": self.imu,
            "estimates": self.estimates,
            "state": self.state,
            "phase": self.phase,
            "keyframes": self.keyframes,
            "loops": self.loops,
            "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_p95_ms": float(np.percentile(lat, 95)) if lat.size else None,
            "frames_in": frames_in,
            "frames_dropped": dropped,
            "drop_percent": 100.0 * dropped / frames_in if frames_in else 0.0,
            "other_drops": int(getattr(live, "dropped_full", 0))
            + int(getattr(live, "dropped_late", 0)),
            "position": None if self.position is None else [float(v) for v in self.position],
        }

    def line(self) -> str:
        """One plain status line (logs, pipes)."""
        s = self.snapshot()
        lat = (
            f"{s['latency_p50_ms']:.0f}/{s['latency_p95_ms']:.0f} ms"
            if s["latency_p50_ms"] is not None
            else "-"
        )
        rates = f"frames {s['frames_processed_hz']:.0f}/s"
        if s["pictures_in_hz"] is not None:
            rates = f"in {s['pictures_in_hz']:.0f} pictures/s, IMU {s['imu_in_hz']:.0f}/s; " + rates
        state = s["state"] + (f" ({s['phase']})" if s["phase"] else "")
        return (
            f"{s['session']} t={s['t_s']:.1f} s: {rates}, poses {s['poses_hz']:.0f}/s; "
            f"tracking {state}; keyframes {s['keyframes']}, loops {s['loops']}; "
            f"latency p50/p95 {lat}; colour dropped {s['frames_dropped']}/{s['frames_in']} "
            f"({s['drop_percent']:.0f} %)"
            + (f", other drops {s['other_drops']}" if s["other_drops"] else "")
        )

    def render(self):
        """The rich table drawn on a terminal."""
        from rich.table import Table

        s = self.snapshot()
        table = Table(title=f"iloco live: {s['session']}", title_justify="left", show_header=False)
        table.add_column("", style="bold")
        table.add_column("")

        def opt(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        colours = {"ok": "green", "lost": "red", "recovered": "yellow", "relocalised": "magenta"}
        colour = colours.get(s["state"], "cyan")
        state = f"[{colour}]{s['state']}[/]" + (f" ({s['phase']})" if s["phase"] else "")
        table.add_row("time", f"{s['t_s']:.1f} s")
        table.add_row(
            "in",
            f"{opt(s['pictures_in_hz'], '.0f')} pictures/s, IMU {opt(s['imu_in_hz'], '.0f')}/s",
        )
        table.add_row(
            "processed",
            f"{s['frames_processed_hz']:.0f} frames/s, {s['poses_hz']:.0f} poses/s "
            f"({s['frames']} frames, {s['imu']} IMU)",
        )
        table.add_row("tracking", state)
        table.add_row("keyframes / loops", f"{s['keyframes']} / {s['loops']}")
        table.add_row(
            "latency p50 / p95",
            f"{opt(s['latency_p50_ms'], '.0f')} / {opt(s['latency_p95_ms'], '.0f')} ms",
        )
        drop_style = "red" if s["drop_percent"] > 50 else "yellow" if s["drop_percent"] else ""
        drops = f"{s['frames_dropped']} of {s['frames_in']} ({s['drop_percent']:.0f} %)"
        table.add_row("colour dropped", f"[{drop_style}]{drops}[/]" if drop_style else drops)
        if s["other_drops"]:
            table.add_row("other drops", str(s["other_drops"]))
        if s["position"] is not None:
            x, y, z = s["position"]
            table.add_row("camera at", f"({x:+.2f}, {y:+.2f}, {z:+.2f}) m")
        return table

    # --- drawing -------------------------------------------------------------------------
    def start(self) -> LiveStatus:
        """Draw it: rich ``Live`` on a terminal, else plain lines through ``say``."""
        console = self.console
        if console is not None and console.is_terminal and self._rich is None:
            from rich.live import Live

            self._rich = Live(
                console=console,
                get_renderable=self.render,
                refresh_per_second=self.refresh_per_second,
            )
            self._rich.start()
        return self

    def stop(self) -> None:
        """Stop drawing (once): the last state stays on screen, or goes out as a last line."""
        if self._stopped:
            return
        self._stopped = True
        if self._rich is not None:
            self._rich.refresh()
            self._rich.stop()
            self._rich = None
        elif self.say is not None and (self.frames or self.imu):
            self.say(self.line())
