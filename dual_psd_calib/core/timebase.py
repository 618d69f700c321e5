"""The clock the aimer and sim_robot time themselves on: the steady clock, or a node's sim time
(``use_sim_time:=true``).

Ages, timeouts, settle times and the pace of the command stream are all read on one
:class:`Timebase`. Without sim time it is the steady clock (``time.monotonic``), as it always was:
waits sleep for exactly what is left. With sim time it is the simulator's clock, whose rate is not
known in advance: waits look at it again every ``poll_s`` of wall time. (rclpy's
``Clock.sleep_until`` would wait for it too, but only node shutdown can end that wait, not a cancel.)

A simulator may stop its clock (paused, or gone). Then nothing goes stale and no timeout runs out,
in sim time that is the truth; :meth:`Timebase.standing` says the clock has not moved for
``stall_s`` of wall time, so that a cancel can end such a wait instead of leaving it forever.

:class:`StepPacer` paces a fixed-step simulation on such a clock (sim_robot's arm): a slower clock
gives a slower arm, a standing one a standing arm.
"""

from __future__ import annotations

import threading
import time
from typing import Callable


class WaitEnded(Exception):
    """A wait given up before its time: ``stop()`` said why (the caller's reason, one line)."""


class Timebase:
    """``now_s()`` on the steady clock (``sim=False``) or on ``now_ns`` (a node's clock in sim time).

    ``wall`` is the steady clock that paces polling and measures how long sim time has stood still.
    """

    def __init__(self, now_ns: Callable[[], int] | None = None, *, sim: bool = False, poll_s: float = 0.001,
                 stall_s: float = 1.0, wall: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if sim and now_ns is None:
            raise ValueError("a sim timebase needs the clock it follows")
        if not (poll_s > 0 and stall_s > 0):
            raise ValueError("poll_s and stall_s must be > 0")
        self.sim = bool(sim)
        self._now_ns = now_ns
        self.poll_s, self.stall_s = float(poll_s), float(stall_s)
        self._wall, self._sleep = wall, sleep
        self._lock = threading.Lock()
        self._seen: tuple[int, float] | None = None        # (last sim reading [ns], wall time it changed)

    @classmethod
    def steady(cls) -> "Timebase":
        return cls()

    def now_s(self) -> float:
        if not self.sim:
            return self._wall()
        ns = self._now_ns()
        with self._lock:
            if self._seen is None or self._seen[0] != ns:
                self._seen = (ns, self._wall())
        return ns * 1e-9

    def started(self) -> bool:
        """Whether there is a time to go by: always on the steady clock; in sim time, once /clock came
        (before it, a node's ROS clock reads 0)."""
        return not self.sim or self._now_ns() > 0

    def standing(self) -> bool:
        """Sim time has not moved for ``stall_s`` of wall time (never on the steady clock)."""
        if not self.sim:
            return False
        self.now_s()
        with self._lock:
            return self._wall() - self._seen[1] >= self.stall_s

    def wall_timeout(self, dt_s: float) -> float:
        """How long to block (wall seconds, e.g. a Condition.wait) before looking at this clock again,
        for something ``dt_s`` away on it."""
        dt_s = max(0.0, dt_s)
        return dt_s if not self.sim else min(dt_s, self.poll_s)

    def sleep_until(self, t_s: float, stop: Callable[[], str] | None = None) -> None:
        """Return once this clock reads ``t_s``. ``stop()`` is asked between looks: a non-empty reason
        ends the wait with :class:`WaitEnded`. (On the steady clock a short sleep is one look, as before.)"""
        while True:
            left = t_s - self.now_s()
            if left <= 0:
                return
            if stop is not None and (why := stop()):
                raise WaitEnded(why)
            self._sleep(min(self.wall_timeout(left), 0.05))

    def sleep(self, dt_s: float, stop: Callable[[], str] | None = None) -> None:
        self.sleep_until(self.now_s() + dt_s, stop)


class StepPacer:
    """How many steps of ``dt_s`` a fixed-step simulation owes when its clock reads ``now_s``.

    The steps follow the elapsed time of the clock, not the calls: a timer that fires late or early
    changes nothing. The first reading is the origin. A backlog of more than ``max_steps`` (a
    stalled process, a clock jumping ahead) is dropped instead of raced through; a clock that goes
    back (a replay looping, a simulator reset) starts a new origin where it now is.
    """

    def __init__(self, dt_s: float, max_steps: int = 50):
        if not (dt_s > 0 and max_steps >= 1):
            raise ValueError("dt_s must be > 0 and max_steps >= 1")
        self.dt_s, self.max_steps = float(dt_s), int(max_steps)
        self.restart()

    def restart(self) -> None:
        """The next reading is a new origin (another clock from now on)."""
        self._t0: float | None = None
        self._last = 0.0
        self._steps = 0

    def due(self, now_s: float) -> int:
        """The steps to take now (0 or more); they are counted as taken."""
        if self._t0 is None or now_s < self._last:
            self._t0, self._last, self._steps = now_s, now_s, 0
            return 0
        self._last = now_s
        # (A thousandth of a step of slack: a timer firing on the step, in float seconds, must get it.)
        due = int((now_s - self._t0) / self.dt_s + 1e-3)
        n = due - self._steps
        if n > self.max_steps:                      # the backlog beyond max_steps is dropped
            self._steps = due - self.max_steps
            n = self.max_steps
        self._steps += n
        return n
