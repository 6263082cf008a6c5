"""The operator dashboard: live against a station, or replaying a flight log.

Layout (one status line on top, the key bindings in the footer):

- 80×24 (``-short``/``-narrow``): the map on the left, controller figures and the
  event log on the right, the vehicle table below; the plots are hidden (their
  latest values stay in the figures).
- from 36 rows: the minimum-separation plot (with its r_n line) and the
  tracking-error plot join the right column; from 120 columns it widens.

Threads: the UI thread owns everything here. In live mode a timer reads the
station's ``snapshot()`` ~10 times a second, and one command thread (a textual
thread worker) runs the :class:`~groundstation.runtime.snapshot.OperatorControls`
calls in the order the keys were pressed and posts each outcome back as a
:class:`CommandFinished` message. In replay mode the same timer moves the
:class:`~groundstation.tui.replay.Timeline` by the wall time that passed.
"""

from __future__ import annotations

import math
import queue
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import ClassVar, Final

from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.reactive import reactive
from textual.widgets import Footer, Static
from textual.worker import get_current_worker

from groundstation.runtime.snapshot import StationSnapshot
from groundstation.safety.monitors import InterlockEvent
from groundstation.tui.live import LiveSource, OperatorCommand, PendingKill, execute, next_step
from groundstation.tui.replay import ReplaySource, Timeline
from groundstation.tui.widgets import EventLog, FlockMap, SeriesPlot, StatsPanel, VehicleTable

POLL_INTERVAL_S: Final = 0.1
"""Snapshot polling period (10 Hz)."""
HISTORY: Final = 600
"""Samples kept for the plots (a minute at 10 Hz)."""
LOG_LINES: Final = 500
"""Event-log lines kept."""

_LIVE_ACTIONS: Final = frozenset(
    {
        "proceed",
        "pause",
        "hold",
        "land",
        "land_all",
        "estop",
        "estop_one",
        "kill",
        "kill_all",
        "cancel_kill",
        "reference",
        "reference_stop",
    }
)
_REPLAY_ACTIONS: Final = frozenset({"play_pause", "seek", "seek_start", "seek_end", "speed"})

_REF = Binding.Group("ref v", compact=True)
_SEEK = Binding.Group("seek", compact=True)
_SPEED = Binding.Group("speed", compact=True)


class CommandFinished(Message):
    """An operator command came back from the station (posted by the command thread).

    Attributes:
        command: What was asked.
        result: The kill token for a kill request, else None.
        error: What the station raised, or None.
        duration_s: How long the call blocked.
    """

    def __init__(
        self,
        command: OperatorCommand,
        result: str | None,
        error: Exception | None,
        duration_s: float,
    ) -> None:
        super().__init__()
        self.command = command
        self.result = result
        self.error = error
        self.duration_s = duration_s


class FlightEnded(Message):
    """The station's flight returned (posted by the thread that flew it).

    Attributes:
        text: How it ended.
    """

    def __init__(self, text: str) -> None:
        super().__init__()
        self.text = text


class DashboardApp(App[None]):
    """The terminal dashboard.

    Args:
        source: A :class:`LiveSource` (a running station) or a :class:`ReplaySource`.
        clock: Monotonic clock, s (the kill window and the replay timeline use it).
        poll_interval_s: Time between snapshot reads.
        start_playing: Replay only: play from the start (else start paused).
    """

    TITLE = "groundstation"
    ENABLE_COMMAND_PALETTE = False
    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (120, "-wide")]  # noqa: RUF012 (textual's API)
    VERTICAL_BREAKPOINTS = [(0, "-short"), (36, "-tall")]  # noqa: RUF012

    CSS = """
    #status { height: 1; background: $boost; text-style: bold; }
    #upper { height: 1fr; }
    #side { width: 32; border-left: vkey $secondary; padding: 0 0 0 1; }
    StatsPanel { margin: 0 0 1 0; }
    .-wide #side { width: 52; }
    .-short SeriesPlot { display: none; }
    Footer.-compact FooterLabel { margin: 0 1 0 0; }
    """

    BINDINGS: ClassVar[list[BindingType]] = [
        # live
        Binding("n", "proceed", "Next", tooltip="start the next mission step"),
        Binding("p", "pause", "Pause", tooltip="pause or resume the flock"),
        Binding("h", "hold", "Hold", tooltip="hold the selected vehicle"),
        Binding("l", "land", "Land", key_display="l/L", tooltip="land selected / L: all"),
        Binding("L", "land_all", "Land all", show=False),
        Binding("e", "estop", "E-stop", tooltip="emergency stop (land) every vehicle"),
        Binding("E", "estop_one", "E-stop selected", show=False),
        Binding("k", "kill", "Kill", key_display="k/K", tooltip="kill selected / K: all (twice)"),
        Binding("K", "kill_all", "Kill all", show=False),
        Binding("escape", "cancel_kill", "Cancel kill", show=False),
        Binding("left", "reference(-1, 0)", "ref v west", group=_REF, priority=True),
        Binding("right", "reference(1, 0)", "ref v east", group=_REF, priority=True),
        Binding("up", "reference(0, 1)", "ref v north", group=_REF, priority=True),
        Binding("down", "reference(0, -1)", "ref v south", group=_REF, priority=True),
        Binding("z", "reference_stop", "Ref v 0", show=False),
        # replay
        Binding("space", "play_pause", "Play/pause"),
        Binding("left", "seek(-1)", "back 1 s", group=_SEEK, priority=True),
        Binding("right", "seek(1)", "on 1 s", group=_SEEK, priority=True),
        Binding("pageup", "seek(-10)", "back 10 s", show=False, priority=True),
        Binding("pagedown", "seek(10)", "on 10 s", show=False, priority=True),
        Binding("home", "seek_start", "Start", show=False),
        Binding("end", "seek_end", "End", show=False),
        Binding("minus", "speed(-1)", "slower", group=_SPEED),
        Binding("plus,equals_sign", "speed(1)", "faster", group=_SPEED),
        # both
        Binding("m", "zoom", "Map", show=False),
        Binding("tab", "select(1)", "Select", priority=True),
        Binding("shift+tab", "select(-1)", "Select previous", show=False, priority=True),
        *[
            Binding(str((i + 1) % 10), f"select_index({i})", f"Select vehicle {i + 1}", show=False)
            for i in range(10)
        ],
        Binding("q", "quit", "Quit"),
    ]

    selected: reactive[int] = reactive(0)

    def __init__(
        self,
        source: LiveSource | ReplaySource,
        *,
        clock: Callable[[], float] = time.monotonic,
        poll_interval_s: float = POLL_INTERVAL_S,
        start_playing: bool = True,
    ) -> None:
        super().__init__()
        self.source = source
        self.live = source if isinstance(source, LiveSource) else None
        self.replay = source if isinstance(source, ReplaySource) else None
        self.timeline = (
            Timeline(source.start_s, source.end_s, playing=start_playing)
            if isinstance(source, ReplaySource)
            else None
        )
        self._clock = clock
        self._poll_s = poll_interval_s
        self._last_tick = clock()
        self.current: StationSnapshot | None = None
        """The snapshot on screen."""
        self.log_lines: deque[str] = deque(maxlen=LOG_LINES)
        """Event-log lines, oldest first (live: interlocks and operator commands)."""
        self._seen_events: set[tuple[object, ...]] = set()
        self._sep: deque[float] = deque(maxlen=HISTORY)
        self._err: deque[float] = deque(maxlen=HISTORY)
        self._last_t: float = -math.inf
        self._commands: queue.SimpleQueue[OperatorCommand | None] = queue.SimpleQueue()
        self.commands_in_flight = 0
        """Commands queued or running (tests and the benchmark wait for 0)."""
        self.proceeded = 0
        """``proceed()`` calls the station accepted."""
        self.paused = False
        self.pending_kill: PendingKill | None = None
        self._pending_lines: dict[int, str] = {}
        self._snapshot_error: str | None = None
        self._reference_target: tuple[float, float] | None = None
        """The reference velocity last asked for: arrow keys step from it (once set, the
        station flies that constant velocity), so quick presses add up."""

    # ------------------------------------------------------------------ layout

    def compose(self) -> ComposeResult:
        yield Static(id="status")
        with Horizontal(id="upper"):
            yield FlockMap(id="map")
            with Vertical(id="side"):
                yield StatsPanel(id="stats")
                yield SeriesPlot("min sep [m]", floor_zero=True, id="separation")
                yield SeriesPlot("track err e(k)", floor_zero=True, id="tracking")
                yield EventLog(id="events")
        yield VehicleTable(id="vehicles")
        yield Footer(compact=True)

    def on_mount(self) -> None:
        if self.live is not None:
            self._serve_commands()
        # The screen owns the timer: it stops with the screen when the app closes.
        self.screen.set_interval(self._poll_s, self.refresh_snapshot)
        self.refresh_snapshot()

    def _on_screen(self) -> bool:
        """The widgets exist (not before mount, nor while the app closes)."""
        return bool(self.screen_stack) and bool(self.query("#status"))

    def on_unmount(self) -> None:
        self._commands.put(None)

    # ------------------------------------------------------------------ bindings

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action in _LIVE_ACTIONS:
            return self.live is not None
        if action in _REPLAY_ACTIONS:
            return self.replay is not None
        return True

    # ------------------------------------------------------------------ polling

    def refresh_snapshot(self) -> None:
        """Read the source once and show what changed (the timer calls this at 10 Hz)."""
        if not self._on_screen():
            return
        now = self._clock()
        dt, self._last_tick = now - self._last_tick, now
        snapshot: StationSnapshot | None
        if self.replay is not None and self.timeline is not None:
            snapshot = self.replay.snapshot_at(self.timeline.advance(dt))
        elif self.live is not None:
            try:
                snapshot = self.live.snapshot()
                self._snapshot_error = None
            except Exception as e:  # shown to the operator (once); the next poll tries again
                error = f"{type(e).__name__}: {e}"
                if error != self._snapshot_error:
                    self._snapshot_error = error
                    self._note(f"! snapshot failed: {error}")
                snapshot = self.current
        else:  # pragma: no cover - the constructor takes one of the two
            snapshot = None
        self._expire_kill(now)
        if snapshot is not None and snapshot is not self.current:
            self._show(snapshot)
        self._show_status()

    def _show(self, snapshot: StationSnapshot) -> None:
        self.current = snapshot
        if self.live is not None:
            self.paused = snapshot.phase == "paused"
        selected = self.selected if self.selected < len(snapshot.vehicles) else 0
        if selected != self.selected:
            self.selected = selected
        self.query_one(FlockMap).snapshot = snapshot
        self.query_one(VehicleTable).snapshot = snapshot
        self.query_one(StatsPanel).snapshot = snapshot
        separation = self.query_one("#separation", SeriesPlot)
        tracking = self.query_one("#tracking", SeriesPlot)
        separation.threshold = snapshot.r_sep_m
        if self.replay is not None and self.timeline is not None:
            sep, err = self.replay.history(self.timeline.position_s, HISTORY)
            separation.values = tuple(float(v) for v in sep)
            tracking.values = tuple(float(v) for v in err)
            lines = [(e.time_s, _event_line(e)) for e in snapshot.events]
            lines += [(t, f"{t:7.1f} {text}") for t, text in self.replay.notes(snapshot.t_s)]
            lines.sort(key=lambda item: item[0])
            self.log_lines = deque((line for _, line in lines), maxlen=LOG_LINES)
        else:
            if snapshot.t_s > self._last_t:
                self._sep.append(snapshot.min_separation_m)
                self._err.append(snapshot.tracking_error_m)
                self._last_t = snapshot.t_s
            separation.values = tuple(self._sep)
            tracking.values = tuple(self._err)
            for event in snapshot.events:
                key = (event.time_s, event.vehicle_id, event.kind, event.action, event.detail)
                if key not in self._seen_events:
                    self._seen_events.add(key)
                    self.log_lines.append(_event_line(event, snapshot.t_s))
        self._show_log()

    def _show_log(self) -> None:
        self.query_one(EventLog).lines = tuple(self.log_lines)

    def status_text(self) -> str:
        """The status line."""
        snapshot = self.current
        parts: list[str] = []
        kill = self.pending_kill
        if kill is not None and self.live is not None:
            target = kill.vehicle_id or "ALL"
            if kill.token is None:
                parts.append(f"KILL {target}: requesting token...")
            else:
                left = kill.remaining_s(self._clock(), self.live.kill_window_s)
                key = "K" if kill.vehicle_id is None else "k"
                parts.append(f"KILL {target}? press {key} again ({left:.0f} s) esc=cancel")
        if self.replay is not None and self.timeline is not None:
            tl = self.timeline
            width = 10
            filled = min(max(round(width * tl.fraction), 0), width)
            parts.append(f"REPLAY {self.replay.name}")
            parts.append(f"{'PLAY' if tl.playing else 'PAUSED'} {tl.speed:g}x")
            parts.append(f"t {tl.position_s:.1f}/{tl.end_s:.1f} s")
            parts.append("[" + "#" * filled + "." * (width - filled) + "]")
        else:
            parts.append(f"LIVE {snapshot.mission if snapshot else ''}".rstrip())
            if snapshot is None:
                parts.append("waiting for the station")
            else:
                phase = "paused" if self.paused else snapshot.phase
                parts.append(f"t {snapshot.t_s:.1f} s  {phase}")
                if self.live is not None:
                    step = next_step(self.live.sequence, snapshot.phase, self.proceeded)
                    parts.append(f"next: {step or 'none'} (n)")
                vx, vy = (float(v) for v in snapshot.reference_velocity_mps[:2])
                parts.append(f"ref ({vx:+.1f},{vy:+.1f})")
        if snapshot is not None and snapshot.vehicles:
            parts.append(f"sel {snapshot.vehicles[self.selected].vehicle_id}")
        return "  ".join(parts)

    def _show_status(self) -> None:
        self.query_one("#status", Static).update(self.status_text())

    def watch_selected(self, selected: int) -> None:
        self.query_one(FlockMap).selected = selected
        self.query_one(VehicleTable).selected = selected
        self._show_status()

    def _note(self, line: str, *, replacing: str | None = None) -> str:
        """Add a line to the event log (or rewrite ``replacing`` in place); returns it."""
        t = self.current.t_s if self.current is not None else 0.0
        text = f"{t:7.1f} {line}"
        if replacing is not None and replacing in self.log_lines:
            lines = list(self.log_lines)
            lines[len(lines) - 1 - lines[::-1].index(replacing)] = text
            self.log_lines = deque(lines, maxlen=LOG_LINES)
        else:
            self.log_lines.append(text)
        self._show_log()
        return text

    # ------------------------------------------------------------------ commands

    @work(thread=True, exclusive=True, group="operator", exit_on_error=False)
    def _serve_commands(self) -> None:
        """The command thread: runs each queued command, in order, and reports back."""
        worker = get_current_worker()
        assert self.live is not None
        controls = self.live.controls
        while not worker.is_cancelled:
            try:
                command = self._commands.get(timeout=0.1)
            except queue.Empty:
                continue
            if command is None:
                return
            start = time.monotonic()
            try:
                result = execute(controls, command)
            except Exception as e:  # handed back to the UI thread and shown
                self.post_message(CommandFinished(command, None, e, time.monotonic() - start))
            else:
                self.post_message(CommandFinished(command, result, None, time.monotonic() - start))

    def send(self, command: OperatorCommand) -> None:
        """Queue a command for the station (never blocks the UI)."""
        self.commands_in_flight += 1
        self._pending_lines[id(command)] = self._note(f"> {command.describe()} ...")
        self._commands.put(command)

    def on_command_finished(self, message: CommandFinished) -> None:
        self.commands_in_flight -= 1
        if not self._on_screen():
            return  # came back while the app closes
        command = message.command
        pending = self._pending_lines.pop(id(command), None)
        if message.error is not None:
            error = f"{type(message.error).__name__}: {message.error}"
            self._note(f"! {command.describe()} failed: {error}", replacing=pending)
            self.notify(error, title=command.describe(), severity="error")
            if command.name == "request_kill":
                self.pending_kill = None
            elif command.name == "set_reference_velocity":
                self._reference_target = None  # step from what the station flies
            self._show_status()
            return
        self.refresh_snapshot()  # the station may have published it already: show it now
        took = f"{1e3 * message.duration_s:.0f} ms"
        self._note(f"ok {command.describe()} ({took})", replacing=pending)
        if command.name == "proceed":
            self.proceeded += 1
        elif command.name == "pause":
            self.paused = True
        elif command.name == "resume":
            self.paused = False
        elif command.name == "request_kill" and message.result is not None:
            kill = self.pending_kill
            if kill is not None and kill.token is None and kill.vehicle_id == command.vehicle_id:
                self.pending_kill = replace(kill, token=message.result, requested_s=self._clock())
                key = "K" if command.vehicle_id is None else "k"
                window = self.live.kill_window_s if self.live is not None else 0.0
                self._note(
                    f"KILL {command.vehicle_id or 'ALL'} token {message.result}: "
                    f"{key} again within {window:g} s stops the motors"
                )
        self._show_status()

    def on_flight_ended(self, message: FlightEnded) -> None:
        if not self._on_screen():
            return
        self._note(message.text)
        self.notify(message.text, title="station")

    def _expire_kill(self, now: float) -> None:
        kill = self.pending_kill
        if kill is None or kill.token is None or self.live is None:
            return
        if kill.remaining_s(now, self.live.kill_window_s) <= 0.0:
            self.pending_kill = None
            self._note(f"kill {kill.vehicle_id or 'ALL'} not confirmed in time: nothing done")

    def _selected_id(self) -> str | None:
        snapshot = self.current
        if snapshot is None or not snapshot.vehicles:
            self.notify("no vehicle to act on yet", severity="warning")
            return None
        return snapshot.vehicles[min(self.selected, len(snapshot.vehicles) - 1)].vehicle_id

    def action_proceed(self) -> None:
        self.send(OperatorCommand("proceed"))

    def action_pause(self) -> None:
        self.send(OperatorCommand("resume" if self.paused else "pause"))

    def action_hold(self) -> None:
        vid = self._selected_id()
        if vid is not None:
            self.send(OperatorCommand("hold", vid))

    def action_land(self) -> None:
        vid = self._selected_id()
        if vid is not None:
            self.send(OperatorCommand("land", vid))

    def action_land_all(self) -> None:
        self.send(OperatorCommand("land", None))

    def action_estop(self) -> None:
        self.send(OperatorCommand("estop", None))

    def action_estop_one(self) -> None:
        vid = self._selected_id()
        if vid is not None:
            self.send(OperatorCommand("estop", vid))

    def action_kill(self) -> None:
        vid = self._selected_id()
        if vid is not None:
            self._kill(vid)

    def action_kill_all(self) -> None:
        self._kill(None)

    def _kill(self, vehicle_id: str | None) -> None:
        """First press: ask for a token. Second press within the window: confirm it."""
        assert self.live is not None
        now = self._clock()
        self._expire_kill(now)
        kill = self.pending_kill
        if kill is not None and kill.vehicle_id == vehicle_id:
            if kill.token is None:
                self.notify("the kill token has not arrived yet", severity="warning")
                return
            self.pending_kill = None
            self.send(OperatorCommand("confirm_kill", token=kill.token))
        else:
            if kill is not None:
                self._note(f"kill {kill.vehicle_id or 'ALL'} dropped (other target)")
            self.pending_kill = PendingKill(vehicle_id, now)
            self.send(OperatorCommand("request_kill", vehicle_id))
        self._show_status()

    def action_cancel_kill(self) -> None:
        kill = self.pending_kill
        if kill is not None:
            self.pending_kill = None
            self._note(f"kill {kill.vehicle_id or 'ALL'} cancelled: nothing done")
            self._show_status()

    def action_reference(self, dx: int, dy: int) -> None:
        assert self.live is not None
        if self._reference_target is not None:
            vx, vy = self._reference_target
        elif self.current is not None:
            vx, vy = (float(v) for v in self.current.reference_velocity_mps[:2])
        else:
            vx, vy = 0.0, 0.0
        step = self.live.reference_step_mps
        vx, vy = vx + dx * step, vy + dy * step
        vmax = self.live.max_speed_mps
        speed = math.hypot(vx, vy)
        if vmax is not None and speed > vmax:  # as the station clamps it
            vx, vy = vx * vmax / speed, vy * vmax / speed
        target = (round(vx, 6), round(vy, 6))
        self._reference_target = target
        self.send(OperatorCommand("set_reference_velocity", velocity_mps=target))

    def action_reference_stop(self) -> None:
        self._reference_target = (0.0, 0.0)
        self.send(OperatorCommand("set_reference_velocity", velocity_mps=(0.0, 0.0)))

    # ------------------------------------------------------------------ replay

    def _replay_moved(self) -> None:
        self._last_tick = self._clock()
        if self.replay is not None and self.timeline is not None:
            snapshot = self.replay.snapshot_at(self.timeline.position_s)
            if snapshot is not self.current:
                self._show(snapshot)
        self._show_status()

    def action_play_pause(self) -> None:
        if self.timeline is not None:
            self.timeline.toggle()
            self._replay_moved()

    def action_seek(self, delta_s: float) -> None:
        if self.timeline is not None:
            self.timeline.seek(float(delta_s))
            self._replay_moved()

    def action_seek_start(self) -> None:
        if self.timeline is not None:
            self.timeline.seek_to(self.timeline.start_s)
            self._replay_moved()

    def action_seek_end(self) -> None:
        if self.timeline is not None:
            self.timeline.seek_to(self.timeline.end_s)
            self._replay_moved()

    def action_speed(self, direction: int) -> None:
        if self.timeline is not None:
            if direction > 0:
                self.timeline.faster()
            else:
                self.timeline.slower()
            self._show_status()

    # ------------------------------------------------------------------ both

    def action_zoom(self) -> None:
        """Map zoom: auto, the flock only, everything (fence, obstacles)."""
        flock_map = self.query_one(FlockMap)
        order = ("auto", "flock", "all")
        flock_map.zoom = order[(order.index(flock_map.zoom) + 1) % len(order)]

    def action_select(self, step: int) -> None:
        n = len(self.current.vehicles) if self.current is not None else 0
        if n:
            self.selected = (self.selected + step) % n

    def action_select_index(self, index: int) -> None:
        n = len(self.current.vehicles) if self.current is not None else 0
        if 0 <= index < n:
            self.selected = index


def _event_line(event: InterlockEvent, seen_at_s: float | None = None) -> str:
    """An interlock event as one log line (time: replay run time or when first seen)."""
    t = event.time_s if seen_at_s is None else seen_at_s
    return f"{t:7.1f} {event.vehicle_id or 'all'} {event.kind}: {event.action.name} {event.detail}"


__all__ = ["CommandFinished", "DashboardApp", "FlightEnded"]
