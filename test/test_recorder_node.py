"""The recorder node over real rclpy: refuses while moving / off-centre, records latched + to disk."""

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
from feeds import Feeder, settle
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from dual_psd_calib.io.bag import read_custom_data, read_joint_sets, summarize
from dual_psd_calib.nodes.common import LATCHED

NAMES = [f"joint_{i}" for i in range(1, 7)]
Q0 = np.array([0.05, 0.3, -0.2, 0.4, 0.6, -0.5])
TRANSIENT = ("stale", "not full", "too few joint_states")
CONFIG = Path(__file__).resolve().parent.parent / "config" / "recorder.params.yaml"


def test_recorder(ros, tmp_path):
    t_start = time.monotonic()
    out = tmp_path / "runs"
    # Max ages above the default 0.2 s: a loaded test machine can stall a process that long.
    ros.procs.start("recorder", "--params-file", str(CONFIG), "-p", f"output_dir:={out}",
                    "-p", "spot_max_age_s:=0.6", "-p", "joint_states_max_age_s:=0.6", "-p", "settle_window_s:=0.2")
    feeder = Feeder(ros.node, np.random.default_rng(3))
    clients = {k: ros.node.create_client(Trigger, f"/recorder/{k}") for k in ("record", "clear", "next_placement")}
    for c in clients.values():
        assert c.wait_for_service(timeout_sec=10)

    def record(tries=4):
        # On a loaded machine a node process can stall for a while; a refusal for a
        # timing reason (stale, window not full) is then right, and a retry is what the aimer does.
        for _ in range(tries):
            r = ros.call(clients["record"], Trigger.Request())
            if not any(w in r.message for w in TRANSIENT):
                return r
            settle(ros, 0.3)
        return r

    # Moving: 5 mrad/s on joint 3.
    feeder.velocity[2] = 5e-3
    settle(ros)
    r = record()
    assert not r.success and r.message.startswith("[moving] ") and "joint_3" in r.message, r.message

    # Still, but PSD1 is 20 um off centre.
    feeder.q, feeder.velocity[:] = feeder.truth(), 0.0
    feeder.t0 = time.monotonic()
    feeder.spot1 = np.array([20e-6, 0.0])
    settle(ros)
    r = record()
    assert not r.success and r.message.startswith("[off_centre] ") and "PSD1" in r.message, r.message

    # NaN on PSD2.
    feeder.spot1 = np.zeros(2)
    feeder.spot2 = np.array([np.nan, np.nan])
    settle(ros)
    r = record()
    assert not r.success and r.message.startswith("[spot_invalid] ") and "PSD2 spot invalid (NaN)" in r.message, \
        r.message

    # Still and centred: recorded.
    feeder.spot2 = np.array([0.5e-6, 0.0])
    settle(ros)
    r = record()
    assert r.success, r.message
    assert r.message.startswith("joint set 1 (placement_1, 1 in this placement) recorded; spots "), r.message

    # A late subscriber (transient-local) still gets it.
    got = []
    ros.node.create_subscription(JointState, "/calibration/joint_sets", got.append, LATCHED)
    assert ros.spin_until(lambda: len(got) == 1, 5)
    m = got[0]
    assert list(m.name) == NAMES and m.header.frame_id == "placement_1"
    assert np.abs(np.array(m.position) - feeder.q).max() < 3e-6        # averaged readings, in model order
    stamp_ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
    assert stamp_ns > 0

    # ... and it is in the bag on disk (the recorder is still running), with the very same numbers.
    logs = sorted(out.glob("calib_*"))
    assert len(logs) == 1
    data = read_joint_sets(logs[0])
    assert len(data) == 1 and data.placements == ("placement_1",)
    assert np.array_equal(data.q_rad[0], np.array(m.position)) and data.stamps_ns == (stamp_ns,)

    # Second set in the same placement, then a new placement.
    r = record()
    assert r.success and "joint set 2 (placement_1, 2 in this placement)" in r.message, r.message
    r = ros.call(clients["next_placement"], Trigger.Request())
    assert r.success and "placement_2" in r.message
    r = record()
    assert r.success and "joint set 3 (placement_2, 1 in this placement)" in r.message, r.message
    assert ros.spin_until(lambda: len(got) == 3, 5)
    assert got[2].header.frame_id == "placement_2"
    assert len(read_joint_sets(logs[0])) == 3

    # Joint names that don't match (once the last of ours is stale).
    feeder.names = ["a1", "a2", "a3", "a4", "a5", "a6"]
    settle(ros, 0.9)
    r = record(tries=1)
    assert not r.success and "joint names" in r.message, r.message
    feeder.names = list(NAMES)
    settle(ros)

    # Spots stop: stale.
    feeder.spots_on = False
    settle(ros, 0.9)
    r = record(tries=1)
    assert not r.success and r.message.startswith("[stale] "), r.message
    feeder.spots_on = True

    # Streams that queued on their way (a recorder that stalled behind them): arriving now, stamped 3 s ago.
    # They are 3 s old, not fresh: stale, where taking them at their arrival judged the arm of 3 s ago.
    from diagnostic_msgs.msg import DiagnosticArray
    lag = []
    ros.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: lag.extend(
        v.value for st in m.status if st.name == "recorder: recording" for v in st.values
        if v.key == "stream lag [s] (joint_states/psd1/psd2)"), 10)
    feeder.stamp_lag_s = 3.0
    settle(ros, 0.5)
    r = record(tries=1)
    assert not r.success and r.message.startswith("[stale] "), r.message
    assert re.search(r"joint_states stale \(3\.\d s old\); spots stale \(3\.\d s old\)", r.message), r.message
    # /diagnostics show how far behind: each stream's arrival - stamp (the recorder warns: stale).
    assert ros.spin_until(lambda: lag and re.fullmatch(r"(3\.\d{3}/){2}3\.\d{3}", lag[-1]), 5.0), lag[-3:]
    feeder.stamp_lag_s = 0.0

    # clear: says how many, keeps the log; the next set starts from 1 in a new run directory.
    r = ros.call(clients["clear"], Trigger.Request())
    assert r.success and "cleared 3 joint sets" in r.message and f"bag kept: {logs[0]}" in r.message, r.message
    assert len(read_joint_sets(logs[0])) == 3
    # The closed bag has the raw streams too, and the experiment's metadata.
    info = summarize(logs[0])
    counts = {t.topic: t.count for t in info.topics}
    assert counts["/joint_states"] > 100 and counts["/psd1/spot"] > 100 and counts["/psd2/spot"] > 100, counts
    custom = read_custom_data(logs[0])
    assert custom["dual_psd_calib.version"] and "joint_2" in custom["dual_psd_calib.robot_model"]
    settle(ros)
    r = record()
    assert r.success and r.message.startswith("joint set 1 (placement_2, 1 in this placement)"), r.message
    bags = sorted(out.glob("calib_*"))
    assert len(bags) == 2 and bags[0] == logs[0], bags
    # A subscriber that joins now gets only the set recorded after the clear.
    late = []
    ros.node.create_subscription(JointState, "/calibration/joint_sets", late.append, LATCHED)
    assert ros.spin_until(lambda: len(late) >= 1, 5)
    settle(ros, 0.3)
    assert len(late) == 1

    codes = ros.procs.stop_all()
    assert codes == {"recorder": 0}, ros.procs.log("recorder")
    assert time.monotonic() - t_start < 30          # typically 3-8 s; a guard against hangs


def test_bad_parameter_exits_2(ros, tmp_path):
    p = ros.procs.start("recorder", "-p", f"output_dir:={tmp_path}", "-p", "joint_names:=[a, b]")
    assert p.wait(15) == 2
    assert "joint_names" in ros.procs.log("recorder")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_joint_sets_survive_sigkill_of_the_recorder(ros, tmp_path, cell, storage):
    """Kill -9 mid-campaign: every joint set the recorder said it recorded is in the bag, and identify works."""
    import json
    import signal
    import subprocess
    import sys
    out = tmp_path / "bags"
    rec = ros.procs.start("recorder", "-p", f"output_dir:={out}", "-p", f"storage:={storage}",
                          "-p", "spot_max_age_s:=0.6", "-p", "joint_states_max_age_s:=0.6",
                          "-p", "settle_window_s:=0.15")
    feeder = Feeder(ros.node, np.random.default_rng(5))
    feeder.noise = 0.0
    client = ros.node.create_client(Trigger, "/recorder/record")
    assert client.wait_for_service(timeout_sec=10)
    # The exact aimed poses of two placements (true readings; the feeder's spots are centred).
    poses = [(pl.label, q) for pl in cell.placements[:2] for q in cell.designed_poses(pl).q_rad[:4]]
    recorded = []
    nxt = ros.node.create_client(Trigger, "/recorder/next_placement")
    label = poses[0][0]
    for pl_label, q in poses:
        if pl_label != label:
            assert ros.call(nxt, Trigger.Request()).success
            label = pl_label
        feeder.q, feeder.t0 = q.copy(), time.monotonic()
        for _ in range(6):
            settle(ros, 0.3)
            r = ros.call(client, Trigger.Request())
            if r.success:
                recorded.append(q)
                break
        assert r.success, r.message
    settle(ros, 1.5)                                       # raw streams keep coming after the last set
    killed_ns = time.time_ns()
    os.kill(rec.pid, signal.SIGKILL)
    rec.wait(10)
    assert rec.returncode == -signal.SIGKILL

    bags = list(out.glob("calib_*"))
    assert len(bags) == 1
    data = read_joint_sets(bags[0])
    assert len(data) == len(recorded) == 8
    assert np.abs(data.q_rad - np.array(recorded)).max() < 1e-12            # noise-free feeder: exact readings
    assert data.placements == ("placement_1",) * 4 + ("placement_2",) * 4
    info = summarize(bags[0])
    counts = {t.topic: t.count for t in info.topics}
    assert counts["/joint_states"] > 100 and counts["/psd1/spot"] > 100, counts
    # The raw streams lose at most their last second (flush_period_s 0.5 s by default).
    from dual_psd_calib.io.bagfile import open_bag
    with open_bag(bags[0]) as b:
        last = max(t for _, t, _ in b.messages(["/joint_states"]))
    assert killed_ns - last < 1_000_000_000, (killed_ns - last) / 1e9
    p = subprocess.run([sys.executable, "-m", "dual_psd_calib.cli.main", "identify", str(bags[0]), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    if storage == "mcap":       # an MCAP file without its summary: read up to the kill, and said so
        assert "not closed" in " ".join(res["warnings"]) and "note:" in p.stderr
    assert res["converged"] and res["n_joint_sets"] == 8 and res["n_placements"] == 2
    for i in range(1, 6):
        assert abs(res["offsets_rad"][f"joint_{i + 1}"] - cell.offsets_rad[i]) < 1e-6, res["offsets_deg"]
