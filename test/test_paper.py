"""The paper's Section III re-run against NOTES §6."""

import numpy as np
import pytest

from dual_psd_calib.core import paper
from dual_psd_calib.core.geometry import distance_to_line
from dual_psd_calib.core.identification import IdentificationConfig, identify
from dual_psd_calib.core.kinematics import beam

TRUE = np.radians(paper.TABLE3_OFFSETS_DEG)


def test_table2_is_collinear_under_nominal_model(model):
    o, d = beam(model, np.radians(paper.TABLE2_DEG))
    p0, u = paper.table2_line(model)
    assert distance_to_line(o, p0, u).max() < 0.03e-3
    spread_deg = np.degrees(np.arccos(np.clip(d @ u, -1, 1))).max()
    assert spread_deg < 0.02


def test_table2_line_matches_notes(model):
    p0, u = paper.table2_line(model)
    assert np.allclose(u, [0.336738, 0.059575, -0.939712], atol=2e-6)
    # NOTES' point lies on our line to within the table's own scatter (0.03 mm).
    notes_point = np.array([335.344709, -48.325987, 409.337527]) * 1e-3
    assert distance_to_line(notes_point[None], p0, u)[0] < 0.03e-3
    # s from +60 to -60 mm along the line, roll constant.
    o, _ = beam(model, np.radians(paper.TABLE2_DEG))
    s = (o - p0) @ u
    assert s.max() - s.min() == pytest.approx(0.120, abs=0.005)


@pytest.mark.parametrize("idx", [[0, 3, 6], list(range(7)), [1, 2, 5]])
@pytest.mark.parametrize("method", ["symmetric", "paper"])
def test_exact_table2_recovers_table3(model, idx, method):
    exact = paper.exact_table2_true_angles(model)
    assert np.degrees(np.abs(exact - np.radians(paper.TABLE2_DEG))).max() < 0.03   # a re-aim, not a new design
    res = identify(model, paper.readings(exact[idx]), IdentificationConfig(method=method))
    assert res.ok
    assert res.iterations <= 7
    assert np.degrees(np.abs(res.offsets_rad - TRUE)).max() < 1e-9


def test_rounded_table2_sensitivity_is_reported(model):
    """NOTES §6: from the rounded table the fit is off by 0.1-0.3 deg, and the tool says so."""
    res = identify(model, paper.readings(np.radians(paper.TABLE2_DEG)),
                   IdentificationConfig(sigma_q_rad=paper.ROUNDING_STD_RAD))
    err = np.degrees(res.offsets_rad - TRUE)[1:]
    assert res.converged
    assert 0.1 < err[0] < 0.3 and 0.1 < err[1] < 0.3            # delta_2, delta_3 pulled up
    assert np.abs(err[2:]).max() < 0.1
    std = np.degrees(res.std)
    assert std[0] > 0.2                                          # honest: delta_2 is barely determined
    assert np.all(np.abs(err) < 3 * std)                         # the reported std covers the error
    assert res.condition_number > 30
    assert any("poorly conditioned" in w for w in res.warnings)


def test_unweighted_rounded_fit_close_to_notes(model):
    """NOTES §6 quotes errors of about +0.26 +0.15 -0.05 +0.08 -0.02 deg: an unweighted symmetric fit
    with its stations just ahead of the laser (an unweighted fit depends on where the stations are)."""
    cfg = IdentificationConfig(weighted=False, station_offsets_m=(0.0, 0.1))
    res = identify(model, paper.readings(np.radians(paper.TABLE2_DEG)), cfg)
    err = np.degrees(res.offsets_rad - TRUE)[1:]
    assert np.allclose(err, [0.26, 0.15, -0.05, 0.08, -0.02], atol=0.03)


def test_paper_residuals_fail_on_rounded_table(model):
    """The ratio residuals converge to a far-off minimum on the rounded data (delta_2 near 14 deg)."""
    res = identify(model, paper.readings(np.radians(paper.TABLE2_DEG)), IdentificationConfig(method="paper"))
    assert np.degrees(res.offsets_rad[1]) > 5.0


def test_reproduce_runs_all_cases(model):
    cases = paper.reproduce(model)
    assert [c.n for c in cases] == [3, 3, 7, 7, 7, 7]
    for c in cases[:4]:
        assert np.abs(c.errors_deg).max() < 1e-9
