"""The sensor model of the device's quadrant position-sensitive detectors (PSDs).

In the PSD's own in-plane frame (x, y) with the origin at the centre of the
active area, SI units (metres): :class:`QuadrantPSD`, a segmented
four-quadrant cell lit by a Gaussian spot of 1/e^2 intensity radius w.
Quadrants follow the ``$PSQ`` frame of the contract: A (+x,+y), B (-x,+y),
C (-x,-y), D (+x,-y).  With no gap X = erf(sqrt(2)*x0/w), hence
x0 = (w/sqrt(2))*erfinv(X); with a dead strip of width g between the
quadrants the exact model is inverted numerically.

Everything is plain numpy/scipy (no ROS) and vectorised over arrays of spots.
Invalid *configuration* raises :class:`~dual_psd_calib.errors.InputError`;
invalid *measurements* (a spot off the sensor, a non-finite value, no light)
give NaN, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from scipy.optimize import brentq
from scipy.special import erf, erfc, erfcinv, log_ndtr

from ..errors import InputError
from .checks import non_negative, positive, real

__all__ = ["QuadrantPSD", "spot_array", "spot_noise"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------

def _check_rng(rng) -> None:
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise InputError(
            f"rng must be a numpy.random.Generator or None, got {type(rng).__name__}")


def spot_array(spot_xy_m) -> np.ndarray:
    """Spot array of shape (..., 2) as float."""
    try:
        s = np.asarray(spot_xy_m, dtype=float)
    except (TypeError, ValueError):
        raise InputError("spot positions must be numeric, shape (..., 2)") from None
    if s.ndim == 0 or s.shape[-1] != 2:
        raise InputError(f"spot positions must have shape (..., 2), got {s.shape}")
    return s


def _out(a: np.ndarray):
    """Return a 0-d result as a numpy scalar, anything else unchanged."""
    return a[()] if a.ndim == 0 else a


def spot_noise(rng: Optional[np.random.Generator], shape, std_m: float) -> np.ndarray:
    """Zero-mean Gaussian noise of standard deviation ``std_m`` and ``shape``.

    Returns zeros when ``rng`` is None or ``std_m`` is 0, so callers can add
    the result unconditionally.
    """
    std = non_negative("noise std", std_m)
    _check_rng(rng)
    if rng is None or std == 0.0:
        return np.zeros(shape)
    return rng.normal(0.0, std, size=shape)


# --------------------------------------------------------------------------
# segmented (quadrant) PSD
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class QuadrantPSD:
    """Four-quadrant cell lit by a circular Gaussian spot.

    Parameters (SI):

    * ``spot_radius_m`` -- w, the 1/e^2 intensity radius of the spot; the
      intensity is ``exp(-2 r^2 / w^2)``, i.e. each axis is a normal law of
      standard deviation w/2.
    * ``gap_m`` -- width g of the dead strips between quadrants (both axes).
    * ``gains`` -- relative responsivities of quadrants A, B, C, D.
    * ``half_width_m`` -- half side of the square active area: positions
      whose centre falls outside it are reported as NaN.
    * ``current_noise_rel`` -- standard deviation of the additive Gaussian
      noise on each quadrant current, as a fraction of the total current
      (used by :meth:`measure` only).

    Model: the cell's finite outer edge is *ignored* -- each quadrant extends
    to infinity beyond the gap.  This is exact in the limit and accurate while
    the spot stays inside: the light lost past an edge a distance d from the
    spot centre is 0.5*erfc(sqrt(2)*d/w) of the total, 1.3e-3 at d = 1.5 w and
    3e-5 at d = 2 w.  It keeps the response monotonic and the axes separable
    (X depends on x0 only, Y on y0 only), which makes the inverse unique.
    """

    spot_radius_m: float = 1.0e-3
    gap_m: float = 0.0
    gains: Tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    half_width_m: float = 5.0e-3
    current_noise_rel: float = 0.0

    def __post_init__(self) -> None:
        w = positive("quadrant spot_radius_m", self.spot_radius_m)
        g = non_negative("quadrant gap_m", self.gap_m)
        hw = positive("quadrant half_width_m", self.half_width_m)
        if g >= 2.0 * hw:
            raise InputError(
                f"quadrant gap_m ({g!r}) must be smaller than the active width ({2.0 * hw!r})")
        try:
            gains = tuple(self.gains)
        except TypeError:
            raise InputError(f"quadrant gains must be 4 numbers, got {self.gains!r}") from None
        if len(gains) != 4:
            raise InputError(f"quadrant gains must be 4 numbers (A, B, C, D), got {len(gains)}")
        gains = tuple(positive(f"quadrant gain {n}", v) for n, v in zip("ABCD", gains))
        noise = non_negative("quadrant current_noise_rel", self.current_noise_rel)
        object.__setattr__(self, "spot_radius_m", w)
        object.__setattr__(self, "gap_m", g)
        object.__setattr__(self, "half_width_m", hw)
        object.__setattr__(self, "gains", gains)
        object.__setattr__(self, "current_noise_rel", noise)

    # -- forward model ---------------------------------------------------

    @property
    def _sigma(self) -> float:
        return 0.5 * self.spot_radius_m

    def _halves(self, c):
        """P(coordinate > g/2) and P(coordinate < -g/2) for spot centre c."""
        k = math.sqrt(2.0) / self.spot_radius_m
        a = 0.5 * self.gap_m
        return 0.5 * erfc(k * (a - c)), 0.5 * erfc(k * (a + c))

    def currents(self, x0, y0, power=1.0):
        """Photocurrents (A, B, C, D) of a spot of total ``power`` centred at (x0, y0).

        Exact for a Gaussian spot on quadrants separated by the gap (outer
        edge ignored, see the class docstring).  Broadcasts over arrays;
        non-finite input gives NaN currents.
        """
        x0 = np.asarray(x0, dtype=float)
        y0 = np.asarray(y0, dtype=float)
        p = np.asarray(power, dtype=float)
        if np.any(p < 0.0):
            raise InputError("spot power must be >= 0")
        xp, xm = self._halves(x0)
        yp, ym = self._halves(y0)
        ga, gb, gc, gd = self.gains
        a = ga * p * xp * yp
        b = gb * p * xm * yp
        c = gc * p * xm * ym
        d = gd * p * xp * ym
        return _out(a), _out(b), _out(c), _out(d)

    def ratio_model(self, x0):
        """Normalised difference X of one axis as a function of the spot offset.

        X = (P+ - P-)/(P+ + P-) with P+- the fractions of the spot beyond
        +-g/2; equals erf(sqrt(2)*x0/w) with no gap.  The same function gives
        Y from y0.
        """
        x0 = np.asarray(x0, dtype=float)
        if self.gap_m == 0.0:
            return _out(erf(math.sqrt(2.0) * x0 / self.spot_radius_m))
        hp, hm = self._halves(x0)
        return _out((hp - hm) / (hp + hm))

    @property
    def slope_per_m(self) -> float:
        """Small-signal slope dX/dx0 at x0 = 0 (1/m).

        2*sqrt(2)/(sqrt(pi)*w) with no gap; with a gap the spot fraction
        P = 0.5*erfc(g/(sqrt(2)*w)) in each half and the edge density
        q = sqrt(2/pi)/w*exp(-g^2/(2 w^2)) give q/P.
        """
        w, g = self.spot_radius_m, self.gap_m
        q = math.sqrt(2.0 / math.pi) / w * math.exp(-0.5 * (g / w) ** 2)
        p = 0.5 * math.erfc(g / (math.sqrt(2.0) * w))
        return q / p

    # -- inverse model ---------------------------------------------------

    def _corrected(self, a, b, c, d):
        arrs = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, b, c, d)))
        ga, gb, gc, gd = self.gains
        a, b, c, d = (arr / g for arr, g in zip(arrs, (ga, gb, gc, gd)))
        with np.errstate(invalid="ignore", over="ignore"):
            total = a + b + c + d
            ok = np.isfinite(a) & np.isfinite(b) & np.isfinite(c) & np.isfinite(d)
            ok &= np.isfinite(total) & (total > 0.0)
        return a, b, c, d, total, ok

    def ratios(self, a, b, c, d):
        """Gain-corrected normalised differences (X, Y).

        Each current is divided by its gain first, then
        X = ((A+D) - (B+C))/S and Y = ((A+B) - (C+D))/S with S the corrected
        sum.  A non-finite current or S <= 0 gives NaN.
        """
        a, b, c, d, total, ok = self._corrected(a, b, c, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            x = np.where(ok, ((a + d) - (b + c)) / total, np.nan)
            y = np.where(ok, ((a + b) - (c + d)) / total, np.nan)
        return _out(x), _out(y)

    def position(self, a, b, c, d, method: str = "auto"):
        """Spot centre (x0, y0) in metres from the four photocurrents.

        ``method``: ``"closed"`` (no gap only) uses x0 = (w/sqrt(2))*erfinv(X),
        evaluated as erfcinv of the smaller half so it stays accurate as
        |X| -> 1; ``"numeric"`` inverts the exact model by bracketed Newton
        iteration on log(P+/P-) to better than 1e-12 m; ``"auto"`` picks the
        closed form when the gap is 0.  The spot (both coordinates) is NaN if
        a current is non-finite, the corrected sum is <= 0, one half of an
        axis receives no light (|X| >= 1), or the centre lies outside the
        active area.
        """
        if method not in ("auto", "closed", "numeric"):
            raise InputError(f"method must be 'auto', 'closed' or 'numeric', got {method!r}")
        if method == "closed" and self.gap_m != 0.0:
            raise InputError("the closed-form quadrant inverse needs gap_m = 0")
        closed = method == "closed" or (method == "auto" and self.gap_m == 0.0)
        a, b, c, d, total, ok = self._corrected(a, b, c, d)
        x0 = self._axis(a + d, b + c, ok, closed)
        y0 = self._axis(a + b, c + d, ok, closed)
        with np.errstate(invalid="ignore"):
            good = np.isfinite(x0) & np.isfinite(y0)
            good &= (np.abs(x0) <= self.half_width_m) & (np.abs(y0) <= self.half_width_m)
        x0 = np.where(good, x0, np.nan)
        y0 = np.where(good, y0, np.nan)
        return _out(x0), _out(y0)

    def _axis(self, pos, neg, ok, closed: bool) -> np.ndarray:
        """Offset along one axis from the light on its + and - halves."""
        with np.errstate(invalid="ignore"):
            ok = ok & (pos > 0.0) & (neg > 0.0)
        out = np.full(np.shape(pos), np.nan)
        if not ok.any():
            return out
        p, n = pos[ok], neg[ok]
        if closed:
            k = self.spot_radius_m / math.sqrt(2.0)
            s = p + n
            # X >= 0: 1 - X = 2n/s exactly; X < 0: 1 + X = 2p/s.
            out[ok] = np.where(p >= n, k * erfcinv(2.0 * n / s), -k * erfcinv(2.0 * p / s))
        else:
            out[ok] = self._invert_log_ratio(np.log(p) - np.log(n))
        return out

    def _h(self, x):
        """log(P+/P-) of the exact model for offsets x (odd, increasing)."""
        s, a = self._sigma, 0.5 * self.gap_m
        return log_ndtr((x - a) / s) - log_ndtr((-x - a) / s)

    def _dh(self, x):
        s, a = self._sigma, 0.5 * self.gap_m
        z1, z2 = (x - a) / s, (-x - a) / s
        m1 = np.exp(-0.5 * z1 * z1 - _LOG_SQRT_2PI - log_ndtr(z1))
        m2 = np.exp(-0.5 * z2 * z2 - _LOG_SQRT_2PI - log_ndtr(z2))
        return (m1 + m2) / s

    def _invert_log_ratio(self, t, xtol: float = 1e-13, max_iter: int = 100) -> np.ndarray:
        """Solve h(x) = t, vectorised: bracketed Newton with bisection fallback.

        h is odd and, for x >= 0, increasing and convex, so Newton started at
        the lower bracket end converges monotonically from above; the bracket
        only guards against a step that would leave it.
        """
        t = np.asarray(t, dtype=float)
        sign = np.where(t < 0.0, -1.0, 1.0)
        ta = np.abs(t)
        lo = np.zeros_like(ta)
        hi = np.full_like(ta, self.spot_radius_m)
        for _ in range(200):        # grow the upper end until h(hi) >= t
            low = self._h(hi) < ta
            if not low.any():
                break
            lo = np.where(low, hi, lo)
            hi = np.where(low, 2.0 * hi, hi)
        x = lo.copy()
        for _ in range(max_iter):
            f = self._h(x) - ta
            lo = np.where(f < 0.0, x, lo)
            hi = np.where(f > 0.0, x, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                xn = x - f / self._dh(x)
            bad = ~np.isfinite(xn) | (xn < lo) | (xn > hi)
            xn = np.where(bad, 0.5 * (lo + hi), xn)
            step = np.abs(xn - x)
            x = xn
            if np.all((step <= xtol + 4.0 * np.finfo(float).eps * np.abs(x)) | (f == 0.0)):
                break
        return sign * x

    # -- characterisation ------------------------------------------------

    def linear_range_m(self, tol: float = 0.01) -> float:
        """Largest |x0| over which the linear reading is within ``tol``.

        The linear approximation is X ~ k*x0 with k the small-signal slope
        (:attr:`slope_per_m`, 2*sqrt(2)/(sqrt(pi)*w) with no gap); the error
        is that of the linear position estimate X/k relative to x0,
        |1 - X(x0)/(k*x0)|.  The first |x0| where it reaches ``tol`` is
        returned (solved with brentq, not tabulated).  With no gap this is
        0.123 w for 1 % and 0.280 w for 5 %.  The active area does not limit
        the value.
        """
        tol = real("linear-range tolerance", tol)
        if not 0.0 < tol < 1.0:
            raise InputError(f"linear-range tolerance must be in (0, 1), got {tol!r}")
        w, k = self.spot_radius_m, self.slope_per_m

        def err(x):
            return np.abs(1.0 - np.asarray(self.ratio_model(x)) / (k * x)) - tol

        grid = w * np.geomspace(1e-4, 1e4, 4001)
        e = err(grid)
        if e[0] >= 0.0:
            raise InputError(f"linear-range tolerance {tol!r} is below the model resolution")
        above = np.flatnonzero(e >= 0.0)
        if above.size == 0:
            raise InputError(f"linear-range tolerance {tol!r} is never reached")
        i = int(above[0])
        return float(brentq(lambda x: float(err(x)), grid[i - 1], grid[i],
                            xtol=1e-15 * w, rtol=1e-13))

    # -- simulation ------------------------------------------------------

    def measure(self, spot_xy_m, rng: Optional[np.random.Generator] = None,
                power: float = 1.0) -> np.ndarray:
        """Simulated reading (..., 2) in metres: currents, noise, inverse.

        Gaussian noise of ``current_noise_rel`` times the total current is
        added to each quadrant when ``rng`` is given.  Spots whose true
        centre is off the active area or non-finite read NaN.
        """
        s = spot_array(spot_xy_m)
        _check_rng(rng)
        a, b, c, d = (np.asarray(v, dtype=float) for v in self.currents(s[..., 0], s[..., 1],
                                                                          power))
        cur = np.stack([a, b, c, d], axis=-1)
        with np.errstate(invalid="ignore"):
            total = cur.sum(axis=-1, keepdims=True)
        noise = spot_noise(rng, cur.shape, 1.0) * self.current_noise_rel * total
        cur = cur + noise
        x0, y0 = self.position(cur[..., 0], cur[..., 1], cur[..., 2], cur[..., 3])
        out = np.stack([np.asarray(x0), np.asarray(y0)], axis=-1)
        with np.errstate(invalid="ignore"):
            off = ~np.all(np.isfinite(s) & (np.abs(s) <= self.half_width_m), axis=-1)
        out[off] = np.nan
        return out
