"""Tests of the simulator's lateral-effect PSD model (dual_psd_calib.sim.lateral_psd)."""

import math

import numpy as np
import pytest

from dual_psd_calib.errors import InputError
from dual_psd_calib.sim.lateral_psd import LateralPSD


def test_lateral_linear_inside_nan_outside():
    psd = LateralPSD()
    spots = np.array([[0.0, 0.0], [1e-3, -2e-3], [5e-3, -5e-3], [5.0001e-3, 0.0],
                      [0.0, -6e-3], [np.nan, 0.0], [0.0, np.inf]])
    out = psd.measure(spots)
    np.testing.assert_array_equal(out[:3], spots[:3])
    assert np.all(np.isnan(out[3:]))
    # any leading shape
    block = np.zeros((3, 4, 2)) + np.array([1e-3, 2e-3])
    assert psd.measure(block).shape == (3, 4, 2)
    np.testing.assert_array_equal(psd.measure(block), block)


def test_lateral_noise_statistics():
    psd = LateralPSD(noise_std_m=2e-6)
    rng = np.random.default_rng(20240601)
    truth = np.array([1.5e-3, -0.7e-3])
    out = psd.measure(np.tile(truth, (20000, 1)), rng=rng)
    err = out - truth
    std = err.std(axis=0, ddof=1)
    np.testing.assert_allclose(std, 2e-6, rtol=0.03)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * 2e-6 / math.sqrt(20000))
    # outside spots stay NaN even with noise
    assert np.all(np.isnan(psd.measure(np.array([[6e-3, 0.0]]), rng=rng)))


def test_lateral_saturation_clips():
    psd = LateralPSD(half_width_m=5e-3, noise_std_m=0.0, saturation_m=4e-3)
    out = psd.measure(np.array([[4.5e-3, -4.8e-3], [1e-3, 2e-3]]))
    np.testing.assert_array_equal(out, [[4e-3, -4e-3], [1e-3, 2e-3]])


@pytest.mark.parametrize("make", [
    lambda: LateralPSD(half_width_m=-5e-3),
    lambda: LateralPSD(half_width_m=0.0),
    lambda: LateralPSD(half_width_m=float("nan")),
    lambda: LateralPSD(noise_std_m=-1e-6),
    lambda: LateralPSD(saturation_m=0.0),
    lambda: LateralPSD(half_width_m="wide"),
    lambda: LateralPSD().measure(np.zeros((4, 3))),
    lambda: LateralPSD().measure(np.zeros(2), rng=42),
])
def test_invalid_parameters_raise_input_error(make):
    with pytest.raises(InputError) as info:
        make()
    assert "\n" not in str(info.value) and str(info.value)
