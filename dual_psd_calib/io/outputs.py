"""What a user applies: a URDF fragment of the calibrated arm and a per-joint correction table.

Sign convention (the contract's): the controller reads q_i and the DH
joint angle is theta_i = q_i + theta_home_i + delta_i. The correction of
joint i is c_i = delta_i: a corrected reading q_i + c_i, put into the
nominal model, gives the true pose. On the controller that is a shift of
joint i's zero (its calibration offset) by -c_i, so that it reads q_i + c_i
where it read q_i. delta_1 is not identified and its correction is 0.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.geometry import matrix_to_rpy
from ..core.identification import IdentificationResult
from ..core.kinematics import urdf_origins
from ..core.model import RobotModel

__all__ = ["correction_table", "corrected_readings", "urdf_fragment"]

Z95 = 1.959963984540054


def corrected_readings(q_rad: np.ndarray, result: IdentificationResult) -> np.ndarray:
    """Controller readings with the corrections applied: q + delta (for the nominal model)."""
    return np.asarray(q_rad, dtype=float) + result.offsets_rad


def correction_table(result: IdentificationResult) -> str:
    """The corrections as CSV (with a header of comments stating the sign convention)."""
    lines = [
        "# dual_psd_calib joint zero corrections",
        "# convention: theta_i = q_i + theta_home_i + delta_i, q_i = the controller's reading",
        "# corrected reading = q_i + correction_i (then the nominal model gives the true pose);",
        "# on the controller: move joint i's zero (calibration offset) by -correction_i",
        "joint,correction_rad,correction_deg,std_deg,ci95_low_deg,ci95_high_deg,identified",
    ]
    for i, name in enumerate(result.joint_names):
        p = f"delta_{i + 1}"
        c = float(result.offsets_rad[i])
        if p in result.parameters:
            sd = math.degrees(result.std_of(p))
            lo, hi = math.degrees(c) - Z95 * sd, math.degrees(c) + Z95 * sd
            lines.append(f"{name},{c:.12g},{math.degrees(c):.9g},{sd:.6g},{lo:.9g},{hi:.9g},yes")
        else:
            lines.append(f"{name},{c:.12g},{math.degrees(c):.9g},,,,no (fixed)")
    return "\n".join(lines) + "\n"


def urdf_fragment(model: RobotModel, result: IdentificationResult, *, prefix: str = "") -> str:
    """A URDF/xacro fragment: the arm's links and joints with the calibrated joint origins.

    Joint values are the controller's readings; the offsets are in the
    origins, so a robot_state_publisher fed /joint_states shows the true pose.
    """
    origins = urdf_origins(model, result.offsets_rad, result.mount)
    links = [f"{prefix}base_link"] + [f"{prefix}link_{i}" for i in range(1, 7)] + [f"{prefix}flange",
                                                                                      f"{prefix}laser"]
    out = [
        "<?xml version=\"1.0\"?>",
        "<!-- dual_psd_calib: calibrated joint origins of " + model.name + ".",
        "     theta_i = q_i + theta_home_i + delta_i; joint values are the controller readings q_i.",
        "     offsets [deg]: " + ", ".join(f"{n} {math.degrees(v):+.6f}"
                                           for n, v in zip(model.joint_names, result.offsets_rad)) + " -->",
        f"<robot xmlns:xacro=\"http://www.ros.org/wiki/xacro\" name=\"{model.name.replace(' ', '_')}_calibrated\">",
    ]
    out += [f"  <link name=\"{link}\"/>" for link in links]

    def origin(T):
        r, p, y = matrix_to_rpy(T[:3, :3])
        return (f"<origin xyz=\"{T[0, 3]:.12g} {T[1, 3]:.12g} {T[2, 3]:.12g}\" "
                f"rpy=\"{r:.15g} {p:.15g} {y:.15g}\"/>")
    for i, name in enumerate(model.joint_names):
        out += [f"  <joint name=\"{prefix}{name}\" type=\"revolute\">",
                f"    <parent link=\"{links[i]}\"/>", f"    <child link=\"{links[i + 1]}\"/>",
                f"    {origin(origins[i])}", "    <axis xyz=\"0 0 1\"/>",
                f"    <limit lower=\"{model.lower_rad[i]:.12g}\" upper=\"{model.upper_rad[i]:.12g}\" "
                f"effort=\"0\" velocity=\"{model.max_velocity_rad_s[i]:.12g}\"/>",
                "  </joint>"]
    for k, (parent, child) in enumerate(((links[6], links[7]), (links[7], links[8]))):
        out += [f"  <joint name=\"{prefix}{'flange' if k == 0 else 'laser'}_joint\" type=\"fixed\">",
                f"    <parent link=\"{parent}\"/>", f"    <child link=\"{child}\"/>",
                f"    {origin(origins[6 + k])}", "  </joint>"]
    out.append("</robot>")
    return "\n".join(out) + "\n"
