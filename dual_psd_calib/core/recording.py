"""Recording aimed joint sets: when is the arm still, are the spots centred, which placement.

Plain Python + numpy (no ROS): the recorder node feeds these with the
arrival time of every message (its clock, in seconds) and asks them at the
moment a ``record`` request comes in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import DataError, InputError
from .checks import plain_name
from .refusals import Refusal

# Reading noise must not count as motion: the spread is taken over the
# averages of this many consecutive parts of the settle window (a raw
# peak-to-peak of 60 samples is ~4.6 sigma of the encoder noise).
STILL_BINS = 3
_MAX_SAMPLES = 200_000          # a bound on memory whatever the rates and windows
# A header.stamp within this much before the receiver's clock (or STAMP_AHEAD_S after it) shows that a
# stream is stamped on that clock.
STAMP_WINDOW_S = 2.0
STAMP_AHEAD_S = 0.05


class SampleClock:
    """When the samples of one stream were taken [s], from their header.stamp and arrival [ns].

    A stamp within [arrival - STAMP_WINDOW_S, arrival + STAMP_AHEAD_S] is on the receiver's clock: it is
    the sample time. Once a stream has shown so, an older stamp is the time too: samples that queued
    while the receiver stalled (a slow disk, a loaded machine) are as old as they are. Taken at their
    arrival they looked fresh: a recorder 3 s behind recorded the arm of 3 s ago as a joint set (a test),
    and likely so refused a pose twice at 15 um that the aim had within 2 um, judging the spots from
    before the aim's last correction. A stream that has not shown it
    (a driver stamping with another clock) and a zero stamp (not stamped) are timed by their arrival.
    The recorder times its monitors so, and reading a bag's still windows back does the same.
    ``lag_s``: arrival - stamp of the newest sample timed by its stamp (how far behind the receiver is).
    """

    def __init__(self) -> None:
        self.on_clock = False          # a stamp of this stream has been on the receiver's clock
        self.lag_s: float | None = None   # arrival - stamp of the newest sample timed by its stamp

    def __call__(self, stamp_ns: int, arrival_ns: int) -> float:
        now, t = arrival_ns * 1e-9, stamp_ns * 1e-9
        if stamp_ns and now - STAMP_WINDOW_S <= t <= now + STAMP_AHEAD_S:
            self.on_clock = True
        elif not (self.on_clock and 0 < t < now):
            return now
        self.lag_s = (arrival_ns - stamp_ns) * 1e-9
        return t


@dataclass(frozen=True)
class Verdict:
    """A yes/no with the reason when no; ``bool(verdict)`` is ``verdict.ok``."""

    ok: bool
    reason: str = ""
    code: Refusal | None = None        # why not, for callers that branch on it

    def __bool__(self) -> bool:
        return self.ok


def _short(value: float) -> str:
    """A number for a message: 0.1 resolution, but 3 significant digits when huge (not 300 digits of 1e302)."""
    return f"{value:.1f}" if abs(value) < 1e6 else f"{value:.3g}"


def _age(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 100 else f"{seconds:.0f} s"


# ------------------------------------------------------------------ stillness


class StillnessDetector:
    """Is the arm still over the last ``window_s``, and what did it read meanwhile.

    ``add(t, q, velocity=None)`` with t in seconds (any monotonic time base,
    the same as ``now``); ``still(now)`` is true when the samples cover the
    whole window, the newest is not older than ``max_age_s``, every joint's
    spread within the window (ending at the newest sample) is below ``tol_rad`` (the spread of the window's
    ``bins`` part-averages, so reading noise is not motion) and, when
    ``velocity_tol_rad_s`` > 0 and velocities are reported, every joint's RMS
    velocity over the window is below it. ``mean(now)`` is the average reading
    over the window: the joint set.
    """

    def __init__(self, window_s: float, tol_rad: float, *, max_age_s: float = 0.2,
                 velocity_tol_rad_s: float = 0.0, joint_names: Sequence[str] | None = None,
                 bins: int = STILL_BINS):
        if not (window_s > 0 and tol_rad > 0 and max_age_s > 0 and velocity_tol_rad_s >= 0 and bins >= 1):
            raise InputError("stillness: window, tolerance and max age must be positive")
        self.window_s = float(window_s)
        self.tol_rad = float(tol_rad)
        self.max_age_s = float(max_age_s)
        self.velocity_tol = float(velocity_tol_rad_s)
        self.joint_names = tuple(joint_names) if joint_names is not None else None
        self.bins = int(bins)
        self._t: deque[float] = deque()
        self._q: deque[np.ndarray] = deque()
        self._v: deque[np.ndarray | None] = deque()

    def reset(self) -> None:
        self._t.clear()
        self._q.clear()
        self._v.clear()

    def add(self, t: float, q: Sequence[float], velocity: Sequence[float] | None = None) -> None:
        q = np.asarray(q, dtype=float).reshape(-1)
        v = None if velocity is None or len(velocity) == 0 else np.asarray(velocity, dtype=float).reshape(-1)
        if v is not None and v.shape != q.shape:
            v = None
        if self._t and (t < self._t[-1] or q.shape != self._q[-1].shape):
            self.reset()        # the clock went back (sim time restarted) or another arm: start over
        self._t.append(float(t))
        self._q.append(q)
        self._v.append(v)
        # Keep one sample at or before the window start, so "full" can be told.
        edge = self._t[-1] - self.window_s
        while len(self._t) > 2 and (self._t[1] <= edge or len(self._t) > _MAX_SAMPLES):
            self._t.popleft()
            self._q.popleft()
            self._v.popleft()

    def _window(self, now: float) -> list[int]:
        # The window ends at the newest sample (not later than now): a reader that lags
        # behind its stream (a loaded machine) still sees a full window; max_age_s bounds the lag.
        end = min(now, self._t[-1]) if self._t else now
        start = end - self.window_s
        return [i for i, t in enumerate(self._t) if start <= t <= end]

    def _name(self, i: int) -> str:
        return self.joint_names[i] if self.joint_names and i < len(self.joint_names) else f"joint {i + 1}"

    def spread(self, now: float) -> np.ndarray | None:
        """Per joint: peak-to-peak of the window's part-averages (None: no samples)."""
        idx = self._window(now)
        if not idx:
            return None
        Q = np.array([self._q[i] for i in idx])
        parts = [p for p in np.array_split(Q, min(self.bins, len(Q))) if len(p)]
        means = np.array([p.mean(axis=0) for p in parts])
        return means.max(axis=0) - means.min(axis=0)

    def still(self, now: float) -> Verdict:
        if not self._t:
            return Verdict(False, "no joint_states yet", Refusal.NO_DATA)
        age = now - self._t[-1]
        if age > self.max_age_s:
            return Verdict(False, f"joint_states stale ({_age(age)} old)", Refusal.STALE)
        covered = min(now, self._t[-1]) - self._t[0]
        if covered < self.window_s - 1e-9:
            return Verdict(False, f"settle window not full ({covered:.2f} of {self.window_s:.2f} s of joint_states)",
                           Refusal.WINDOW)
        idx = self._window(now)
        if len(idx) < 2:
            return Verdict(False, f"too few joint_states in the {self.window_s:.2f} s settle window ({len(idx)})",
                           Refusal.WINDOW)
        Q = np.array([self._q[i] for i in idx])
        if not np.isfinite(Q).all():
            j = int(np.flatnonzero(~np.isfinite(Q).all(axis=0))[0])
            return Verdict(False, f"{self._name(j)} reading is not finite", Refusal.BAD_READING)
        spread = self.spread(now)
        j = int(np.argmax(spread / self.tol_rad))
        if spread[j] >= self.tol_rad:
            return Verdict(False, f"robot moving: {self._name(j)} moved {_short(spread[j] * 1e6)} urad within "
                                  f"{self.window_s:.2f} s (tolerance {self.tol_rad * 1e6:.1f} urad)", Refusal.MOVING)
        if self.velocity_tol > 0:
            V = [self._v[i] for i in idx if self._v[i] is not None]
            if V:
                rms = np.sqrt(np.mean(np.square(V), axis=0))
                j = int(np.argmax(rms))
                if not rms[j] < self.velocity_tol:
                    return Verdict(False, f"robot moving: {self._name(j)} velocity {rms[j]:.2g} rad/s "
                                          f"(tolerance {self.velocity_tol:.2g} rad/s)", Refusal.MOVING)
        return Verdict(True)

    def mean(self, now: float) -> np.ndarray:
        """Average reading over the window (raises DataError when the window is empty)."""
        idx = self._window(now)
        if not idx:
            raise DataError("no joint_states in the settle window")
        return np.mean([self._q[i] for i in idx], axis=0)


# ---------------------------------------------------------------------- spots


class SpotMonitor:
    """Are both spots centred: fresh, valid (not NaN) and, averaged over ``window_s``, within ``tol_m``.

    ``add(t, spot1, spot2)`` with spots as (x, y) in metres (NaN: no valid
    spot); ``add_one(i, t, spot)`` for PSD i (1 or 2) alone, as the two
    topics arrive separately. ``centred(now)`` gives the reason when not;
    ``mean(now)`` the average spots over the window (for the record).
    """

    def __init__(self, tol_m: float, max_age_s: float, window_s: float = 0.3):
        if not (tol_m > 0 and max_age_s > 0 and window_s > 0):
            raise InputError("spot monitor: tolerance, max age and window must be positive")
        self.tol_m = float(tol_m)
        self.max_age_s = float(max_age_s)
        self.window_s = float(window_s)
        self._s: tuple[deque, deque] = (deque(), deque())     # (t, x, y) per PSD

    def reset(self) -> None:
        for d in self._s:
            d.clear()

    def add(self, t: float, spot1: Sequence[float], spot2: Sequence[float]) -> None:
        self.add_one(1, t, spot1)
        self.add_one(2, t, spot2)

    def add_one(self, psd: int, t: float, spot: Sequence[float]) -> None:
        if psd not in (1, 2):
            raise ValueError(f"PSD index must be 1 or 2, got {psd}")
        d = self._s[psd - 1]
        x, y = float(spot[0]), float(spot[1])
        if d and t < d[-1][0]:
            d.clear()
        d.append((float(t), x, y))
        edge = t - max(self.window_s, self.max_age_s)
        while len(d) > 1 and (d[0][0] < edge or len(d) > _MAX_SAMPLES):
            d.popleft()

    def _window(self, psd: int, now: float) -> list[tuple[float, float, float]]:
        d = self._s[psd - 1]
        end = min(now, d[-1][0]) if d else now          # as StillnessDetector: ends at the newest sample
        w = [s for s in d if end - self.window_s <= s[0] <= end]
        return w or ([d[-1]] if d else [])

    def mean(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Average (x, y) of each spot over the window (NaN if there is no valid sample)."""
        out = []
        for psd in (1, 2):
            w = np.array([(x, y) for _, x, y in self._window(psd, now)], dtype=float).reshape(-1, 2)
            ok = np.isfinite(w).all(axis=1)
            out.append(w[ok].mean(axis=0) if ok.any() else np.full(2, np.nan))
        return out[0], out[1]

    def offsets(self, now: float) -> tuple[float, float]:
        """Distance of each averaged spot from its PSD centre [m] (NaN: none)."""
        m1, m2 = self.mean(now)
        return float(np.hypot(*m1)), float(np.hypot(*m2))

    def centred(self, now: float) -> Verdict:
        have = [bool(d) for d in self._s]
        if not any(have):
            return Verdict(False, "no spots yet", Refusal.NO_DATA)
        if not all(have):
            return Verdict(False, f"no PSD{have.index(False) + 1} spot yet", Refusal.NO_DATA)
        ages = [now - d[-1][0] for d in self._s]
        stale = [a > self.max_age_s for a in ages]
        if all(stale):
            return Verdict(False, f"spots stale ({_age(min(ages))} old)", Refusal.STALE)
        if any(stale):
            i = stale.index(True)
            return Verdict(False, f"PSD{i + 1} spot stale ({_age(ages[i])} old)", Refusal.STALE)
        reasons = []
        for psd in (1, 2):
            d = self._s[psd - 1]
            if not (math.isfinite(d[-1][1]) and math.isfinite(d[-1][2])):
                reasons.append(f"PSD{psd} spot invalid (NaN)")
            elif not all(math.isfinite(x) and math.isfinite(y) for _, x, y in self._window(psd, now)):
                reasons.append(f"PSD{psd} spot invalid (NaN) within the last {self.window_s:.2f} s")
        if reasons:
            return Verdict(False, "; ".join(reasons), Refusal.SPOT_INVALID)
        for psd, r, age in zip((1, 2), self.offsets(now), ages):
            if not r <= self.tol_m:
                # How old the window is: one ending well before now may predate the last small move (data late).
                reasons.append(f"PSD{psd} spot {_short(r * 1e6)} um off centre (tolerance {self.tol_m * 1e6:.1f} um; "
                               f"newest spot {age * 1e3:.0f} ms old)")
        return Verdict(not reasons, "; ".join(reasons), Refusal.OFF_CENTRE if reasons else None)


class PlacementLabels:
    """``<prefix>_1``, ``<prefix>_2``, ...: ``current``, and ``next()`` to start the following one."""

    def __init__(self, prefix: str = "placement"):
        # Labels name placements in bags, results and reports: a plain name, never a path.
        self.prefix = plain_name("the placement prefix", prefix)
        self.index = 1

    @property
    def current(self) -> str:
        return f"{self.prefix}_{self.index}"

    def next(self) -> str:
        self.index += 1
        return self.current
