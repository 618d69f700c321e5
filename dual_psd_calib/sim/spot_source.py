"""The virtual dual-PSD of the sim cell as a spot source: joint states in, spot pairs out at a rate.

Plain Python, no ROS. It keeps the recent usable joint states (the arm's true positions, by name, each
from its stamp on), and at every tick of its :class:`~dual_psd_calib.device.sampling.SampleTimer`
emits the samples due (:class:`~dual_psd_calib.device.sampling.SampleSchedule`), each stamped at its
scheduled time and showing the :class:`.VirtualPSD`'s reading of the arm as it was then: the newest
joint state stamped at or before that time (one ``measure`` call per tick). A sample never shows a
joint state that came after its time; and one whose joint state is overdue (a starved process: the
stream's next one is late) waits for it, up to ``max_backlog_s``. With no joint state of its time, or
one older than ``stale_timeout_s``, it emits NaN spots (never stale ones). Used by psd_driver (mode
sim) and by fake_psd_device, which writes the same samples to a pty.

The schedule and the joint states' ages are on a :class:`~dual_psd_calib.core.timebase.Timebase`:
the steady clock, or the node's sim time (``use_sim_time``), so that the virtual device gives
``rate_hz`` samples per second of the simulation however fast its clock runs, none while it stands
and none before it starts.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..core.joint_state import JointStateError, JointStateMap
from ..core.timebase import Timebase
from ..device.sampling import MAX_BACKLOG_S, Emit, Health, Log, SampleSchedule, SampleTimer, SpotSource, quiet
from ..errors import InputError
from .simcell import SimCell
from .virtual_psd import VirtualPSD

__all__ = ["SimSpotSource"]

_NAN2 = np.array([math.nan, math.nan])
# Times this close are one [s]: a stamp and a sample of the same instant differ by the float rounding of
# the timebase and by reading two clocks one after the other.
_SAME_S = 1e-6
# The most joint states kept: what the window a sample may still need (stale_timeout_s + the backlog,
# 0.55 s by default) holds of a 1 kHz stream, with room.
_MAX_POSES = 1024


class _Pose(NamedTuple):
    """One usable joint state, times on the source's timebase [s]."""

    q: np.ndarray
    valid_s: float        # the arm was there from this time on: its stamp (or its arrival, without one)
    arrival_s: float      # when it came (its age, for stale)
    stamped: bool         # its time is its stamp: the stream's period says when the next one is due


class SimSpotSource(SpotSource):
    """The cell's virtual dual-PSD sampled at ``rate_hz``, looking at the joint states it is given.

    Args:
        cell: the sim cell (device placements, true kinematics, noise).
        emit: ``emit(spot1, spot2, stamp_ns)`` per sample, from the sampling thread.
        placement: label of a placement of the cell ('' = the first).
        noise_m: reading noise, 1-sigma per axis [m] (< 0: the cell's ``psd_noise_m``).
        rate_hz: samples per second.
        stale_timeout_s: a joint state older than this gives NaN spots [s].
        joint_names: the six names, in model order (default: the cell model's).
        seed: seed of the reading noise (< 0: the cell's seed).
        saturation_m: readings clip at +-this [m] (0: none).
        clock_ns: the clock the samples are stamped on [ns] (a node's clock; default the system clock).
        timebase: the clock that schedules the samples and ages the joint states (default the steady
            clock; with sim time, the one ``clock_ns`` reads).
        log: ``log(level, text)`` for changes of state and settings.
        alive: False once the owner is shutting down (a failing emit is then not an error).
        topic: where the joint states come from, for messages and diagnostics (their topic).
        max_backlog_s: a late tick emits the samples it missed up to this far back, and a sample waits
            for the joint state of its time at most this long [s].
    """

    mode = "sim"
    runtime_parameters = frozenset({"placement", "noise_m", "rate_hz", "stale_timeout_s"})

    def __init__(self, cell: SimCell, emit: Emit, *, placement: str = "", noise_m: float = -1.0,
                 rate_hz: float = 500.0, stale_timeout_s: float = 0.5, joint_names: Sequence[str] | None = None,
                 seed: int = -1, saturation_m: float = 0.0, clock_ns: Callable[[], int] = time.time_ns,
                 timebase: Timebase | None = None, log: Log = quiet,
                 topic: str = "", max_backlog_s: float = MAX_BACKLOG_S, alive: Callable[[], bool] = lambda: True):
        self.cell = cell
        self._emit = emit
        self._clock_ns, self._log, self._alive = clock_ns, log, alive
        self._time = Timebase.steady() if timebase is None else timebase
        self.topic = topic
        self._what = f"joint states on {topic}" if topic else "joint states"
        self.labels = tuple(p.label for p in cell.placements)
        for name, value in (("placement", placement), ("noise_m", noise_m), ("rate_hz", rate_hz),
                            ("stale_timeout_s", stale_timeout_s)):
            if reason := self.problem(name, value):
                raise InputError(f"parameter {name}: {reason}")
        names = tuple(cell.model.joint_names if joint_names is None else (str(n) for n in joint_names))
        if len(names) != 6 or len(set(names)) != 6 or not all(names):
            raise InputError(f"parameter joint_names: needs 6 distinct non-empty names, got {list(names)}")
        self.joint_names = names
        self._saturation = saturation_m if saturation_m > 0 else None
        self._rng = np.random.default_rng(cell.seed if seed < 0 else seed)
        self._noise_param = float(noise_m)
        self.vpsd = self._virtual(placement, self._noise_param)
        self.stale_timeout_s = float(stale_timeout_s)
        self.schedule = SampleSchedule(rate_hz, max_backlog_s)

        # Recent usable joint states, oldest first: one tuple, replaced whole (the sampler reads it unlocked).
        self._poses: tuple[_Pose, ...] = ()
        self._poses_lock = threading.Lock()      # the writers: joint states vs. a change of clock
        self._pending: deque[float] = deque()    # scheduled times due but waiting for their joint state
        self._n_given_up = 0                     # pending samples dropped: the clock went back
        self._joints = JointStateMap(self.joint_names)
        self.n_rejected = 0
        self.reject_reason = ""
        self._state = "none"              # none | fresh | stale: for one log line per change
        self._last_stamp_ns = 0
        self.before_clock = 0             # samples not emitted: the stamping clock had not started
        self._lock = threading.Lock()     # sampling vs. run-time setting changes
        self._timer: SampleTimer | None = None

    def _virtual(self, placement: str, noise_param: float) -> VirtualPSD:
        noise = None if noise_param < 0 else noise_param
        return VirtualPSD(self.cell, placement or None, noise_m=noise, rng=self._rng, saturation_m=self._saturation)

    @property
    def rate_hz(self) -> float:
        return self.schedule.rate_hz

    @property
    def n_dropped(self) -> int:
        """Samples given up after stalls longer than the schedule's backlog, or still waiting for their
        joint state when the clock went back."""
        return self.schedule.n_dropped + self._n_given_up

    # -- joint states ----------------------------------------------------

    def on_joint_state(self, names: Sequence[str], positions: Sequence[float], stamp_ns: int = 0) -> bool:
        """Take a joint state (names, positions): the arm's positions from ``stamp_ns`` on (its header
        stamp, on the stamping clock; 0: from now). False if it was rejected."""
        try:
            q = self._joints.positions(names, positions)
        except JointStateError as exc:
            self.n_rejected += 1
            if str(exc) != self.reject_reason:
                self._log("warning", f"ignoring {self._what}: {exc}")
            self.reject_reason = str(exc)
            return False
        with self._poses_lock:
            now = self._time.now_s()
            pose = self._pose(q, now, int(stamp_ns))
            poses = self._poses
            if poses and pose.valid_s < poses[-1].valid_s:
                if pose.valid_s < poses[-1].valid_s - self.stale_timeout_s:
                    poses = ()                   # back in time: a clock reset; what came before is of another run
                else:
                    # A little back (a republished stamp, the skew of two clock reads, a late state timed by
                    # its arrival before a timely one): it holds from where the last one began, not before.
                    pose = pose._replace(valid_s=poses[-1].valid_s)
            self._poses = self._pruned(poses + (pose,))
        return True

    def _pose(self, q: np.ndarray, now: float, stamp_ns: int) -> _Pose:
        clock = self._clock_ns() if stamp_ns > 0 else 0
        lag = (clock - stamp_ns) * 1e-9                  # how old the stamp is at its arrival [s]
        if clock == 0 or abs(lag) > self.stale_timeout_s:
            # No stamp, no clock to read it on, or one of another clock (sim time against the system
            # clock): it holds from its arrival.
            return _Pose(q, now, now, False)
        # The stamp on the timebase, by the two clocks read together; never after its arrival (a stamp
        # a little ahead is another node's clock running ahead: sim time heard a little earlier there).
        return _Pose(q, now - max(lag, 0.0), now, True)

    def _pruned(self, poses: tuple[_Pose, ...]) -> tuple[_Pose, ...]:
        """Without the poses no sample can still need: those followed by one valid before the oldest
        time a sample may still have (a stale one's, held the backlog long)."""
        cut = poses[-1].arrival_s - self.stale_timeout_s - self.schedule.max_backlog_s
        # At most _MAX_POSES: while the timebase stands (sim time paused) nothing ages, and a publisher that
        # goes on would grow the tuple, and each copy of it, without end.
        first = max(len(poses) - _MAX_POSES, 0)
        while first + 1 < len(poses) and poses[first + 1].valid_s <= cut:
            first += 1
        return poses[first:]

    def age_s(self) -> float | None:
        """How old the latest usable joint state is [s on the timebase] (None: none yet)."""
        poses = self._poses
        return None if not poses else self._time.now_s() - poses[-1].arrival_s

    # -- time ------------------------------------------------------------

    def use_timebase(self, timebase: Timebase) -> None:
        """Schedule and age on ``timebase`` from now on (the node's clock changed: use_sim_time set at run
        time). Times taken on the old clock mean nothing on the new one: the grid starts again, the latest
        joint state is dropped (the next one replaces it), and the stamps follow the new clock (even back)."""
        with self._lock, self._poses_lock:
            self._time = timebase
            self.schedule.restart()
            self._poses = ()
            self._pending.clear()
            self._last_stamp_ns = 0

    # -- sampling --------------------------------------------------------

    def tick(self) -> float:
        """Emit the sample(s) due (one, unless called late); return how long to wait [s, wall] before the
        next tick."""
        with self._lock:
            tb = self._time
            if not tb.started():
                # Sim time before the first /clock: nothing is due on it; look again soon.
                return tb.wall_timeout(math.inf)
            now = tb.now_s()
            if self._pending and now < self._pending[-1]:
                # The clock went back (a simulator reset): the samples waiting are of the run before.
                self._n_given_up += len(self._pending)
                self._pending.clear()
            self._pending.extend(self.schedule.due(now))
            if self._pending:
                self._emit_due(tb, now)
            return tb.wall_timeout(self.schedule.next_s - tb.now_s())

    def _emit_due(self, tb: Timebase, now: float) -> None:
        clock = self._clock_ns()
        if clock == 0:
            # A stamping clock at 0 has not started (sim time before the first /clock, while the schedule is
            # still on the steady clock: use_sim_time just set): no time to stamp with.
            self.before_clock += len(self._pending)
            self._pending.clear()
            return
        poses = self._poses
        ready = self._ready(poses, now)
        if not ready:
            return
        sched = [self._pending.popleft() for _ in range(ready)]
        s1, s2 = self._spots(poses, sched)
        # Each sample at its scheduled time, on the stamping clock (read next to the timebase),
        # strictly increasing whatever the jitter between the two reads.
        now, clock = tb.now_s(), self._clock_ns()
        for i, t in enumerate(sched):
            stamp = max(clock - int((now - t) * 1e9), self._last_stamp_ns + 1)
            self._last_stamp_ns = stamp
            self._emit(s1[i], s2[i], stamp)

    def _ready(self, poses: tuple[_Pose, ...], now: float) -> int:
        """How many of the pending samples (oldest first) can be computed now: those before the next
        joint state is due (the newest one's stamp plus the stream's period), and those that waited
        for theirs longer than the backlog (then the newest one is what there is). Without stamps
        nothing says one is overdue: none waits."""
        known = math.inf
        if len(poses) >= 2 and poses[-1].stamped and poses[-2].stamped and poses[-1].valid_s > poses[-2].valid_s:
            # (two states of one time, a paused clock or a republished stamp, give no period: no wait)
            known = 2 * poses[-1].valid_s - poses[-2].valid_s
        waited = now - self.schedule.max_backlog_s
        n = 0
        for t in self._pending:
            if t >= known - _SAME_S and t > waited:
                break
            n += 1
        return n

    def _spots(self, poses: tuple[_Pose, ...], sched: list[float]) -> tuple[np.ndarray, np.ndarray]:
        """The readings (k, 2) of the samples at ``sched``, each of the newest pose valid at its time;
        NaN where none is (none yet, or only later ones) or it is stale by then."""
        k = len(sched)
        which = [self._pose_at(poses, t) for t in sched]
        rows = [i for i in range(k) if which[i] is not None]
        if not rows:
            stale = bool(poses) and sched[-1] - poses[-1].arrival_s > self.stale_timeout_s
            self._note("stale" if stale else "none")     # none: no joint state of their time yet
            return np.broadcast_to(_NAN2, (k, 2)), np.broadcast_to(_NAN2, (k, 2))
        # One measure() call per tick: vectorised over the samples due.
        if len(rows) == 1:
            q = which[rows[0]].q
        elif all(which[i] is which[rows[0]] for i in rows):
            q = np.broadcast_to(which[rows[0]].q, (len(rows), 6))
        else:
            q = np.stack([which[i].q for i in rows])
        m1, m2 = self.vpsd.measure(q)
        self._note("fresh")
        if len(rows) == k:
            return np.reshape(m1, (k, 2)), np.reshape(m2, (k, 2))
        s1, s2 = np.full((k, 2), math.nan), np.full((k, 2), math.nan)
        s1[rows], s2[rows] = np.reshape(m1, (-1, 2)), np.reshape(m2, (-1, 2))
        return s1, s2

    def _pose_at(self, poses: tuple[_Pose, ...], t: float) -> _Pose | None:
        """The newest pose valid at ``t`` (the arm held it until the next), None if none is or it was
        stale by then."""
        for pose in reversed(poses):
            if pose.valid_s <= t + _SAME_S:
                return None if t - pose.arrival_s > self.stale_timeout_s else pose
        return None

    def _note(self, state: str) -> None:
        if state == self._state:
            return
        self._state = state
        if state == "stale":
            self._log("warning", f"{self._what} older than {self.stale_timeout_s} s: publishing NaN spots")
        elif state == "fresh":
            self._log("info", f"{self._what}: publishing spots")

    # -- SpotSource ------------------------------------------------------

    def start(self) -> None:
        if self._timer is None:
            self._timer = SampleTimer(self.tick, "psd_sim_sampler", on_error=self._sampling_failed,
                                      alive=self._alive).start()

    def _sampling_failed(self, exc: BaseException) -> None:
        self._log("error", f"sampling failed: {type(exc).__name__}: {exc}")

    def sampling(self) -> bool:
        """Whether the sampling thread runs (started and not closed)."""
        return self._timer is not None and self._timer.running()

    def expected_rate_hz(self) -> float | None:
        return self.rate_hz

    def health(self) -> Health:
        age = self.age_s()
        values = {"placement": self.vpsd.label, "noise_m": self.vpsd.noise_m,
                  "joint_states_topic": self.topic,
                  "joint_state_age_s": "never" if age is None else f"{age:.3f}",
                  "rejected_joint_states": self.n_rejected, "dropped_samples": self.n_dropped}
        if self.before_clock:
            values["samples_before_clock"] = self.before_clock
        if self._clock_ns() == 0:
            return Health(False, "the clock has not started (use_sim_time: no /clock yet): publishing nothing",
                          values)
        if age is None:
            msg = f"no {self._what}"
            if self.reject_reason:
                msg += f" (ignored {self.n_rejected}: {self.reject_reason})"
            return Health(False, msg, values)
        if age > self.stale_timeout_s:
            return Health(False, f"joint states stale ({age:.2f} s > {self.stale_timeout_s} s)", values)
        return Health(True, "", values)

    def problem(self, name: str, value) -> str | None:
        if name == "placement" and value and value not in self.labels:
            return f"unknown placement '{value}' (have: {', '.join(self.labels)})"
        if name == "noise_m" and not math.isfinite(value):
            return "noise_m must be finite"
        if name in ("rate_hz", "stale_timeout_s") and not (math.isfinite(value) and value > 0):
            return f"{name} must be a positive number"
        return None

    def set(self, name: str, value) -> None:
        with self._lock:
            if name == "placement":
                pl = self.vpsd.set_placement(value or None)
                self._log("info", f"placement: {pl.label}")
            elif name == "noise_m":
                self._noise_param = float(value)
                self.vpsd = self._virtual(self.vpsd.label, self._noise_param)
                self._log("info", f"PSD noise: {self.vpsd.noise_m:g} m")
            elif name == "stale_timeout_s":
                self.stale_timeout_s = float(value)
            elif name == "rate_hz":
                self.schedule.rate_hz = float(value)
                self._log("info", f"publish rate: {self.rate_hz:g} Hz")

    def close(self) -> None:
        if self._timer is not None:
            self._timer.stop()
