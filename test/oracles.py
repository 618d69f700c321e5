"""Independent computations the tests check the package against (first principles, other libraries),
and the exact data they are fed with. One place, shared by the test files."""

from __future__ import annotations

import dataclasses
import functools
import operator

import numpy as np
from scipy.spatial.transform import Rotation

from dual_psd_calib.core.design import aimed_configurations
from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.core.kinematics import fk

NAMES = tuple(f"joint_{i}" for i in range(1, 7))


def exact_sets(cell, offsets_rad, mount, design=None, placements=None):
    """Perfect aimed joint sets of the cell's placements on a robot with these offsets and mount."""
    cell = dataclasses.replace(cell, offsets_rad=np.asarray(offsets_rad), mount=mount)
    if design is not None:
        cell = dataclasses.replace(cell, design=design)
    qs, labels = [], []
    for pl in cell.placements[:placements]:
        c1, d = cell.placed_device(pl).incident_line()
        poses = aimed_configurations(cell.model, c1, d, cell.first_aimed_pose(pl), cell.design,
                                     delta=cell.offsets_rad, mount=mount)
        qs.append(poses.q_rad)
        labels += [pl.label] * len(poses.q_rad)
    return JointSets(np.vstack(qs), tuple(labels))


def spots_by_hand(cell, placement, q):
    """Spots from first principles: FK at theta = q + theta_home + delta, then ray/plane hits and a mirror."""
    q = np.atleast_2d(q)
    T = fk(cell.model, q + cell.offsets_rad)          # delta folded into the readings: independent of beam()
    o = T[:, :3, 3] + np.einsum("nij,j->ni", T[:, :3, :3], cell.mount.origin_m)
    d = np.einsum("nij,j->ni", T[:, :3, :3], cell.mount.direction)
    dev = cell.placed_device(placement)
    out = []
    hit = None                                           # PSD1's hit point, the origin of the reflected ray
    for p, dd, oo in ((dev.psd1, d, o), (dev.psd2, None, None)):
        if dd is None:                                   # reflect off PSD1 at its hit point
            n1 = dev.psd1.normal
            dd = d - 2.0 * (d @ n1)[:, None] * n1
            oo = hit
        t = ((p.centre_m - oo) @ p.normal) / (dd @ p.normal)
        hit = oo + t[:, None] * dd
        s = (hit - p.centre_m) @ p.axes
        ok = np.all(np.abs(s) <= p.half_width_m, axis=1) & (t > 0) & (dd @ p.normal < 0)
        if out:
            ok &= np.isfinite(out[0][:, 0])
        out.append(np.where(ok[:, None], s, np.nan))
    return out


def poses_near(cell, placement, n, scale, rng):
    q0 = cell.first_aimed_pose(placement)
    return q0 + rng.normal(0.0, scale, (n, 6))


def urdf_chain(text, q, names=NAMES):
    """Every link's pose from a URDF by urdfdom-py and scipy: origins and axis rotations composed here."""
    from urdf_parser_py.urdf import URDF
    robot = URDF.from_xml_string(text.encode())
    poses = {robot.get_root(): np.eye(4)}
    qmap = dict(zip(names, q))
    pending = list(robot.joints)
    while pending:
        j = pending.pop(0)
        if j.parent not in poses:
            pending.append(j)
            continue
        M = np.eye(4)
        M[:3, :3] = Rotation.from_euler("xyz", j.origin.rpy).as_matrix()
        M[:3, 3] = j.origin.xyz
        if j.type == "revolute":
            R = np.eye(4)
            R[:3, :3] = Rotation.from_rotvec(np.asarray(j.axis) * qmap[j.name]).as_matrix()
            M = M @ R
        poses[j.child] = poses[j.parent] @ M
    return poses


def framed(body: bytes, hh: str | None = None) -> bytes:
    hh = hh if hh is not None else "%02X" % functools.reduce(operator.xor, body, 0)
    return b"$" + body + b"*" + hh.encode() + b"\r\n"
