"""The command line tool: the contract's JSON, exit codes, and every bad input of the contract."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bags import joint_state, write_raw
from cells import simulated

from dual_psd_calib.cli.main import main
from dual_psd_calib.io.bag import typestore, write_joint_sets

CLI = Path(sys.executable).parent / "dual-psd-calib"
KEYS = {"converged", "iterations", "n_joint_sets", "n_placements", "parameters", "offsets_rad", "offsets_deg",
        "std_deg", "condition_number", "residual_rms_m", "mount", "warnings"}
JOINTS = [f"joint_{i}" for i in range(2, 7)]


def write_bag_with_rosbags(path, q, labels, storage="sqlite3", names=None, msgtype="sensor_msgs/msg/JointState"):
    """Write joint sets with rosbags directly (independent of our writer)."""
    names = names or [f"joint_{i}" for i in range(1, 7)]
    if msgtype == "sensor_msgs/msg/JointState":
        msgs = [joint_state(names, row, frame_id=lab, stamp_ns=1_000_000_000 * (j + 1))
                for j, (row, lab) in enumerate(zip(q, labels))]
    else:
        msgs = [typestore().types[msgtype](data="hello") for _ in zip(q, labels)]
    return write_raw(path, msgs, msgtype=msgtype, storage=storage,
                     times_ns=[1_000_000_000 * (j + 1) for j in range(len(msgs))])


@pytest.fixture(scope="module")
def campaign(cell):
    return simulated(cell, 3)


@pytest.fixture
def good_bag(tmp_path, campaign):
    c = campaign.joint_sets
    return write_bag_with_rosbags(tmp_path / "bag", c.q_rad, c.placements)


def run_cli(*args):
    env = dict(os.environ, HOME=os.environ.get("HOME", "/tmp"))
    return subprocess.run([str(CLI), *map(str, args)], capture_output=True, text=True, env=env, timeout=120)


def test_identify_json_contract(good_bag, cell):
    p = run_cli("identify", good_bag, "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)                      # nothing but the JSON on stdout
    assert KEYS <= set(doc)
    assert doc["converged"] is True and doc["n_joint_sets"] == 27 and doc["n_placements"] == 3
    assert doc["parameters"] == [f"delta_{i}" for i in range(2, 7)]
    assert list(doc["offsets_rad"]) == JOINTS and list(doc["std_deg"]) == JOINTS
    for i, j in enumerate(JOINTS, start=1):
        assert abs(doc["offsets_rad"][j] - cell.offsets_rad[i]) < np.radians(0.01)
        assert doc["offsets_deg"][j] == pytest.approx(np.degrees(doc["offsets_rad"][j]))
        assert 0 < doc["std_deg"][j] < 0.01
    assert doc["mount"] is None and doc["warnings"] == []
    assert doc["condition_number"] > 1 and 0 < doc["residual_rms_m"] < 1e-4


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_identify_reads_both_storages_and_single_mcap(tmp_path, campaign, storage, capsys):
    c = campaign.joint_sets
    bag = write_bag_with_rosbags(tmp_path / "b", c.q_rad, c.placements, storage=storage)
    assert main(["identify", str(bag), "--json"]) == 0
    a = json.loads(capsys.readouterr().out)
    if storage == "mcap":
        single = next(bag.glob("*.mcap"))
        assert main(["identify", str(single), "--json"]) == 0
        b = json.loads(capsys.readouterr().out)
        assert a["offsets_rad"] == b["offsets_rad"]
    assert a["n_joint_sets"] == 27


def test_identify_estimate_mount_and_output(tmp_path, good_bag, capsys):
    out = tmp_path / "result.yaml"
    assert main(["identify", str(good_bag), "--json", "--estimate-mount", "--output", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["parameters"][-3:] == ["b2", "oy", "oz"]
    assert len(doc["mount"]["direction"]) == 3 and len(doc["mount"]["origin_m"]) == 3
    import yaml
    y = yaml.safe_load(out.read_text())
    assert y["offsets_rad"] == doc["offsets_rad"] and y["robot_model"] == "ABB IRB120"
    # Radians and degrees, std, the model, and where the data came from.
    assert y["offsets_deg"] == doc["offsets_deg"] and y["std_deg"] == doc["std_deg"]
    assert y["model"]["name"] == "ABB IRB120" and len(y["model"]["dh"]["a_m"]) == 6
    prov = y["provenance"]
    assert prov["source"] == str(good_bag.resolve()) and sum(prov["joint_sets_per_placement"].values()) == \
        doc["n_joint_sets"]
    assert "correction_i = delta_i" in y["sign_convention"]
    before = out.read_bytes()
    assert main(["identify", str(good_bag), "--output", str(out)]) == 2     # never overwritten
    assert "exists" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_identify_text_output(good_bag, capsys):
    assert main(["identify", str(good_bag)]) == 0
    out = capsys.readouterr().out
    assert "joint_2" in out and "converged: True" in out


def test_paper_method_selectable(tmp_path, cell, capsys):
    from dual_psd_calib.core import paper
    exact = paper.exact_table2_true_angles(cell.model)
    js = paper.readings(exact)
    bag = write_joint_sets(tmp_path / "t2", js)
    assert main(["identify", str(bag), "--json", "--method", "paper"]) == 0
    doc = json.loads(capsys.readouterr().out)
    got = np.array([doc["offsets_deg"][j] for j in JOINTS])
    assert np.abs(got - paper.TABLE3_OFFSETS_DEG[1:]).max() < 1e-9


def _bad(path, capsys, *extra):
    code = main(["identify", str(path), *extra])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and "error:" in err
    return err


def test_bad_inputs_exit_2_with_one_line(tmp_path, campaign, capsys):
    c = campaign.joint_sets
    assert "does not exist" in _bad(tmp_path / "nope", capsys) or "no such" in _bad(tmp_path / "nope", capsys).lower()
    (tmp_path / "empty_dir").mkdir()
    _bad(tmp_path / "empty_dir", capsys)
    # corrupt database
    bag = write_bag_with_rosbags(tmp_path / "corrupt", c.q_rad, c.placements)
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 3])
    _bad(bag, capsys)
    # a bag with the topic but no joint set on it
    empty = write_bag_with_rosbags(tmp_path / "none", np.zeros((0, 6)), ())
    assert "no joint sets" in _bad(empty, capsys)
    # two joint sets
    two = write_bag_with_rosbags(tmp_path / "two", c.q_rad[:2], c.placements[:2])
    assert "at least 3" in _bad(two, capsys)
    # wrong joint count
    five = write_bag_with_rosbags(tmp_path / "five", c.q_rad[:, :5], c.placements,
                                  names=[f"joint_{i}" for i in range(1, 6)])
    _bad(five, capsys)
    # wrong names
    wrong = write_bag_with_rosbags(tmp_path / "names", c.q_rad, c.placements, names=[f"j{i}" for i in range(6)])
    _bad(wrong, capsys)
    # non-finite values: that joint set is skipped with a warning (issue 13, item 4), not the whole bag
    q = c.q_rad.copy()
    q[4, 2] = np.nan
    nan = write_bag_with_rosbags(tmp_path / "nan", q, c.placements)
    assert main(["identify", str(nan)]) == 0
    assert "joint set 5 of" in capsys.readouterr().err
    # wrong message type
    s = write_bag_with_rosbags(tmp_path / "str", c.q_rad, c.placements, msgtype="std_msgs/msg/String")
    assert "expected sensor_msgs/msg/JointState" in _bad(s, capsys)
    # a bad model file
    bad_model = tmp_path / "m.yaml"
    bad_model.write_text("dh: [1, 2\n")
    good = write_bag_with_rosbags(tmp_path / "good", c.q_rad, c.placements)
    _bad(good, capsys, "--model", str(bad_model))
    _bad(good, capsys, "--sigma-psd-um", "-1")


def test_not_identifiable_exits_3_with_json(tmp_path, cell, capsys):
    """One line, roll fixed and only 3 poses with the mount estimated: solved but not identifiable."""
    from dual_psd_calib.core import paper
    js = paper.readings(paper.exact_table2_true_angles(cell.model)[[0, 3, 6]])
    bag = write_joint_sets(tmp_path / "t3", js)
    code = main(["identify", str(bag), "--json", "--estimate-mount"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 3
    assert doc["warnings"] and (not doc["converged"] or "not identifiable" in " ".join(doc["warnings"]))


def test_subprocess_bad_input_has_no_traceback(tmp_path):
    p = run_cli("identify", tmp_path / "missing")
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert p.stdout == ""


def test_paper_command(capsys):
    assert main(["paper", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    exact = [c for c in doc["cases"] if c["data"].startswith("exact")]
    assert len(exact) == 4 and all(max(abs(e) for e in c["errors_deg"]) < 1e-9 for c in exact)
    rounded = [c for c in doc["cases"] if c["data"].startswith("published")]
    sym = next(c for c in rounded if c["method"] == "symmetric")
    assert 0.1 < sym["errors_deg"][0] < 0.3 and sym["result"]["std_deg"]["joint_2"] > 0.2
    assert main(["paper"]) == 0
    assert "Table 3" in capsys.readouterr().out


def test_simulate_json_and_bag(tmp_path, capsys):
    bag = tmp_path / "sim"
    assert main(["simulate", "--json", "--bag", str(bag)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert max(abs(v) for v in doc["errors_deg"].values()) < 0.01
    assert doc["result"]["n_joint_sets"] == 27
    assert main(["identify", str(bag), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["offsets_rad"] == doc["result"]["offsets_rad"]       # the bag round trip is exact
    assert main(["simulate", "--bag", str(bag)]) == 2                  # never overwritten
