"""Forward kinematics, Jacobians and analytic IK of a standard-DH 6R arm.

Everything is vectorised over a leading batch axis: q has shape (N, 6) (or
(6,) for one configuration). Angles: theta = q + theta_home + delta.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import KinematicsError
from .model import LaserMount, RobotModel


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; np.cross spends most of its time on axis bookkeeping."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _theta(model: RobotModel, q: np.ndarray, delta: np.ndarray | None) -> np.ndarray:
    theta = np.asarray(q, dtype=float) + model.theta_home_rad + model.zero_offsets_rad
    return theta if delta is None else theta + np.asarray(delta, dtype=float)


def dh_transforms(model: RobotModel, theta: np.ndarray) -> np.ndarray:
    """Link transforms A_1..A_6 for joint angles theta (..., 6) -> (..., 6, 4, 4)."""
    theta = np.asarray(theta, dtype=float)
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(model.alpha_rad), np.sin(model.alpha_rad)
    A = np.zeros(theta.shape + (4, 4))
    A[..., 0, 0] = ct
    A[..., 0, 1] = -st * ca
    A[..., 0, 2] = st * sa
    A[..., 0, 3] = model.a_m * ct
    A[..., 1, 0] = st
    A[..., 1, 1] = ct * ca
    A[..., 1, 2] = -ct * sa
    A[..., 1, 3] = model.a_m * st
    A[..., 2, 1] = sa
    A[..., 2, 2] = ca
    A[..., 2, 3] = model.d_m
    A[..., 3, 3] = 1.0
    if model.has_beta:
        # Hayati: A_i <- A_i Ry(beta_i); only the rotation columns x and z change.
        cb, sb = np.cos(model.beta_rad), np.sin(model.beta_rad)
        x, z = A[..., :3, 0].copy(), A[..., :3, 2].copy()
        A[..., :3, 0] = x * cb[:, None] - z * sb[:, None]
        A[..., :3, 2] = x * sb[:, None] + z * cb[:, None]
    return A


def frames(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Base-to-frame transforms T_0 (identity) .. T_6 (flange): (..., 7, 4, 4)."""
    A = dh_transforms(model, _theta(model, q, delta))
    T = np.empty(A.shape[:-3] + (7, 4, 4))
    T[..., 0, :, :] = np.eye(4)
    for i in range(6):
        T[..., i + 1, :, :] = T[..., i, :, :] @ A[..., i, :, :]
    return T


def fk(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Flange pose {E} in the base frame: (..., 4, 4)."""
    return frames(model, q, delta)[..., 6, :, :]


def geometric_jacobian(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """Flange Jacobian [v; w] (base frame) w.r.t. the six joint angles: (..., 6, 6)."""
    T = frames(model, q, delta)
    z = T[..., :6, :3, 2]                     # joint axes z_0..z_5
    p = T[..., :6, :3, 3]                     # their origins
    pe = T[..., 6, :3, 3][..., None, :]
    J = np.empty(T.shape[:-3] + (6, 6))
    J[..., :3, :] = np.swapaxes(_cross(z, pe - p), -1, -2)
    J[..., 3:, :] = np.swapaxes(z, -1, -2)
    return J


def beam(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None,
         mount: LaserMount | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World beam origin and unit direction, each (..., 3)."""
    mount = model.laser if mount is None else mount
    T = fk(model, q, delta)
    R, p = T[..., :3, :3], T[..., :3, 3]
    return p + R @ mount.origin_m, R @ mount.direction


def beam_jacobians(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None,
                   mount: LaserMount | None = None):
    """Beam (o, d) and their Jacobians w.r.t. the joint angles.

    Returns o (..., 3), d (..., 3), J_o (..., 3, 6), J_d (..., 3, 6), plus
    the flange rotation R (..., 3, 3) that the mount derivatives need.
    Joint i turns everything beyond it about z_{i-1} through p_{i-1}:
    do = z x (o - p), dd = z x d.
    """
    mount = model.laser if mount is None else mount
    T = frames(model, q, delta)
    R, pe = T[..., 6, :3, :3], T[..., 6, :3, 3]
    o = pe + R @ mount.origin_m
    d = R @ mount.direction
    z = T[..., :6, :3, 2]
    p = T[..., :6, :3, 3]
    J_o = np.swapaxes(_cross(z, o[..., None, :] - p), -1, -2)
    J_d = np.swapaxes(_cross(z, d[..., None, :]), -1, -2)
    return o, d, J_o, J_d, R


# The geometric parameters the full model scope can estimate, in the column order of
# ``beam_parameter_jacobians``: corrections to the model's theta (= the zero offsets), a, alpha, d, beta.
GEOMETRY_KINDS = ("delta", "a", "alpha", "d", "beta")


def beam_parameter_jacobians(model: RobotModel, q: np.ndarray, delta: np.ndarray | None = None,
                             mount: LaserMount | None = None):
    """Beam (o, d) and their Jacobians w.r.t. the 30 DH parameters (theta_i, a_i, alpha_i, d_i, beta_i).

    Returns o, d (N, 3), J_o, J_d (N, 3, 30), columns grouped as GEOMETRY_KINDS x joints 1..6, and the
    flange rotation R (N, 3, 3).
    Link i is Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i) Ry(beta_i): theta_i turns about z_(i-1),
    d_i slides along it, a_i slides along x of the link's DH frame F_i = T_i Ry(-beta_i), alpha_i
    and beta_i turn about x and y of F_i through its origin.
    """
    mount = model.laser if mount is None else mount
    q = np.atleast_2d(np.asarray(q, dtype=float))
    T = frames(model, q, delta)
    R, pe = T[:, 6, :3, :3], T[:, 6, :3, 3]
    o = pe + R @ mount.origin_m
    d = R @ mount.direction
    z_prev = T[:, :6, :3, 2]
    p_prev = T[:, :6, :3, 3]
    RF = T[:, 1:, :3, :3]
    if model.has_beta:
        cb, sb = np.cos(model.beta_rad), np.sin(model.beta_rad)
        xT, zT = RF[..., :, 0], RF[..., :, 2]
        xF = xT * cb[:, None] + zT * sb[:, None]        # columns of T_i Ry(-beta_i)
    else:
        xF = RF[..., :, 0]
    yF = RF[..., :, 1]
    pF = T[:, 1:, :3, 3]
    n = len(q)
    J_o = np.zeros((n, 3, 30))
    J_d = np.zeros((n, 3, 30))
    dop, dd_ = o[:, None, :] - p_prev, d[:, None, :]
    J_o[:, :, 0:6] = np.swapaxes(_cross(z_prev, dop), 1, 2)
    J_d[:, :, 0:6] = np.swapaxes(_cross(z_prev, dd_), 1, 2)
    J_o[:, :, 6:12] = np.swapaxes(xF, 1, 2)
    dof = o[:, None, :] - pF
    J_o[:, :, 12:18] = np.swapaxes(_cross(xF, dof), 1, 2)
    J_d[:, :, 12:18] = np.swapaxes(_cross(xF, dd_), 1, 2)
    J_o[:, :, 18:24] = np.swapaxes(z_prev, 1, 2)
    J_o[:, :, 24:30] = np.swapaxes(_cross(yF, dof), 1, 2)
    J_d[:, :, 24:30] = np.swapaxes(_cross(yF, dd_), 1, 2)
    return o, d, J_o, J_d, R


def corrected_model(model: RobotModel, corrections: np.ndarray) -> RobotModel:
    """``model`` with additive corrections (30, GEOMETRY_KINDS x joints) to zero offsets, a, alpha, d, beta."""
    c = np.asarray(corrections, dtype=float).reshape(5, 6)
    if not c.any():
        return model
    return dataclasses.replace(model, zero_offsets_rad=model.zero_offsets_rad + c[0], a_m=model.a_m + c[1],
                               alpha_rad=model.alpha_rad + c[2], d_m=model.d_m + c[3],
                               beta_rad=model.beta_rad + c[4])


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
        A1 = dh_transforms(model, np.array([th1, 0, 0, 0, 0, 0]))[0]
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
            th123 = np.array([th1, th2, th3, 0.0, 0.0, 0.0])
            T3 = np.eye(4)
            A = dh_transforms(model, th123)
            for i in range(3):
                T3 = T3 @ A[i]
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
