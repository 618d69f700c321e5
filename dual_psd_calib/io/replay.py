"""Replaying a bag with its original timing: which message goes out when.

Plain Python (no ROS): :func:`replay` walks a bag's records in time order
and hands each to ``publish(topic, data)`` at ``start + (t - t0) / rate`` on a
monotonic clock, optionally looping. The ``bag_replay`` node gives it rclpy
publishers; tests give it a list and a fake clock.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from .bagfile import BagTopic, open_bag

__all__ = ["ReplayConfig", "ReplayStats", "replay", "replay_bag", "topics_to_replay"]

_NS = 1_000_000_000
# Sleep in slices of at most this, so a stop request is seen promptly.
_SLICE_S = 0.05


@dataclass(frozen=True)
class ReplayConfig:
    """How to replay: ``rate`` x real time, ``loop`` until stopped, only ``topics`` (empty: all)."""

    rate: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] = ()

    def __post_init__(self):
        if not (isinstance(self.rate, (int, float)) and math.isfinite(self.rate) and self.rate > 0):
            raise InputError(f"replay rate must be a positive number, got {self.rate!r}")


@dataclass
class ReplayStats:
    """What a replay did; ``max_lag_s``: the latest a message went out after its due time."""

    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    bag_span_s: float = 0.0          # bag time covered (one pass)
    wall_s: float = 0.0
    max_lag_s: float = 0.0
    stopped: bool = False

    @property
    def speed(self) -> float:
        """Bag seconds replayed per wall second (= rate when it keeps up)."""
        return self.bag_span_s * max(self.loops, 1) / self.wall_s if self.wall_s > 0 else 0.0


def topics_to_replay(topics: Sequence[BagTopic], wanted: Sequence[str]) -> list[BagTopic]:
    """The bag's topics that ``wanted`` names (all when empty); an unknown name is an InputError."""
    if not wanted:
        return list(topics)
    names = {t.name for t in topics}
    missing = [w for w in wanted if w not in names]
    if missing:
        raise InputError(f"topics {', '.join(missing)} not in the bag (it has {', '.join(sorted(names)) or 'none'})")
    return [t for t in topics if t.name in wanted]


def replay(
    passes: Callable[[], Iterable[tuple[str, int, bytes]]],
    publish: Callable[[str, bytes], None],
    config: ReplayConfig = ReplayConfig(),
    *,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    on_time: Callable[[int], None] | None = None,
) -> ReplayStats:
    """Publish the records of ``passes()`` (``(topic, time_ns, data)``, time ordered) with their timing.

    ``on_time(t_ns)`` is told the bag time of each record just before it goes out (for /clock).

    ``passes`` is called once per pass (loop: again and again until ``stop``).
    The first record of every pass goes out at once; record k at
    ``(t_k - t_0) / rate`` after it. A late message (a slow subscriber, a
    loaded machine) goes out as soon as possible, and the schedule does not
    slip: the next ones keep their due times.
    """
    stop = stop or threading.Event()
    stats = ReplayStats()
    start_wall = clock()
    while not stop.is_set():
        t0 = None
        pass_start = clock()
        n_pass = 0
        last_t = None
        for topic, t_ns, data in passes():
            if t0 is None:
                t0 = t_ns
            due = pass_start + (t_ns - t0) / _NS / config.rate
            while True:
                now = clock()
                if now >= due or stop.is_set():
                    break
                sleep(min(due - now, _SLICE_S))
            if stop.is_set():
                stats.stopped = True
                break
            stats.max_lag_s = max(stats.max_lag_s, clock() - due)
            if on_time is not None:
                on_time(t_ns)                   # the bag's time, before what was recorded at it
            publish(topic, data)
            stats.messages += 1
            stats.per_topic[topic] = stats.per_topic.get(topic, 0) + 1
            n_pass += 1
            last_t = t_ns
        if stats.stopped:
            break
        stats.loops += 1
        if t0 is not None:
            stats.bag_span_s = (last_t - t0) / _NS
        if not config.loop or n_pass == 0:
            break
    stats.wall_s = clock() - start_wall
    return stats


def replay_bag(path: str | Path, publish: Callable[[str, bytes], None], config: ReplayConfig = ReplayConfig(),
               *, stop: threading.Event | None = None, on_time: Callable[[int], None] | None = None) -> ReplayStats:
    """Replay the bag at ``path`` (see :func:`replay`); raises BagError for a bad bag."""
    wanted = list(config.topics)

    def one_pass():
        with open_bag(path) as bag:
            names = [t.name for t in topics_to_replay(bag.topics, wanted)]
            for topic, t_ns, data in bag.messages(names):
                yield topic.name, t_ns, data

    return replay(one_pass, publish, config, stop=stop, on_time=on_time)
