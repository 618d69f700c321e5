"""sim.virtual_psd: the simulated device, checked against an independent composition of the core."""

import numpy as np
import pytest
from oracles import poses_near, spots_by_hand

from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.optics import spots
from dual_psd_calib.errors import InputError
from dual_psd_calib.sim.virtual_psd import VirtualPSD


def test_noise_free_equals_independent_computation(cell, rng):
    for pl in cell.placements:
        v = VirtualPSD(cell, pl.label, noise_m=0.0)
        q = poses_near(cell, pl, 50, 2e-3, rng)
        s1, s2 = v.measure(q)
        assert s1.shape == s2.shape == (50, 2)
        # The same composition of the core functions ...
        o, d = beam(cell.model, q, cell.offsets_rad, cell.mount)
        ref = spots(cell.placed_device(pl), o, d)
        np.testing.assert_array_equal(s1, ref.psd1)
        np.testing.assert_array_equal(s2, ref.psd2)
        # ... and first principles.
        h1, h2 = spots_by_hand(cell, pl, q)
        assert np.isfinite(h1).all() and np.isfinite(h2).all()
        np.testing.assert_allclose(s1, h1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(s2, h2, rtol=0, atol=1e-12)
        # One configuration gives (2,) spots.
        a1, a2 = v.measure(q[0])
        assert a1.shape == a2.shape == (2,)
        np.testing.assert_allclose(a1, s1[0], rtol=0, atol=1e-15)   # batched matmul order: last bits only
        np.testing.assert_allclose(a2, s2[0], rtol=0, atol=1e-15)


def test_truth_offsets_matter(cell):
    pl = cell.placements[0]
    q = cell.first_aimed_pose(pl)
    v = VirtualPSD(cell, pl.label, noise_m=0.0)
    o, d = beam(cell.model, q, None, cell.mount)        # nominal model: the beam is off the line
    nominal = spots(cell.placed_device(pl), o, d)
    s1, _ = v.measure(q)
    assert not np.allclose(s1, nominal.psd1[0], atol=1e-5, equal_nan=True)


def test_aimed_configuration_centres_both_spots(cell):
    for pl in cell.placements:
        s1, s2 = VirtualPSD(cell, pl.label, noise_m=0.0).measure(cell.first_aimed_pose(pl))
        np.testing.assert_allclose(s1, 0.0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(s2, 0.0, rtol=0, atol=1e-12)


def test_noise_std_and_seed(cell):
    pl = cell.placements[1]
    q = np.tile(cell.first_aimed_pose(pl), (20000, 1))
    v = VirtualPSD(cell, pl.label, noise_m=3e-6, rng=np.random.default_rng(4))
    s1, s2 = v.measure(q)
    for s in (s1, s2):
        assert np.isfinite(s).all()
        np.testing.assert_allclose(s.std(axis=0), 3e-6, rtol=0.03)
        np.testing.assert_allclose(s.mean(axis=0), 0.0, atol=4 * 3e-6 / np.sqrt(len(q)))
    # Reproducible from the seed; independent samples on the two PSDs.
    r1, r2 = VirtualPSD(cell, pl.label, noise_m=3e-6, rng=np.random.default_rng(4)).measure(q)
    np.testing.assert_array_equal(r1, s1)
    np.testing.assert_array_equal(r2, s2)
    assert abs(np.corrcoef(s1[:, 0], s2[:, 0])[0, 1]) < 0.05
    # Default: the cell's noise level, a reproducible default generator.
    d = VirtualPSD(cell, pl.label)
    assert d.noise_m == cell.psd_noise_m
    a, _ = d.measure(q[:5000])
    np.testing.assert_allclose(a.std(axis=0), cell.psd_noise_m, rtol=0.06)
    b, _ = VirtualPSD(cell, pl.label).measure(q[:5000])
    np.testing.assert_array_equal(a, b)


def test_outside_active_area_is_nan(cell):
    pl = cell.placements[0]
    q0 = cell.first_aimed_pose(pl)
    v = VirtualPSD(cell, pl.label, noise_m=2e-6, rng=np.random.default_rng(1))
    q = np.array([q0, q0 + [0, 0.05, 0, 0, 0, 0], q0 + [0.2, 0, 0, 0, 0, 0]])
    s1, s2 = v.measure(q)
    assert np.isfinite(s1[0]).all() and np.isfinite(s2[0]).all()
    assert np.isnan(s1[1:]).all() and np.isnan(s2[1:]).all()     # both axes NaN, no noise on NaN
    # A beam that hits PSD1 but misses PSD2's active area: NaN on PSD2 only.
    for scale in np.geomspace(1e-4, 3e-2, 40):
        qs = poses_near(cell, pl, 400, scale, np.random.default_rng(2))
        a, b = VirtualPSD(cell, pl.label, noise_m=0.0).measure(qs)
        one = np.isfinite(a).all(axis=1) & np.isnan(b).all(axis=1)
        if one.any():
            break
    assert one.any()
    assert (np.abs(a[one]) <= cell.device.psd1.half_width_m).all()
    t1, t2 = v.true_spots(qs[one])
    assert np.isfinite(t1).all() and np.isnan(t2).all()


def test_saturation_clips(cell):
    pl = cell.placements[0]
    qs = poses_near(cell, pl, 200, 3e-3, np.random.default_rng(3))
    free, _ = VirtualPSD(cell, pl.label, noise_m=0.0).measure(qs)
    sat, _ = VirtualPSD(cell, pl.label, noise_m=0.0, saturation_m=1e-3).measure(qs)
    ok = np.isfinite(free).all(axis=1)
    assert ok.any() and (np.abs(free[ok]) > 1e-3).any()
    np.testing.assert_array_equal(sat[ok], np.clip(free[ok], -1e-3, 1e-3))


def test_placement_switch(cell):
    front, left = cell.placements[0], cell.placements[1]
    qf, ql = cell.first_aimed_pose(front), cell.first_aimed_pose(left)
    v = VirtualPSD(cell, None, noise_m=0.0)
    assert v.label == front.label                    # None / '' = the first placement
    assert VirtualPSD(cell, "", noise_m=0.0).label == front.label
    before = v.measure(np.array([qf, ql]))
    assert v.set_placement(left.label) is left
    assert v.label == left.label and v.placement is left
    after = v.measure(np.array([qf, ql]))
    np.testing.assert_allclose(before[0][0], 0.0, atol=1e-12)
    np.testing.assert_allclose(after[0][1], 0.0, atol=1e-12)
    assert not np.allclose(before[0][0], after[0][0], atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(after[0], VirtualPSD(cell, left.label, noise_m=0.0).measure(np.array([qf, ql]))[0])
    with pytest.raises(InputError, match="no placement 'nowhere'"):
        v.set_placement("nowhere")
    assert v.label == left.label                     # unchanged by the failed switch
    with pytest.raises(InputError):
        VirtualPSD(cell, "nowhere")


def test_bad_input(cell):
    v = VirtualPSD(cell, noise_m=0.0)
    for q in (np.zeros(5), np.zeros((3, 7)), np.zeros((2, 2, 6)), "abc"):
        with pytest.raises(InputError):
            v.measure(q)
    with pytest.raises(InputError):
        VirtualPSD(cell, noise_m=-1e-6)
    with pytest.raises(InputError):
        VirtualPSD(cell, rng=42)
    s1, s2 = v.measure(np.full(6, np.nan))           # non-finite readings: no spot, no exception
    assert np.isnan(s1).all() and np.isnan(s2).all()
