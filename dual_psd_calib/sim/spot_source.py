"""The virtual dual-PSD of the sim cell as a spot source: joint states in, spot pairs out at a rate.

Plain Python, no ROS. It keeps the latest usable joint state (the arm's true positions, by name), and
at every tick of its :class:`~dual_psd_calib.device.sampling.SampleTimer` emits the samples due
(:class:`~dual_psd_calib.device.sampling.SampleSchedule`): the :class:`.VirtualPSD`'s readings of
that joint state, one ``measure`` call per tick, each stamped at its scheduled time. With no joint
state yet, or one older than ``stale_timeout_s``, it emits NaN spots (never stale ones). Used by
psd_driver (mode sim) and by fake_psd_device, which writes the same samples to a pty.

The schedule and the joint states' ages are on a :class:`~dual_psd_calib.core.timebase.Timebase`:
the steady clock, or the node's sim time (``use_sim_time``), so that the virtual device gives
``rate_hz`` samples per second of the simulation however fast its clock runs, none while it stands
and none before it starts.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, Sequence

import numpy as np

from ..core.joint_state import JointStateError, JointStateMap
from ..core.timebase import Timebase
from ..device.sampling import MAX_BACKLOG_S, Emit, Health, Log, SampleSchedule, SampleTimer, SpotSource, quiet
from ..errors import InputError
from .simcell import SimCell
from .virtual_psd import VirtualPSD

__all__ = ["SimSpotSource"]

_NAN2 = np.array([math.nan, math.nan])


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

        # Latest usable joint state: (q (6,), receive time on the timebase); one reference, swapped atomically.
        self._latest: tuple[np.ndarray, float] | None = None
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
        """Samples given up after stalls longer than the schedule's backlog."""
        return self.schedule.n_dropped

    # -- joint states ----------------------------------------------------

    def on_joint_state(self, names: Sequence[str], positions: Sequence[float]) -> bool:
        """Take a joint state (names, positions) as the arm's positions now; False if it was rejected."""
        try:
            q = self._joints.positions(names, positions)
        except JointStateError as exc:
            self.n_rejected += 1
            if str(exc) != self.reject_reason:
                self._log("warning", f"ignoring {self._what}: {exc}")
            self.reject_reason = str(exc)
            return False
        self._latest = (q, self._time.now_s())
        return True

    def age_s(self) -> float | None:
        """How old the latest usable joint state is [s on the timebase] (None: none yet)."""
        latest = self._latest
        return None if latest is None else self._time.now_s() - latest[1]

    # -- time ------------------------------------------------------------

    def use_timebase(self, timebase: Timebase) -> None:
        """Schedule and age on ``timebase`` from now on (the node's clock changed: use_sim_time set at run
        time). Times taken on the old clock mean nothing on the new one: the grid starts again, the latest
        joint state is dropped (the next one replaces it), and the stamps follow the new clock (even back)."""
        with self._lock:
            self._time = timebase
            self.schedule.restart()
            self._latest = None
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
            sched = self.schedule.due(now)
            if len(sched):
                self._emit_due(tb, now, sched)
            return tb.wall_timeout(self.schedule.next_s - tb.now_s())

    def _emit_due(self, tb: Timebase, now: float, sched: np.ndarray) -> None:
        k = len(sched)
        clock = self._clock_ns()
        if clock == 0:
            # A stamping clock at 0 has not started (sim time before the first /clock, while the schedule is
            # still on the steady clock: use_sim_time just set): no time to stamp with.
            self.before_clock += k
            return
        latest = self._latest
        if latest is None or now - latest[1] > self.stale_timeout_s:
            s1 = s2 = np.broadcast_to(_NAN2, (k, 2))
            self._note("none" if latest is None else "stale")
        else:
            # One measure() call per tick: vectorised over the samples due.
            s1, s2 = self.vpsd.measure(latest[0] if k == 1 else np.broadcast_to(latest[0], (k, 6)))
            s1, s2 = np.reshape(s1, (k, 2)), np.reshape(s2, (k, 2))
            self._note("fresh")
        # Each sample at its scheduled time, on the stamping clock (read next to the timebase),
        # strictly increasing whatever the jitter between the two reads.
        now, clock = tb.now_s(), self._clock_ns()
        for i in range(k):
            stamp = max(clock - int((now - sched[i]) * 1e9), self._last_stamp_ns + 1)
            self._last_stamp_ns = stamp
            self._emit(s1[i], s2[i], stamp)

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
