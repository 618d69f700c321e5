"""Robust fitting: Huber / Cauchy losses on the whitened residuals, and the outlier report."""

import json

import numpy as np
import pytest
from cells import simulated

from dual_psd_calib.core.identification import IdentificationConfig, identify, robust_weights
from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.errors import DataError

BAD = {4: (2, 0.05), 15: (4, -0.08)}         # joint set index -> (joint index, error [deg])


@pytest.fixture(scope="module")
def campaign(cell):
    return simulated(cell, 3).joint_sets


def corrupted(js):
    q = js.q_rad.copy()
    for j, (joint, deg) in BAD.items():
        q[j, joint] += np.radians(deg)
    return JointSets(q, js.placements, js.joint_names, js.stamps_ns)


def test_weights_closed_form():
    z = np.array([0.0, 1.0, 3.0, 6.0, 30.0])
    assert np.array_equal(robust_weights(z, "linear", 3.0), np.ones(5))
    assert robust_weights(z, "huber", 3.0) == pytest.approx([1, 1, 1, 0.5, 0.1])
    assert robust_weights(z, "cauchy", 3.0) == pytest.approx([1, 0.9, 0.5, 0.2, 1 / 101])


def test_on_clean_data_the_robust_fits_are_the_least_squares_fit(cell, campaign):
    ls = identify(cell.model, campaign)
    assert ls.outliers == [] and ls.loss == "linear"
    for loss in ("huber", "cauchy"):
        r = identify(cell.model, campaign, IdentificationConfig(loss=loss))
        assert r.converged and r.outliers == []
        assert np.all(np.abs(r.values - ls.values) < 0.3 * ls.std), (loss, (r.values - ls.values) / ls.std)


def test_two_bad_aims_spoil_least_squares_but_not_the_robust_fit(cell, campaign):
    clean = identify(cell.model, campaign)
    bad = corrupted(campaign)
    ls = identify(cell.model, bad)
    shift = np.abs(ls.values - clean.values) / clean.std
    assert shift.max() > 3, shift                                   # least squares is pulled away
    assert set(BAD) <= set(ls.outliers)                             # ... but says which sets do not fit
    assert any("do not fit" in w for w in ls.warnings)
    for loss in ("huber", "cauchy"):
        r = identify(cell.model, bad, IdentificationConfig(loss=loss))
        assert r.converged
        assert r.outliers == sorted(BAD), (loss, r.outliers)        # exactly the corrupted ones
        assert np.all(r.robust_weights[sorted(BAD)] < (0.25 if loss == "huber" else 0.05))
        limit = 1.5 if loss == "cauchy" else 3.0
        deviation = (r.values - clean.values) / clean.std
        assert np.all(np.abs(deviation) < limit), (loss, deviation)
        report = r.outlier_report(bad)
        assert [o["joint_set"] for o in report] == [j + 1 for j in sorted(BAD)]
        assert report[0]["placement"] == bad.placements[4] and report[0]["whitened_residual"] > 10


def test_cli_loss_option_and_outliers_in_json(tmp_path, cell, campaign, capsys):
    from dual_psd_calib.cli.main import main
    from dual_psd_calib.io.bag import write_joint_sets
    bag = write_joint_sets(tmp_path / "bad", corrupted(campaign))
    assert main(["identify", str(bag), "--json", "--loss", "cauchy"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["loss"] == "cauchy" and [o["joint_set"] for o in doc["outliers"]] == [5, 16]
    assert doc["outliers"][1]["placement"] == campaign.placements[15]
    assert main(["identify", str(bag), "--loss", "cauchy", "--method", "paper"]) == 2
    assert "needs the symmetric method" in capsys.readouterr().err


def test_config_errors():
    with pytest.raises(DataError, match="unknown loss"):
        IdentificationConfig(loss="l1")
    with pytest.raises(DataError, match="positive"):
        IdentificationConfig(loss="huber", loss_scale=0.0)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_a_robust_fit_ends_where_its_weights_reweighted_there_leave_no_step(cell, campaign, loss):
    """With a robust loss the next point re-derives the weights from its residuals, so the fit may not
    end on a step predicted with this point's weights (it used to: cauchy ended with 0.01 sigma still to
    go): it ends where a fresh linearisation, reweighted at the result, finds a step below
    step_tolerance."""
    from dual_psd_calib.core.identification import _gn_step, _reweighted, _Symmetric
    bad = corrupted(campaign)
    cfg = IdentificationConfig(loss=loss)
    r = identify(cell.model, bad, cfg)
    assert r.converged
    p = _Symmetric(cell.model, bad, cfg)
    frames = p.frame(r.values)
    res, J, *_ = p.evaluate(r.values, frames, _reweighted(p, r.values, frames, p.weights(r.values, frames), cfg))
    assert np.abs(_gn_step(J, res, cfg.rank_tolerance)).max() < cfg.step_tolerance
