"""Forward kinematics, Jacobians and analytic IK of a standard-DH 6R arm.

Everything is vectorised over a leading batch axis: q has shape (N, 6) (or
(6,) for one configuration). Angles: theta = q + theta_home + delta.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from ..errors import KinematicsError
from .geometry import cross_cm
from .model import LaserMount, RobotModel


def _theta(model: RobotModel, q: np.ndarray, delta: np.ndarray | None) -> np.ndarray:
    theta = np.asarray(q, dtype=float) + model._theta_zero_rad          # theta_home + zero_offsets
    return theta if delta is None else theta + delta


# The kinematics is computed component-major: the batch is the last, contiguous axis, so every numpy
# operation runs over all configurations at once (with the batch first, operations over the 3- and
# 4-long inner axes of millions of tiny matrices are several times slower at 10 000 configurations).


def _dh_columns(model: RobotModel, theta_t: np.ndarray) -> np.ndarray:
    """Link transforms of joint angles theta_t (6, N), component-major, without the constant last row
    (0, 0, 0, 1): (6, 3 rows, 4 columns, N). Rows x and y are linear in cos and sin of theta, row z is
    constant (``model._dh_basis``): a few numpy operations instead of one per matrix entry."""
    Kc, Ks, row_z = model._dh_basis
    A = np.empty((6, 3, 4, theta_t.shape[-1]))
    np.multiply(np.cos(theta_t)[:, None, None], Kc, out=A[:, :2])     # rows x and y: cos Kc + sin Ks
    A[:, :2] += np.sin(theta_t)[:, None, None] * Ks
    A[:, 2] = row_z                                                    # row z does not depend on theta
    return A


def dh_transforms(model: RobotModel, theta: np.ndarray) -> np.ndarray:
    """Link transforms A_1..A_6 for joint angles theta (..., 6) -> (..., 6, 4, 4)."""
    theta = np.asarray(theta, dtype=float)
    A = _dh_columns(model, theta.reshape(-1, 6).T)
    out = np.zeros((A.shape[-1], 6, 4, 4))
    out[:, :, :3, :] = np.moveaxis(A, -1, 0)
    out[:, :, 3, 3] = 1.0
    return out.reshape(theta.shape + (4, 4))


def _link(model: RobotModel, i: int, theta: float) -> np.ndarray:
    """Link transform A_(i+1) (4, 4) of one DH angle: dh_transforms' numbers for one link, without building
    all six (the analytic IK asks for 10 of them a pose)."""
    Kc, Ks, row_z = model._dh_basis
    A = np.zeros((4, 4))
    A[:2] = np.cos(theta) * Kc[i, :, :, 0]
    A[:2] += np.sin(theta) * Ks[i, :, :, 0]
    A[2] = row_z[i, :, 0]
    A[3, 3] = 1.0
    return A


_BASE_FRAME = np.eye(4, 3)[:, :, None]           # T_0: axes x, y, z and the origin, component-major


def _chain(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Frames T_0 (identity) .. T_6 (flange) of configurations q (..., 6), component-major:
    (7, 4, 3, N) = frame, column (x, y, z axes and origin), coordinate, configuration."""
    A = _dh_columns(model, _theta(model, q, delta).reshape(-1, 6).T)
    n = A.shape[-1]
    F = np.empty((7, 4, 3, n))
    F[0] = _BASE_FRAME
    for i in range(6):
        # T_(i+1) = T_i A_i: column j of it is sum_k (column k of T_i) A_i[k, j], plus T_i's origin for j = 3.
        np.einsum("kcn,kjn->jcn", F[i, :3], A[i], out=F[i + 1])
        F[i + 1, 3] += F[i, 3]
    return F


def _to_matrices(F: np.ndarray, lead: tuple) -> np.ndarray:
    """Component-major frames (k, 4, 3, N) as homogeneous matrices (lead..., k, 4, 4)."""
    T = np.empty((F.shape[-1], F.shape[0], 4, 4))
    T[:, :, :3, :] = F.transpose(3, 0, 2, 1)
    T[:, :, 3, :3] = 0.0
    T[:, :, 3, 3] = 1.0
    return T.reshape(lead + (F.shape[0], 4, 4))


def frames(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Base-to-frame transforms T_0 (identity) .. T_6 (flange): (..., 7, 4, 4)."""
    q = np.asarray(q, dtype=float)
    return _to_matrices(_chain(model, q, delta), q.shape[:-1])


def fk(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Flange pose {E} in the base frame: (..., 4, 4)."""
    q = np.asarray(q, dtype=float)
    return _to_matrices(_chain(model, q, delta)[6:], q.shape[:-1])[..., 0, :, :]


def geometric_jacobian(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Flange Jacobian [v; w] (base frame) w.r.t. the six joint angles: (..., 6, 6)."""
    q = np.asarray(q, dtype=float)
    return _geometric_jacobian_of(_chain(model, q, delta), q.shape[:-1])


def _geometric_jacobian_of(F: np.ndarray, lead: tuple) -> np.ndarray:
    z = F[:6, 2].transpose(1, 0, 2)                       # joint axes z_0..z_5: (3, 6, N)
    J = np.concatenate([cross_cm(z, F[6, 3][:, None] - F[:6, 3].transpose(1, 0, 2)), z])
    return np.moveaxis(J, -1, 0).reshape(lead + (6, 6))


def pose_beam_jacobian(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None,
                       mount: LaserMount | None = None):
    """fk, beam and geometric_jacobian of q (..., 6) from one forward-kinematics chain (the same numbers as
    the three calls, which build three chains: a servo or design walk asks for all three every step)."""
    q = np.asarray(q, dtype=float)
    lead = q.shape[:-1]
    F = _chain(model, q, delta)
    o, d = _beam_of(F, model.laser if mount is None else mount)
    return (_to_matrices(F[6:], lead)[..., 0, :, :], _batch_first(o, lead), _batch_first(d, lead),
            _geometric_jacobian_of(F, lead))


def _beam_of(F: np.ndarray, mount: LaserMount) -> tuple[np.ndarray, np.ndarray]:
    """Beam origin and direction (3, N) of component-major frames F (from _chain)."""
    return _beam_of_vectors(F, mount._vectors)


def _beam_of_vectors(F: np.ndarray, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """_beam_of for the mount's origin and unit direction in the flange frame, (2, 3)."""
    # Both vectors in one pass over the flange axes R (3 columns, 3, N).
    od = np.einsum("vc,cin->vin", vectors, F[6, :3])
    od[0] += F[6, 3]
    return od[0], od[1]


def _combine(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """sum_c v[c] R[c] of component-major axes R (3, 3, N): a rotation applied to a fixed vector.

    Written out rather than v @ R: at thousands of configurations OpenBLAS would run that on several
    threads, which spin-wait afterwards and slow everything else on a loaded machine."""
    out = v[0] * R[0]
    for c in (1, 2):
        if v[c] != 0.0:
            out += v[c] * R[c]
    return out


def _beam_joint_jacobians(F: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d o / d q and d d / d q, component-major (3, 6, N): joint i turns everything beyond it about
    z_(i-1) through p_(i-1): do = z x (o - p), dd = z x d."""
    z = F[:6, 2].transpose(1, 0, 2)
    p = F[:6, 3].transpose(1, 0, 2)
    return cross_cm(z, o[:, None] - p), cross_cm(z, d[:, None])


def _batch_first(a: np.ndarray, lead: tuple) -> np.ndarray:
    """A component-major array (..., N) as (lead..., ...)."""
    return np.ascontiguousarray(a.transpose((a.ndim - 1,) + tuple(range(a.ndim - 1)))).reshape(lead + a.shape[:-1])


def beam(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None,
         mount: LaserMount | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World beam origin and unit direction, each (..., 3)."""
    q = np.asarray(q, dtype=float)
    o, d = _beam_of(_chain(model, q, delta), model.laser if mount is None else mount)
    return _batch_first(o, q.shape[:-1]), _batch_first(d, q.shape[:-1])


def beam_jacobians(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None,
                   mount: LaserMount | None = None):
    """Beam (o, d) and their Jacobians w.r.t. the joint angles.

    Returns o (..., 3), d (..., 3), J_o (..., 3, 6), J_d (..., 3, 6), plus
    the flange rotation R (..., 3, 3) that the mount derivatives need.
    Joint i turns everything beyond it about z_{i-1} through p_{i-1}:
    do = z x (o - p), dd = z x d.
    """
    q = np.asarray(q, dtype=float)
    lead = q.shape[:-1]
    F = _chain(model, q, delta)
    o, d = _beam_of(F, model.laser if mount is None else mount)
    J_o, J_d = _beam_joint_jacobians(F, o, d)
    R = F[6, :3].transpose(1, 0, 2)                      # (row, column, N)
    return tuple(_batch_first(a, lead) for a in (o, d, J_o, J_d, R))


# The geometric parameters the full model scope can estimate, in the column order of
# ``_beam_parameter_jacobians``: corrections to the model's theta (= the zero offsets), a, alpha, d, beta.
GEOMETRY_KINDS = ("delta", "a", "alpha", "d", "beta")


class _MotionLayout(NamedTuple):
    """Where the motions of DH-parameter columns come from in the frames F (see _parameter_motions)."""
    turns: np.ndarray          # positions (in ``columns``) of the turns: theta, alpha, beta
    turn_frames: np.ndarray    # the frame whose axis and origin each turn is about / through
    turn_axes: np.ndarray      # that axis: 2 (z_(i-1)) for theta, 0 (x) for alpha, 1 (y) for beta
    turn_tilted: np.ndarray    # rows of the turns whose axis is x of F_i (alpha): tilted by beta_i
    slides: np.ndarray         # positions of the slides: a, d
    slide_frames: np.ndarray
    slide_axes: np.ndarray     # 0 (x of F_i) for a, 2 (z_(i-1)) for d
    slide_tilted: np.ndarray   # rows of the slides along x of F_i (a)
    tilt_joints: tuple         # the joints of the tilted turns and slides (for beta_i)


@functools.lru_cache(maxsize=32)
def _motion_layout(columns: tuple) -> _MotionLayout:
    """The index arrays of _parameter_motions for ``columns``: computed once per column set (a fit asks
    for the same columns every linearisation)."""
    kinds, joints = np.divmod(np.asarray(columns, dtype=int), 6)
    turn = np.isin(kinds, (0, 2, 4))
    t, sl = np.flatnonzero(turn), np.flatnonzero(~turn)
    # theta_i and d_i act about / along z_(i-1) (frame i-1, 0-based i), the others at F_i (frame i).
    frame = np.where(np.isin(kinds, (0, 3)), joints, joints + 1)
    axis = np.select([kinds == 1, kinds == 2, kinds == 4], [0, 0, 1], 2)
    lay = _MotionLayout(t, frame[t], axis[t], np.flatnonzero(kinds[t] == 2), sl, frame[sl], axis[sl],
                        np.flatnonzero(kinds[sl] == 1), (joints[t][kinds[t] == 2], joints[sl][kinds[sl] == 1]))
    for a in (*lay[:-1], *lay.tilt_joints):
        a.flags.writeable = False          # shared by every caller (the cache)
    return lay


def _parameter_motions(model: RobotModel, F: np.ndarray, columns=range(30)):
    """How the DH parameters ``columns`` (indices of the 30, GEOMETRY_KINDS x joints 1..6) move the arm
    beyond their link, component-major: the turns (theta, alpha, beta) as unit axes and points on them
    (3, m_t, N) each, the slides (a, d) as unit axes (3, m_s, N); and the positions of each in
    ``columns`` (``_motion_layout``).

    Link i is Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i) Ry(beta_i): theta_i turns about z_(i-1),
    d_i slides along it, a_i slides along x of the link's DH frame F_i = T_i Ry(-beta_i), alpha_i
    and beta_i turn about x and y of F_i through its origin. The one home of that geometry: the beam's
    Jacobians (_beam_parameter_jacobians) and the identification's residual Jacobian are built from it.
    """
    lay = _motion_layout(tuple(int(c) for c in columns))
    turn_axes = F[lay.turn_frames, lay.turn_axes]                 # (m_t, 3, N)
    slide_axes = F[lay.slide_frames, lay.slide_axes]
    if model.has_beta:
        # x of F_i = x of T_i Ry(-beta_i) = x cos(beta_i) + z sin(beta_i) of T_i
        for axes, frame_of, rows, joints in ((turn_axes, lay.turn_frames, lay.turn_tilted, lay.tilt_joints[0]),
                                             (slide_axes, lay.slide_frames, lay.slide_tilted, lay.tilt_joints[1])):
            if rows.size:
                b = model.beta_rad[joints][:, None, None]
                fr = frame_of[rows]
                axes[rows] = F[fr, 0] * np.cos(b) + F[fr, 2] * np.sin(b)
    return (turn_axes.transpose(1, 0, 2), F[lay.turn_frames, 3].transpose(1, 0, 2),
            slide_axes.transpose(1, 0, 2), lay)


def _beam_parameter_jacobians(model: RobotModel, F: np.ndarray, o: np.ndarray, d: np.ndarray,
                              columns=range(30)):
    """d o / d p and d d / d p for the DH parameters (theta_i, a_i, alpha_i, d_i, beta_i), component-major
    (3, len(columns), N): ``columns`` index the 30 of them, grouped as GEOMETRY_KINDS x joints 1..6.
    From _parameter_motions: a turn about axis z through p moves o by z x (o - p) and d by z x d, a
    slide along z moves o by z."""
    z, p, s, lay = _parameter_motions(model, F, columns)
    n = F.shape[-1]
    J_o = np.zeros((3, len(lay.turns) + len(lay.slides), n))
    J_d = np.zeros_like(J_o)
    J_o[:, lay.turns] = cross_cm(z, o[:, None] - p)
    J_d[:, lay.turns] = cross_cm(z, d[:, None])
    J_o[:, lay.slides] = s
    return J_o, J_d


def corrected_model(model: RobotModel, corrections: np.ndarray) -> RobotModel:
    """``model`` with additive corrections (30, GEOMETRY_KINDS x joints) to zero offsets, a, alpha, d, beta."""
    c = np.asarray(corrections, dtype=float).reshape(5, 6)
    if not c.any():
        return model
    return model._with_geometry(model.zero_offsets_rad + c[0], model.a_m + c[1], model.alpha_rad + c[2],
                                model.d_m + c[3], model.beta_rad + c[4])


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def nearest_equivalent(model: RobotModel, q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Each joint value of q (..., 6) moved by a whole number of turns to the one nearest q_ref, within limits.

    A joint whose range spans more than a turn (the IRB120's joint 6 turns
    +-400 deg) reaches the same DH angle at several readings: motion must use
    the one the arm is nearest to, or it winds a whole turn (or is refused at
    a limit it need not go near). Where no equivalent is within the limits,
    the nearest one is returned (and fails ``within_limits``).
    """
    q = np.asarray(q, dtype=float)
    ref = np.broadcast_to(np.asarray(q_ref, dtype=float), q.shape)
    turn = 2 * np.pi
    c = q + turn * np.round((ref - q) / turn)
    lo, hi = model.lower_rad, model.upper_rad
    # The nearest may lie beyond a limit while the next one (a turn the other way) is inside.
    c = np.where((c > hi) & (c - turn >= lo), c - turn, c)
    return np.where((c < lo) & (c + turn <= hi), c + turn, c)


def ik(model: RobotModel, T: np.ndarray, delta: np.ndarray | None = None,
       *, within_limits: bool = False, tol: float = 1e-9, near: np.ndarray | None = None) -> np.ndarray:
    """All analytic IK branches (up to 8) of one flange pose T (4, 4).

    Valid for arms with a spherical wrist in the IRB120 arrangement
    (a1 = 0 shoulder, a2, a3/d4 elbow, intersecting wrist axes, d6 flange).
    Returns readings q (K, 6) with q = theta - theta_home - delta, each
    wrapped to [-pi, pi), or, given ``near`` (the current readings), each
    joint the equivalent nearest to it within the limits (multi-turn joints);
    every branch is verified by FK to ``tol``.
    """
    T = np.asarray(T, dtype=float)
    if model.has_beta or not _spherical(model, 1e-12) or _twist_error(model) > 1e-12:
        return _ik_refined(model, T, delta, within_limits=within_limits, tol=tol, near=near)
    if not (abs(model.a_m[0]) < 1e-12 and abs(model.a_m[3]) < 1e-12 and abs(model.a_m[4]) < 1e-12
            and abs(model.d_m[1]) < 1e-12 and abs(model.d_m[2]) < 1e-12 and abs(model.d_m[4]) < 1e-12):
        raise KinematicsError(f"model {model.name}: analytic IK needs a spherical wrist (IRB120-like DH)")
    delta = np.zeros(6) if delta is None else np.asarray(delta, dtype=float)
    R, p = T[:3, :3], T[:3, 3]
    pw = p - model.d_m[5] * R[:, 2]           # wrist centre
    a2, a3, d4 = model.a_m[1], model.a_m[2], model.d_m[3]
    rho = np.hypot(a3, d4)
    beta = np.arctan2(d4, a3)
    sols = []
    base = np.arctan2(pw[1], pw[0])
    for th1 in (base, base + np.pi):
        A1 = _link(model, 0, th1)
        pw1 = A1[:3, :3].T @ (pw - A1[:3, 3])    # wrist centre in frame 1 (arm plane x1-y1)
        r2 = pw1[0] ** 2 + pw1[1] ** 2
        k = (r2 - a2 ** 2 - rho ** 2) / (2 * a2)
        if abs(k) > rho * (1 + 1e-12):
            continue
        acos = np.arccos(np.clip(k / rho, -1.0, 1.0))
        for th3 in (beta + acos, beta - acos):
            u = a2 + a3 * np.cos(th3) + d4 * np.sin(th3)
            v = a3 * np.sin(th3) - d4 * np.cos(th3)
            th2 = np.arctan2(pw1[1], pw1[0]) - np.arctan2(v, u)
            T3 = A1 @ _link(model, 1, th2) @ _link(model, 2, th3)
            # R36 = Rz(th4) Rx(alpha4) Rz(th5) Rx(alpha5) Rz(th6); for alpha4 = -alpha5
            # = -90 deg this is Rz(th4) Ry(th5) Rz(th6) (ZYZ Euler angles).
            R36 = T3[:3, :3].T @ R
            s5 = np.hypot(R36[0, 2], R36[1, 2])
            for sign in (1.0, -1.0):
                th5 = np.arctan2(sign * s5, R36[2, 2])
                # At the wrist singularity only th4 + th6 is fixed: put it all in th6.
                th4 = np.arctan2(sign * R36[1, 2], sign * R36[0, 2]) if s5 > 1e-12 else 0.0
                # th6 from what th4 and th5 leave, not from its own small entries:
                # near the singularity those carry large relative errors.
                c4, s4, c5, s5_ = np.cos(th4), np.sin(th4), np.cos(th5), np.sin(th5)
                R45 = np.array([[c4 * c5, -s4, c4 * s5_], [s4 * c5, c4, s4 * s5_], [-s5_, 0.0, c5]])
                R6 = R45.T @ R36
                th6 = np.arctan2(R6[1, 0], R6[0, 0])
                sols.append([th1, th2, th3, th4, th5, th6])
    if not sols:
        return np.zeros((0, 6))
    theta = np.array(sols)
    q = _wrap(theta - model.theta_home_rad - model.zero_offsets_rad - delta)
    ok = np.linalg.norm((fk(model, q, delta) - T).reshape(len(q), -1), axis=1) < tol
    return _branches(model, q[ok], near, within_limits)


def _branches(model: RobotModel, q: np.ndarray, near: np.ndarray | None, within_limits: bool) -> np.ndarray:
    """IK solutions as the caller asked for them: multi-turn joints nearest ``near``, within the limits, each
    branch once (singular cases produce the same branch twice)."""
    if near is not None:
        q = nearest_equivalent(model, q, near)
    if within_limits:
        q = q[model.within_limits(q)]
    if len(q) > 1:
        same = np.abs(_wrap(q[:, None, :] - q[None, :, :])).max(axis=-1) <= 1e-9
        first = np.argmax(same, axis=1)           # index of the first copy of each row
        q = q[first == np.arange(len(q))]
    return q


# A real or calibrated arm deviates from the IRB120 structure by fractions of a millimetre; Newton from
# the analytic solution converges (checked to 1 mm, 0.1 deg); far beyond, it is no IRB120-like arm.
_NEAR_SPHERICAL_M = 5e-3


def _spherical(model: RobotModel, tol: float) -> bool:
    return bool(abs(model.a_m[0]) < tol and abs(model.a_m[3]) < tol and abs(model.a_m[4]) < tol
                and abs(model.d_m[1]) < tol and abs(model.d_m[2]) < tol and abs(model.d_m[4]) < tol)


def _twist_error(model: RobotModel) -> float:
    """How far the twists are from multiples of 90 deg (the analytic IK's arrangement), rad."""
    q = np.pi / 2
    return float(np.max(np.abs(model.alpha_rad - np.round(model.alpha_rad / q) * q)))


def refine_ik(model: RobotModel, T: np.ndarray, q0: np.ndarray, delta: np.ndarray | None = None,
              iterations: int = 20, tol: float = 1e-13) -> np.ndarray:
    """Newton iterations on ``model``'s own FK from readings q0 (6,) to the flange pose T.

    For a model that is not exactly the analytic structure (DH errors, a Hayati angle): its analytic
    IK is solved for the nearest IRB120-like structure, then refined here. The pose error is the
    position error and the rotation vector of T_R R^T; the update is the geometric Jacobian's solve.
    """
    q = np.array(q0, dtype=float)
    for _ in range(iterations):
        Tq = fk(model, q, delta)
        dp = T[:3, 3] - Tq[:3, 3]
        Re = T[:3, :3] @ Tq[:3, :3].T
        w = 0.5 * np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])
        err = np.r_[dp, w]
        if np.max(np.abs(err)) < tol:
            break
        J = geometric_jacobian(model, q, delta)
        q = q + np.linalg.lstsq(J, err, rcond=None)[0]
    return q


def _ik_refined(model, T, delta, *, within_limits, tol, near=None):
    if np.max(np.abs(model.beta_rad)) > 0.01 or _twist_error(model) > 0.01 \
            or not _spherical(model, _NEAR_SPHERICAL_M):
        raise KinematicsError(f"model {model.name}: analytic IK needs a spherical wrist (IRB120-like DH)")
    a, dd = model.a_m.copy(), model.d_m.copy()
    a[[0, 3, 4]] = 0.0
    dd[[1, 2, 4]] = 0.0
    q90 = np.pi / 2
    ideal = dataclasses.replace(model, a_m=a, d_m=dd, beta_rad=np.zeros(6),
                                alpha_rad=np.round(model.alpha_rad / q90) * q90)
    start = ik(ideal, T, delta, tol=5e-2)     # only a start: the refined branches are checked below
    if not len(start):
        return np.zeros((0, 6))
    q = np.array([refine_ik(model, T, s, delta) for s in start])
    ok = np.linalg.norm((fk(model, q, delta) - T).reshape(len(q), -1), axis=1) < tol
    return _branches(model, _wrap(q[ok]), near, within_limits)


def urdf_origins(model: RobotModel, delta: np.ndarray | None = None,
                 mount: LaserMount | None = None) -> np.ndarray:
    """The fixed transforms of a URDF chain equal to the DH model with offsets ``delta``: (8, 4, 4).

    URDF joint i turns its child by ``Rz(q_i)`` (q: the controller reading)
    after its fixed ``<origin>`` O_i. With theta_i = q_i + theta_home_i +
    delta_i, Rz(theta_i) = Rz(q_i) Rz(theta_home_i + delta_i), so O_1 = I
    (the base), O_(i+1) = Rz(theta_home_i + delta_i) Tz(d_i) Tx(a_i) Rx(alpha_i),
    O_7 the flange's fixed joint, and O_8 the laser's (origin at the mount
    origin, x along the beam). ``fk(q) = O_1 Rz(q_1) O_2 ... Rz(q_6) O_7``.
    """
    delta = np.zeros(6) if delta is None else np.asarray(delta, dtype=float)
    mount = model.laser if mount is None else mount
    fixed = dh_transforms(model, model.theta_home_rad + model.zero_offsets_rad + delta)   # Rz(home + delta) F_i
    origins = np.empty((8, 4, 4))
    origins[0] = np.eye(4)
    origins[1:7] = fixed
    L = np.eye(4)
    x = mount.direction / np.linalg.norm(mount.direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    L[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
    L[:3, 3] = mount.origin_m
    origins[7] = L
    return origins
