"""Forward kinematics, Jacobians and analytic IK of a standard-DH 6R arm.

Everything is vectorised over a leading batch axis: q has shape (N, 6) (or
(6,) for one configuration). Angles: theta = q + theta_home + delta.
"""

from __future__ import annotations

import numpy as np

from ..errors import KinematicsError
from .model import LaserMount, RobotModel


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; np.cross spends most of its time on axis bookkeeping."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _theta(model: RobotModel, q: np.ndarray, delta: np.ndarray | None) -> np.ndarray:
    theta = np.asarray(q, dtype=float) + model.theta_home_rad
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
    q = _wrap(theta - model.theta_home_rad - delta)
    ok = np.linalg.norm((fk(model, q, delta) - T).reshape(len(q), -1), axis=1) < tol
    q = q[ok]
    if near is not None:
        q = nearest_equivalent(model, q, near)
    if within_limits:
        q = q[model.within_limits(q)]
    # Drop duplicates (singular cases produce the same branch twice).
    if len(q) > 1:
        same = np.abs(_wrap(q[:, None, :] - q[None, :, :])).max(axis=-1) <= 1e-9
        first = np.argmax(same, axis=1)           # index of the first copy of each row
        q = q[first == np.arange(len(q))]
    return q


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
    fixed = dh_transforms(model, model.theta_home_rad + delta)        # Rz(home + delta) F_i, i = 1..6
    O = np.empty((8, 4, 4))
    O[0] = np.eye(4)
    O[1:7] = fixed
    L = np.eye(4)
    x = mount.direction / np.linalg.norm(mount.direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    L[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
    L[:3, 3] = mount.origin_m
    O[7] = L
    return O
