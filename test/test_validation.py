"""core.validation: projected beam spread before/after (paper IV.b), k-fold cross-validation, the CLI."""

import io
import json

import numpy as np
import pytest
from cells import simulated

from dual_psd_calib.cli.progress import Progress
from dual_psd_calib.core.identification import identify
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.validation import cross_validate, folds_of, per_configuration, projected_spread, validate
from dual_psd_calib.errors import DataError


@pytest.fixture(scope="module")
def campaign(cell):
    return simulated(cell, 11).joint_sets


def test_exact_aimed_poses_have_no_spread_with_the_true_parameters(cell):
    pl = cell.placements[0]
    q = cell.designed_poses(pl).q_rad
    true = projected_spread(cell.model, q, cell.offsets_rad, cell.mount, pl.label)
    assert true.n == len(q) and true.max_radius_m < 1e-9
    nominal = projected_spread(cell.model, q, np.zeros(6), cell.model.laser, pl.label)
    assert nominal.std_radius_m > 1e-4                       # ~1 deg offsets: the beams miss by millimetres


def test_radius_is_the_distance_of_each_origin_from_the_line(cell, campaign):
    q = campaign.q_rad[:9]
    s = projected_spread(cell.model, q, np.zeros(6), cell.model.laser)
    o, _ = beam(cell.model, q, np.zeros(6), cell.model.laser)
    # Independently: |(o - c) x u| for the reported line.
    dist = np.linalg.norm(np.cross(o - s.line_point_m, s.line_direction), axis=1)
    assert np.allclose(np.linalg.norm(s.projected_m, axis=1), dist, rtol=0, atol=1e-12)
    assert s.std_radius_m == pytest.approx(np.std(dist), abs=1e-12)
    with pytest.raises(DataError, match="at least 2"):
        projected_spread(cell.model, q[:1], np.zeros(6), cell.model.laser)


def test_identified_offsets_shrink_the_spread_to_the_noise(cell, campaign):
    res = identify(cell.model, campaign)
    rep = validate(cell.model, campaign, res)
    assert set(rep.before) == set(rep.after) == set(campaign.placement_labels)
    for label in rep.after:
        assert rep.before[label].std_radius_m > 5e-4 and rep.after[label].std_radius_m < 2e-5, label
    rows = per_configuration(res, campaign)
    assert len(rows) == len(campaign) and all(r["residual_m"] < 1e-4 for r in rows)
    assert [r["joint_set"] for r in rows] == list(range(1, len(campaign) + 1))


def test_cross_validation_folds_and_held_out_spread(cell, campaign):
    seen = []
    cv = cross_validate(cell.model, campaign, k=3, rng=np.random.default_rng(1),
                        progress=lambda done, k: seen.append((done, k)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    every = np.sort(np.concatenate(cv.folds))
    assert np.array_equal(every, np.arange(len(campaign)))            # a partition
    for f in cv.folds:
        assert {campaign.placements[j] for j in f} == set(campaign.placement_labels)
    assert np.all(cv.held_out_before_m > 5e-4) and np.all(cv.held_out_after_m < 2e-5)
    # The folds' parameters agree to within their reported uncertainty.
    assert np.all(cv.spread_of_values < 3 * cv.fold_std.mean(axis=0))
    assert np.all(np.abs(cv.fold_values - cell.offsets_rad[1:]) < 5 * cv.fold_std)
    with pytest.raises(DataError, match="too few"):
        folds_of(campaign.subset(np.arange(4)), 3, np.random.default_rng(0))
    with pytest.raises(DataError, match="use at most 4 folds"):               # 9 per placement
        folds_of(campaign, 20, np.random.default_rng(0))


def test_cli_validate_json_and_progress(tmp_path, cell, campaign, capsys):
    from dual_psd_calib.cli.main import main
    from dual_psd_calib.io.bag import write_joint_sets
    bag = write_joint_sets(tmp_path / "bag", campaign)
    assert main(["validate", str(bag), "--json", "--folds", "3"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["cross_validation"]["folds"] == 3 and len(doc["per_configuration"]) == len(campaign)
    for label, s in doc["spread_um"].items():
        assert s["before"] > 500 and s["after"] < 20, (label, s)
    assert out.err == ""                                   # no progress bar when stderr is not a terminal
    buf = io.StringIO()
    with Progress("cross-validation", 3, stream=buf, force=True) as bar:
        bar.update(2)
    assert "2/3" in buf.getvalue() and "#" * 20 in buf.getvalue()
