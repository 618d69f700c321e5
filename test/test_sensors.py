"""Tests of the PSD sensor models (dual_psd_calib.core.sensors)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.special import erf, erfinv

from dual_psd_calib.core.sensors import QuadrantPSD, spot_noise
from dual_psd_calib.errors import InputError

W = 1.0e-3                       # spot 1/e^2 radius used throughout
UNEQUAL = (1.0, 0.93, 1.07, 0.98)


def grid_spots(extent, n=33):
    """Grid of spot centres covering [-extent, extent]^2, flattened."""
    v = np.linspace(-extent, extent, n)
    x, y = np.meshgrid(v, v)
    return x.ravel(), y.ravel()


# ----------------------------------------------------------------- quadrant

def test_ratio_at_quarter_radius_matches_notes():
    q = QuadrantPSD(spot_radius_m=W)
    a, b, c, d = q.currents(0.25 * W, 0.0)
    x, y = q.ratios(a, b, c, d)
    assert abs(x - 0.38292) < 5e-6
    assert abs(y) < 1e-15
    # X depends on x0 only; the same value comes out for any y0 and on Y.
    a, b, c, d = q.currents(0.25 * W, np.array([-0.7, 0.3, 0.9]) * W)
    x, _ = q.ratios(a, b, c, d)
    np.testing.assert_allclose(x, 0.38292, atol=5e-6)
    a, b, c, d = q.currents(0.0, 0.25 * W)
    assert abs(q.ratios(a, b, c, d)[1] - 0.38292) < 5e-6


@pytest.mark.parametrize("gap", [0.0, 0.05 * W])
@pytest.mark.parametrize("gains", [(1.0, 1.0, 1.0, 1.0), UNEQUAL])
def test_position_round_trip(gap, gains):
    q = QuadrantPSD(spot_radius_m=W, gap_m=gap, gains=gains)
    x0, y0 = grid_spots(0.8 * W)
    x, y = q.position(*q.currents(x0, y0, power=3.7))
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
    assert np.max(np.abs(x - x0)) < 1e-9
    assert np.max(np.abs(y - y0)) < 1e-9


@pytest.mark.parametrize("gap", [0.0, 0.05 * W, 0.3 * W])
def test_position_round_trip_far_from_centre(gap):
    q = QuadrantPSD(spot_radius_m=W, gap_m=gap, gains=UNEQUAL, half_width_m=5e-3)
    x0 = np.array([-4.0, -2.5, -1.5, 1.2, 2.0, 3.0, 4.0]) * W
    y0 = np.array([3.5, -1.0, 0.1, -2.2, 4.0, -4.0, 0.0]) * W
    x, y = q.position(*q.currents(x0, y0))
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(y, y0, rtol=0, atol=1e-9)


def test_gain_correction_is_needed():
    true = QuadrantPSD(spot_radius_m=W, gains=UNEQUAL)
    naive = QuadrantPSD(spot_radius_m=W)
    x0, y0 = grid_spots(0.5 * W, n=5)
    cur = true.currents(x0, y0)
    x, _ = naive.position(*cur)
    assert np.max(np.abs(x - x0)) > 1e-5
    x, _ = true.position(*cur)
    assert np.max(np.abs(x - x0)) < 1e-9


def test_closed_form_and_numeric_inverse_agree_without_gap():
    q = QuadrantPSD(spot_radius_m=W)
    x0, y0 = grid_spots(0.8 * W, n=21)
    cur = q.currents(x0, y0)
    xc, yc = q.position(*cur, method="closed")
    xn, yn = q.position(*cur, method="numeric")
    xa, ya = q.position(*cur)
    np.testing.assert_allclose(xn, xc, rtol=0, atol=1e-12)
    np.testing.assert_allclose(yn, yc, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(xa, xc)
    # and both equal the textbook (w / sqrt 2) erfinv(X)
    x_ratio, y_ratio = q.ratios(*cur)
    np.testing.assert_allclose(xc, W / math.sqrt(2) * erfinv(x_ratio), rtol=0, atol=1e-12)
    np.testing.assert_allclose(yn, W / math.sqrt(2) * erfinv(y_ratio), rtol=0, atol=1e-12)


def test_gap_changes_the_response():
    # Inverting gap currents with the gap-free model is biased: the gap matters.
    gapped = QuadrantPSD(spot_radius_m=W, gap_m=0.05 * W)
    plain = QuadrantPSD(spot_radius_m=W)
    cur = gapped.currents(0.5 * W, 0.0)
    x_plain, _ = plain.position(*cur)
    assert abs(x_plain - 0.5 * W) > 1e-6
    # the slope at the centre grows with the gap; gap-free it is 2 sqrt2/(sqrt(pi) w)
    assert plain.slope_per_m == pytest.approx(2 * math.sqrt(2) / (math.sqrt(math.pi) * W))
    h = 1e-9
    numeric = (gapped.ratio_model(h) - gapped.ratio_model(-h)) / (2 * h)
    assert gapped.slope_per_m == pytest.approx(numeric, rel=1e-6)
    assert gapped.slope_per_m > plain.slope_per_m


def test_linear_range():
    q = QuadrantPSD(spot_radius_m=W)
    r1 = q.linear_range_m(0.01)
    r5 = q.linear_range_m(0.05)
    assert abs(r1 - 0.12 * W) < 0.01 * W
    assert abs(r5 - 0.28 * W) < 0.01 * W
    # at the returned offset the linear estimate is off by exactly tol
    k = 2 * math.sqrt(2) / (math.sqrt(math.pi) * W)
    for r, tol in ((r1, 0.01), (r5, 0.05)):
        err = 1 - erf(math.sqrt(2) * r / W) / (k * r)
        assert err == pytest.approx(tol, rel=1e-9)
        inner = 1 - erf(math.sqrt(2) * 0.99 * r / W) / (k * 0.99 * r)
        assert inner < tol
    # scales with w
    assert QuadrantPSD(spot_radius_m=2 * W).linear_range_m(0.01) == pytest.approx(2 * r1)


def test_linear_range_with_gap_is_consistent():
    q = QuadrantPSD(spot_radius_m=W, gap_m=0.05 * W)
    r = q.linear_range_m(0.02)
    err = abs(1 - q.ratio_model(r) / (q.slope_per_m * r))
    assert err == pytest.approx(0.02, rel=1e-8)
    xs = np.linspace(1e-3, 1.0, 200) * r
    assert np.all(np.abs(1 - q.ratio_model(xs) / (q.slope_per_m * xs)) <= 0.02 + 1e-12)


def test_quadrant_symmetry_equal_gains():
    q = QuadrantPSD(spot_radius_m=W, gap_m=0.1 * W)
    rng = np.random.default_rng(7)
    x, y = rng.uniform(-1.5 * W, 1.5 * W, size=(2, 200))
    a = q.currents(x, y)[0]
    np.testing.assert_allclose(q.currents(-x, y)[1], a, rtol=1e-13, atol=0)
    np.testing.assert_allclose(q.currents(-x, -y)[2], a, rtol=1e-13, atol=0)
    np.testing.assert_allclose(q.currents(x, -y)[3], a, rtol=1e-13, atol=0)
    # A is largest in its own (+x, +y) quadrant
    a, b, c, d = q.currents(0.3 * W, 0.2 * W)
    assert a > b > c and a > d > c


def test_current_totals():
    # no gap: all the power is collected; gap g: erfc(g / (sqrt2 w)) per axis
    q = QuadrantPSD(spot_radius_m=W, gains=UNEQUAL)
    cur = q.currents(0.0, 0.0, power=2.0)
    assert sum(c / g for c, g in zip(cur, UNEQUAL)) == pytest.approx(2.0, rel=1e-14)
    g = 0.2 * W
    q = QuadrantPSD(spot_radius_m=W, gap_m=g)
    expected = math.erfc(g / (math.sqrt(2) * W)) ** 2
    assert sum(q.currents(0.0, 0.0)) == pytest.approx(expected, rel=1e-14)
    assert math.isnan(q.currents(np.nan, 0.0)[0])


def test_ratios_and_position_invalid_input_give_nan():
    q = QuadrantPSD(spot_radius_m=W)
    a = np.array([1.0, 0.0, -1.0, np.nan, np.inf, 1.0, 0.3])
    b = np.array([1.0, 0.0, -1.0, 1.0, 1.0, 0.0, 0.2])
    c = np.array([1.0, 0.0, -1.0, 1.0, 1.0, 0.0, 0.25])
    d = np.array([1.0, 0.0, -1.0, 1.0, 1.0, 1.0, 0.3])
    x, y = q.ratios(a, b, c, d)
    assert np.all(np.isnan(x[1:5])) and np.all(np.isnan(y[1:5]))
    assert x[0] == 0.0 and y[0] == 0.0
    assert x[5] == 1.0                           # all light on +x: ratio 1 ...
    px, py = q.position(a, b, c, d)
    assert px[0] == 0.0 and py[0] == 0.0
    assert np.all(np.isnan(px[1:6])) and np.all(np.isnan(py[1:6]))   # ... no position
    assert np.isfinite(px[6]) and np.isfinite(py[6])
    qg = QuadrantPSD(spot_radius_m=W, gap_m=0.05 * W)
    gx, gy = qg.position(a, b, c, d)
    assert np.all(np.isnan(gx[1:6])) and np.all(np.isnan(gy[1:6]))
    assert gx[0] == 0.0 and np.isfinite(gx[6])


def test_position_outside_active_area_is_nan():
    q = QuadrantPSD(spot_radius_m=W, half_width_m=2.5 * W)
    x, y = q.position(*q.currents(np.array([2.4, 2.6, 0.0]) * W, np.array([0.0, 0.0, -3.0]) * W))
    assert x[0] == pytest.approx(2.4 * W, abs=1e-9)
    assert np.isnan(x[1]) and np.isnan(y[1])
    assert np.isnan(x[2]) and np.isnan(y[2])


def test_scalar_inputs_give_scalars():
    q = QuadrantPSD(spot_radius_m=W, gap_m=0.05 * W)
    x, y = q.position(*q.currents(0.1 * W, -0.2 * W))
    assert np.ndim(x) == 0 and np.ndim(y) == 0
    assert float(x) == pytest.approx(0.1 * W, abs=1e-12)
    assert float(y) == pytest.approx(-0.2 * W, abs=1e-12)


def test_quadrant_measure():
    q = QuadrantPSD(spot_radius_m=W, gap_m=0.05 * W, gains=UNEQUAL, current_noise_rel=1e-4)
    spots = np.array([[0.1, -0.3], [0.5, 0.5], [6.0, 0.0], [np.nan, 0.0]]) * W
    exact = q.measure(spots)
    np.testing.assert_allclose(exact[:2], spots[:2], rtol=0, atol=1e-9)
    assert np.all(np.isnan(exact[2:]))
    rng = np.random.default_rng(3)
    noisy = q.measure(np.tile(spots[:1], (4000, 1)), rng=rng)
    err = noisy - spots[0]
    assert np.all(np.isfinite(err))
    assert 0 < np.std(err[:, 0]) < 1e-6
    assert abs(np.mean(err[:, 0])) < 1e-7


def test_spot_noise():
    assert np.all(spot_noise(None, (3, 2), 1e-6) == 0.0)
    assert np.all(spot_noise(np.random.default_rng(1), (3, 2), 0.0) == 0.0)
    n = spot_noise(np.random.default_rng(1), (50000,), 3e-6)
    assert n.std() == pytest.approx(3e-6, rel=0.03)


# -------------------------------------------------------------- validation

@pytest.mark.parametrize("make", [
    lambda: QuadrantPSD(spot_radius_m=-1e-3),
    lambda: QuadrantPSD(spot_radius_m=0.0),
    lambda: QuadrantPSD(spot_radius_m=float("inf")),
    lambda: QuadrantPSD(gap_m=-1e-5),
    lambda: QuadrantPSD(gap_m=1e-2, half_width_m=5e-3),
    lambda: QuadrantPSD(gains=(1.0, 1.0, 1.0)),
    lambda: QuadrantPSD(gains=(1.0, 0.0, 1.0, 1.0)),
    lambda: QuadrantPSD(gains=(1.0, -1.0, 1.0, 1.0)),
    lambda: QuadrantPSD(gains=3.0),
    lambda: QuadrantPSD(half_width_m=0.0),
    lambda: QuadrantPSD(current_noise_rel=-0.1),
    lambda: QuadrantPSD().linear_range_m(0.0),
    lambda: QuadrantPSD().linear_range_m(1.0),
    lambda: QuadrantPSD().linear_range_m(-0.05),
    lambda: QuadrantPSD().position(1, 1, 1, 1, method="fast"),
    lambda: QuadrantPSD(gap_m=1e-5).position(1, 1, 1, 1, method="closed"),
    lambda: QuadrantPSD().currents(0.0, 0.0, power=-1.0),
    lambda: spot_noise(None, (2,), -1.0),
])
def test_invalid_parameters_raise_input_error(make):
    with pytest.raises(InputError) as info:
        make()
    assert "\n" not in str(info.value) and str(info.value)


def test_models_are_frozen_and_normalised():
    q = QuadrantPSD(gains=[1, 2, 3, 4])
    assert q.gains == (1.0, 2.0, 3.0, 4.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        q.gap_m = 1.0
