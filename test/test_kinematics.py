"""Tests of the robot model and kinematics (dual_psd_calib.core.model / .kinematics).

Oracles: the FK test vector of the design notes (q = 0), Robotics Toolbox for
Python (an independent standard-DH implementation), central finite
differences for every Jacobian, and FK itself for the IK round trip.
"""

import dataclasses
import itertools

import numpy as np
import pytest
import yaml

from dual_psd_calib.core.kinematics import beam, beam_jacobians, fk, frames, geometric_jacobian, ik
from dual_psd_calib.core.model import LaserMount, RobotModel, load_model
from dual_psd_calib.errors import KinematicsError, ModelError
from dual_psd_calib.resources import config_path

DEG = np.pi / 180.0
MODEL = load_model()
ODD_MOUNT = LaserMount.from_params(b1=0.01, b2=-0.02, oy_m=0.003, oz_m=-0.002)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def random_q(rng, n, scale=1.0, model=MODEL):
    return rng.uniform(scale * model.lower_rad, scale * model.upper_rad, size=(n, 6))


def random_delta(rng, n, max_deg=2.0):
    return rng.uniform(-max_deg, max_deg, size=(n, 6)) * DEG


def vee(S):
    """Axial vector of (the skew part of) a 3x3 matrix."""
    A = 0.5 * (S - S.T)
    return np.array([A[2, 1], A[0, 2], A[1, 0]])


def pose_err(T1, T2):
    return np.max(np.abs(np.asarray(T1) - np.asarray(T2)))


# ------------------------------------------------------------------ model

def test_packaged_model_is_table_1():
    m = MODEL
    np.testing.assert_allclose(m.a_m, [0.0, 0.270, -0.070, 0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(m.alpha_rad, np.array([-90, 0, 90, -90, 90, 0]) * DEG, atol=1e-15)
    np.testing.assert_allclose(m.d_m, [0.290, 0.0, 0.0, 0.302, 0.0, 0.075], atol=1e-15)
    np.testing.assert_allclose(m.theta_home_rad, np.array([0, -90, 180, 0, 0, 0]) * DEG, atol=1e-15)
    np.testing.assert_allclose(m.lower_rad, np.array([-165, -110, -90, -160, -120, -400]) * DEG, atol=1e-12)
    np.testing.assert_allclose(m.upper_rad, np.array([165, 110, 70, 160, 120, 400]) * DEG, atol=1e-12)
    np.testing.assert_array_equal(m.laser.origin_m, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(m.laser.direction, [1.0, 0.0, 0.0])


# ---------------------------------------------------------------- FK

def test_home_pose_matches_design_notes():
    T = fk(MODEL, np.zeros(6))
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, 3], [0.377, 0.0, 0.630], rtol=0, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    o, d = beam(MODEL, np.zeros(6))
    np.testing.assert_allclose(o, [0.377, 0.0, 0.630], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d, [0.0, 0.0, -1.0], rtol=0, atol=1e-12)


def test_home_pose_frames_chain():
    F = frames(MODEL, np.zeros(6))
    assert F.shape == (7, 4, 4)
    np.testing.assert_array_equal(F[0], np.eye(4))
    # Shoulder at d1 = 0.290 above the base, wrist centre 0.075 behind the flange.
    np.testing.assert_allclose(F[1, :3, 3], [0.0, 0.0, 0.290], atol=1e-12)
    np.testing.assert_allclose(F[5, :3, 3], [0.302, 0.0, 0.630], atol=1e-12)
    np.testing.assert_array_equal(F[6], fk(MODEL, np.zeros(6)))


def _rtb_robot(model, extra_offset=None):
    rtb = pytest.importorskip("roboticstoolbox")
    off = model.theta_home_rad if extra_offset is None else model.theta_home_rad + extra_offset
    return rtb.DHRobot([rtb.RevoluteDH(a=float(model.a_m[i]), alpha=float(model.alpha_rad[i]),
                                       d=float(model.d_m[i]), offset=float(off[i])) for i in range(6)],
                       name="irb120_oracle")


def test_fk_matches_robotics_toolbox():
    robot = _rtb_robot(MODEL)
    rng = np.random.default_rng(20240601)
    Q = random_q(rng, 200)
    ours = fk(MODEL, Q)
    worst = max(pose_err(ours[i], robot.fkine(Q[i]).A) for i in range(len(Q)))
    assert worst < 1e-12


def test_fk_with_offsets_matches_robotics_toolbox():
    robot = _rtb_robot(MODEL)
    rng = np.random.default_rng(7)
    Q = random_q(rng, 200)
    D = random_delta(rng, 200, max_deg=5.0)
    ours = fk(MODEL, Q, D)
    # theta = q + home + delta: same as feeding q + delta to the oracle ...
    worst = max(pose_err(ours[i], robot.fkine(Q[i] + D[i]).A) for i in range(len(Q)))
    assert worst < 1e-12
    # ... and as an oracle whose offsets include delta.
    delta = D[0]
    shifted = _rtb_robot(MODEL, extra_offset=delta)
    ours = fk(MODEL, Q, delta)
    worst = max(pose_err(ours[i], shifted.fkine(Q[i]).A) for i in range(len(Q)))
    assert worst < 1e-12
    # The offsets really matter (guards against delta being ignored).
    assert pose_err(fk(MODEL, Q[0], delta), fk(MODEL, Q[0])) > 1e-4


def test_batch_shapes_equal_stacked_singles():
    rng = np.random.default_rng(11)
    Q = random_q(rng, 17)
    D = random_delta(rng, 17)
    delta = D[3]
    T = fk(MODEL, Q)
    assert T.shape == (17, 4, 4)
    np.testing.assert_array_equal(T, np.stack([fk(MODEL, q) for q in Q]))
    np.testing.assert_array_equal(fk(MODEL, Q, delta), np.stack([fk(MODEL, q, delta) for q in Q]))
    np.testing.assert_array_equal(fk(MODEL, Q, D), np.stack([fk(MODEL, q, d) for q, d in zip(Q, D)]))
    F = frames(MODEL, Q, delta)
    assert F.shape == (17, 7, 4, 4)
    np.testing.assert_array_equal(F, np.stack([frames(MODEL, q, delta) for q in Q]))
    J = geometric_jacobian(MODEL, Q, delta)
    assert J.shape == (17, 6, 6)
    np.testing.assert_allclose(J, np.stack([geometric_jacobian(MODEL, q, delta) for q in Q]), rtol=0, atol=1e-15)
    o, d = beam(MODEL, Q, delta, mount=ODD_MOUNT)
    assert o.shape == (17, 3) and d.shape == (17, 3)
    singles = [beam(MODEL, q, delta, mount=ODD_MOUNT) for q in Q]
    np.testing.assert_allclose(o, np.stack([s[0] for s in singles]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(d, np.stack([s[1] for s in singles]), rtol=0, atol=1e-15)
    o, d, Jo, Jd, R = beam_jacobians(MODEL, Q, delta, mount=ODD_MOUNT)
    assert (o.shape, d.shape, Jo.shape, Jd.shape, R.shape) == ((17, 3), (17, 3), (17, 3, 6), (17, 3, 6), (17, 3, 3))
    for i, q in enumerate(Q):
        one = beam_jacobians(MODEL, q, delta, mount=ODD_MOUNT)
        for a, b in zip((o, d, Jo, Jd, R), one):
            np.testing.assert_allclose(a[i], b, rtol=0, atol=1e-15)
    # A 2-D batch (..., 6) works too.
    np.testing.assert_array_equal(fk(MODEL, Q[:16].reshape(4, 4, 6)), T[:16].reshape(4, 4, 4, 4))


def test_one_chain_and_one_link_give_the_full_calls_numbers():
    """pose_beam_jacobian and _link are shortcuts for the servo, the design walk and the IK: bit for bit
    what fk, beam, geometric_jacobian and dh_transforms give, also with offsets, an odd mount and a batch."""
    from dual_psd_calib.core.kinematics import _link, dh_transforms, pose_beam_jacobian
    rng = np.random.default_rng(12)
    Q, D = random_q(rng, 9), random_delta(rng, 9)
    for q, delta in [(Q[0], None), (Q[1], D[1]), (Q, D[2])]:
        T, o, d, J = pose_beam_jacobian(MODEL, q, delta, ODD_MOUNT)
        np.testing.assert_array_equal(T, fk(MODEL, q, delta))
        ob, db = beam(MODEL, q, delta, mount=ODD_MOUNT)
        np.testing.assert_array_equal(o, ob)
        np.testing.assert_array_equal(d, db)
        np.testing.assert_array_equal(J, geometric_jacobian(MODEL, q, delta))
    hayati = dataclasses.replace(MODEL, beta_rad=np.radians([0.0, 0.3, -0.2, 0.0, 0.1, 0.0]))
    for model in (MODEL, hayati):
        for theta in rng.uniform(-7.0, 7.0, (20, 6)):
            A = dh_transforms(model, theta)
            for i in range(6):
                np.testing.assert_array_equal(_link(model, i, theta[i]), A[i])


# ---------------------------------------------------------- Jacobians

def fd_flange_jacobian(model, q, delta=None, h=1e-6):
    R0 = fk(model, q, delta)[:3, :3]
    J = np.empty((6, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        Tp, Tm = fk(model, q + e, delta), fk(model, q - e, delta)
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, i] = vee((Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ R0.T)
    return J


def test_geometric_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    Q = random_q(rng, 50)
    D = random_delta(rng, 50)
    J = geometric_jacobian(MODEL, Q, D)
    for i in range(50):
        Jfd = fd_flange_jacobian(MODEL, Q[i], D[i])
        assert np.max(np.abs(J[i] - Jfd)) <= 1e-6 * np.max(np.abs(Jfd))
        # Both halves separately (the angular part is O(1), the linear part O(0.5 m)).
        assert np.max(np.abs(J[i, 3:] - Jfd[3:])) <= 1e-6
        assert np.max(np.abs(J[i, :3] - Jfd[:3])) <= 1e-6 * np.max(np.abs(Jfd[:3]))


def test_beam_jacobians_match_finite_differences_with_odd_mount():
    rng = np.random.default_rng(5)
    Q = random_q(rng, 30)
    delta = random_delta(rng, 1)[0]
    h = 1e-6
    o, d, Jo, Jd, R = beam_jacobians(MODEL, Q, delta, mount=ODD_MOUNT)
    ob, db = beam(MODEL, Q, delta, mount=ODD_MOUNT)
    np.testing.assert_allclose(o, ob, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d, db, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(R, fk(MODEL, Q, delta)[:, :3, :3], rtol=0, atol=1e-15)
    # The odd mount really moves the beam away from the flange X axis.
    assert np.max(np.abs(d - R[:, :, 0])) > 1e-3
    assert np.max(np.abs(o - fk(MODEL, Q, delta)[:, :3, 3])) > 1e-3
    for i, q in enumerate(Q):
        Jo_fd = np.empty((3, 6))
        Jd_fd = np.empty((3, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            op, dp = beam(MODEL, q + e, delta, mount=ODD_MOUNT)
            om, dm = beam(MODEL, q - e, delta, mount=ODD_MOUNT)
            Jo_fd[:, k] = (op - om) / (2 * h)
            Jd_fd[:, k] = (dp - dm) / (2 * h)
        assert np.max(np.abs(Jo[i] - Jo_fd)) <= 1e-6 * np.max(np.abs(Jo_fd))
        assert np.max(np.abs(Jd[i] - Jd_fd)) <= 1e-6 * np.max(np.abs(Jd_fd))


@pytest.mark.parametrize("beta2_deg", [0.0, 0.3])
def test_dh_parameter_jacobians_match_finite_differences(beta2_deg):
    """The beam's derivatives w.r.t. the 30 DH parameters (theta, a, alpha, d, beta of each link) against
    central differences of the FK of the corrected model, on a model with and without a Hayati beta; a
    subset of the columns, in any order, is those columns."""
    from dual_psd_calib.core.kinematics import _beam_of, _beam_parameter_jacobians, _chain, corrected_model
    model = dataclasses.replace(MODEL, beta_rad=np.array([0.0, beta2_deg * DEG, 0.0, 0.0, 0.0, 0.0]),
                                alpha_rad=MODEL.alpha_rad + 0.01)
    Q = random_q(np.random.default_rng(21), 12)
    F = _chain(model, Q)
    o, d = _beam_of(F, ODD_MOUNT)
    Jo, Jd = _beam_parameter_jacobians(model, F, o, d)
    assert Jo.shape == Jd.shape == (3, 30, 12)
    h = 1e-7
    for c in range(30):
        e = np.zeros(30)
        e[c] = h
        op, dp = (beam(corrected_model(model, e), Q, mount=ODD_MOUNT))
        om, dm = (beam(corrected_model(model, -e), Q, mount=ODD_MOUNT))
        np.testing.assert_allclose(Jo[:, c].T, (op - om) / (2 * h), rtol=0, atol=1e-7)
        np.testing.assert_allclose(Jd[:, c].T, (dp - dm) / (2 * h), rtol=0, atol=1e-7)
    cols = [25, 7, 13, 0, 19, 14]
    So, Sd = _beam_parameter_jacobians(model, F, o, d, cols)
    np.testing.assert_array_equal(So, Jo[:, cols])
    np.testing.assert_array_equal(Sd, Jd[:, cols])


def test_corrected_model_is_the_checked_constructors_model():
    """corrected_model skips __post_init__ (a fit builds one per evaluation): its fields and the state the
    kinematics reads (the DH basis, theta's zero, has_beta) are those of dataclasses.replace, which runs it;
    and the mount's unchecked vectors are those of the LaserMount the same parameters make."""
    from dual_psd_calib.core.kinematics import corrected_model
    rng = np.random.default_rng(31)
    for beta in (np.zeros(6), np.array([0.0, 0.3 * DEG, 0.0, 0.0, -0.1 * DEG, 0.0])):
        model = dataclasses.replace(MODEL, beta_rad=beta)
        c = rng.normal(size=(5, 6)) * 1e-3
        fast = corrected_model(model, c)
        slow = dataclasses.replace(model, zero_offsets_rad=model.zero_offsets_rad + c[0], a_m=model.a_m + c[1],
                                   alpha_rad=model.alpha_rad + c[2], d_m=model.d_m + c[3],
                                   beta_rad=model.beta_rad + c[4])
        assert type(fast) is RobotModel and fast.has_beta and slow.has_beta
        for f in dataclasses.fields(RobotModel):
            a, b = getattr(fast, f.name), getattr(slow, f.name)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b)
                assert not a.flags.writeable
            else:
                assert a == b, f.name
        for a, b in zip(fast._dh_basis, slow._dh_basis):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(fast._theta_zero_rad, slow._theta_zero_rad)
        Q = random_q(rng, 5)
        np.testing.assert_array_equal(fk(fast, Q), fk(slow, Q))
        assert corrected_model(model, np.zeros(30)) is model
    assert not corrected_model(MODEL, np.r_[np.ones(6), np.zeros(24)]).has_beta
    for b1, b2, oy, oz in ((0.0, 0.0, 0.0, 0.0), (0.01, -0.02, 0.003, -0.002), (-0.3, 0.2, -0.04, 0.05)):
        np.testing.assert_allclose(LaserMount.vectors_of_params(b1, b2, oy, oz),
                                   LaserMount.from_params(b1, b2, oy, oz)._vectors, rtol=0, atol=1e-16)


def test_beam_jacobians_consistent_with_flange_jacobian():
    """J_o = J_v - [o - p_e]x J_w and J_d = -[d]x J_w (rigid-body transport)."""
    rng = np.random.default_rng(8)
    for q in random_q(rng, 10):
        J = geometric_jacobian(MODEL, q)
        pe = fk(MODEL, q)[:3, 3]
        o, d, Jo, Jd, _ = beam_jacobians(MODEL, q, mount=ODD_MOUNT)
        np.testing.assert_allclose(Jo, J[:3] + np.cross(J[3:].T, o - pe).T, rtol=0, atol=1e-13)
        np.testing.assert_allclose(Jd, np.cross(J[3:].T, d).T, rtol=0, atol=1e-13)


# ----------------------------------------------------------------- IK

def _closest(sols, q):
    return np.min(np.max(np.abs(wrap(sols - q)), axis=1))


def test_ik_round_trip_random_poses():
    rng = np.random.default_rng(2024)
    Q = random_q(rng, 200, scale=0.9)
    D = random_delta(rng, 200, max_deg=2.0)
    n_eight = 0
    for q, delta in zip(Q, D):
        T = fk(MODEL, q, delta)
        sols = ik(MODEL, T, delta)
        assert sols.ndim == 2 and sols.shape[1] == 6
        assert 1 <= len(sols) <= 8
        # Every branch reproduces T.
        back = fk(MODEL, sols, delta)
        assert np.max(np.abs(back - T)) < 1e-9
        # Readings are wrapped.
        assert np.all(np.abs(sols) <= np.pi + 1e-12)
        # The configuration we started from is one of them.
        assert _closest(sols, q) < 1e-8
        # Branches are distinct.
        for a, b in itertools.combinations(sols, 2):
            assert np.max(np.abs(wrap(a - b))) > 1e-6
        n_eight += len(sols) == 8
    # Generic poses (away from every singularity) have all 8 branches.
    assert n_eight >= 195


def test_ik_home_pose():
    sols = ik(MODEL, fk(MODEL, np.zeros(6)))
    assert len(sols) >= 1
    assert np.max(np.abs(fk(MODEL, sols) - fk(MODEL, np.zeros(6)))) < 1e-9
    assert _closest(sols, np.zeros(6)) < 1e-9


def test_ik_within_limits_filters_branches():
    rng = np.random.default_rng(99)
    some_dropped = False
    for q in random_q(rng, 100, scale=0.9):
        T = fk(MODEL, q)
        every = ik(MODEL, T)
        inside = ik(MODEL, T, within_limits=True)
        assert len(inside) >= 1
        assert np.all(MODEL.within_limits(inside))
        assert np.all(np.abs(fk(MODEL, inside) - T) < 1e-9)
        assert _closest(inside, q) < 1e-8
        expected = every[MODEL.within_limits(every)]
        assert len(inside) == len(expected)
        for s in inside:
            assert _closest(expected, s) < 1e-12
        some_dropped |= len(inside) < len(every)
    assert some_dropped


def test_ik_unreachable_pose_is_empty():
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.3]
    for kw in ({}, {"within_limits": True}):
        sols = ik(MODEL, T, **kw)
        assert isinstance(sols, np.ndarray)
        assert sols.shape == (0, 6)
    T = fk(MODEL, np.zeros(6))
    T[:3, 3] = [0.0, 2.0, 0.63]
    assert ik(MODEL, T, np.full(6, 0.01)).shape == (0, 6)


def test_ik_rejects_non_spherical_wrist():
    bad = dataclasses.replace(MODEL, a_m=np.array([0.0, 0.270, -0.070, 0.01, 0.0, 0.0]))
    with pytest.raises(KinematicsError):
        ik(bad, fk(bad, np.zeros(6)))


def test_ik_near_wrist_singularity_keeps_the_branch():
    q = np.array([0.3, 0.2, 0.1, 0.4, 1e-10, 0.5])
    T = fk(MODEL, q)
    sols = ik(MODEL, T)
    assert len(sols) >= 1
    # Some branch has the original arm (joints 1-3) and reproduces T; joints 4 and 6 only
    # matter through their sum at this pose.
    same_arm = sols[np.max(np.abs(wrap(sols[:, :3] - q[:3])), axis=1) < 1e-8]
    assert len(same_arm) >= 1
    assert np.max(np.abs(fk(MODEL, same_arm) - T)) < 1e-9


def test_ik_exactly_at_wrist_singularity():
    q = np.array([0.3, 0.2, 0.1, 0.4, 0.0, 0.5])
    T = fk(MODEL, q)
    sols = ik(MODEL, T)
    same_arm = sols[np.max(np.abs(wrap(sols[:, :3] - q[:3])), axis=1) < 1e-8]
    assert len(same_arm) >= 1
    assert np.max(np.abs(fk(MODEL, sols) - T)) < 1e-9
    # q4 + q6 is what the pose fixes.
    assert np.min(np.abs(wrap(same_arm[:, 3] + same_arm[:, 5] - 0.9))) < 1e-9


# ------------------------------------------------------ bad model input

def _packaged_raw():
    return yaml.safe_load(config_path("irb120.yaml").read_text())


def _write(tmp_path, raw, name="model.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw) if not isinstance(raw, str) else raw)
    return p


def _one_line_model_error(fn, *args, match=None):
    with pytest.raises(ModelError, match=match) as info:
        fn(*args)
    msg = str(info.value)
    assert msg and "\n" not in msg and "Traceback" not in msg
    return msg


def test_packaged_yaml_round_trips_through_from_dict(tmp_path):
    m = load_model(_write(tmp_path, _packaged_raw()))
    for k in ("a_m", "alpha_rad", "d_m", "theta_home_rad", "lower_rad", "upper_rad"):
        np.testing.assert_array_equal(getattr(m, k), getattr(MODEL, k))
    assert m.name == MODEL.name and m.joint_names == MODEL.joint_names


def test_missing_dh_key(tmp_path):
    raw = _packaged_raw()
    del raw["dh"]["d_m"]
    msg = _one_line_model_error(load_model, _write(tmp_path, raw), match="d_m")
    assert "missing" in msg
    _one_line_model_error(RobotModel.from_dict, raw, match="d_m")
    raw = _packaged_raw()
    del raw["dh"]
    _one_line_model_error(RobotModel.from_dict, raw, match="dh")
    _one_line_model_error(load_model, _write(tmp_path, raw, "nodh.yaml"), match="dh")


def test_five_values_instead_of_six(tmp_path):
    raw = _packaged_raw()
    raw["dh"]["a_m"] = raw["dh"]["a_m"][:5]
    _one_line_model_error(load_model, _write(tmp_path, raw), match="a_m")
    raw = _packaged_raw()
    raw["upper_rad"] = raw["upper_rad"][:5]
    _one_line_model_error(RobotModel.from_dict, raw, match="upper_rad")


def test_nan_value(tmp_path):
    text = config_path("irb120.yaml").read_text().replace(
        "d_m:            [0.290,", "d_m:            [.nan,")
    assert ".nan" in text
    _one_line_model_error(load_model, _write(tmp_path, text), match="d_m")
    raw = _packaged_raw()
    raw["lower_rad"][2] = float("nan")
    _one_line_model_error(RobotModel.from_dict, raw, match="lower_rad")
    raw = _packaged_raw()
    raw["dh"]["alpha_rad"][1] = "ninety"
    _one_line_model_error(RobotModel.from_dict, raw, match="alpha_rad")


def test_lower_above_upper(tmp_path):
    raw = _packaged_raw()
    raw["lower_rad"][1], raw["upper_rad"][1] = raw["upper_rad"][1], raw["lower_rad"][1]
    _one_line_model_error(load_model, _write(tmp_path, raw), match="limit")
    raw = _packaged_raw()
    raw["lower_rad"][4] = raw["upper_rad"][4]
    _one_line_model_error(RobotModel.from_dict, raw, match="limit")


def test_missing_file(tmp_path):
    missing = tmp_path / "nope" / "irb.yaml"
    msg = _one_line_model_error(load_model, missing)
    assert "no such file" in msg and str(missing) in msg


def test_invalid_yaml(tmp_path):
    p = _write(tmp_path, "name: x\ndh: {a_m: [0, 1,\n  d_m: [\n")
    _one_line_model_error(load_model, p, match="YAML")
    _one_line_model_error(load_model, _write(tmp_path, "- 1\n- 2\n", "list.yaml"), match="mapping")
    _one_line_model_error(RobotModel.from_dict, [1, 2, 3], match="mapping")


def test_bad_laser_and_joint_names():
    raw = _packaged_raw()
    raw["laser"] = {"origin_m": [0, 0], "direction": [1, 0, 0]}
    _one_line_model_error(RobotModel.from_dict, raw, match="laser")
    raw = _packaged_raw()
    raw["laser"] = {"origin_m": [0, 0, 0], "direction": [0, 0, 0]}
    _one_line_model_error(RobotModel.from_dict, raw, match="laser")
    raw = _packaged_raw()
    raw["joint_names"] = ["a", "b", "c", "d", "e", "e"]
    _one_line_model_error(RobotModel.from_dict, raw, match="joint names")


# -------------------------------------------------------- laser mount

def test_laser_mount_params_round_trip():
    p = {"b1": 0.01, "b2": -0.02, "oy": 0.003, "oz": -0.002}
    m = LaserMount.from_params(b1=p["b1"], b2=p["b2"], oy_m=p["oy"], oz_m=p["oz"])
    np.testing.assert_allclose(np.linalg.norm(m.direction), 1.0, atol=1e-15)
    np.testing.assert_allclose(m.direction, np.array([1.0, 0.01, -0.02]) / np.sqrt(1 + 1e-4 + 4e-4), atol=1e-15)
    got = m.params
    assert set(got) == set(p)
    for k in p:
        assert abs(got[k] - p[k]) < 1e-15
    again = LaserMount.from_params(b1=got["b1"], b2=got["b2"], oy_m=got["oy"], oz_m=got["oz"])
    np.testing.assert_allclose(again.origin_m, m.origin_m, atol=1e-15)
    np.testing.assert_allclose(again.direction, m.direction, atol=1e-15)
    assert LaserMount().params == {"b1": 0.0, "b2": 0.0, "oy": 0.0, "oz": 0.0}


def test_laser_mount_params_move_origin_along_beam():
    rng = np.random.default_rng(12)
    for _ in range(20):
        d = np.array([1.0, *rng.uniform(-0.2, 0.2, 2)]) * rng.uniform(0.5, 3.0)
        o = rng.uniform(-0.05, 0.05, 3)
        m = LaserMount(origin_m=o, direction=d)
        p = m.params
        back = LaserMount.from_params(b1=p["b1"], b2=p["b2"], oy_m=p["oy"], oz_m=p["oz"])
        np.testing.assert_allclose(back.direction, m.direction, atol=1e-15)
        assert back.origin_m[0] == 0.0
        # Same line: the origins differ only along the beam.
        r = back.origin_m - m.origin_m
        np.testing.assert_allclose(r - (r @ m.direction) * m.direction, 0.0, atol=1e-15)
    with pytest.raises(ModelError):
        LaserMount(direction=np.array([0.0, 1.0, 0.0])).params


def test_nearest_equivalent_joint_6_across_a_turn():
    """Joint 6 (+-400 deg) takes the reading a whole turn away when that is nearer; joints 1-5 cannot."""
    from dual_psd_calib.core.kinematics import nearest_equivalent
    q = np.radians([10.0, 0.0, 0.0, 0.0, 30.0, 178.0])
    ref = np.radians([10.0, 0.0, 0.0, 0.0, 30.0, -179.0])
    out = nearest_equivalent(MODEL, q, ref)
    assert np.degrees(out[5]) == pytest.approx(178.0 - 360.0)
    assert np.allclose(out[:5], q[:5])
    # Near the +400 deg limit the nearer equivalent (402 deg) is out of range: the one inside is taken.
    out = nearest_equivalent(MODEL, np.radians([0, 0, 0, 0, 0, 42.0]), np.radians([0, 0, 0, 0, 0, 399.0]))
    assert np.degrees(out[5]) == pytest.approx(402.0 - 360.0)
    # Joint 4 (+-160 deg) has one equivalent only: 170 deg stays 170 (out of range), not -190.
    out = nearest_equivalent(MODEL, np.radians([0, 0, 0, 170.0, 0, 0]), np.radians([0, 0, 0, 150.0, 0, 0]))
    assert np.degrees(out[3]) == pytest.approx(170.0)


def test_ik_near_returns_the_unwrapped_branch():
    q_true = np.radians([22.7, -3.1, 47.1, 153.4, 38.7, -185.0])
    sols = ik(MODEL, fk(MODEL, q_true), near=q_true)
    assert np.min(np.abs(sols - q_true).max(axis=1)) < 1e-9
    plain = ik(MODEL, fk(MODEL, q_true))                          # wrapped: joint 6 a turn away
    assert np.min(np.abs(plain - q_true).max(axis=1)) > 1.0
    assert np.min(np.abs(plain - (q_true + [0, 0, 0, 0, 0, 2 * np.pi])).max(axis=1)) < 1e-9


@pytest.mark.parametrize("key", ["a_m", "alpha_rad", "d_m", "theta_home_rad"])
def test_a_model_built_with_a_dh_vector_of_the_wrong_length_is_a_model_error(key):
    """Built in code (not from YAML, which checks first): a DH vector of 5 values is refused as a
    ModelError naming it, before anything is derived from it."""
    model = load_model(config_path("irb120.yaml"))
    with pytest.raises(ModelError, match=key):
        dataclasses.replace(model, **{key: getattr(model, key)[:5]})
