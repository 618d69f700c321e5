"""Small rigid-body and line helpers shared by optics, design and identification."""

from __future__ import annotations

import math

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.sqrt((v * v).sum(axis=-1, keepdims=True))      # np.linalg.norm, without its wrapper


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
    (..., 3, 2). e1 = helper x u normalised, with helper z (or x when u is within ~26 deg of z); e2 = u x e1.

    Vector by vector in plain floats: it is asked for one vector or a few (one per device placement),
    where numpy's cost per call is many times the arithmetic.
    """
    u = np.asarray(u, dtype=float)
    rows = []
    for ux, uy, uz in u.reshape(-1, 3).tolist():
        n = math.sqrt(ux * ux + uy * uy + uz * uz) or math.nan        # a zero vector has no plane: NaN
        x, y, z = ux / n, uy / n, uz / n
        a, b, c = (0.0, -z, y) if abs(z) >= 0.9 else (-y, x, 0.0)
        m = math.sqrt(a * a + b * b + c * c)
        a, b, c = a / m, b / m, c / m
        rows.append(((a, y * c - z * b), (b, z * a - x * c), (c, x * b - y * a)))
    return np.array(rows).reshape(u.shape + (2,))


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
    f, Jf = line_deviation_cm(o, d, U, np.asarray(E, dtype=float).transpose(1, 2, 0), np.stack((Pa, Pb)),
                              *((None, None) if Jo is None else (Jo.transpose(1, 2, 0), Jd.transpose(1, 2, 0))))
    return f.T, (None if Jf is None else Jf.transpose(2, 0, 1))


def line_deviation_cm(o, d, U, E, P, Jo=None, Jd=None, axes=None, slides=None):
    """:func:`line_deviation` component-major, the batch last: o, d, U (3, N), E (3, 2, N), the two
    stations' points P (2, 3, N), Jo, Jd (3, k, N) -> f (4, N) and Jf (4, m + m_s + k, N) (None without
    Jo, axes and slides). Both stations in each numpy operation: at a few dozen joint sets its cost is per call.

    ``axes`` = (z, p) (3, m, N): the first m columns of Jf are those of turning the beam about the unit
    axes z through the points p (the joints of an arm: do = z x (o - p), dd = z x d), as the triple
    product (PE_c x z) . (x_s - p) with x_s where the beam crosses station s (one cross product for
    both stations instead of two for do and dd). ``slides`` (3, m_s, N): the next m_s columns are those of
    moving the beam along these unit axes without turning it (do = z, dd = 0): PE_c . z, the same on both
    stations. Column order: axes, slides, then Jo/Jd's.
    """
    du = (d * U).sum(axis=0)
    t = ((P - o) * U).sum(axis=1) / du                             # (2, N): along the beam to each station
    xs = t[:, None] * d
    xs += o                                                        # the crossings (2, 3, N)
    f = (E * (xs - P)[:, :, None]).sum(axis=1).reshape((4,) + du.shape)
    if Jo is None and axes is None and slides is None:
        return f, None
    # (I - d u^T / (d.u)) projected on the plane axes, component-major: E - u (d^T E) / (d.u), (3, 2, N)
    PE = E - (U / du)[:, None] * (E * d[:, None]).sum(axis=0)
    m = 0 if axes is None else axes[0].shape[1]
    ms = 0 if slides is None else slides.shape[1]
    k = 0 if Jo is None else Jo.shape[1]
    Jf = np.empty((2, 2, m + ms + k) + du.shape)                  # station, plane axis, column, N
    if axes is not None:
        z, p = axes
        A = cross_cm(PE[:, :, None], z[:, None])                   # (3, 2, m, N)
        np.einsum("icjn,sijn->scjn", A, xs[:, :, None] - p, out=Jf[:, :, :m])
    if slides is not None:
        np.einsum("icn,ijn->cjn", PE, slides, out=Jf[0, :, m:m + ms])
        Jf[1, :, m:m + ms] = Jf[0, :, m:m + ms]
    if Jo is not None:
        np.einsum("icn,sikn->sckn", PE, Jo + t[:, None, None] * Jd, out=Jf[:, :, m + ms:])
    return f, Jf.reshape((4, m + ms + k) + du.shape)


def cross_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the first axis (component-major arrays (3, ...)); written into one array, since
    np.stack and np.cross cost more than the products at small batches."""
    out = np.empty(np.broadcast(a, b).shape)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        np.multiply(a[j], b[k], out=out[i])
        out[i] -= a[k] * b[j]
    return out
