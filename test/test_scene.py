"""core.scene: the markers' geometry, against kinematics.beam and the identification's own numbers."""

import numpy as np
import pytest
from cells import simulated

from dual_psd_calib.core.geometry import unit
from dual_psd_calib.core.identification import IdentificationConfig, identify
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.scene import DEFAULT_BEAM_LENGTH_M, build_scene


@pytest.fixture(scope="module")
def campaign(cell):
    data = simulated(cell, 5).joint_sets
    return data, identify(cell.model, data)


def test_before_identification_only_nominal_beams(cell, campaign):
    data, _ = campaign
    q = data.q_rad[2]
    s = build_scene(cell.model, q_now=q, data=data, current_placement=data.placements[2])
    o, d = beam(cell.model, q)
    assert np.allclose(s.beam_now, [o, o + DEFAULT_BEAM_LENGTH_M * d])
    assert s.beam_now_calibrated is None and not s.lines and not s.squares and not len(s.residual_arrows)
    o, d = beam(cell.model, data.q_rad)
    assert np.allclose(s.joint_set_beams[:, 0], o)
    assert np.allclose(s.joint_set_beams[:, 1], o + DEFAULT_BEAM_LENGTH_M * d)
    assert not len(build_scene(cell.model, spots_m=np.zeros((2, 2)), current_placement="x").spots)


def test_after_identification(cell, campaign):
    data, res = campaign
    sep = 0.06
    s = build_scene(cell.model, q_now=data.q_rad[0], data=data, result=res, result_data=data, separation_m=sep,
                    current_placement=data.placements[0], spots_m=np.array([[np.nan, np.nan], [2e-3, 1e-3]]))
    o, d = beam(cell.model, data.q_rad, res.offsets_rad, res.mount)
    assert np.allclose(s.joint_set_beams[:, 0], o, atol=1e-12)
    for j, label in enumerate(data.placements):
        a, u = res.lines[label]
        u = unit(u)
        end = s.joint_set_beams[j, 1]
        assert abs((end - (a + sep * u)) @ u) < 1e-12           # each beam ends on PSD2's station plane
        assert np.allclose(unit(end - o[j]), d[j], atol=1e-12)
    lengths = np.linalg.norm(np.diff(s.residual_arrows, axis=2)[:, :, 0], axis=-1) / s.residual_scale
    assert np.allclose(lengths, np.linalg.norm(res.residuals_m.reshape(-1, 2, 2), axis=-1), rtol=1e-6, atol=1e-12)
    # Only PSD2's spot is valid: one point, 2.24 mm from its station, in the plane normal to the line.
    a, u = res.lines[data.placements[0]]
    b = a + sep * unit(u)
    assert s.spots.shape == (1, 3) and abs(np.linalg.norm(s.spots[0] - b) - np.hypot(2e-3, 1e-3)) < 1e-12
    assert abs((s.spots[0] - b) @ unit(u)) < 1e-12


def test_paper_method_has_no_lines_to_draw(cell, campaign):
    data, _ = campaign
    res = identify(cell.model, data, IdentificationConfig(method="paper"))
    s = build_scene(cell.model, q_now=data.q_rad[0], data=data, result=res, result_data=data,
                    current_placement=data.placements[0])
    assert not s.lines and not len(s.residual_arrows) and s.beam_now_calibrated is not None
    o, d = beam(cell.model, data.q_rad[0], res.offsets_rad, res.mount)
    assert np.allclose(s.beam_now_calibrated, [o, o + DEFAULT_BEAM_LENGTH_M * d])
