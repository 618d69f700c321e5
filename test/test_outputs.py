"""io.outputs: the URDF fragment rebuilds the calibrated kinematics; the corrections, applied, do what they say."""

import csv
import io
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from cells import simulated
from scipy.spatial.transform import Rotation

from dual_psd_calib.core.geometry import matrix_to_rpy, rpy
from dual_psd_calib.core.identification import MOUNT_PARAMETERS, IdentificationConfig, identify
from dual_psd_calib.core.kinematics import beam, fk, urdf_origins
from dual_psd_calib.core.validation import validate
from dual_psd_calib.io.outputs import corrected_readings, correction_table, urdf_fragment


@pytest.fixture(scope="module")
def campaign(cell):
    return simulated(cell, 5)


def test_rpy_round_trip(rng):
    for _ in range(200):
        angles = rng.uniform(-np.pi, np.pi, 3) * np.array([1, 0.49, 1])
        assert np.allclose(matrix_to_rpy(rpy(*angles)), angles, atol=1e-12)
    R = rpy(0.3, np.pi / 2, 0.0)                                     # gimbal lock: any split, same matrix
    assert np.allclose(rpy(*matrix_to_rpy(R)), R, atol=1e-12)


def test_urdf_origins_chain_is_the_dh_model_with_offsets(cell, rng):
    delta = np.radians([0.0, 1.2, 0.8, -1.4, -0.6, -1.0])
    origins = urdf_origins(cell.model, delta, cell.mount)
    for q in rng.uniform(-2, 2, (20, 6)):
        T = origins[0]
        for i in range(6):
            Rz = np.eye(4)
            Rz[:2, :2] = [[np.cos(q[i]), -np.sin(q[i])], [np.sin(q[i]), np.cos(q[i])]]
            T = T @ Rz @ origins[i + 1]
        assert np.allclose(T, fk(cell.model, q, delta), atol=1e-12)
        laser = T @ origins[7]
        o, d = beam(cell.model, q, delta, cell.mount)
        assert np.allclose(laser[:3, 3], o, atol=1e-12) and np.allclose(laser[:3, 0], d, atol=1e-12)


def _urdf_fk(text, q):
    """FK from the URDF text alone, with scipy's rotations (an independent reading of xyz/rpy)."""
    root = ET.fromstring(text.split("?>", 1)[1])
    T = np.eye(4)
    k = 0
    for j in root.findall("joint"):
        o = j.find("origin")
        M = np.eye(4)
        M[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in o.get("rpy").split()]).as_matrix()
        M[:3, 3] = [float(v) for v in o.get("xyz").split()]
        T = T @ M
        if j.get("type") == "revolute":
            assert j.find("axis").get("xyz") == "0 0 1"
            R = np.eye(4)
            R[:3, :3] = Rotation.from_euler("z", q[k]).as_matrix()
            T = T @ R
            k += 1
        if j.get("name") == "flange_joint":
            flange = T.copy()
    return flange, T


def test_urdf_fragment_gives_the_calibrated_pose(cell, campaign, rng):
    res = identify(cell.model, campaign.joint_sets, IdentificationConfig(parameters=MOUNT_PARAMETERS))
    text = urdf_fragment(cell.model, res)
    root = ET.fromstring(text.split("?>", 1)[1])
    names = [j.get("name") for j in root.findall("joint")]
    assert names == list(cell.model.joint_names) + ["flange_joint", "laser_joint"]
    lim = root.findall("joint")[1].find("limit")
    assert float(lim.get("lower")) == pytest.approx(cell.model.lower_rad[1])
    for q in rng.uniform(-2, 2, (10, 6)):
        flange, laser = _urdf_fk(text, q)
        assert np.allclose(flange, fk(cell.model, q, res.offsets_rad), atol=1e-9)
        o, d = beam(cell.model, q, res.offsets_rad, res.mount)
        assert np.allclose(laser[:3, 3], o, atol=1e-9) and np.allclose(laser[:3, 0], d, atol=1e-9)


def test_corrections_round_trip_shrink_the_held_out_spread(cell, campaign):
    """Fit on two thirds; apply the corrections to the held-out readings; the nominal model then agrees."""
    js = campaign.joint_sets
    held = np.arange(len(js)) % 3 == 0
    res = identify(cell.model, js.subset(~held))
    test = js.subset(held)
    rep = validate(cell.model, test, res)
    fixed = type(test)(corrected_readings(test.q_rad, res), test.placements, test.joint_names, test.stamps_ns)
    nominal_on_corrected = validate(cell.model, fixed, identify(cell.model, js.subset(~held)))
    for label in rep.before:
        # The nominal model (zero offsets) on corrected readings = the calibrated model on raw readings.
        assert nominal_on_corrected.before[label].std_radius_m == pytest.approx(rep.after[label].std_radius_m,
                                                                                rel=1e-6, abs=1e-12)
        assert nominal_on_corrected.before[label].std_radius_m < 0.05 * rep.before[label].std_radius_m
    # Applying the corrections with the wrong sign makes it worse, not better: the sign is tested.
    wrong = type(test)(test.q_rad - res.offsets_rad, test.placements, test.joint_names, test.stamps_ns)
    worse = validate(cell.model, wrong, res)
    for label in rep.before:
        assert worse.before[label].std_radius_m > rep.before[label].std_radius_m


def test_correction_table_csv(cell, campaign):
    res = identify(cell.model, campaign.joint_sets)
    text = correction_table(res)
    assert "corrected reading = q_i + correction_i" in text
    rows = list(csv.DictReader(io.StringIO("\n".join(ln for ln in text.splitlines() if not ln.startswith("#")))))
    assert [r["joint"] for r in rows] == list(cell.model.joint_names)
    assert rows[0]["identified"].startswith("no") and float(rows[0]["correction_rad"]) == 0.0
    for i, r in enumerate(rows[1:], start=1):
        assert float(r["correction_rad"]) == pytest.approx(res.offsets_rad[i], abs=1e-12)
        sd = float(r["std_deg"])
        assert float(r["ci95_high_deg"]) - float(r["ci95_low_deg"]) == pytest.approx(2 * 1.959964 * sd, rel=1e-5)


def test_cli_writes_urdf_and_corrections_and_never_overwrites(tmp_path, campaign, capsys):
    from dual_psd_calib.cli.main import main
    from dual_psd_calib.io.bag import write_joint_sets
    bag = write_joint_sets(tmp_path / "bag", campaign.joint_sets)
    urdf, corr = tmp_path / "arm.urdf", tmp_path / "corrections.csv"
    assert main(["identify", str(bag), "--urdf", str(urdf), "--corrections", str(corr)]) == 0
    assert urdf.read_text().startswith("<?xml") and corr.read_text().startswith("# dual_psd_calib")
    before = urdf.read_text()
    capsys.readouterr()
    assert main(["identify", str(bag), "--urdf", str(urdf)]) == 2
    assert "exists already" in capsys.readouterr().err and urdf.read_text() == before
