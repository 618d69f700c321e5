"""What every spot source of the driver shares: its interface, its health, and sampling at a rate.

Plain Python, no ROS. A spot source calls ``emit(spot1 (2,), spot2 (2,), stamp_ns)`` once per sample
[m], NaN = invalid, from one thread at a time (its sampling or its reader thread); it reports its
health, checks and applies its run-time settings, and is closed at shutdown. The ROS glue (parameters,
subscriptions, ``/diagnostics``) is ``nodes/spot_sources.py``.

:class:`SampleSchedule` says which samples of a fixed rate are due on a clock (the steady one, or sim
time: a late caller gets the ones it missed, a long stall re-phases it); :class:`SampleTimer` calls a
callback when it wants to be called, in a thread of its own.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import InputError

__all__ = ["MAX_BACKLOG_S", "CallbackFailures", "Emit", "Health", "Log", "SampleSchedule", "SampleTimer",
           "SpotSource", "quiet"]

#: emit(spot1 (2,), spot2 (2,), stamp_ns): one sample; stamp_ns its time on the caller's clock [ns]
Emit = Callable[..., None]
#: log(level, text), level one of "info", "warning", "error"
Log = Callable[[str, str], None]
# A sampler that comes late publishes the samples it missed (stamped at their scheduled times), up to
# this much backlog; a longer stall drops the backlog instead of bursting it out.
MAX_BACKLOG_S = 0.05


def quiet(level: str, text: str) -> None:
    """The default log: says nothing."""


@dataclass(frozen=True)
class Health:
    """A source's state for diagnostics: ok, or why not; ``values`` are shown as they are."""

    ok: bool
    message: str = ""
    values: dict = field(default_factory=dict)


class SpotSource:
    """Interface of a spot source (see the module's text)."""

    mode = ""
    #: settings this source lets the user change while it runs
    runtime_parameters: frozenset[str] = frozenset()

    def start(self) -> None:
        """Start producing samples."""

    def expected_rate_hz(self) -> float | None:
        """The rate the source should reach (None: set by the device)."""
        return None

    def health(self) -> Health:
        return Health(True)

    def problem(self, name: str, value) -> str | None:
        """Why ``value`` cannot be applied to the run-time setting ``name``, or None."""
        return None

    def set(self, name: str, value) -> None:
        """Apply a run-time setting that :meth:`problem` accepted."""

    def close(self) -> None:
        """Stop producing samples (threads, ports)."""


class SampleSchedule:
    """Which samples of a fixed rate are due, on one clock [s] (the steady clock, or sim time).

    The first call to :meth:`due` starts the grid at its ``now``; each later call returns the scheduled
    times of the samples whose time has come since (none before the next one is due, none while the
    clock stands). A caller more than ``max_backlog_s`` late, or a clock jumping ahead by more, gets one
    sample, at ``now``, and the grid starts again there (re-phased); the samples skipped are counted in
    ``n_dropped``. A clock that goes back (a simulator reset, a replay looping) starts a new grid where
    it now is.
    """

    def __init__(self, rate_hz: float, max_backlog_s: float = MAX_BACKLOG_S):
        self.max_backlog_s = float(max_backlog_s)
        self.n_dropped = 0
        self._next: float | None = None
        self._last = -math.inf             # the latest ``now`` seen
        self.rate_hz = rate_hz

    @property
    def rate_hz(self) -> float:
        return self._rate

    @rate_hz.setter
    def rate_hz(self, value: float) -> None:
        value = float(value)
        if not np.isfinite(value) or value <= 0:
            raise InputError(f"rate_hz must be a positive number, got {value!r}")
        self._rate = value
        self.restart()                     # a new rate starts a new grid at the next call

    def restart(self) -> None:
        """The next call starts a new grid (another clock from now on, or another rate)."""
        self._next = None
        self._last = -math.inf

    @property
    def next_s(self) -> float | None:
        """When the next sample is due (None: at the next call)."""
        return self._next

    def due(self, now: float) -> np.ndarray:
        """The scheduled times [s] of the samples due at ``now`` (oldest first; possibly none)."""
        period = 1.0 / self._rate
        if self._next is None or now < self._last:
            self._next = now
        self._last = now
        if now < self._next:
            return np.empty(0)
        k = int((now - self._next) // period) + 1        # samples whose time has passed
        if (k - 1) * period > self.max_backlog_s:
            self.n_dropped += k - 1
            self._next = now
            k = 1
        times = self._next + period * np.arange(k)
        self._next += k * period
        return times


class CallbackFailures:
    """What a device thread (the sampler, the serial reader) does with an exception its callback raised.

    The thread must not die silently: the failure is counted and reported to ``on_error(exc)`` once per
    distinct message, and the thread goes on. Unless it is stopping or ``alive()`` says the owner is
    shutting down (what the callback used is gone, a node's context first): then nothing is said, and
    the thread is to end.
    """

    def __init__(self, on_error: Callable[[BaseException], None] | None = None,
                 alive: Callable[[], bool] = lambda: True):
        self._on_error = on_error or (lambda exc: None)
        self._alive = alive
        self.count = 0
        self._last: str | None = None

    def take(self, exc: BaseException, stopping: bool) -> bool:
        """True: counted (and reported if new), the thread goes on; False: it is to end, quietly."""
        if stopping or not self._alive():
            return False
        self.count += 1
        if str(exc) != self._last:
            self._last = str(exc)
            self._on_error(exc)
        return True


class SampleTimer:
    """Calls ``callback()`` in a thread of its own when it asks to be called.

    ``callback()`` does the work due and returns how long [s of wall time] to wait before calling it
    again (on whatever clock its work is due: the callback knows, the thread only waits). An exception in
    it is reported to ``on_error(exc)`` (once per distinct message, the thread must not die silently)
    and the call is retried 0.1 s later, unless ``alive()`` says the owner is shutting down.

    Why a thread of its own and not the executor's timer: under a loaded executor a 500 Hz rclpy timer is
    dispatched 5-100 ms late at a time (measured 30-460 Hz of 500 on a loaded 2-core machine), where this
    thread holds the rate (a late wake-up publishes the samples it owes, see :class:`SampleSchedule`).
    """

    RETRY_S = 0.1

    def __init__(self, callback: Callable[[], float], name: str = "sampler", *,
                 on_error: Callable[[BaseException], None] | None = None, alive: Callable[[], bool] = lambda: True):
        self._callback = callback
        self._failures = CallbackFailures(on_error, alive)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "SampleTimer":
        self._thread.start()
        return self

    @property
    def n_errors(self) -> int:
        return self._failures.count

    def _run(self) -> None:
        wait_s = 0.0
        while not self._stop.wait(max(0.0, wait_s)):
            try:
                wait_s = self._callback()
            except Exception as exc:            # noqa: BLE001 -- a sampling thread must not die silently
                if not self._failures.take(exc, self._stop.is_set()):
                    return
                wait_s = self.RETRY_S

    def running(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread to end (by stop(), or by itself at shutdown); True if it has."""
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)
