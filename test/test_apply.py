"""The README's "Apply the result": a correction applied at the controller, or the calibrated URDF, does what it
says."""

import dataclasses

import numpy as np
import pytest
from cells import simulated

from dual_psd_calib.core.identification import identify
from dual_psd_calib.core.validation import validate
from dual_psd_calib.io.urdf import robot_urdf
from dual_psd_calib.sim.simcell import simulate_campaign

urdf_mod = pytest.importorskip("urdf_parser_py.urdf", reason="urdfdom-py (requirements-dev.txt) is not installed")


def test_corrected_controller_then_a_short_campaign_and_validate_find_nothing_left(cell):
    """Campaign, identify, move each controller zero so that it reads q + c; a one-placement campaign on the
    corrected arm then finds offsets within 3 sigma of zero, and its beams (nominal model) already on their line."""
    first = simulated(cell, 11).joint_sets
    res = identify(cell.model, first)
    assert res.ok
    # Reading q + c where the arm read q: the arm's angle
    # theta = q + home + delta_true = (q + c) + home + (delta_true - c).
    corrected = dataclasses.replace(cell, offsets_rad=np.asarray(cell.offsets_rad) - res.offsets_rad,
                                    placements=cell.placements[:1])
    check = simulate_campaign(corrected, np.random.default_rng(12)).joint_sets
    after = identify(cell.model, check)
    assert after.ok
    for i in range(1, 6):
        p = f"delta_{i + 1}"
        assert abs(after.offsets_rad[i]) < 3 * np.hypot(after.std_of(p), res.std_of(p)), (p, after.offsets_rad[i])
    before_first = validate(cell.model, first, res).mean_std_radius_m("before")
    before_check = validate(cell.model, check, after).mean_std_radius_m("before")
    assert before_check < 0.1 * before_first, (before_check, before_first)


def test_ros_side_and_controller_side_are_the_same_pose(cell, rng):
    """The calibrated URDF at the readings q is the nominal URDF at the corrected readings q + c (never both)."""
    from oracles import urdf_chain
    res = identify(cell.model, simulated(cell, 11).joint_sets)
    calibrated = robot_urdf(cell.model, None, res.offsets_rad, None)
    nominal = robot_urdf(cell.model)
    for q in rng.uniform(-2, 2, (10, 6)):
        a, b = urdf_chain(calibrated, q), urdf_chain(nominal, q + res.offsets_rad)
        for frame in ("link_3", "link_6", "flange", "tool0", "laser"):
            assert np.allclose(a[frame], b[frame], atol=1e-9), frame
        both = urdf_chain(calibrated, q + res.offsets_rad)["tool0"]      # applied twice: off
        assert np.abs(both[:3, 3] - a["tool0"][:3, 3]).max() > 1e-4
