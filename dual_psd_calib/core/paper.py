"""The paper's simulation (Section III): Table 2 joint angles, Table 3 offsets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import fit_line, rotation
from .identification import METHODS, IdentificationConfig, IdentificationResult, identify
from .jointsets import JointSets
from .kinematics import beam, fk, ik
from .model import RobotModel

# Table 2: joint angles of seven configurations on one line, in degrees,
# published rounded to 0.01 deg. They are the *true* angles: under the
# nominal model (delta = 0) their beams lie on one line.
TABLE2_DEG = np.array([
    [-16.28, 18.99, 38.13, 130.79, 86.98, -163.13],
    [-16.85, 14.95, 38.85, 130.13, 85.07, -160.39],
    [-17.45, 11.04, 39.28, 129.36, 83.13, -157.46],
    [-18.06, 7.29, 39.40, 128.48, 81.17, -154.35],
    [-18.71, 3.74, 39.21, 127.46, 79.22, -151.08],
    [-19.38, 0.41, 38.73, 126.33, 77.34, -147.65],
    [-20.08, -2.67, 37.94, 125.07, 75.54, -144.09],
])
# Table 3: the synthetic offsets delta_2..delta_6 in degrees (delta_1 = 0).
TABLE3_OFFSETS_DEG = np.array([0.0, 1.20, 0.80, -1.40, -0.60, -1.00])


def table2_line(model: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """The common line of the Table 2 beam origins under the nominal model.

    Total least squares through the flange positions, as the paper fits its
    validation line: (centroid, unit direction pointing the way the beam does).
    """
    o, d = beam(model, np.radians(TABLE2_DEG))
    c, u = fit_line(o)
    return c, u * np.sign(u @ d.mean(axis=0))


def exact_table2_true_angles(model: RobotModel) -> np.ndarray:
    """Table 2 moved exactly onto its common line (true angles, rad, nominal model).

    Each configuration keeps its position along the line and its roll about
    it; position and direction are projected onto the line and solved by IK
    on the branch nearest the published angles.
    """
    p0, u = table2_line(model)
    q_pub = np.radians(TABLE2_DEG)
    T = fk(model, q_pub)
    out = []
    for Tj, qj in zip(T, q_pub):
        R = Tj[:3, :3]
        d = R @ model.laser.direction
        # Smallest rotation taking this beam direction onto the line direction.
        axis = np.cross(d, u)
        s = np.linalg.norm(axis)
        Rc = rotation(axis / s, np.arcsin(min(s, 1.0))) if s > 1e-15 else np.eye(3)
        R_new = Rc @ R
        o = Tj[:3, 3] + R @ model.laser.origin_m
        o_new = p0 + ((o - p0) @ u) * u
        T_new = np.eye(4)
        T_new[:3, :3] = R_new
        T_new[:3, 3] = o_new - R_new @ model.laser.origin_m
        sols = ik(model, T_new)
        out.append(sols[np.argmin(np.abs(sols - qj).max(axis=1))])
    return np.array(out)


def readings(true_angles_rad: np.ndarray, offsets_rad: np.ndarray = np.radians(TABLE3_OFFSETS_DEG),
             placement: str = "table2") -> JointSets:
    """Controller readings of true angles on a robot with these offsets: q = theta - delta."""
    q = np.asarray(true_angles_rad) - offsets_rad
    return JointSets(q, (placement,) * len(q))




# Reading noise of angles published to 0.01 deg: uniform rounding, std = q/sqrt(12).
ROUNDING_STD_RAD = np.radians(0.01) / np.sqrt(12.0)


@dataclass
class PaperCase:
    label: str
    method: str
    n: int
    result: IdentificationResult

    @property
    def errors_deg(self) -> np.ndarray:
        return np.degrees(self.result.offsets_rad[1:]) - TABLE3_OFFSETS_DEG[1:]


def reproduce(model: RobotModel) -> list[PaperCase]:
    """Section III of the paper, re-run: exact data on the Table 2 line, then the published table."""
    exact = exact_table2_true_angles(model)
    cases = []
    for n, idx in ((3, [0, 3, 6]), (7, list(range(7)))):
        for method in METHODS:
            cfg = IdentificationConfig(method=method)
            cases.append(PaperCase(f"exact, N = {n}", method, n, identify(model, readings(exact[idx]), cfg)))
    published = readings(np.radians(TABLE2_DEG))
    for method in METHODS:
        cfg = IdentificationConfig(method=method, sigma_q_rad=ROUNDING_STD_RAD)
        cases.append(PaperCase("published Table 2 (rounded to 0.01 deg)", method, 7, identify(model, published, cfg)))
    return cases
