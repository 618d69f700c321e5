"""Fewer moves per pose: the aimer predicts each design point from what it recorded (core, no ROS)."""

import dataclasses

import numpy as np
import pytest
import yaml
from cells import cell_around_pose

from dual_psd_calib.core.identification import identify
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.optics import spots
from dual_psd_calib.core.predict import MovePredictor
from dual_psd_calib.sim.simcell import aimed_campaign, load_cell

PROBE_MOVES_JOINTS = 13          # the former probe: every joint +-, then back
PROBE_MOVES_DEVIATIONS = 4       # the probe along the beam's four deviation axes


def _true_spots(cell, placement, q):
    o, d = beam(cell.truth_model, np.asarray(q), cell.offsets_rad, cell.mount)
    return spots(cell.placed_device(placement), o[None], d[None]).vector[0]


def test_predictor_fit_and_targets_match_the_true_aimed_poses(cell):
    """On exact aimed poses the fit is the truth, and a predicted move lands on the true line.

    The check is independent of the predictor: the true spots at the predicted readings (true kinematics and
    optics), and the design's poses that the simulator walks on the true robot."""
    pred = MovePredictor(cell.model)
    assert pred.target(cell.designed_poses(cell.placements[0]).q_rad[0], 0.1, 0.5) is None   # nothing yet
    for pl in cell.placements:
        pred.start_placement()
        for q in cell.designed_poses(pl).q_rad:
            pred.add(q)
    assert pred.offsets(None)[1] == "identify" and pred.fitted_on == 27
    assert np.degrees(np.abs(pred.offsets_rad - cell.offsets_rad)).max() < 1e-6
    pl = cell.placements[1]
    poses = cell.designed_poses(pl)
    q_pred = pred.target(poses.q_rad[0], 0.12, np.pi / 2)
    assert np.abs(_true_spots(cell, pl, q_pred)).max() < 1e-9
    # The design's (s, phi) = (+0.12, +90 deg) pose, walked by the simulator on the true robot.
    k = poses.s_phi.index((0.12, float(np.pi / 2)))
    assert np.abs(q_pred - poses.q_rad[k]).max() < 1e-6


def test_predictor_waits_until_identify_is_determined(cell):
    pred = MovePredictor(cell.model)
    pred.start_placement()
    poses = cell.designed_poses(cell.placements[0]).q_rad
    pred.add(poses[0])
    pred.add(poses[1])
    assert pred.offsets(None) == (None, "")          # 2 sets of one line: 8 equations for 9 unknowns
    pred.add(poses[2])
    assert pred.offsets(None)[1] == "identify"
    # A new placement's single set cannot join the fit (a line needs 2): the fit stays on the first line.
    pred.start_placement()
    pred.add(cell.designed_poses(cell.placements[1]).q_rad[0])
    assert pred.fitted_on == 3


def _moves_after_first_probe(run, probe_moves):
    """Moves of the whole campaign after the first placement's probing, per recorded pose."""
    return (sum(run.arm_moves) - probe_moves * run.probes[0]) / sum(r.n_recorded for r in run.reports)


@pytest.mark.parametrize("seed", [0, 1])
def test_offline_campaign_at_most_3_moves_per_pose_and_no_more_servo_iterations(cell, seed):
    new = aimed_campaign(cell, seed=seed)
    old = aimed_campaign(cell, predict=False, seed=seed)
    n = [r.n_recorded for r in new.reports]
    assert n == [9, 9, 9] and [r.n_recorded for r in old.reports] == [9, 9, 9]
    # The arm's own count of moves is the aimer's.
    assert new.arm_moves == [r.moves for r in new.reports]
    assert _moves_after_first_probe(new, PROBE_MOVES_DEVIATIONS) <= 3.0
    assert _moves_after_first_probe(old, PROBE_MOVES_JOINTS) > 9.0          # the former walk, for scale
    assert sum(r.iterations for r in new.reports) <= sum(r.iterations for r in old.reports)
    assert sum(new.arm_moves) < 0.5 * sum(old.arm_moves)
    assert all(p <= 1 for p in new.probes)
    assert sum(r.predicted_moves for r in new.reports) >= 20          # 24 moves between 27 poses
    # What was recorded calibrates as well as before.
    for run in (new, old):
        res = identify(cell.model, run.joint_sets)
        assert res.ok
        assert np.degrees(np.abs(res.offsets_rad - cell.offsets_rad)).max() < 0.01


def test_offline_campaign_on_a_robot_with_dh_errors_converges_and_records():
    from dual_psd_calib.resources import config_path
    cell = load_cell(config_path("sim_cell_dh_errors.yaml"))
    run = aimed_campaign(cell, seed=3)
    total = len(cell.design.grid())
    assert [r.n_recorded for r in run.reports] == [total] * len(cell.placements)
    assert sum(r.predicted_moves for r in run.reports) >= 0.8 * len(cell.placements) * (total - 1)
    # The offsets-only fit does not know the link errors: more servo, still far below walking (~9 per pose).
    assert sum(run.arm_moves) / sum(r.n_recorded for r in run.reports) <= 4.0
    # Every recorded pose was aimed: the true spots there (true robot and optics) are at the centre.
    for q, label in zip(run.exact_q_rad, run.joint_sets.placements):
        assert np.abs(_true_spots(cell, cell.placement(label), q)).max() < 2e-6 + 4 * 0.6e-6


def test_offline_campaign_at_an_operators_placement_across_joint_6_half_turn(tmp_path, cell):
    c = cell_around_pose(tmp_path, cell, np.radians([10.0, 5.0, 20.0, 0.0, 60.0, -175.0]),
                         design=((-0.05, 0.0, 0.05), (-0.6, 0.0, 0.6)))
    run = aimed_campaign(c, seed=2)
    assert run.reports[0].n_recorded == 9
    q6 = np.degrees(run.joint_sets.q_rad[:, 5])
    assert q6.min() < -180.0 < q6.max()                              # walked past -180 deg
    assert run.reports[0].predicted_moves >= 5


def _two_placement_cell(tmp_path, cell, shift_m, roll_rad):
    """The packaged cell's first placement, then the device moved by shift_m and turned roll_rad about its line."""
    raw = yaml.safe_load(cell.path.read_text())
    raw["robot_model"] = str(cell.model_path)
    first = dict(raw["placements"][0])
    second = dict(first, label="moved", roll_rad=float(first["roll_rad"] + roll_rad),
                  psd1_position_m=[float(v + dv) for v, dv in zip(first["psd1_position_m"], shift_m)])
    raw["placements"] = [first, second]
    path = tmp_path / "two.yaml"
    path.write_text(yaml.safe_dump(raw))
    return load_cell(path)


def test_device_sensitivity_carried_when_the_device_moved_little_else_probed(tmp_path, cell):
    logs = []
    near = _two_placement_cell(tmp_path, cell, (0.004, -0.003, 0.002), np.radians(1.0))
    run = aimed_campaign(near, seed=1, log=logs.append)
    assert run.probes == [1, 0]                                       # one probe for two placements
    assert [r.n_recorded for r in run.reports] == [9, 9]
    assert any("carried over" in m for m in logs)
    # Turned a quarter turn about the beam: the old sensitivity is wrong there; it is tried, then probed.
    logs.clear()
    turned = _two_placement_cell(tmp_path, cell, (0.0, 0.0, 0.0), np.radians(90.0))
    run = aimed_campaign(turned, seed=1, log=logs.append)
    assert run.probes == [1, 1]
    assert [r.n_recorded for r in run.reports] == [9, 9]
    assert any("does not fit here: probing" in m for m in logs)
    res = identify(turned.model, run.joint_sets)
    assert np.degrees(np.abs(res.offsets_rad - turned.offsets_rad)).max() < 0.02


def test_a_wrong_prediction_that_loses_the_spots_walks_instead(cell):
    """A fit far off (8 deg on joint 2) sends the beam off the sensors: back where it was, then walked."""

    class Wrong(MovePredictor):
        def offsets(self, sensitivity=None):
            return cell.offsets_rad + np.radians([0, 8.0, 0, 0, 0, 0]), "identify"

    logs = []
    one = dataclasses.replace(cell, placements=cell.placements[:1])
    run = aimed_campaign(one, seed=4, predictor=Wrong(cell.model), log=logs.append)
    assert run.reports[0].n_recorded == 9
    fell_back = sum("lost the spots: back" in m for m in logs)
    assert fell_back >= 3
    assert run.reports[0].predicted_moves <= 8 - 3      # those that fell back were walked
    for q in run.exact_q_rad:
        assert np.abs(_true_spots(cell, cell.placements[0], q)).max() < 2e-6 + 4 * 0.6e-6
