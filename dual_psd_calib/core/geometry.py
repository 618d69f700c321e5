"""Small rigid-body and line helpers shared by optics, design and identification."""

from __future__ import annotations

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation about a unit axis."""
    k = unit(axis)
    K = skew(k)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll), the inverse of :func:`rpy` (URDF's rpy)."""
    R = np.asarray(R, dtype=float)
    pitch = float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])))
    if np.hypot(R[0, 0], R[1, 0]) < 1e-12:          # gimbal lock: put all of the yaw into roll
        return float(np.arctan2(-R[1, 2], R[1, 1])), pitch, 0.0
    return float(np.arctan2(R[2, 1], R[2, 2])), pitch, float(np.arctan2(R[1, 0], R[0, 0]))


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (the ROS fixed-axis convention)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def perpendicular_basis(u: np.ndarray) -> np.ndarray:
    """A deterministic 3x2 orthonormal basis of the plane normal to u (3,), or of each of u (..., 3):
    (..., 3, 2)."""
    u = np.asarray(u, dtype=float)
    v = u / np.sqrt((u * u).sum(axis=-1, keepdims=True))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    near_z = np.abs(z) >= 0.9
    # e1 = helper x u with helper = z (or x when u is near z); e2 = u x e1. Written into one array:
    # at a few vectors numpy's call overhead is the cost.
    B = np.zeros(u.shape + (2,))
    e1, e2 = B[..., 0], B[..., 1]
    e1[..., 0] = np.where(near_z, 0.0, -y)
    e1[..., 1] = np.where(near_z, -z, x)
    e1[..., 2] = np.where(near_z, y, 0.0)
    e1 /= np.sqrt((e1 * e1).sum(axis=-1, keepdims=True))
    e2[..., 0] = y * e1[..., 2] - z * e1[..., 1]
    e2[..., 1] = z * e1[..., 0] - x * e1[..., 2]
    e2[..., 2] = x * e1[..., 1] - y * e1[..., 0]
    return B


def fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares line through points (N, 3): (centroid, unit direction)."""
    pts = np.asarray(points, dtype=float)
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c)
    return c, vt[0]


def distance_to_line(points: np.ndarray, point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    u = unit(direction)
    r = np.asarray(points, dtype=float) - point
    return np.linalg.norm(r - np.outer(r @ u, u), axis=-1)


def closest_line_to_rays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line closest to a bundle of nearly parallel rays.

    Direction: principal axis of the ray directions (sign-aligned to the
    first); point: the least-squares point closest to all rays.
    """
    d = unit(directions)
    d = d * np.sign(d @ d[0])[:, None]
    u = unit(d.mean(axis=0))
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    # Least squares, not solve: rays that are exactly parallel (identical joint sets) leave the point
    # free along them; the minimum-norm one is a point of the line all the same.
    p = np.linalg.lstsq(P.sum(axis=0), np.einsum("nij,nj->i", P, origins), rcond=None)[0]
    return p, u


def line_deviation(o: np.ndarray, d: np.ndarray, U: np.ndarray, E: np.ndarray, Pa: np.ndarray, Pb: np.ndarray,
                   Jo: np.ndarray | None = None, Jd: np.ndarray | None = None):
    """Where beams (o, d) cross two planes normal to a line, in the planes' axes: (N, 4) [m].

    Per row: line direction U (3,), plane axes E (3, 2), plane points Pa,
    Pb (3,). With the beam Jacobians Jo, Jd (N, 3, k) also returns the
    (N, 4, k) Jacobian, dh = (I - d u^T / (d.u)) (do + t dd). This is the
    residual of the identification and the sensor model of the aimer.
    """
    o, d, U, Pa, Pb = (np.asarray(a, dtype=float).T for a in (o, d, U, Pa, Pb))
    f, Jf = line_deviation_cm(o, d, U, np.asarray(E, dtype=float).transpose(1, 2, 0), Pa, Pb,
                              *((None, None) if Jo is None else (Jo.transpose(1, 2, 0), Jd.transpose(1, 2, 0))))
    return f.T, (None if Jf is None else Jf.transpose(2, 0, 1))


def line_deviation_cm(o, d, U, E, Pa, Pb, Jo=None, Jd=None):
    """:func:`line_deviation` component-major, the batch last: o, d, U, Pa, Pb (3, N), E (3, 2, N),
    Jo, Jd (3, k, N) -> f (4, N) and Jf (4, k, N) (None without Jo)."""
    du = (d * U).sum(axis=0)
    want_jac = Jo is not None
    f = np.empty((4,) + du.shape)
    Jf = np.empty((4,) + Jo.shape[1:]) if want_jac else None
    if want_jac:
        # (I - d u^T / (d.u)) projected on the plane axes: E^T - (E^T d) u^T / (d.u)
        Ed = (E * d[:, None]).sum(axis=0)
        PE = E.swapaxes(0, 1) - Ed[:, None] * (U / du)[None]        # (2, 3, N)
    for s, Ps in ((0, Pa), (2, Pb)):
        t = ((Ps - o) * U).sum(axis=0) / du
        h = o + t * d - Ps
        f[s:s + 2] = (E * h[:, None]).sum(axis=0)
        if want_jac:
            np.einsum("cin,ikn->ckn", PE, Jo + t * Jd, out=Jf[s:s + 2])
    return f, Jf
