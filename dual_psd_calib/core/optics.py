"""Optics of the portable dual-PSD device.

The device holds two PSD planes on a fixture. The laser beam hits PSD1,
reflects specularly and hits PSD2; the beam that hits the centre of both is
unique, so aiming at both centres puts the beam on one line in space.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .geometry import perpendicular_basis, rotation, unit

# Below this |cos| between beam and sensor normal we call the beam parallel
# to the sensor: the hit point would be numerically meaningless.
_GRAZING = 1e-9


@dataclass(frozen=True)
class PSDPlane:
    """One sensor: centre c, unit normal n (facing the incoming beam), in-plane axes E (3x2)."""

    centre_m: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    half_width_m: float = 5e-3

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "PSDPlane":
        return PSDPlane(R @ self.centre_m + t, R @ self.normal, R @ self.axes, self.half_width_m)


@dataclass(frozen=True)
class DualPSD:
    """The two sensors of one device, all in one frame (device or world)."""

    psd1: PSDPlane
    psd2: PSDPlane

    @classmethod
    def standard(cls, separation_m: float = 0.06, incidence_rad: float = np.radians(30.0),
                 half_width_m: float = 5e-3) -> "DualPSD":
        """The reference fixture, in its own frame.

        PSD1 at the origin facing +z; the aimed incident beam comes down in
        the x-z plane at ``incidence_rad`` from the normal, reflects, and
        meets PSD2 ``separation_m`` further on, PSD2 facing back along the
        reflected ray.
        """
        if not (separation_m > 0 and 0 < incidence_rad < np.pi / 2 and half_width_m > 0):
            raise InputError("dual PSD: separation and half width must be > 0, incidence in (0, 90) deg")
        n1 = np.array([0.0, 0.0, 1.0])
        r = np.array([np.sin(incidence_rad), 0.0, np.cos(incidence_rad)])
        psd1 = PSDPlane(np.zeros(3), n1, np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), half_width_m)
        psd2 = PSDPlane(separation_m * r, -r, perpendicular_basis(-r), half_width_m)
        return cls(psd1, psd2)

    def placed(self, R: np.ndarray, t: np.ndarray) -> "DualPSD":
        """This device with its frame at pose (R, t) in the world."""
        return DualPSD(self.psd1.transformed(R, t), self.psd2.transformed(R, t))

    @property
    def reflection(self) -> np.ndarray:
        n = self.psd1.normal
        return np.eye(3) - 2.0 * np.outer(n, n)

    def incident_line(self) -> tuple[np.ndarray, np.ndarray]:
        """The unique beam through both centres: (point c1, unit direction d)."""
        c1, c2 = self.psd1.centre_m, self.psd2.centre_m
        return c1.copy(), self.reflection @ unit(c2 - c1)


def pose_from_incident_line(device: DualPSD, psd1_position_m: np.ndarray, incident_direction: np.ndarray,
                            roll_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Device pose (R, t) that puts PSD1's centre at a point and its incident line along a direction.

    ``roll_rad`` turns the fixture about that line (the line stays the same).
    """
    _, d_dev = device.incident_line()
    d_world = unit(incident_direction)
    axis = np.cross(d_dev, d_world)
    s, c = np.linalg.norm(axis), float(d_dev @ d_world)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else rotation(perpendicular_basis(d_dev)[:, 0], np.pi)
    else:
        R = rotation(axis / s, np.arctan2(s, c))
    R = rotation(d_world, roll_rad) @ R
    t = np.asarray(psd1_position_m, dtype=float) - R @ device.psd1.centre_m
    return R, t


@dataclass
class Spots:
    """Spot positions on both PSDs (N, 2) [m] in each PSD's frame; NaN where invalid."""

    psd1: np.ndarray
    psd2: np.ndarray
    valid: np.ndarray
    hit1: np.ndarray = field(repr=False, default=None)
    hit2: np.ndarray = field(repr=False, default=None)
    t1: np.ndarray = field(repr=False, default=None)
    t2: np.ndarray = field(repr=False, default=None)
    reflected: np.ndarray = field(repr=False, default=None)

    @property
    def vector(self) -> np.ndarray:
        """The 4 spot coordinates [x1, y1, x2, y2] per beam: (N, 4)."""
        return np.concatenate([self.psd1, self.psd2], axis=-1)


def _hit(plane: PSDPlane, o: np.ndarray, d: np.ndarray):
    dn = d @ plane.normal
    # A beam parallel to the plane gives t = inf: flagged invalid below, silently.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = ((plane.centre_m - o) @ plane.normal) / dn
        h = o + t[..., None] * d
        spot = (h - plane.centre_m) @ plane.axes
    # Valid: the beam meets the sensor's front face, ahead of where it starts,
    # inside the active area.
    ok = (dn < -_GRAZING) & (t > 0) & np.isfinite(t)
    with np.errstate(invalid="ignore"):
        ok &= (np.abs(spot) <= plane.half_width_m).all(axis=-1)
    return t, h, spot, ok


def spots(device: DualPSD, o: np.ndarray, d: np.ndarray) -> Spots:
    """Where beams (origin o, unit direction d; (N, 3)) hit PSD1 and, reflected, PSD2.

    A beam parallel to a sensor, meeting it from behind or behind its own
    origin, or landing outside the active area gives NaN on that sensor;
    PSD2 is NaN whenever PSD1 is (no reflection without a hit).
    """
    o = np.atleast_2d(np.asarray(o, dtype=float))
    d = np.atleast_2d(np.asarray(d, dtype=float))
    t1, h1, s1, ok1 = _hit(device.psd1, o, d)
    dr = d @ device.reflection.T
    t2, h2, s2, ok2 = _hit(device.psd2, h1, dr)
    ok2 &= ok1
    s1 = np.where(ok1[:, None], s1, np.nan)
    s2 = np.where(ok2[:, None], s2, np.nan)
    return Spots(s1, s2, ok1 & ok2, h1, h2, t1, t2, dr)


def image_jacobian(device: DualPSD, o: np.ndarray, d: np.ndarray, J_o: np.ndarray, J_d: np.ndarray) -> np.ndarray:
    """d[spot1; spot2]/dq (N, 4, n) from the beam Jacobians J_o, J_d (N, 3, n).

    dh1 = (I - d n1^T/(d.n1)) (J_o + t1 J_d)
    dh2 = (I - d' n2^T/(d'.n2)) (dh1 + t2 R1 J_d)
    Rank 4 at an aimed pose; its null space is sliding along and rolling
    about the beam.
    """
    o = np.atleast_2d(o)
    d = np.atleast_2d(d)
    sp = spots(device, o, d)
    p1, p2 = device.psd1, device.psd2
    R1 = device.reflection
    dr = sp.reflected

    def proj(dv, n):
        return np.eye(3)[None] - dv[:, :, None] * n[None, None, :] / (dv @ n)[:, None, None]

    dh1 = proj(d, p1.normal) @ (J_o + sp.t1[:, None, None] * J_d)
    dh2 = proj(dr, p2.normal) @ (dh1 + sp.t2[:, None, None] * (R1 @ J_d))
    return np.concatenate([p1.axes.T @ dh1, p2.axes.T @ dh2], axis=1)
