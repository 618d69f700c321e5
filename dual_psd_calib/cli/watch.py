"""``dual-psd-calib watch``: the cell live in a terminal, without RViz.

Three parts, so that what is drawn can be tested without ROS or a terminal:

* :class:`Watcher` collects what the graph says (joint states, spots, the aimer's
  progress, ``/diagnostics``), each with the time it arrived, and gives a
  :class:`WatchState` snapshot: plain data, ages computed at the snapshot's time.
  The aimer's state, last outcome and campaign poses are values of its ``servo``
  status (``state``, ``last``, ``poses_*``); its progress texts are only shown.
* :func:`render` is a pure function of a snapshot: the screen as a list of text lines.
* :class:`Screen` owns the terminal (ANSI: alternate screen, hidden cursor, no echo)
  and always gives it back; :func:`run` is the loop. The rclpy side that feeds the
  watcher is :mod:`dual_psd_calib.nodes.watch_feed`.

Everything that came from the network is shown through :func:`~dual_psd_calib.errors.printable`:
a joint name or a progress text must not drive the terminal.
"""

from __future__ import annotations

import math
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from ..core.joint_state import JointStateError, JointStateMap
from ..errors import printable

# Diagnostic levels (diagnostic_msgs/DiagnosticStatus) as the screen names them.
LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
# /diagnostics comes once a second from each node: it is stale only after a few missed periods.
DIAGNOSTICS_STALE_S = 3.0
# --once waits this long at least: each node publishes /diagnostics once a second.
ONCE_MIN_WAIT_S = 1.2
PROGRESS_LINES = 3                      # the aimer's newest progress messages kept on screen


@dataclass(frozen=True)
class Glyphs:
    """The characters of a frame: Unicode box drawing, or plain ASCII for any terminal."""

    corners: str            # top-left, top-right, bottom-left, bottom-right
    horizontal: str
    vertical: str
    axis: str               # the centre row and column
    centre: str
    spot: str
    stale_spot: str         # the last spot seen, on a stream that went stale
    off_square: str         # a spot the driver reports outside the active area, at the edge
    bar: str                # progress: done, to do


UNICODE = Glyphs("┌┐└┘", "─", "│", "·", "+", "●", "○", "×", "█░")
ASCII = Glyphs("++++", "-", "|", ".", "+", "O", "o", "X", "#-")


@dataclass(frozen=True)
class SpotView:
    """One PSD's newest spot as the screen shows it."""

    topic: str
    half_width_m: float                 # half side of the sensor's square active area
    xy_m: tuple[float, float] | None    # None: nothing heard yet; NaN: the driver says no valid spot
    age_s: float | None = None          # since the newest message arrived

    @property
    def heard(self) -> bool:
        return self.xy_m is not None

    @property
    def valid(self) -> bool:
        return self.xy_m is not None and all(math.isfinite(v) for v in self.xy_m)


@dataclass(frozen=True)
class JointsView:
    topic: str
    names: tuple[str, ...]
    positions_rad: tuple[float, ...] | None = None
    velocities_rad_s: tuple[float, ...] | None = None
    age_s: float | None = None
    problem: str = ""                   # why the newest message could not be used
    dropped: int = 0                    # messages that could not be used, since the start


@dataclass(frozen=True)
class DiagLine:
    name: str
    level: int
    message: str
    age_s: float
    values: tuple[tuple[str, str], ...] = ()

    def value(self, key: str, default: str = "") -> str:
        return dict(self.values).get(key, default)


@dataclass(frozen=True)
class AimerView:
    node: str                           # the aimer's node name ('aimer')
    progress_topic: str
    status: DiagLine | None = None      # its '<node>: servo' status on /diagnostics
    progress: tuple[tuple[str, float], ...] = ()    # newest last: (text, age [s])
    poses: tuple[int, int, int] | None = None       # the campaign's (recorded, skipped, design points)


@dataclass(frozen=True)
class WatchState:
    """Everything one frame shows (a snapshot: no clocks inside)."""

    clock: str                          # wall-clock time of the snapshot, as shown
    namespace: str
    period_s: float
    stale_s: float                      # a stream older than this is flagged STALE
    joints: JointsView
    spots: tuple[SpotView, SpotView]
    aimer: AimerView
    diagnostics: tuple[DiagLine, ...] = ()
    diagnostics_topic: str = "/diagnostics"


class Watcher:
    """Collects the graph's messages as they arrive; :meth:`snapshot` is what to draw now.

    ``t`` arguments are ``time.monotonic()`` seconds of arrival. No ROS types: the feed
    passes plain fields, so this is tested without rclpy.
    """

    def __init__(self, joint_names: Sequence[str], half_widths_m: tuple[float, float], *,
                 topics: dict[str, str], aimer_node: str = "aimer", namespace: str = "/",
                 period_s: float = 0.2, stale_s: float = 1.0):
        self.map = JointStateMap(joint_names)
        self.half_widths_m = half_widths_m
        self.topics = dict(topics)
        self.aimer_node, self.namespace = aimer_node, namespace
        self.period_s, self.stale_s = period_s, stale_s
        self._joints: tuple | None = None           # (q, qd, t)
        self._joint_problem = ""
        self.joints_dropped = 0
        self._spots: list[tuple | None] = [None, None]   # (x, y, t)
        self._progress: list[tuple[str, float]] = []
        self._diag: dict[str, tuple[int, str, tuple, float]] = {}

    def joint_state(self, names: Sequence[str], position: Sequence[float], velocity: Sequence[float],
                    t: float) -> None:
        try:
            q = self.map.positions(names, position)
        except JointStateError as exc:
            self._joint_problem = str(exc)
            self.joints_dropped += 1
            return
        qd = self.map.velocities(names, velocity)
        self._joints = (tuple(float(v) for v in q), None if qd is None else tuple(float(v) for v in qd), t)
        self._joint_problem = ""

    def spot(self, k: int, x_m: float, y_m: float, t: float) -> None:
        self._spots[k] = (float(x_m), float(y_m), t)

    def progress(self, text: str, t: float) -> None:
        self._progress = (self._progress + [(text, t)])[-PROGRESS_LINES:]

    def diagnostics(self, statuses: Sequence[tuple[str, int, str, Sequence[tuple[str, str]]]], t: float) -> None:
        """One DiagnosticArray: (name, level, message, key-value pairs) per status."""
        for name, level, message, values in statuses:
            self._diag[name] = (int(level), message, tuple(values), t)

    def seen(self) -> dict[str, bool]:
        """What has been heard at all (``--once`` waits for it)."""
        return {"joint_states": self._joints is not None, "psd1": self._spots[0] is not None,
                "psd2": self._spots[1] is not None, "aimer": self._aimer_status_name() in self._diag}

    def fresh(self, now: float) -> bool:
        """Joint states and both spots heard, none older than ``stale_s``."""
        items = [self._joints, *self._spots]
        return all(i is not None and now - i[-1] <= self.stale_s for i in items)

    def _aimer_status_name(self) -> str:
        return f"{self.aimer_node}: servo"

    def snapshot(self, now: float, clock: str = "") -> WatchState:
        j = self._joints
        joints = JointsView(self.topics["joint_states"], self.map.joint_names,
                            None if j is None else j[0], None if j is None else j[1],
                            None if j is None else now - j[2], self._joint_problem, self.joints_dropped)
        spots = tuple(SpotView(self.topics[f"psd{k + 1}"], self.half_widths_m[k],
                               None if s is None else (s[0], s[1]), None if s is None else now - s[2])
                      for k, s in enumerate(self._spots))
        diag = tuple(DiagLine(name, lv, msg, now - t, vals) for name, (lv, msg, vals, t) in sorted(self._diag.items()))
        status = next((d for d in diag if d.name == self._aimer_status_name()), None)
        aimer = AimerView(self.aimer_node, self.topics["progress"], status,
                          tuple((text, now - t) for text, t in self._progress), _poses(status))
        return WatchState(clock, self.namespace, self.period_s, self.stale_s, joints, spots, aimer, diag,
                          self.topics.get("diagnostics", "/diagnostics"))


def _poses(status: DiagLine | None) -> tuple[int, int, int] | None:
    """The aimer's campaign (recorded, skipped, design points), None before one (or from an aimer
    that does not say)."""
    if status is None:
        return None
    try:
        poses = tuple(int(status.value(k)) for k in ("poses_recorded", "poses_skipped", "poses_total"))
    except ValueError:
        return None
    return poses if poses[2] > 0 else None


# -- drawing ----------------------------------------------------------------------------------

def cell_of(x_m: float, y_m: float, half_width_m: float, columns: int, rows: int) -> tuple[int, int, bool]:
    """(column, row, inside) of the grid cell that holds the point (x, y) of a square of half side ``half_width_m``.

    The square is cut into ``columns`` x ``rows`` equal cells; column 0 is at x = -half width
    (left), row 0 at y = +half width (top: y up, as the sensor's frame is drawn). A point outside
    the square is put in the nearest edge cell, with ``inside`` False.
    """
    u = (x_m + half_width_m) / (2 * half_width_m)
    v = (half_width_m - y_m) / (2 * half_width_m)
    inside = 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0
    col = min(max(int(math.floor(u * columns)), 0), columns - 1)
    row = min(max(int(math.floor(v * rows)), 0), rows - 1)
    return col, row, inside


def _age(age_s: float | None, stale_s: float) -> str:
    if age_s is None:
        return "no data"
    return f"STALE {age_s:.1f} s" if age_s > stale_s else f"{age_s:.2f} s"


def _square(spot: SpotView, stale_s: float, columns: int, rows: int, g: Glyphs) -> list[str]:
    """The sensor square: border, axes through the centre, the spot (or a note)."""
    grid = [[" "] * columns for _ in range(rows)]
    cc, cr = columns // 2, rows // 2
    for c in range(columns):
        grid[cr][c] = g.axis
    for r in range(rows):
        grid[r][cc] = g.axis
    grid[cr][cc] = g.centre
    note = ""
    if not spot.heard:
        note = "no data"
    elif not spot.valid:
        note = "no spot"
    else:
        col, row, inside = cell_of(spot.xy_m[0], spot.xy_m[1], spot.half_width_m, columns, rows)
        stale = spot.age_s is not None and spot.age_s > stale_s
        grid[row][col] = g.off_square if not inside else (g.stale_spot if stale else g.spot)
    if note:                     # written across the upper half, so the centre stays visible
        text = f" {note} "
        start = max(0, (columns - len(text)) // 2)
        r = max(0, cr - max(1, rows // 4))
        for i, ch in enumerate(text[:columns]):
            grid[r][start + i] = ch
    tl, tr, bl, br = g.corners
    return ([tl + g.horizontal * columns + tr] + [g.vertical + "".join(row) + g.vertical for row in grid]
            + [bl + g.horizontal * columns + br])


def _spot_block(k: int, spot: SpotView, stale_s: float, columns: int, rows: int, g: Glyphs) -> list[str]:
    head = f"PSD{k + 1} {printable(spot.topic)}"
    lines = [head, *_square(spot, stale_s, columns, rows, g)]
    if not spot.heard:
        lines.append("no data")
    elif not spot.valid:
        lines.append(f"no spot   {_age(spot.age_s, stale_s)}")
    else:
        x, y = spot.xy_m
        off = "" if max(abs(x), abs(y)) <= spot.half_width_m else "  OUTSIDE"
        lines.append(f"x {x * 1e6:+9.1f} um  {_age(spot.age_s, stale_s)}{off}")
        lines.append(f"y {y * 1e6:+9.1f} um  |r| {math.hypot(x, y) * 1e6:.1f} um")
    return lines


def _joints_block(j: JointsView, stale_s: float) -> list[str]:
    lines = [f"joints {printable(j.topic)}  {_age(j.age_s, stale_s)}"]
    lines.append(f"{'':<10}{'q [deg]':>11}{'dq [deg/s]':>12}")
    for i, name in enumerate(j.names):
        q = f"{math.degrees(j.positions_rad[i]):+11.4f}" if j.positions_rad is not None else f"{'-':>11}"
        v = f"{math.degrees(j.velocities_rad_s[i]):+12.3f}" if j.velocities_rad_s is not None else ""
        lines.append(f"{printable(name)[:10]:<10}{q}{v}")
    if j.problem:
        lines.append(f"dropped {j.dropped}: {printable(j.problem)}")
    return lines


def _aimer_block(a: AimerView, stale_s: float, g: Glyphs) -> list[str]:
    s = a.status
    if s is None:
        lines = [f"{printable(a.node)}: not heard (no '{printable(a.node)}: servo' status on /diagnostics yet)"]
    else:
        stale = "  STALE" if s.age_s > max(stale_s, DIAGNOSTICS_STALE_S) else ""
        values = dict(s.values)
        text = f"last: {values['last']}" if "last" in values else s.message
        if values.get("clock", "steady") != "steady":
            text += f"  clock: {values['clock']}"
        lines = [f"{printable(a.node)}: {printable(values.get('state', '?'))}  [{LEVELS.get(s.level, s.level)}]  "
                 f"{printable(text)}  ({s.age_s:.1f} s){stale}"]
    if a.poses is not None:
        recorded, skipped, n = a.poses
        size = 20
        done = min(size, round(size * (recorded + skipped) / n))
        also = f", {skipped} skipped" if skipped else ""
        lines.append(f"campaign: {recorded} of {n} poses recorded{also}  {g.bar[0] * done}{g.bar[1] * (size - done)}")
    if a.progress:
        lines.append(f"progress {printable(a.progress_topic)}:")
        lines += [f"  {age:6.1f} s ago  {printable(text)}" for text, age in a.progress]
    else:
        lines.append(f"progress {printable(a.progress_topic)}: nothing yet")
    return lines


def _diag_block(state: WatchState) -> list[str]:
    if not state.diagnostics:
        return [f"diagnostics {printable(state.diagnostics_topic)}: nothing yet"]
    lines = [f"diagnostics {printable(state.diagnostics_topic)}:"]
    limit = max(state.stale_s, DIAGNOSTICS_STALE_S)
    for d in state.diagnostics:
        stale = f"  STALE {d.age_s:.1f} s" if d.age_s > limit else ""
        lines.append(f"  {LEVELS.get(d.level, str(d.level)):<5} {printable(d.name):<28} {printable(d.message)}{stale}")
    return lines


def _beside(blocks: Sequence[list[str]], gap: int = 3) -> list[str]:
    widths = [max((len(s) for s in b), default=0) for b in blocks]
    height = max(len(b) for b in blocks)
    out = []
    for r in range(height):
        parts = [(b[r] if r < len(b) else "").ljust(w) for b, w in zip(blocks, widths)]
        out.append((" " * gap).join(parts).rstrip())
    return out


def render(state: WatchState, width: int = 100, height: int | None = None, *, glyphs: Glyphs = UNICODE,
           columns: int = 21, rows: int = 11) -> list[str]:
    """The frame of ``state`` for a terminal ``width`` x ``height`` (None: as long as it takes).

    Lines are cut at ``width``; past ``height`` the diagnostics (drawn last) are left off.
    ``columns`` x ``rows`` cells per sensor square (odd: a centre cell); a terminal cell is about
    twice as tall as wide, so 21 x 11 draws a square.
    """
    hz = 1.0 / state.period_s if state.period_s > 0 else 0.0
    title = (f"dual-psd-calib watch   namespace {printable(state.namespace)}   {hz:.1f} Hz   {state.clock}"
             "   (q or Ctrl-C quits)")
    squares = [_spot_block(k, s, state.stale_s, columns, rows, glyphs) for k, s in enumerate(state.spots)]
    hw = state.spots[0].half_width_m
    same = all(s.half_width_m == hw for s in state.spots)
    scale = (f"squares {2 * hw * 1e3:g} mm wide (x right, y up), a cell {2 * hw / columns * 1e3:.2f} x "
             f"{2 * hw / rows * 1e3:.2f} mm" if same else
             "squares " + " / ".join(f"{2 * s.half_width_m * 1e3:g}" for s in state.spots) + " mm wide")
    joints = _joints_block(state.joints, state.stale_s)
    pair = _beside(squares)
    pair_w = max(len(s) for s in pair)
    joints_w = max(len(s) for s in joints)
    lines = [title, ""]
    if pair_w + 3 + joints_w <= width:
        lines += _beside([pair, joints])
    elif pair_w <= width:
        lines += pair + [""] + joints
    else:
        lines += squares[0] + [""] + squares[1] + [""] + joints
    lines += [scale, ""]
    lines += _aimer_block(state.aimer, state.stale_s, glyphs) + [""]
    lines += _diag_block(state)
    lines = [s[:width] for s in lines]
    if height is not None and len(lines) > height:
        lines = lines[:height]
    return lines


# -- the terminal ------------------------------------------------------------------------------

class Screen:
    """The terminal while watching: alternate screen, cursor hidden, keys not echoed; given back on exit
    and while suspended (Ctrl-Z).

    Plain ANSI (any VT100-like terminal). Not a terminal (a pipe, a file): frames are printed one
    after the other, nothing else is written.
    """

    ENTER = "\x1b[?1049h\x1b[?25l"
    LEAVE = "\x1b[?25h\x1b[?1049l"

    def __init__(self, out=None, inp=None):
        self.out = out or sys.stdout
        self.inp = inp if inp is not None else sys.stdin
        self.tty = self.out.isatty()
        self._saved = None
        self._old_tstp = None

    def __enter__(self) -> "Screen":
        self._take()
        if self.tty and hasattr(signal, "SIGTSTP") and threading.current_thread() is threading.main_thread():
            self._old_tstp = signal.signal(signal.SIGTSTP, self._suspend)
        return self

    def __exit__(self, *exc) -> None:
        if self._old_tstp is not None:
            signal.signal(signal.SIGTSTP, self._old_tstp)
            self._old_tstp = None
        self.restore()

    def _suspend(self, _signum, _frame) -> None:
        """Ctrl-Z: the terminal goes back to the shell while stopped, and is taken again on fg."""
        self.restore()
        signal.signal(signal.SIGTSTP, signal.SIG_DFL)
        try:
            os.kill(os.getpid(), signal.SIGTSTP)       # stops here until SIGCONT
        finally:
            signal.signal(signal.SIGTSTP, self._suspend)
        self._take()

    def _take(self) -> None:
        if self.tty:
            try:
                import termios
                import tty
                if self.inp is not None and self.inp.isatty():
                    fd = self.inp.fileno()
                    self._saved = termios.tcgetattr(fd)
                    tty.setcbreak(fd, termios.TCSANOW)      # one key at a time, no echo; Ctrl-C still signals
            except (ImportError, OSError, ValueError):
                self._saved = None
            self.out.write(self.ENTER)
            self.out.flush()

    def restore(self) -> None:
        if self.tty:
            try:
                self.out.write(self.LEAVE)
                self.out.flush()
            except (OSError, ValueError):
                pass
        if self._saved is not None:
            import termios
            try:
                termios.tcsetattr(self.inp.fileno(), termios.TCSADRAIN, self._saved)
            except (OSError, ValueError):
                pass
            self._saved = None

    def size(self) -> tuple[int, int | None]:
        if not self.tty:
            return 200, None
        try:
            s = os.get_terminal_size(self.out.fileno())
            return s.columns, s.lines
        except OSError:
            return 80, 24

    def draw(self, lines: list[str]) -> None:
        if self.tty:
            # Home, each line then clear to its end, clear below: no flicker, no scrolling.
            self.out.write("\x1b[H" + "\x1b[K\r\n".join(lines) + "\x1b[K\x1b[J")
        else:
            self.out.write("\n".join(lines) + "\n\n")
        self.out.flush()

    def wait_key(self, timeout_s: float) -> str:
        """Wait up to ``timeout_s``; the key pressed meanwhile ('' if none, or not a terminal)."""
        if self._saved is None:
            time.sleep(max(0.0, timeout_s))
            return ""
        ready, _, _ = select.select([self.inp], [], [], max(0.0, timeout_s))
        if not ready:
            return ""
        data = os.read(self.inp.fileno(), 32)
        return data.decode(errors="replace")[-1:] if data else ""


def glyphs_for(out, ascii_only: bool) -> Glyphs:
    """ASCII when asked, or when the output's encoding cannot carry the box-drawing characters."""
    if ascii_only:
        return ASCII
    try:
        "".join(UNICODE.corners + UNICODE.horizontal + UNICODE.spot + UNICODE.bar + UNICODE.axis).encode(
            getattr(out, "encoding", None) or "ascii")
    except (UnicodeEncodeError, LookupError):
        return ASCII
    return UNICODE


@dataclass
class Loop:
    """What :func:`run` needs from the feed: poll() takes what arrived into the watcher."""

    watcher: Watcher
    poll: Callable[[], None]
    glyphs: Glyphs = UNICODE
    clock: Callable[[], float] = time.monotonic
    wall: Callable[[], str] = field(default=lambda: time.strftime("%H:%M:%S"))


def once(loop: Loop, timeout_s: float, out=None) -> int:
    """One frame, printed when everything was heard or after ``timeout_s``. 0 when the streams are
    fresh, 3 when one was not heard or is stale (the frame says which)."""
    out = out or sys.stdout
    start = loop.clock()
    deadline = start + timeout_s
    while True:
        loop.poll()
        # At least one /diagnostics period too, so that every node's status is in the frame.
        if (all(loop.watcher.seen().values()) and loop.clock() - start >= ONCE_MIN_WAIT_S) \
                or loop.clock() >= deadline:
            break
        time.sleep(min(0.05, max(0.0, deadline - loop.clock())))
    now = loop.clock()
    out.write("\n".join(render(loop.watcher.snapshot(now, loop.wall()), width=200, glyphs=loop.glyphs)) + "\n")
    out.flush()
    return 0 if loop.watcher.fresh(now) else 3


def live(loop: Loop, screen: Screen) -> int:
    """Redraw every period until 'q' (or Ctrl-C / SIGTERM, which unwind through the caller)."""
    period = loop.watcher.period_s
    with screen:
        next_t = loop.clock()
        while True:
            loop.poll()
            w, h = screen.size()
            screen.draw(render(loop.watcher.snapshot(loop.clock(), loop.wall()), width=w, height=h,
                               glyphs=loop.glyphs))
            next_t += period
            key = screen.wait_key(next_t - loop.clock())
            if key in ("q", "Q"):
                return 0
            if loop.clock() > next_t + period:        # fell behind (a suspended terminal): do not catch up
                next_t = loop.clock()


__all__ = ["Watcher", "WatchState", "SpotView", "JointsView", "AimerView", "DiagLine", "render", "cell_of",
           "Screen", "Loop", "once", "live", "glyphs_for", "UNICODE", "ASCII"]
