"""dual-psd-calib bag info: a summary of a bag, and one clear line for a bad one."""

import json

import numpy as np
import pytest
from bags import joint_state, point_stamped, write_topics
from cells import simulated
from rosbags.rosbag2 import StoragePlugin

from dual_psd_calib.cli.main import main
from dual_psd_calib.io.bag import summarize, write_joint_sets


def _bag_with_spots(path, joint_sets, spots, storage=StoragePlugin.SQLITE3):
    """A bag with the joint sets and a /psd1/spot stream, written with rosbags directly."""
    js = [((100 + j) * 10 ** 9, joint_state(joint_sets.joint_names, q, frame_id=lab, stamp_ns=(100 + j) * 10 ** 9))
          for j, (q, lab) in enumerate(zip(joint_sets.q_rad, joint_sets.placements))]
    sp = [(100 * 10 ** 9 + k * 1000, point_stamped(x, y, stamp_ns=100 * 10 ** 9 + k * 1000))
          for k, (x, y) in enumerate(spots)]
    return write_topics(path, {"/calibration/joint_sets": ("sensor_msgs/msg/JointState", js),
                               "/psd1/spot": ("geometry_msgs/msg/PointStamped", sp)}, storage=storage)


@pytest.fixture(scope="module")
def joint_sets(cell):
    return simulated(cell, 4).joint_sets


def test_summary_counts_placements_spots_and_time(tmp_path, joint_sets):
    spots = [(1e-6, -2e-6), (3e-6, 4e-6), (np.nan, np.nan), (0.0, 0.0)]
    bag = _bag_with_spots(tmp_path / "b", joint_sets, spots)
    info = summarize(bag)
    assert info.storage == "sqlite3"
    assert info.joint_sets_per_placement == {"left": 9, "right": 9, "front": 9}
    assert {t.topic: t.count for t in info.topics} == {"/calibration/joint_sets": 27, "/psd1/spot": 4}
    (sp,) = info.spots
    assert sp.count == 4 and sp.valid_fraction == pytest.approx(0.75)
    assert sp.mean_radius_m == pytest.approx((np.hypot(1, 2) + 5 + 0) * 1e-6 / 3)
    assert sp.max_radius_m == pytest.approx(5e-6)
    assert info.duration_s == pytest.approx(26.0)


def test_cli_text_and_json(tmp_path, joint_sets, capsys):
    bag = write_joint_sets(tmp_path / "m", joint_sets, storage="mcap", custom_data={"robot_model": "ABB IRB120"})
    assert main(["bag", "info", str(bag), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["joint_sets"] == 27 and doc["placements"]["left"] == 9 and doc["storage"] == "mcap"
    assert doc["custom_data"]["robot_model"] == "ABB IRB120" and doc["spots"] == []
    assert main(["bag", "info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "joint sets: 27 in 3 placement(s)" in out and "/calibration/joint_sets" in out


def test_bad_bags_exit_2_with_one_line(tmp_path, joint_sets, capsys):
    assert main(["bag", "info", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    bag = write_joint_sets(tmp_path / "c", joint_sets)
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[:500])
    assert main(["bag", "info", str(bag)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bag" in err


def test_mcap_bag_opens_with_the_independent_mcap_library(tmp_path, joint_sets):
    """Our MCAP bags decode with mcap + mcap-ros2-support (what Foxglove and `ros2 bag` rely on)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    bag = write_joint_sets(tmp_path / "m", joint_sets, storage="mcap")
    path = next(bag.glob("*.mcap"))
    rows, labels = [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, msg in reader.iter_decoded_messages(topics=["/calibration/joint_sets"]):
            assert schema.name == "sensor_msgs/msg/JointState" and channel.message_encoding == "cdr"
            rows.append([msg.position[list(msg.name).index(n)] for n in joint_sets.joint_names])
            labels.append(msg.header.frame_id)
    assert np.array_equal(np.array(rows), joint_sets.q_rad)
    assert tuple(labels) == joint_sets.placements
