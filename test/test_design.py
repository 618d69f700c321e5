"""Pose design and its predicted precision (CRLB) against a Monte Carlo of the estimator."""

import dataclasses

import numpy as np
import pytest

from dual_psd_calib.core.design import PoseDesign, aimed_configurations, predicted_std
from dual_psd_calib.core.identification import identify
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.optics import spots
from dual_psd_calib.errors import InputError
from dual_psd_calib.sim.simcell import simulate_campaign


def test_designed_poses_are_aimed(cell):
    pl = cell.placements[0]
    dev = cell.placed_device(pl)
    c1, d = dev.incident_line()
    poses = aimed_configurations(cell.model, c1, d, cell.first_aimed_pose(pl), cell.design,
                                 delta=cell.offsets_rad, mount=cell.mount)
    assert len(poses.q_rad) == 9 and not poses.skipped
    o, dd = beam(cell.model, poses.q_rad, cell.offsets_rad, cell.mount)
    sp = spots(dev, o, dd)
    assert sp.valid.all()
    assert np.abs(sp.vector).max() < 1e-12                  # spot = 0 at every aimed pose
    assert np.all(cell.model.within_limits(poses.q_rad))
    s = (o - c1) @ d
    assert s.max() - s.min() == pytest.approx(0.24, abs=1e-9)


def test_all_branches_are_aimed(cell):
    pl = cell.placements[0]
    dev = cell.placed_device(pl)
    c1, d = dev.incident_line()
    poses = aimed_configurations(cell.model, c1, d, cell.first_aimed_pose(pl), PoseDesign(s_m=(0.0,), phi_rad=(0.0,)),
                                 delta=cell.offsets_rad, mount=cell.mount, branches="all")
    assert len(poses.q_rad) >= 2
    o, dd = beam(cell.model, poses.q_rad, cell.offsets_rad, cell.mount)
    assert np.abs(spots(dev, o, dd).vector).max() < 1e-12


def test_roll_only_design_is_worse_than_grid(cell):
    camp = simulate_campaign(dataclasses.replace(cell, design=PoseDesign(s_m=(-0.12, 0.0, 0.12), phi_rad=(0.0,))))
    narrow = predicted_std(cell.model, camp.exact_joint_sets, cell.offsets_rad)
    grid = predicted_std(cell.model, simulate_campaign(cell).exact_joint_sets, cell.offsets_rad)
    assert all(narrow[k] > 1.5 * grid[k] for k in grid)


def test_crlb_matches_monte_carlo(cell):
    """The predicted std of the default design within 15 % of the estimator's Monte Carlo spread."""
    errs = []
    rng = np.random.default_rng(2024)
    for _ in range(150):
        camp = simulate_campaign(cell, rng)
        res = identify(cell.model, camp.joint_sets)
        assert res.ok
        errs.append(res.offsets_rad[1:] - cell.offsets_rad[1:])
    mc = np.std(errs, axis=0, ddof=1)
    pred = predicted_std(cell.model, camp.exact_joint_sets, cell.offsets_rad)
    crlb = np.array([pred[f"delta_{i}"] for i in range(2, 7)])
    ratio = mc / crlb
    assert np.all(np.abs(ratio - 1) < 0.15), ratio
    # Unbiased: the mean error is within 3 standard errors of zero.
    assert np.all(np.abs(np.mean(errs, axis=0)) < 3 * mc / np.sqrt(len(errs)))


def test_optimised_design_is_reachable_and_beats_or_equals_the_default(cell):
    from dual_psd_calib.core.design import optimise_design, trace_design
    from dual_psd_calib.core.jointsets import JointSets
    pl = cell.placement("right")
    q1 = cell.first_aimed_pose(pl)
    s_ext, phi_ext = (0.04, 0.12), tuple(np.radians([60.0, 90.0, 150.0]))
    choice = optimise_design(cell.model, q1, s_extents_m=s_ext, phi_extents_rad=phi_ext)
    o, d = beam(cell.model, q1)

    def a_value(design):
        poses = trace_design(cell.model, o, d, q1, design)
        if poses.skipped:
            return None
        std = predicted_std(cell.model, JointSets(poses.q_rad, ("p",) * len(poses.q_rad)), np.zeros(6),
                            cell.model.laser)
        return sum(v ** 2 for v in std.values())
    # Every candidate, recomputed independently through predicted_std: the choice is the smallest.
    values = {}
    for a in s_ext:
        for b in phi_ext:
            values[(a, b)] = a_value(PoseDesign(s_m=(-a, 0.0, a), phi_rad=(-b, 0.0, b)))
    reachable = {k: v for k, v in values.items() if v is not None}
    assert reachable and len(reachable) < len(values)              # some extents are out of reach
    best = min(reachable, key=reachable.get)
    assert choice.design.s_m[-1] == pytest.approx(best[0]) and choice.design.phi_rad[-1] == pytest.approx(best[1])
    assert choice.value == pytest.approx(reachable[best], rel=1e-9)
    assert [c[2] is None for c in choice.candidates] == [values[k] is None for k in values]
    default = a_value(PoseDesign(s_m=(-0.12, 0.0, 0.12), phi_rad=(-np.pi / 2, 0.0, np.pi / 2)))
    assert choice.value <= default * (1 + 1e-9)
    d_choice = optimise_design(cell.model, q1, s_extents_m=s_ext, phi_extents_rad=phi_ext, criterion="D")
    assert d_choice.criterion == "D" and np.isfinite(d_choice.value)
    with pytest.raises(InputError):
        optimise_design(cell.model, q1, criterion="E")


def test_cli_design_json(capsys):
    import json

    from dual_psd_calib.cli.main import main
    from dual_psd_calib.resources import config_path
    assert main(["design", "--cell", str(config_path("sim_cell.yaml")), "--placement", "front", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["design_s_m"]) == 3 and doc["design_s_m"][1] == 0.0
    assert doc["aimer_parameters"].startswith("-p design_s_m:=[")
    a = sum(v ** 2 for v in doc["predicted_std_deg"].values())
    assert a <= sum(v ** 2 for v in doc["default_design_predicted_std_deg"].values()) * (1 + 1e-9)
    assert main(["design"]) == 2
    assert "--first-pose" in capsys.readouterr().err


def test_beam_motion_across_joint_6_half_turn():
    """The issue's case: from joint 6 at -179.1 deg a 30 mm slide needs joint 6 beyond -180, not another branch."""
    from dual_psd_calib.core.design import beam_motion
    from dual_psd_calib.core.model import load_model
    model = load_model()
    q = np.radians([22.7, -3.1, 47.1, 153.4, 38.7, -179.1])
    q1 = beam_motion(model, q, 0.03, 0.0)
    assert np.abs(q1 - q).max() < np.radians(10.0)
    assert np.degrees(q1[5]) < -180.0
    o0, d0 = beam(model, q)
    o1, d1 = beam(model, q1)
    assert np.allclose(d1, d0, atol=1e-9) and np.linalg.norm(np.cross(o1 - o0, d0)) < 1e-9
    assert (o1 - o0) @ d0 == pytest.approx(0.03, abs=1e-9)


@pytest.mark.parametrize("q6_deg", [175.0, -175.0])
def test_trace_design_walks_joint_6_across_half_turn_both_ways(q6_deg):
    """A roll design from joint 6 near +-180 deg: the walk crosses the half turn and comes back, all reached."""
    from dual_psd_calib.core.design import trace_design
    from dual_psd_calib.core.model import load_model
    model = load_model()
    q_first = np.radians([10.0, 5.0, 20.0, 0.0, 60.0, q6_deg])
    o, d = beam(model, q_first)
    poses = trace_design(model, o, d, q_first, PoseDesign(s_m=(-0.05, 0.0, 0.05), phi_rad=(-0.6, 0.0, 0.6)))
    assert not poses.skipped and len(poses.q_rad) == 9
    q6 = np.degrees(poses.q_rad[:, 5])
    sign = np.sign(q6_deg)
    assert (sign * q6).max() > 180.0 and (sign * q6).min() < 180.0     # both sides of the half turn
    assert np.abs(np.diff(poses.q_rad, axis=0)).max() < np.radians(60.0)  # no turn-sized jumps
    ob, db = beam(model, poses.q_rad)
    assert np.abs(np.cross(ob - o, d)).max() < 1e-9 and np.allclose(db, d, atol=1e-9)


@pytest.mark.parametrize("q6_deg", [175.0, -175.0])
def test_offline_campaign_across_joint_6_half_turn(tmp_path, cell, q6_deg):
    """simulate on an operator's placement at joint 6 = +-175 deg: every point walked, the offsets recovered."""
    from cells import cell_around_pose
    c = cell_around_pose(tmp_path, cell, np.radians([10.0, 5.0, 20.0, 0.0, 60.0, q6_deg]),
                         design=((-0.05, 0.0, 0.05), (-0.6, 0.0, 0.6)))
    first = c.first_aimed_pose(c.placements[0])
    assert abs(np.degrees(first[5]) - q6_deg) < 10.0
    camp = simulate_campaign(c)
    assert camp.skipped["operator"] == [] and len(camp.joint_sets.q_rad) == 9
    q6 = np.degrees(camp.exact_joint_sets.q_rad[:, 5])
    assert (np.sign(q6_deg) * q6).max() > 180.0 > (np.sign(q6_deg) * q6).min()
    # The readings beyond 180 deg are the real ones: the true beams are on the placement's line.
    dev = c.placed_device(c.placements[0])
    o, d = beam(c.model, camp.exact_joint_sets.q_rad, c.offsets_rad, c.mount)
    assert np.abs(spots(dev, o, d).vector).max() < 1e-9
    res = identify(c.model, camp.joint_sets)
    assert res.ok
    pred = predicted_std(c.model, camp.exact_joint_sets, c.offsets_rad)
    for i in range(1, 6):
        assert abs(res.offsets_rad[i] - c.offsets_rad[i]) < 5 * pred[f"delta_{i + 1}"] + 1e-6


def test_design_check_offline_matches_the_walk(capsys):
    """design --check: reachable/unreachable points and the predicted 1-sigma, without optimising; exit 3
    when the reachable points cannot identify the offsets."""
    import json

    from dual_psd_calib.cli.main import main
    q = ["0.17", "0.09", "0.35", "0", "1.05", "-3.05"]             # joint 6 at -175 deg
    assert main(["design", "--first-pose", *q, "--check", "--s-m", "-0.05", "0", "0.05", "-0.4",
                 "--phi-rad", "-0.6", "0", "0.6", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["reachable"]) + len(doc["unreachable"]) == 12
    assert doc["unreachable"] and all(p["s_m"] == -0.4 for p in doc["unreachable"])
    assert set(doc["predicted_std_deg"]) == {f"delta_{i}" for i in range(2, 7)}
    assert all(0 < v < 0.05 for v in doc["predicted_std_deg"].values())
    q6 = np.degrees(np.array(doc["q_rad"])[:, 5])
    assert q6.min() < -180.0 < q6.max()                               # the walk crosses the half turn
    assert main(["design", "--first-pose", *q, "--check", "--s-m", "0", "--phi-rad", "0", "0.1"]) == 3
    assert "no prediction" in capsys.readouterr().out
