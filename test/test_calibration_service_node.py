"""The calibration_service node over real rclpy: latched joint sets in, offsets + result YAML out."""

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from bags import ros_joint_state as joint_set_msg
from cells import simulated
from diagnostic_msgs.msg import DiagnosticArray
from oracles import exact_sets
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from dual_psd_calib.nodes.common import LATCHED

CONFIG = Path(__file__).resolve().parent.parent / "config" / "calibration_service.params.yaml"
NAMES = [f"joint_{i}" for i in range(1, 7)]


class DiagWatch:
    def __init__(self, node):
        self.values = {}
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on, 10)

    def _on(self, msg):
        for st in msg.status:
            if st.name.startswith("calibration_service"):
                self.values = {kv.key: kv.value for kv in st.values}

    def received(self):
        return int(self.values.get("sets received", -1))


def test_identify_from_latched_sets(ros, tmp_path, cell):
    t_start = time.monotonic()
    truth = np.asarray(cell.offsets_rad)
    data = exact_sets(cell, truth, cell.model.laser, placements=1)
    assert len(data) == 9
    # Published BEFORE the service starts: it must get them from the latched history.
    pub = ros.node.create_publisher(JointState, "/calibration/joint_sets", LATCHED)
    base = 1_700_000_000_000_000_000
    for j, (q, label) in enumerate(zip(data.q_rad, data.placements)):
        order = [5, 0, 1, 2, 3, 4] if j % 2 else list(range(6))          # any name order
        pub.publish(joint_set_msg(q[order], label, base + j * 10_000_000, [NAMES[i] for i in order]))
    pub.publish(joint_set_msg(data.q_rad[0], data.placements[0], base))                # a duplicate: ignored
    pub.publish(joint_set_msg([0.1] * 5, "front", base + 1, NAMES[:5]))                 # malformed: rejected
    pub.publish(joint_set_msg([0.1, 0.2, math.nan, 0.1, 0.1, 0.1], "front", base + 2))  # NaN: rejected
    pub.publish(joint_set_msg([0.1] * 6, "", base + 3))                                 # no label: rejected
    ros.spin_until(lambda: False, 0.2)

    out = tmp_path / "results"
    ros.procs.start("calibration_service", "--params-file", str(CONFIG), "-p", f"output_dir:={out}")
    diag = DiagWatch(ros.node)
    assert ros.spin_until(lambda: diag.received() == 9 and int(diag.values.get("rejected", 0)) == 3, 12), \
        (diag.values, ros.procs.log("calibration_service"))
    assert diag.values["duplicates ignored"] == "1"

    client = ros.node.create_client(Trigger, "/calibration/identify")
    r = ros.call(client, Trigger.Request())
    assert r.success, r.message
    assert r.message.startswith("identified 9 joint sets, 1 placement: joint_2 +1.2000 deg (1s "), r.message
    assert "cond " in r.message and "rms " in r.message and "\n" not in r.message

    # Offsets, latched, to a late subscriber: the truth to 1e-9 rad.
    got = []
    ros.node.create_subscription(JointState, "/calibration/offsets", got.append, LATCHED)
    results = []
    ros.node.create_subscription(String, "/calibration/result", results.append, LATCHED)
    assert ros.spin_until(lambda: got and results, 5)
    assert list(got[-1].name) == NAMES[1:]
    assert np.abs(np.array(got[-1].position) - truth[1:]).max() < 1e-9
    doc = json.loads(results[-1].data)
    assert doc["converged"] and doc["n_joint_sets"] == 9 and doc["n_placements"] == 1
    assert abs(doc["offsets_rad"]["joint_4"] - truth[3]) < 1e-9

    # The result YAML, in a new file of its own; a second identify writes another one.
    files = sorted(out.glob("calibration_*[0-9].yaml"))
    assert len(files) == 1 and str(files[0]) in r.message
    y = yaml.safe_load(files[0].read_text())
    assert abs(y["offsets_rad"]["joint_2"] - truth[1]) < 1e-9 and y["n_joint_sets"] == 9
    # ... with the URDF fragment and the correction table beside it.
    urdf = files[0].with_suffix(".urdf")
    corrections = files[0].with_name(files[0].stem + "_corrections.csv")
    assert urdf.read_text().startswith("<?xml") and "joint_6" in urdf.read_text()
    row = next(ln.split(",") for ln in corrections.read_text().splitlines() if ln.startswith("joint_2,"))
    assert abs(float(row[1]) - truth[1]) < 1e-9
    first = files[0].read_text()
    r2 = ros.call(client, Trigger.Request())
    assert r2.success, r2.message
    files = sorted(out.glob("calibration_*[0-9].yaml"))
    assert len(files) == 2 and files[0].read_text() == first

    codes = ros.procs.stop_all()          # SIGINT
    assert codes == {"calibration_service": 0}, ros.procs.log("calibration_service")
    assert time.monotonic() - t_start < 30          # typically 3-8 s; a guard against hangs


def test_too_few_sets_and_malformed_messages(ros, tmp_path, cell):
    t_start = time.monotonic()
    out = tmp_path / "results"
    proc = ros.procs.start("calibration_service", "-p", f"output_dir:={out}")
    client = ros.node.create_client(Trigger, "/calibration/identify")
    r = ros.call(client, Trigger.Request())
    assert not r.success and r.message.startswith("[too_few_sets] ") and "at least 3" in r.message, r.message

    data = exact_sets(cell, np.asarray(cell.offsets_rad), cell.model.laser, placements=1)
    pub = ros.node.create_publisher(JointState, "/calibration/joint_sets", LATCHED)
    diag = DiagWatch(ros.node)
    for j in range(2):
        pub.publish(joint_set_msg(data.q_rad[j], "front", 1000 + j))
    # Garbage of every kind: wrong names, too few positions, NaN, inf, empty label.
    pub.publish(joint_set_msg(data.q_rad[2], "front", 2000, ["a", "b", "c", "d", "e", "f"]))
    bad = joint_set_msg(data.q_rad[2], "front", 2001)
    bad.position = [0.1, 0.2]
    pub.publish(bad)
    pub.publish(joint_set_msg([math.nan] * 6, "front", 2002))
    pub.publish(joint_set_msg([math.inf] * 6, "front", 2003))
    pub.publish(joint_set_msg(data.q_rad[2], "   ", 2004))
    assert ros.spin_until(lambda: diag.received() == 2 and diag.values.get("rejected") == "5", 8), diag.values
    assert proc.poll() is None

    r = ros.call(client, Trigger.Request())
    assert not r.success and "2 joint sets" in r.message and "at least 3" in r.message, r.message
    assert not list(out.glob("*.yaml"))

    # Unusable data (one placement of 2 + one of 1 ...) is refused with the core's reason, not a crash.
    pub.publish(joint_set_msg(data.q_rad[2], "other", 3000))
    assert ros.spin_until(lambda: diag.received() == 3, 5)
    r = ros.call(client, Trigger.Request())
    assert not r.success and r.message.startswith("[bad_data] ") and "placement 'other'" in r.message, r.message

    # clear forgets them.
    clear = ros.node.create_client(Trigger, "/calibration/clear")
    r = ros.call(clear, Trigger.Request())
    assert r.success and "3" in r.message
    r = ros.call(client, Trigger.Request())
    assert not r.success and "0 joint sets" in r.message

    codes = ros.procs.stop_all()
    assert codes == {"calibration_service": 0}, ros.procs.log("calibration_service")
    assert "rejected a joint set" in ros.procs.log("calibration_service")
    assert time.monotonic() - t_start < 30          # typically 3-8 s; a guard against hangs


def test_a_bad_joint_set_is_rejected_and_a_fault_is_left_to_the_common_guard(ros, tmp_path, cell):
    """A message that is no joint set is rejected and counted (diagnostics' "rejected"); a fault that is
    nobody's input (here: the joint-set filter failing) is not called a rejected joint set but reaches
    CalibNode's guard, which counts it as a callback error of the topic."""
    from rclpy.parameter import Parameter

    from dual_psd_calib.nodes.calibration_service import CalibrationService
    from dual_psd_calib.nodes.common import JOINT_SETS, WARN

    node = CalibrationService(context=ros.context, parameter_overrides=[Parameter("output_dir", value=str(tmp_path))])
    try:
        deliver = node.sub.callback                    # what the executor calls: the guarded callback
        q = simulated(cell, 2).joint_sets.q_rad
        deliver(joint_set_msg(q[0], "front", 1000, ["a", "b", "c", "d", "e", "f"]))
        deliver(joint_set_msg(q[0], "front", 1001))
        assert (node.rejected, len(node.rows), node.callback_errors) == (1, 1, {})
        level, message, values = node._diagnose()
        assert level == WARN and values["rejected"] == 1 and "1 malformed" in message

        def broken(*_):
            raise RuntimeError("the filter broke")
        node._filter.check = broken
        deliver(joint_set_msg(q[1], "front", 1002))
        assert (node.rejected, len(node.rows)) == (1, 1)
        assert node.callback_errors == {JOINT_SETS: 1}
        assert "RuntimeError: the filter broke" in node.last_callback_error
    finally:
        node.shutdown()
        node.destroy_node()


@pytest.mark.parametrize("args, what", [(["-p", "method:=nonsense"], "method"),
                                        (["-p", "model_file:=/nonexistent.yaml"], "nonexistent")])
def test_bad_parameters_exit_2(ros, tmp_path, args, what):
    p = ros.procs.start("calibration_service", "-p", f"output_dir:={tmp_path}", *args)
    assert p.wait(15) == 2
    assert what in ros.procs.log("calibration_service")


def test_inadequate_model_is_refused_full_scope_accepted(ros, tmp_path):
    """Issue 11: joint sets of a robot off its DH table. model_scope offsets: success=false with the
    adequacy reason and nothing written; model_scope full: success."""
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell(CONFIG.parent / "sim_cell_dh_errors.yaml")
    data = simulated(cell, 4).joint_sets
    pub = ros.node.create_publisher(JointState, "/calibration/joint_sets", LATCHED)
    base = 1_700_000_000_000_000_000
    for j, (q, label) in enumerate(zip(data.q_rad, data.placements)):
        pub.publish(joint_set_msg(q, label, base + j * 10_000_000))
    client = ros.node.create_client(Trigger, "/calibration/identify")
    for scope, ok in (("offsets", False), ("full", True)):
        out = tmp_path / f"results_{scope}"
        proc = ros.procs.start("calibration_service", "-p", f"output_dir:={out}", "-p", f"model_scope:={scope}")
        diag = DiagWatch(ros.node)
        assert ros.spin_until(lambda: diag.received() == len(data), 15), (diag.values,
                                                                          ros.procs.log("calibration_service"))
        r = ros.call(client, Trigger.Request())
        assert r.success is ok, r.message
        if ok:
            assert len(list(out.glob("calibration_*[0-9].yaml"))) == 1
            assert len(list(out.glob("*_corrections.csv"))) == 1
        else:
            assert "model inadequate" in r.message and "--model-scope full" in r.message, r.message
            assert not list(out.glob("*"))
        assert ros.procs.stop(proc) == 0
