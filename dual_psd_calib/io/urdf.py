"""The whole arm as a URDF (for /robot_description) and its joint origins as a kinematics YAML.

Frames as ROS-Industrial names them (REP-199 draft): ``base_link`` (the
root), ``base`` (the controller's base frame; the DH base frame 0, identity
for this arm), ``link_1`` .. ``link_6``, ``flange`` (X out of the flange) and
``tool0`` (Z out of the flange: the DH frame {E}), plus ``laser`` (origin on
the beam, X along it). Joint values are the controller's readings q.

Link frames follow ROS-Industrial's layout rather than the DH frames: with
the *nominal* model at zero readings every link frame is aligned with
``base_link`` and sits on its joint's axis (link_i at the origin of DH frame
i-1, link_6 at the flange), as in ROS-Industrial's abb_irb120_support, so a
mesh made for the nominal arm stays on its link. A calibration
moves the links as the calibrated model does, and every joint keeps its
nominal axis in its child link (x, y or z here): all of the calibration is
in the joints' origins, as in UR's calibrated URDFs, so a xacro that takes
only the origins from the kinematics YAML is right, and so are tools that
expect principal axes. Where a full-model result tilts a joint axis or moves
it sideways, the link frame is turned by that tilt and its origin put back
on the axis (URDF turns a child about its own origin): the kinematics stay
exact, a mesh would be off by that correction (sub-millimetre, sub-mrad).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import yaml

from ..core.geometry import matrix_to_rpy, rotation
from ..core.kinematics import urdf_origins
from ..core.model import LaserMount, RobotModel

__all__ = ["URDF_LINKS", "link_frames", "robot_urdf", "kinematics_yaml", "FLANGE_FROM_TOOL0"]

URDF_LINKS = ("base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6")
# flange = tool0 * Ry(-90 deg): X of the flange is Z of tool0 (REP-199; ROS-Industrial's ABB packages
# put tool0 at flange * rpy(0, 90 deg, 0)).
FLANGE_FROM_TOOL0 = np.array([[0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0],
                              [0.0, 0.0, 0.0, 1.0]])


def _chain(origins: np.ndarray) -> np.ndarray:
    """DH frames T_0 .. T_6 at zero readings from urdf_origins' transforms (T_i = T_(i-1) O_i)."""
    T = np.empty((7, 4, 4))
    T[0] = np.eye(4)
    for i in range(1, 7):
        T[i] = T[i - 1] @ origins[i]
    return T


def link_frames(nominal: RobotModel, calibrated: RobotModel | None = None, delta: np.ndarray | None = None,
                mount: LaserMount | None = None) -> dict[str, np.ndarray]:
    """Every URDF frame at zero readings, in base_link: {name: 4x4}, plus the joints' axes (``axis_i``, base_link).

    ``nominal`` places the links (see the module doc); ``calibrated``,
    ``delta`` and ``mount`` are the geometry (default: the nominal's).
    """
    calibrated = nominal if calibrated is None else calibrated
    N = _chain(urdf_origins(nominal))
    origins = urdf_origins(calibrated, delta, mount)
    T = _chain(origins)
    out: dict[str, np.ndarray] = {"base_link": np.eye(4), "base": np.eye(4)}
    for i in range(1, 7):
        # Rigid with DH frame i: nominally base-aligned at the origin of DH frame i-1 (the last link at the
        # flange, where ROS-Industrial puts it and its flange frame).
        W = np.eye(4)
        W[:3, 3] = N[i - 1 if i < 6 else 6][:3, 3]
        L = T[i] @ np.linalg.solve(N[i], W)
        # The nominal axis in the child (W's frame); turn the link so the calibrated axis is that one.
        nominal_axis = W[:3, :3].T @ N[i - 1][:3, 2]
        p, z = T[i - 1][:3, 3], T[i - 1][:3, 2]
        axis = L[:3, :3].T @ z
        c = np.cross(nominal_axis, axis)
        if np.linalg.norm(c) > 1e-15:
            L[:3, :3] = L[:3, :3] @ rotation(c, float(np.arctan2(np.linalg.norm(c), nominal_axis @ axis)))
        # Onto the calibrated joint axis (through T_(i-1)'s origin along its z).
        L[:3, 3] = p + z * float((L[:3, 3] - p) @ z)
        out[URDF_LINKS[i]] = L
        out[f"axis_{i}"] = z.copy()
    out["tool0"] = T[6]
    out["flange"] = T[6] @ FLANGE_FROM_TOOL0
    out["laser"] = T[6] @ origins[7]
    return out


# Below this (m or rad) a value is round-off of the frame algebra: written as 0.
_ROUND_OFF = 1e-13


def _clean(v: float) -> float:
    return 0.0 if abs(v) < _ROUND_OFF else float(v)


def _origin_values(M: np.ndarray) -> dict[str, float]:
    r, p, y = matrix_to_rpy(M[:3, :3])
    return {k: _clean(v) for k, v in (("x", M[0, 3]), ("y", M[1, 3]), ("z", M[2, 3]), ("roll", r), ("pitch", p),
                                      ("yaw", y))}


def _joints(nominal, calibrated, delta, mount) -> list[dict]:
    """The URDF joints in chain order: name, type, parent, child, origin (4x4, parent frame), axis (child frame)."""
    calibrated = nominal if calibrated is None else calibrated
    F = link_frames(nominal, calibrated, delta, mount)
    joints = [{"name": "base_link-base", "type": "fixed", "parent": "base_link", "child": "base",
               "origin": F["base"]}]
    for i in range(1, 7):
        parent, child = F[URDF_LINKS[i - 1]], F[URDF_LINKS[i]]
        axis = child[:3, :3].T @ F[f"axis_{i}"]
        joints.append({"name": calibrated.joint_names[i - 1], "type": "revolute", "parent": URDF_LINKS[i - 1],
                       "child": URDF_LINKS[i], "origin": np.linalg.solve(parent, child), "axis": axis, "index": i - 1})
    # ROS-Industrial's names, "link_6-tool0" (whose parent is the flange) included.
    for name, parent, child in (("joint_6-flange", "link_6", "flange"), ("link_6-tool0", "flange", "tool0"),
                                ("flange-laser", "flange", "laser")):
        joints.append({"name": name, "type": "fixed", "parent": parent, "child": child,
                       "origin": np.linalg.solve(F[parent], F[child])})
    return joints


def _fmt(v: float) -> str:
    v = float(v)
    return "0" if v == 0 else f"{v:.15g}"


def robot_urdf(nominal: RobotModel, calibrated: RobotModel | None = None, delta: np.ndarray | None = None,
               mount: LaserMount | None = None, *, prefix: str = "", note: str = "") -> str:
    """The arm as a complete URDF (no meshes): what robot_state_publisher needs to show it in RViz.

    ``note`` goes into the leading comment (e.g. which result this is).
    """
    model = nominal if calibrated is None else calibrated
    links = ("base_link", "base", *URDF_LINKS[1:], "flange", "tool0", "laser")
    name = "".join(c if c.isalnum() else "_" for c in model.name).strip("_") or "robot"
    out = ["<?xml version=\"1.0\"?>",
           f"<!-- dual_psd_calib: {model.name}, "
           f"{'calibrated' if (calibrated is not None or delta is not None) else 'nominal'}"
           " geometry. Joint values are the controller's readings q (theta_i = q_i + theta_home_i + delta_i)."
           + (f" {note}" if note else "") + " -->",
           f"<robot name=\"{name}\">"]
    out += [f"  <link name=\"{prefix}{link}\"/>" for link in links]
    for j in _joints(nominal, calibrated, delta, mount):
        o = _origin_values(j["origin"])
        out += [f"  <joint name=\"{prefix}{j['name']}\" type=\"{j['type']}\">",
                f"    <parent link=\"{prefix}{j['parent']}\"/>", f"    <child link=\"{prefix}{j['child']}\"/>",
                f"    <origin xyz=\"{_fmt(o['x'])} {_fmt(o['y'])} {_fmt(o['z'])}\" "
                f"rpy=\"{_fmt(o['roll'])} {_fmt(o['pitch'])} {_fmt(o['yaw'])}\"/>"]
        if j["type"] == "revolute":
            i = j["index"]
            a = [_clean(v) for v in j["axis"]]
            out += [f"    <axis xyz=\"{_fmt(a[0])} {_fmt(a[1])} {_fmt(a[2])}\"/>",
                    f"    <limit lower=\"{_fmt(model.lower_rad[i])}\" upper=\"{_fmt(model.upper_rad[i])}\" "
                    f"effort=\"0\" velocity=\"{_fmt(model.max_velocity_rad_s[i])}\"/>"]
        out.append("  </joint>")
    out.append("</robot>")
    return "\n".join(out) + "\n"


def kinematics_yaml(nominal: RobotModel, calibrated: RobotModel | None = None, delta: np.ndarray | None = None,
                    mount: LaserMount | None = None, *, note: str = "") -> str:
    """Every joint's origin of :func:`robot_urdf` as x y z roll pitch yaw [m, rad], plus each revolute axis.

    The layout of UR's calibration output (``kinematics: {<joint>: {x, y, z,
    roll, pitch, yaw}, hash}``): a user's xacro reads it with
    ``xacro.load_yaml`` and puts the values into its own joints' origins.
    """
    joints = _joints(nominal, calibrated, delta, mount)
    kin: dict[str, dict] = {}
    for j in joints:
        entry = _origin_values(j["origin"])
        entry["parent"], entry["child"] = j["parent"], j["child"]
        if j["type"] == "revolute":
            entry["axis"] = [_clean(v) for v in j["axis"]]
        kin[j["name"]] = entry
    body = yaml.safe_dump({"kinematics": kin}, sort_keys=False, default_flow_style=None)
    digest = hashlib.sha256(body.encode()).hexdigest()[:16]
    model = nominal if calibrated is None else calibrated
    head = [f"# dual_psd_calib: joint origins of {model.name} (metres, radians; rpy = URDF's fixed-axis roll,",
            "# pitch, yaw), frames as in its URDF: base_link, base, link_1..link_6, flange, tool0, laser.",
            "# Joint values stay the controller's readings q; the calibration is in these origins."]
    if note:
        head.append(f"# {note}")
    if delta is not None:
        head.append("# offsets [deg]: " + ", ".join(f"{n} {math.degrees(v):+.6f}"
                                                   for n, v in zip(model.joint_names, delta)))
    return "\n".join(head) + "\n" + body.rstrip("\n") + f"\n  hash: calib_{digest}\n"
