"""Sensor noise measured from the raw streams recorded while the arm is still (plain numpy, no ROS).

The input is the samples of the settle windows: for each recorded joint set, the spots of each PSD
and the joint readings of the window over which the recorder averaged them (``io.streams`` cuts
them out of a bag). Only those windows count: the recorder checked that the arm was still there.

- **Spot noise**, per PSD and axis: the pooled 1-sigma about each window's mean, and the flat part
  of the spectrum: the median of the Welch periodogram (Hann, linearly detrended segments, pooled
  over every window) over the upper half of the band, as the sigma of white noise of that level.
  A drift or a vibration line inflates the first, not the second.
- **Joint reading noise**, per joint: the pooled 1-sigma about each window's mean; and the
  **resolution**: the quantum all readings are integer multiples of (a float gcd of the steps
  between distinct readings), or why it cannot be told.

The parameters for identification (IdentificationConfig ``sigma_psd_m``, ``sigma_q_rad``) are the
1-sigma of one *joint set*, what the fit weights (the offline campaign draws them once per set):

- ``sigma_psd_m``: how far, per axis, the window means of the spots sat from the centres (the aim
  offsets: the fit takes the beam through the centres), RMS over both PSDs;
- ``sigma_q_rad``: the noise of a window's mean reading, sigma / sqrt(samples per window), or the
  quantisation q / sqrt(12) when the readings are steadier than their quantum (averaging does not
  help then), RMS over the joints. A floor: a reading error that is constant over a window (a bias at
  each pose, repeatability) is not in still-window data and is not measured here.

The per-sample values (``sigma_psd_sample_m``, ``sigma_q_sample_rad``) are given too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import DataError

__all__ = ["FLOOR_NOTE", "AxisNoise", "JointNoise", "NoiseEstimate", "SpotNoise", "StillWindow", "estimate",
           "flat_sigma", "joint_noise", "quantum", "spot_noise"]

# Always among the notes: what still-window data cannot show (callers leave it out of error messages).
FLOOR_NOTE = ("errors constant over a settle window (a reading bias at each pose, repeatability) are not "
              "in still-window data: sigma_q_rad is a floor; the fit's chi-square test tells if they dominate")

# Welch segments: at most this long (a longer window gives several), at least MIN (fewer bins in the
# upper band than a quarter of that give no usable median).
SEGMENT = 64
MIN_SEGMENT = 16
# Distinct readings below this apart are one reading (float noise of a driver's unit conversion);
# a quantum is at least _MIN_QUANTUM.
_SAME_RAD = 1e-12
_MIN_QUANTUM = 1e-9
_MAX_INNER = 64                    # divisors of the smallest step inside a window tried
_MAX_OUTER = 20_000                # divisors of the smallest step between windows tried
_NEAR = 1e4                        # steps of up to this many quanta fix the quantum for the longer ones
# Distinct readings needed: a grid fitting continuous readings by chance is then out of the question
# (20 000 grids x 0.04^11 each: 8e-12).
_MIN_READINGS = 12
# A reading is a multiple of the quantum when within this fraction of it from one.
_ON_GRID = 0.02


@dataclass(frozen=True)
class StillWindow:
    """The raw samples of one settle window: spots (n, 2) [m] per PSD with times [s], readings (m, 6) [rad]."""

    label: str
    end_s: float
    spot_t_s: tuple[np.ndarray, np.ndarray]
    spot_xy_m: tuple[np.ndarray, np.ndarray]
    joint_t_s: np.ndarray
    q_rad: np.ndarray


@dataclass(frozen=True)
class AxisNoise:
    sigma: float | None                # pooled 1-sigma about each window's mean
    dof: int                           # its degrees of freedom: samples - windows
    flat_sigma: float | None           # white-noise sigma of the spectrum's flat part (None: too few samples)
    segments: int = 0                  # Welch segments pooled
    band_bins: int = 0                 # bins in the upper band whose median is taken
    segment_length: int = 0

    def to_dict(self, unit: str) -> dict:
        return {f"sigma_{unit}": self.sigma, "dof": self.dof, f"flat_sigma_{unit}": self.flat_sigma,
                "segments": self.segments, "band_bins": self.band_bins, "segment_length": self.segment_length}


@dataclass(frozen=True)
class SpotNoise:
    """One PSD's spot noise (per axis) and how far from the centre its window means were."""

    name: str
    x: AxisNoise
    y: AxisNoise
    samples: int
    windows: int
    rate_hz: float | None
    aim_offset_rms_m: float | None     # RMS over the windows of the mean spot's distance from the centre

    @property
    def sigma_m(self) -> float | None:
        """The per-axis sigma this PSD stands for: RMS of the axes' flat-spectrum sigmas (raw where none)."""
        v = [a.flat_sigma if a.flat_sigma is not None else a.sigma for a in (self.x, self.y)]
        return None if any(s is None for s in v) else float(math.sqrt((v[0] ** 2 + v[1] ** 2) / 2))

    @property
    def sigma_set_m(self) -> float | None:
        """Per axis, the error of one joint set: the aim offsets' RMS (2-D distance / sqrt(2))."""
        return None if self.aim_offset_rms_m is None else self.aim_offset_rms_m / math.sqrt(2.0)

    @property
    def density_m_per_rt_hz(self) -> float | None:
        """Noise density of the flat part (one-sided) [m/sqrt(Hz)]."""
        s = self.sigma_m
        return None if s is None or not self.rate_hz else s * math.sqrt(2.0 / self.rate_hz)

    def to_dict(self) -> dict:
        return {"samples": self.samples, "windows": self.windows, "rate_hz": self.rate_hz,
                "x": self.x.to_dict("m"), "y": self.y.to_dict("m"), "sigma_m": self.sigma_m,
                "sigma_set_m": self.sigma_set_m,
                "density_m_per_rt_hz": self.density_m_per_rt_hz, "aim_offset_rms_m": self.aim_offset_rms_m}


@dataclass(frozen=True)
class JointNoise:
    name: str
    sigma_rad: float | None            # pooled 1-sigma about each window's mean
    dof: int
    resolution_rad: float | None       # the quantum of the readings (None: cannot be told, see resolution_note)
    resolution_note: str
    samples: int
    windows: int
    rate_hz: float | None

    @property
    def sigma_used_rad(self) -> float | None:
        """The reading noise of one sample: the measured sigma, or the quantisation's q/sqrt(12) if larger
        (readings steadier than the quantum are still only known to within it)."""
        parts = [s for s in (self.sigma_rad, None if self.resolution_rad is None else
                             self.resolution_rad / math.sqrt(12.0)) if s is not None]
        return max(parts) if parts else None

    @property
    def sigma_set_rad(self) -> float | None:
        """The error of one joint set's reading, a window's mean: sigma / sqrt(samples per window), but not
        below q / sqrt(12) when the readings are steadier than their quantum (the mean of equal readings
        is as coarse as one)."""
        if self.sigma_rad is None or not self.windows or not self.samples:
            return None if self.resolution_rad is None else self.resolution_rad / math.sqrt(12.0)
        mean = self.sigma_rad / math.sqrt(self.samples / self.windows)
        if self.resolution_rad is not None and self.sigma_rad < self.resolution_rad / 2:
            mean = max(mean, self.resolution_rad / math.sqrt(12.0))
        return mean

    def to_dict(self) -> dict:
        return {"sigma_rad": self.sigma_rad, "dof": self.dof, "resolution_rad": self.resolution_rad,
                "resolution": self.resolution_note, "sigma_used_rad": self.sigma_used_rad,
                "sigma_set_rad": self.sigma_set_rad,
                "samples": self.samples, "windows": self.windows, "rate_hz": self.rate_hz}


@dataclass(frozen=True)
class NoiseEstimate:
    spots: tuple[SpotNoise, ...]
    joints: tuple[JointNoise, ...]
    windows: int                       # settle windows with any samples
    sigma_psd_m: float | None          # for IdentificationConfig, per joint set: RMS of the PSDs' sigma_set_m
    sigma_q_rad: float | None          # for IdentificationConfig, per joint set: RMS of the joints' sigma_set_rad
    notes: tuple[str, ...] = ()
    sigma_psd_sample_m: float | None = None     # per sample: RMS over the PSD axes of the flat-spectrum sigma
    sigma_q_sample_rad: float | None = None     # per sample: RMS over the joints of sigma_used_rad

    @property
    def missing(self) -> list[str]:
        """The identification parameters this estimate cannot give."""
        return [n for n, v in (("sigma_psd_m", self.sigma_psd_m), ("sigma_q_rad", self.sigma_q_rad)) if v is None]

    def to_dict(self) -> dict:
        return {"sigma_psd_m": self.sigma_psd_m, "sigma_q_rad": self.sigma_q_rad,
                "sigma_psd_sample_m": self.sigma_psd_sample_m, "sigma_q_sample_rad": self.sigma_q_sample_rad,
                "windows": self.windows,
                "psds": {s.name: s.to_dict() for s in self.spots},
                "joints": {j.name: j.to_dict() for j in self.joints}, "notes": list(self.notes)}


# ------------------------------------------------------------------ pieces


def _pooled(groups: Sequence[np.ndarray]) -> tuple[float | None, int]:
    """Pooled sigma about each group's own mean, and its degrees of freedom (groups of >= 2 finite values)."""
    ss, dof = 0.0, 0
    for g in groups:
        g = g[np.isfinite(g)]
        if g.size >= 2:
            ss += float(np.sum((g - g.mean()) ** 2))
            dof += g.size - 1
    return (math.sqrt(ss / dof), dof) if dof else (None, 0)


def _rate(times: Sequence[np.ndarray]) -> float | None:
    """Median sample rate [Hz] from the steps between consecutive sample times."""
    steps = np.concatenate([np.diff(t) for t in times if len(t) >= 2] or [np.zeros(0)])
    steps = steps[steps > 0]
    return float(1.0 / np.median(steps)) if steps.size else None


def _segment_response(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Hann window, the linear-detrend projector and, per rFFT bin, E|X_k|^2 for unit-variance white
    noise after both: the periodogram divided by it estimates the variance without bias in every bin."""
    w = np.hanning(n + 2)[1:-1]                       # no zero end points: every sample counts
    t = np.arange(n, dtype=float)
    A = np.column_stack([np.ones(n), t - t.mean()])
    detrend = np.eye(n) - A @ np.linalg.pinv(A)       # residual of the straight-line fit (symmetric)
    M = np.fft.rfft(w[:, None] * detrend, axis=0)     # bin k of a segment x is M[k] @ x
    return w, detrend, np.sum(np.abs(M) ** 2, axis=1)


def _chi2_median_ratio(nu: float) -> float:
    """Median of chi^2_nu / nu (Wilson-Hilferty; better than 0.1 % for nu >= 4)."""
    return (1.0 - 2.0 / (9.0 * nu)) ** 3


def flat_sigma(series: Sequence[np.ndarray], segment: int = SEGMENT) -> tuple[float | None, int, int, int]:
    """The white-noise sigma of the flat (upper-band) part of the spectrum of ``series`` (1-D arrays, one
    per still window, uniformly sampled), and (segments, band bins, segment length).

    Each window is cut into non-overlapping segments (linearly detrended, Hann; the length a typical
    window allows, up to ``segment``); the periodograms of all
    segments are averaged, normalised bin by bin to the variance of white noise, and the median over
    the bins from a quarter of the sample rate to below Nyquist is taken, corrected for the median of
    a chi-square (each bin is the mean of 2 x segments chi-square-1 terms).
    """
    lengths = [len(s) for s in series if len(s)]
    if not lengths:
        return None, 0, 0, 0
    # As long as a typical window allows (all of a short one is used), even, at most ``segment``.
    n = min(segment, int(np.median(lengths)))
    n -= n % 2
    if n < MIN_SEGMENT:
        return None, 0, 0, n
    segs = [np.asarray(s, dtype=float)[:len(s) // n * n].reshape(-1, n) for s in series if len(s) >= n]
    S = np.vstack(segs) if segs else np.zeros((0, n))
    S = S[np.isfinite(S).all(axis=1)]
    if not len(S):
        return None, 0, 0, n
    w, detrend, response = _segment_response(n)
    power = np.abs(np.fft.rfft(w * (S @ detrend), axis=1)) ** 2
    band = np.arange(n // 4, n // 2)                  # [fs/4, fs/2): no Nyquist bin (a real chi^2_1)
    level = power[:, band].mean(axis=0) / response[band]
    med = float(np.median(level)) / _chi2_median_ratio(2.0 * len(S))
    return math.sqrt(med), len(S), band.size, n


def _distinct(x: np.ndarray) -> np.ndarray:
    """The distinct finite readings of ``x``, readings closer than float noise merged."""
    v = np.unique(x[np.isfinite(x)])
    return v[np.concatenate([[True], np.diff(v) > _SAME_RAD])] if v.size else v


def _refined(steps: np.ndarray, g: float) -> float | None:
    """``g`` least-squares refined through ``steps`` if every step is a multiple of it, else None."""
    n = np.round(steps / g)
    if np.any(n == 0) or np.abs(steps / g - n).max() > _ON_GRID:
        return None
    return float(np.sum(n * steps) / np.sum(n * n))


def _on_grid(values: np.ndarray, d0: float, kmax: int) -> float | None:
    """The largest d0 / k (k = 1 .. kmax) that every step between the sorted ``values`` is a multiple of,
    least-squares refined; or None.

    A step of many quanta needs the quantum to better than 1/(its multiple): the candidate is first
    tried and refined on the steps of up to _NEAR quanta, then on all.
    """
    steps = np.diff(values)
    for k0 in range(1, kmax + 1, 256):
        g = d0 / np.arange(k0, min(k0 + 256, kmax + 1))
        r = steps[:, None] / g[None, :]
        close = r <= np.maximum(_NEAR, 1.001 * r.min(axis=0))        # never none: the smallest step is in
        off = np.where(close, np.abs(r - np.round(r)), 0.0)
        for i in np.flatnonzero(off.max(axis=0) <= _ON_GRID):
            near = steps[close[:, i]]
            g1 = _refined(near, float(g[i]))
            g2 = None if g1 is None else _refined(steps, g1)
            if g2 is not None:
                return g2
    return None


def quantum(windows: Sequence[np.ndarray]) -> tuple[float | None, str]:
    """The quantum every reading of ``windows`` (1-D arrays, one joint) is an integer multiple of, or
    None and why not.

    When the noise reaches the quantum, the readings inside a window step by small multiples of it:
    the largest divisor (up to 1/_MAX_INNER) of the smallest such step that puts every reading on one
    grid. When the readings are steadier (one value per window), the steps between the windows are
    large multiples and more divisors are tried. Either way it takes _MIN_READINGS distinct readings.
    """
    values = [_distinct(np.asarray(w, float)) for w in windows]
    values = [v for v in values if v.size]
    if not values:
        return None, "no readings"
    inner = np.concatenate([np.diff(v) for v in values if v.size >= 2] or [np.zeros(0)])
    every = _distinct(np.concatenate(values))
    if every.size < _MIN_READINGS:
        return None, f"cannot be told: only {every.size} distinct reading(s) (needs {_MIN_READINGS})"
    if inner.size:
        g = _on_grid(every, float(inner.min()), _MAX_INNER)
        where = "the steps between readings within the windows"
        smallest = float(inner.min())
    else:
        smallest = float(np.diff(every).min())
        g = _on_grid(every, smallest, _MAX_OUTER)
        where = "the steps between the windows' readings (steadier than the quantum within each)"
    if g is not None and g >= _MIN_QUANTUM:
        return g, f"from {where}"
    return None, f"cannot be told: the readings look continuous (smallest step {smallest:.3g} rad)"


# ------------------------------------------------------------------ the estimate


def spot_noise(name: str, times: Sequence[np.ndarray], xy: Sequence[np.ndarray]) -> SpotNoise:
    """One PSD's noise from its still windows: ``times[w]`` (n,) [s] and ``xy[w]`` (n, 2) [m]; NaN samples
    (no valid spot) are left out."""
    axes = []
    kept = [np.asarray(a, float).reshape(-1, 2) for a in xy]
    valid = [a[np.isfinite(a).all(axis=1)] for a in kept]
    for axis in (0, 1):
        sigma, dof = _pooled([a[:, axis] for a in valid])
        # The spectrum wants uniform sampling: runs without a NaN, each on its own.
        flat, segs, bins, n = flat_sigma([r for a in kept for r in _finite_runs(a[:, axis])])
        axes.append(AxisNoise(sigma, dof, flat, segs, bins, n))
    means = [a.mean(axis=0) for a in valid if len(a)]
    aim = float(np.sqrt(np.mean([m @ m for m in means]))) if means else None
    return SpotNoise(name, axes[0], axes[1], int(sum(len(a) for a in valid)), sum(1 for a in valid if len(a)),
                     _rate([np.asarray(t, float) for t in times]), aim)


def _finite_runs(x: np.ndarray) -> list[np.ndarray]:
    ok = np.isfinite(x)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    return [x[a:b] for a, b in zip(edges[::2], edges[1::2])]


def joint_noise(names: Sequence[str], times: Sequence[np.ndarray], q: Sequence[np.ndarray]) -> tuple[JointNoise, ...]:
    """Each joint's reading noise and resolution from its still windows: ``q[w]`` (m, len(names)) [rad]."""
    q = [np.asarray(a, float).reshape(-1, len(names)) for a in q]
    rate = _rate([np.asarray(t, float) for t in times])
    out = []
    for j, name in enumerate(names):
        col = [a[:, j] for a in q if len(a)]
        sigma, dof = _pooled(col)
        res, note = quantum(col)
        out.append(JointNoise(name, sigma, dof, res, note, int(sum(np.isfinite(c).sum() for c in col)),
                              len(col), rate))
    return tuple(out)


def _rms(values: Sequence[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(math.sqrt(sum(x * x for x in v) / len(v))) if v and len(v) == len(values) else None


def estimate(windows: Sequence[StillWindow], joint_names: Sequence[str]) -> NoiseEstimate:
    """The noise of the spots and joint readings in ``windows``; DataError when none has any sample."""
    used = [w for w in windows if len(w.q_rad) or len(w.spot_xy_m[0]) or len(w.spot_xy_m[1])]
    if not used:
        raise DataError(f"no raw samples in the settle windows of the {len(windows)} joint sets")
    notes: list[str] = []
    spots = []
    for k in (0, 1):
        if any(len(w.spot_xy_m[k]) for w in used):
            spots.append(spot_noise(f"psd{k + 1}", [w.spot_t_s[k] for w in used], [w.spot_xy_m[k] for w in used]))
        else:
            notes.append(f"no PSD{k + 1} spots in the settle windows")
    joints: tuple[JointNoise, ...] = ()
    if any(len(w.q_rad) for w in used):
        joints = joint_noise(joint_names, [w.joint_t_s for w in used], [w.q_rad for w in used])
    else:
        notes.append("no joint_states in the settle windows")
    axes = [(s, a, ax) for s in spots for ax, a in (("x", s.x), ("y", s.y))]
    for s, a, ax in axes:
        if a.flat_sigma is None:
            notes.append(f"{s.name} {ax}: too few samples per window for a spectrum; its raw sigma is used")
        elif a.sigma is not None and a.sigma > 1.5 * a.flat_sigma:
            notes.append(f"{s.name} {ax}: raw sigma {a.sigma * 1e6:.3g} um is {a.sigma / a.flat_sigma:.1f} x the "
                         "flat spectrum's: drift or vibration in the spots (the flat part is used)")
    for j in joints:
        if j.sigma_used_rad is None:
            notes.append(f"{j.name}: no reading noise measurable ({j.resolution_note})")
    sample_psd = _rms([s.sigma_m for s in spots]) if len(spots) == 2 else None
    sample_q = _rms([j.sigma_used_rad for j in joints]) if joints else None
    sig_psd = _rms([s.sigma_set_m for s in spots]) if len(spots) == 2 else None
    sig_q = _rms([j.sigma_set_rad for j in joints]) if joints else None
    used_q = [j.sigma_used_rad for j in joints if j.sigma_used_rad]
    if used_q and max(used_q) > 2 * min(used_q):
        notes.append("the joints' reading noise differs by more than 2x; identification takes one sigma for "
                     "all joints (their RMS)")
    notes.append(FLOOR_NOTE)
    return NoiseEstimate(tuple(spots), joints, len(used), sig_psd, sig_q, tuple(notes), sample_psd, sample_q)
