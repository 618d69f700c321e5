"""Tests of the dual-PSD optics (dual_psd_calib.core.optics).

Oracles: hand-written ray/plane/mirror formulas, central finite differences
of the spots through the robot's beam, and the geometric Jacobian for the
two motions (slide along, roll about the beam) that keep the beam on its line.
"""

import warnings

import numpy as np
import pytest

from dual_psd_calib.core.geometry import perpendicular_basis, rotation, unit
from dual_psd_calib.core.kinematics import beam, beam_jacobians, fk, geometric_jacobian, ik
from dual_psd_calib.core.model import LaserMount, load_model
from dual_psd_calib.core.optics import DualPSD, image_jacobian, pose_from_incident_line, spots
from dual_psd_calib.errors import InputError

MODEL = load_model()
ODD_MOUNT = LaserMount.from_params(b1=0.01, b2=-0.02, oy_m=0.003, oz_m=-0.002)
STD = DualPSD.standard()


def place(device, p, direction, roll=0.0):
    R, t = pose_from_incident_line(device, np.asarray(p, float), np.asarray(direction, float), roll)
    return device.placed(R, t)


def random_placements(rng, n, device=STD):
    """PSD1 in front of the robot, incident beam roughly downwards, random roll."""
    out = []
    for _ in range(n):
        p = np.array([0.45 + rng.uniform(-0.03, 0.03), rng.choice([-0.15, 0.15]) + rng.uniform(-0.03, 0.03),
                      rng.uniform(0.1, 0.3)])
        direction = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), -1.0]) * rng.uniform(0.5, 2.0)
        roll = rng.uniform(-np.pi, np.pi)
        out.append((p, direction, roll, place(device, p, direction, roll)))
    return out


def frame(u):
    """Right-handed rotation whose first column is unit(u)."""
    return np.column_stack([unit(u), perpendicular_basis(u)])


def aimed_q(device, mount=None, standoff=0.3, phi=0.0):
    """Joint readings (within limits) that put the beam on the device's incident line."""
    mount = MODEL.laser if mount is None else mount
    c1, d = device.incident_line()
    o = c1 - standoff * d
    R = rotation(d, phi) @ frame(d) @ frame(mount.direction).T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = o - R @ mount.origin_m
    sols = ik(MODEL, T, within_limits=True)
    assert len(sols) >= 1, "test placement not reachable"
    return sols[0]


# Reachable placements (checked: IK has in-limit branches for these flange rolls).
AIM_CASES = [
    # (psd1 position, incident direction, fixture roll, standoff, flange roll about the beam)
    ((0.40, 0.0, 0.15), (0.2, 0.0, -1.0), 0.0, 0.25, 0.6),
    ((0.40, 0.0, 0.15), (0.2, 0.0, -1.0), 1.0, 0.30, -0.7),
    ((0.45, 0.15, 0.20), (0.1, -0.1, -1.0), 0.4, 0.30, 0.3),
    ((0.45, -0.15, 0.10), (0.1, 0.1, -1.0), -2.0, 0.20, 1.2),
]


def hand_spots(device, o, d):
    """One beam, written out from first principles."""
    c1, n1, E1 = device.psd1.centre_m, device.psd1.normal, device.psd1.axes
    c2, n2, E2 = device.psd2.centre_m, device.psd2.normal, device.psd2.axes
    d = d / np.sqrt(d @ d)
    t1 = np.dot(c1 - o, n1) / np.dot(d, n1)
    h1 = o + t1 * d
    R1 = np.eye(3) - 2.0 * np.outer(n1, n1)
    dr = R1 @ d
    t2 = np.dot(c2 - h1, n2) / np.dot(dr, n2)
    h2 = h1 + t2 * dr
    return np.array([E1[:, 0] @ (h1 - c1), E1[:, 1] @ (h1 - c1), E2[:, 0] @ (h2 - c2), E2[:, 1] @ (h2 - c2)])


# ---------------------------------------------------------------- fixture

def test_standard_device_geometry():
    dev = DualPSD.standard(separation_m=0.06, incidence_rad=np.radians(30.0))
    for p in (dev.psd1, dev.psd2):
        np.testing.assert_allclose(np.linalg.norm(p.normal), 1.0, atol=1e-15)
        np.testing.assert_allclose(p.axes.T @ p.axes, np.eye(2), atol=1e-15)
        np.testing.assert_allclose(p.axes.T @ p.normal, 0.0, atol=1e-15)
        assert p.half_width_m == 5e-3
    np.testing.assert_allclose(np.linalg.norm(dev.psd2.centre_m - dev.psd1.centre_m), 0.06, atol=1e-15)
    c1, d = dev.incident_line()
    # 30 deg from the PSD1 normal, coming down onto it.
    np.testing.assert_allclose(d, [0.5, 0.0, -np.sqrt(3) / 2], atol=1e-15)
    np.testing.assert_array_equal(c1, [0.0, 0.0, 0.0])
    for bad in ({"separation_m": 0.0}, {"incidence_rad": 0.0}, {"incidence_rad": np.pi / 2},
                {"half_width_m": -1e-3}):
        with pytest.raises(InputError):
            DualPSD.standard(**bad)


@pytest.mark.parametrize("device", [
    STD,
    DualPSD.standard(separation_m=0.08, incidence_rad=np.radians(45.0)),
    # An already-placed fixture (PSD1 not at its frame origin, arbitrary orientation).
    DualPSD.standard(separation_m=0.05, incidence_rad=np.radians(20.0)).placed(
        rotation(np.array([0.3, -0.5, 0.8]), 1.1), np.array([0.02, -0.01, 0.03])),
], ids=["standard", "45deg", "preplaced"])
def test_placed_incident_line_and_centred_spots(device):
    rng = np.random.default_rng(42)
    for p, direction, roll, dev in random_placements(rng, 8, device):
        c1, d = dev.incident_line()
        if device is STD:
            np.testing.assert_array_equal(c1, p)
        np.testing.assert_allclose(c1, p, rtol=0, atol=1e-15)
        np.testing.assert_allclose(d, direction / np.linalg.norm(direction), rtol=0, atol=1e-14)
        np.testing.assert_allclose(dev.psd1.centre_m, p, rtol=0, atol=1e-15)
        # Beams started anywhere upstream on the line hit both centres.
        s = np.array([1e-3, 0.05, 0.25, 0.4, 1.5])
        sp = spots(dev, c1 - s[:, None] * d, np.broadcast_to(d, (len(s), 3)))
        assert sp.valid.all()
        np.testing.assert_allclose(sp.psd1, 0.0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sp.psd2, 0.0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sp.vector, 0.0, rtol=0, atol=1e-12)
        assert sp.vector.shape == (len(s), 4)


def test_roll_of_fixture_keeps_incident_line():
    rng = np.random.default_rng(1)
    for _ in range(5):
        p = np.array([0.45, rng.uniform(-0.2, 0.2), rng.uniform(0.1, 0.3)])
        direction = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), -1.0])
        ref_c1, ref_d = place(STD, p, direction, 0.0).incident_line()
        ref_c2 = place(STD, p, direction, 0.0).psd2.centre_m
        for roll in (-2.5, -0.4, 0.9, 3.0):
            dev = place(STD, p, direction, roll)
            c1, d = dev.incident_line()
            np.testing.assert_allclose(c1, ref_c1, rtol=0, atol=1e-12)
            np.testing.assert_allclose(d, ref_d, rtol=0, atol=1e-12)
            # The fixture did turn (PSD2 moved), the line did not.
            assert np.linalg.norm(dev.psd2.centre_m - ref_c2) > 1e-3
            sp = spots(dev, c1 - 0.3 * d, d)
            assert sp.valid.all()
            np.testing.assert_allclose(sp.vector, 0.0, rtol=0, atol=1e-12)


def test_pose_from_incident_line_parallel_and_antiparallel():
    _, d_dev = STD.incident_line()
    for direction in (d_dev, -d_dev):
        for roll in (0.0, 0.7):
            dev = place(STD, [0.4, 0.1, 0.2], direction, roll)
            c1, d = dev.incident_line()
            np.testing.assert_allclose(c1, [0.4, 0.1, 0.2], atol=1e-15)
            np.testing.assert_allclose(d, direction, atol=1e-14)
            R, _ = pose_from_incident_line(STD, np.zeros(3), direction, roll)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
            assert np.linalg.det(R) > 0


# ------------------------------------------------------------------ spots

def test_spots_match_hand_formulas():
    rng = np.random.default_rng(17)
    for _, _, _, dev in random_placements(rng, 6):
        c1, d = dev.incident_line()
        B = perpendicular_basis(d)
        n = 40
        # Beams near the line: origins up to 2 mm off it, directions up to ~0.6 deg off.
        o = c1 - rng.uniform(0.1, 0.5, n)[:, None] * d + rng.uniform(-2e-3, 2e-3, (n, 2)) @ B.T
        dirs = unit(d + rng.uniform(-0.007, 0.007, (n, 2)) @ B.T)
        sp = spots(dev, o, dirs)
        hand = np.array([hand_spots(dev, o[i], dirs[i]) for i in range(n)])
        # Valid exactly where the hand-computed spots are on both active areas
        # (a few of these beams land just outside).
        inside = np.all(np.abs(hand) <= dev.psd1.half_width_m, axis=1)
        np.testing.assert_array_equal(sp.valid, inside)
        assert inside.sum() >= 0.8 * n
        np.testing.assert_allclose(sp.vector[inside], hand[inside], rtol=0, atol=1e-12)
        assert np.isnan(sp.psd2[~inside]).all()
        # Not a trivial comparison: the spots are really off centre.
        assert np.max(np.abs(hand)) > 1e-3
        # A single (3,) beam gives a batch of one.
        i = int(np.flatnonzero(inside)[0])
        one = spots(dev, o[i], dirs[i])
        assert one.psd1.shape == (1, 2) and one.psd2.shape == (1, 2)
        np.testing.assert_allclose(one.vector[0], hand[i], rtol=0, atol=1e-12)


def _aimed_device():
    return place(STD, [0.45, 0.1, 0.2], [0.1, -0.1, -1.0], 0.5)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # see test_beam_parallel_to_psd1_is_silent
def test_beam_parallel_to_psd1_is_nan():
    dev = _aimed_device()
    c1, d = dev.incident_line()
    n1 = dev.psd1.normal
    e = perpendicular_basis(n1)
    o = np.array([c1 + 0.05 * n1, c1 + 0.01 * n1 + 1e-3 * e[:, 1]])
    dirs = np.array([e[:, 0], unit(e[:, 0] + e[:, 1])])
    sp = spots(dev, o, dirs)
    assert not sp.valid.any()
    assert np.isnan(sp.psd1).all() and np.isnan(sp.psd2).all()
    # Exactly parallel in floating point (unplaced fixture, normal +z, beam along x).
    sp = spots(STD, np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    assert not sp.valid.any()
    assert np.isnan(sp.psd1).all() and np.isnan(sp.psd2).all()


def test_beam_parallel_to_psd1_is_silent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sp = spots(STD, np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    assert not sp.valid.any()


def test_hit_behind_laser_origin_is_nan():
    dev = _aimed_device()
    c1, d = dev.incident_line()
    # Origin already past PSD1 (t1 < 0), direction along the line.
    sp = spots(dev, c1 + 0.1 * d, d)
    assert not sp.valid[0]
    assert np.isnan(sp.psd1).all() and np.isnan(sp.psd2).all()
    # Origin upstream, beam pointing away from the device.
    sp = spots(dev, c1 - 0.3 * d, -d)
    assert not sp.valid[0]
    assert np.isnan(sp.psd1).all() and np.isnan(sp.psd2).all()


def test_hit_psd1_from_behind_is_nan():
    dev = _aimed_device()
    c1, d = dev.incident_line()
    n1 = dev.psd1.normal
    e = perpendicular_basis(n1)[:, 0]
    for direction in (n1, unit(n1 + 0.3 * e), -d):
        o = c1 - 0.1 * direction            # on the back side, aimed at the centre
        assert (o - c1) @ n1 < 0
        sp = spots(dev, o, direction)
        assert not sp.valid[0]
        assert np.isnan(sp.psd1).all() and np.isnan(sp.psd2).all()


def test_spot_outside_active_area_is_nan():
    dev = _aimed_device()
    c1, d = dev.incident_line()
    E1 = dev.psd1.axes
    hw = dev.psd1.half_width_m
    # A beam parallel to the line, shifted so that it lands at (x, 0) or (0, y) on PSD1.
    shifts = np.array([[1.2 * hw, 0.0], [0.0, -1.2 * hw], [-1.01 * hw, 0.0], [0.5 * hw, 0.5 * hw]])
    o = c1 + shifts @ E1.T - 0.3 * d
    sp = spots(dev, o, np.broadcast_to(d, o.shape))
    np.testing.assert_array_equal(sp.valid, [False, False, False, True])
    assert np.isnan(sp.psd1[:3]).all() and np.isnan(sp.psd2[:3]).all()
    np.testing.assert_allclose(sp.psd1[3], [0.5 * hw, 0.5 * hw], rtol=0, atol=1e-12)
    assert np.isfinite(sp.psd2[3]).all()


def test_reflection_missing_psd2():
    dev = _aimed_device()
    c1, d = dev.incident_line()
    B = perpendicular_basis(d)
    hw = dev.psd2.half_width_m
    missed = 0
    for k in range(8):
        a = 2 * np.pi * k / 8
        tilted = unit(d + np.tan(np.radians(8.0)) * (np.cos(a) * B[:, 0] + np.sin(a) * B[:, 1]))
        o = c1 - 0.3 * tilted               # still through the PSD1 centre
        sp = spots(dev, o, tilted)
        hand = hand_spots(dev, o, tilted)
        np.testing.assert_allclose(sp.psd1[0], 0.0, atol=1e-12)
        assert np.max(np.abs(hand[2:])) > hw   # the reflected ray lands off PSD2's active area
        assert not sp.valid[0]
        assert np.isnan(sp.psd2).all()
        missed += 1
    assert missed == 8


# --------------------------------------------------------- image Jacobian

def spot_vector(device, q, mount):
    o, d = beam(MODEL, q, mount=mount)
    sp = spots(device, o, d)
    assert sp.valid.all()
    return sp.vector[0]


def fd_image_jacobian(device, q, mount, h=1e-6):
    J = np.empty((4, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (spot_vector(device, q + e, mount) - spot_vector(device, q - e, mount)) / (2 * h)
    return J


@pytest.mark.parametrize("mount", [None, ODD_MOUNT], ids=["nominal_mount", "odd_mount"])
def test_image_jacobian_matches_finite_differences(mount):
    mount_ = MODEL.laser if mount is None else mount
    rng = np.random.default_rng(23)
    Qs, devs = [], []
    for p, direction, roll, standoff, phi in AIM_CASES:
        dev = place(STD, p, direction, roll)
        q = aimed_q(dev, mount_, standoff, phi)
        # Aimed: both spots at the centre.
        np.testing.assert_allclose(spot_vector(dev, q, mount_), 0.0, rtol=0, atol=1e-8)
        for dq in (np.zeros(6), np.radians(rng.uniform(-0.1, 0.1, 6))):
            Qs.append(q + dq)
            devs.append(dev)
    for dev, q in zip(devs, Qs):
        o, d, Jo, Jd, _ = beam_jacobians(MODEL, q[None], mount=mount_)
        J = image_jacobian(dev, o, d, Jo, Jd)
        assert J.shape == (1, 4, 6)
        Jfd = fd_image_jacobian(dev, q, mount_)
        assert np.max(np.abs(J[0] - Jfd)) <= 1e-6 * np.max(np.abs(Jfd))
    # Slightly-off configurations really are off.
    assert max(np.max(np.abs(spot_vector(dv, q, mount_))) for dv, q in zip(devs[1::2], Qs[1::2])) > 1e-4


def test_image_jacobian_batch_shape():
    dev = place(STD, *AIM_CASES[0][:3])
    q0 = aimed_q(dev, None, *AIM_CASES[0][3:])
    rng = np.random.default_rng(4)
    Q = q0 + np.radians(rng.uniform(-0.05, 0.05, (5, 6)))
    o, d, Jo, Jd, _ = beam_jacobians(MODEL, Q)
    J = image_jacobian(dev, o, d, Jo, Jd)
    assert J.shape == (5, 4, 6)
    for i in range(5):
        one = image_jacobian(dev, o[i], d[i], Jo[i:i + 1], Jd[i:i + 1])
        np.testing.assert_allclose(J[i], one[0], rtol=0, atol=1e-14)


def _slide_and_roll(q, mount):
    """Joint motions that translate the flange along the beam / turn it about the beam axis."""
    J = geometric_jacobian(MODEL, q)
    pe = fk(MODEL, q)[:3, 3]
    o, u = beam(MODEL, q, mount=mount)
    slide = np.linalg.solve(J, np.concatenate([u, np.zeros(3)]))
    # Rotation about the axis through o along u: flange-origin velocity u x (pe - o).
    roll = np.linalg.solve(J, np.concatenate([np.cross(u, pe - o), u]))
    return slide, roll


@pytest.mark.parametrize("mount", [None, ODD_MOUNT], ids=["nominal_mount", "odd_mount"])
@pytest.mark.parametrize("case", AIM_CASES)
def test_image_jacobian_rank_and_null_space_at_aimed_pose(case, mount):
    mount_ = MODEL.laser if mount is None else mount
    p, direction, roll, standoff, phi = case
    dev = place(STD, p, direction, roll)
    q = aimed_q(dev, mount_, standoff, phi)
    o, d, Jo, Jd, _ = beam_jacobians(MODEL, q[None], mount=mount_)
    Ji = image_jacobian(dev, o, d, Jo, Jd)[0]
    # Rank 4: all four singular values clearly nonzero.
    _, s, Vt = np.linalg.svd(Ji)
    assert len(s) == 4
    assert s[3] / s[0] > 1e-3
    # The 4x6 map padded to 6x6: the 5th and 6th singular values vanish.
    s6 = np.linalg.svd(np.vstack([Ji, np.zeros((2, 6))]), compute_uv=False)
    assert s6[4] / s6[0] < 1e-8 and s6[5] / s6[0] < 1e-8

    slide, rollq = _slide_and_roll(q, mount_)
    for dq in (slide, rollq):
        assert np.linalg.norm(dq) > 1e-3
        assert np.linalg.norm(Ji @ dq) < 1e-10 * s[0] * np.linalg.norm(dq)
    # ... and they span the whole null space (principal angles ~ 0).
    null = Vt[4:].T                                   # 6x2
    Q, _ = np.linalg.qr(np.column_stack([slide, rollq]))
    cosines = np.linalg.svd(null.T @ Q, compute_uv=False)
    np.testing.assert_allclose(cosines, 1.0, rtol=0, atol=1e-8)

    # Finite steps along those motions keep both spots at the centre (to second order).
    for dq in (slide, rollq):
        step = 1e-4 * dq / np.linalg.norm(dq)
        assert np.max(np.abs(spot_vector(dev, q + step, mount_))) < 1e-7
    # Whereas a step of the same size in the row space moves them.
    step = 1e-4 * Vt[0]
    assert np.max(np.abs(spot_vector(dev, q + step, mount_))) > 1e-6
