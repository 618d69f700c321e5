"""The node graph as a whole: ros2-run resolution, the launch file, the aimer over topics, end to end."""

import ast
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dual_psd_calib.cli.graph import pick_domain_id

ROOT = Path(__file__).resolve().parent.parent
EXECUTABLES = ("psd_driver", "sim_robot", "aimer", "recorder", "calibration_service", "bag_replay")


def _setup_nodes():
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "NODES":
            return tuple(ast.literal_eval(node.value))
    raise AssertionError("setup.py has no NODES")


def test_every_node_has_an_entry_point_and_a_params_file():
    nodes = _setup_nodes()
    assert set(EXECUTABLES) <= set(nodes)
    for n in nodes:
        assert (ROOT / "dual_psd_calib" / "nodes" / f"{n}.py").is_file()
        params = yaml.safe_load((ROOT / "config" / f"{n}.params.yaml").read_text())
        key = next(iter(params))
        assert list(params) == [key] and key in (n, f"/**/{n}") and "ros__parameters" in params[key]


@pytest.mark.parametrize("launch_file", ["calibration_cell.launch.py", "replay.launch.py", "real_cell.launch.py"])
def test_launch_file_names_real_executables_and_files(launch_file):
    src = (ROOT / "launch" / launch_file).read_text()
    tree = ast.parse(src)                                  # syntax
    names = None
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "NODES":
            names = ast.literal_eval(node.value)
    assert names and set(names) <= set(_setup_nodes())
    assert "generate_launch_description" in src
    for n in names:
        assert (ROOT / "config" / f"{n}.params.yaml").is_file()


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    (ws / "src").mkdir()
    (ws / "src" / "dual_psd_calib").symlink_to(ROOT)
    colcon = Path(sys.executable).parent / "colcon"
    env = dict(os.environ, HOME=str(ws))
    p = subprocess.run([str(colcon), "build", "--base-paths", "src", "--build-base", "build",
                        "--install-base", "install"], cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return ws / "install"


def test_colcon_build_and_ros2_run_resolution(colcon_install, tmp_path):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory
    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = str(colcon_install / "dual_psd_calib") + (os.pathsep + old if old else "")
    try:
        prefix = Path(get_package_prefix("dual_psd_calib"))
        share = Path(get_package_share_directory("dual_psd_calib"))
    finally:
        if old is None:
            del os.environ["AMENT_PREFIX_PATH"]
        else:
            os.environ["AMENT_PREFIX_PATH"] = old
    assert prefix == colcon_install / "dual_psd_calib"
    assert (share / "package.xml").is_file() and (share / "config" / "irb120.yaml").is_file()
    assert (share / "launch" / "calibration_cell.launch.py").is_file()
    assert (share / "launch" / "replay.launch.py").is_file()
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, ROS_DOMAIN_ID=str(pick_domain_id()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_LOG_DIR=str(tmp_path / "log"),
               PYTHONPATH=str(site), HOME=str(tmp_path))
    for exe in EXECUTABLES + ("dual-psd-calib",):
        path = prefix / "lib" / "dual_psd_calib" / exe
        assert path.is_file() and os.access(path, os.X_OK), exe
    # Every node starts with --ros-args and shuts down cleanly on SIGINT.
    from dual_psd_calib.core.jointsets import JointSets
    from dual_psd_calib.io.bag import write_joint_sets
    bag = write_joint_sets(tmp_path / "bag", JointSets(q_rad=np.zeros((3, 6)), placements=("p1",) * 3,
                                                       joint_names=tuple(f"joint_{i}" for i in range(1, 7))))
    procs = {}
    try:
        for exe in EXECUTABLES:
            args = ["--ros-args", "-p", f"output_dir:={tmp_path / exe}"] if exe in ("recorder", "calibration_service") \
                else ["--ros-args", "-r", "__node:=" + exe]
            if exe == "bag_replay":
                args = [str(bag), "--rate", "2"] + args
            with open(tmp_path / f"{exe}.log", "w") as log:
                procs[exe] = subprocess.Popen([str(prefix / "lib" / "dual_psd_calib" / exe), *args], env=env,
                                              stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        # Up when it has logged its start line (SIGINT before rclpy.init would be a KeyboardInterrupt).
        deadline = time.monotonic() + 60
        for exe, p in procs.items():
            while "[INFO]" not in (tmp_path / f"{exe}.log").read_text() and p.poll() is None \
                    and time.monotonic() < deadline:
                time.sleep(0.1)
            assert p.poll() is None, f"{exe} exited: {(tmp_path / f'{exe}.log').read_text()[-500:]}"
            assert "[INFO]" in (tmp_path / f"{exe}.log").read_text(), f"{exe} did not start within 60 s"
        time.sleep(1.0)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {}
        for exe, p in procs.items():
            try:
                codes[exe] = p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                codes[exe] = p.wait(5)
    assert codes == {e: 0 for e in EXECUTABLES}, {
        e: (c, (tmp_path / f"{e}.log").read_text()[-800:]) for e, c in codes.items() if c != 0}
    out = subprocess.run([str(prefix / "lib" / "dual_psd_calib" / "dual-psd-calib"), "--version"], env=env,
                         capture_output=True, text=True)
    assert out.returncode == 0 and "dual-psd-calib" in out.stdout


def _spot_listener(ros):
    from geometry_msgs.msg import PointStamped
    got = []
    ros.node.create_subscription(PointStamped, "/psd1/spot", lambda m: got.append((1, m.point.x, m.point.y)), 50)
    ros.node.create_subscription(PointStamped, "/psd2/spot", lambda m: got.append((2, m.point.x, m.point.y)), 50)
    return got


def test_aimer_converges_over_topics_and_refuses_without_spots(ros, cell):
    from rostest import wait_aimer_hears_its_streams
    from std_srvs.srv import Trigger
    ros.procs.start("sim_robot", "-p", "rate_hz:=125.0", "-p", "max_acceleration_rad_s2:=60.0")
    ros.procs.start("psd_driver", "-p", "rate_hz:=125.0")
    ros.procs.start("aimer")
    got = _spot_listener(ros)
    # PSD1's own samples: the two subscriptions are discovered one after the other, PSD2's can come first.
    psd1 = lambda: [(x, y) for k, x, y in got if k == 1 and np.isfinite(x)]      # noqa: E731
    assert ros.spin_until(lambda: len(psd1()) >= 10, 30.0), got[-5:]
    start = np.array(psd1()[-10:]).mean(axis=0)
    assert np.hypot(*start) > 200e-6                       # the operator's start: a few hundred um off
    wait_aimer_hears_its_streams(ros)
    aim = ros.node.create_client(Trigger, "/aimer/aim")
    res = ros.call(aim, Trigger.Request(), 60.0)
    assert res.success, res.message
    iterations = int(res.message.split("aimed in ")[1].split(" ")[0])
    assert iterations <= 10
    got.clear()
    ros.spin_until(lambda: len(got) > 200, 10.0)
    s1 = np.array([[x, y] for k, x, y in got if k == 1]).mean(axis=0)
    s2 = np.array([[x, y] for k, x, y in got if k == 2]).mean(axis=0)
    # The aimer judged <= 2 um on its own averages; our independent average (~100 samples of
    # 2 um noise per coordinate) adds 3 sigma = 0.6 um of measurement uncertainty.
    assert np.max(np.abs(np.r_[s1, s2])) <= 2e-6 + 0.6e-6
    # Without spots (the driver gone), the aimer refuses instead of moving blindly.
    ros.procs.stop(ros.procs.procs[1][1])
    time.sleep(1.0)
    res = ros.call(aim, Trigger.Request(), 30.0)
    assert not res.success and "spots" in res.message


def _log_tails(logs) -> str:
    """The last 15 lines of each of these node logs (those that exist), under their names."""
    return "\n".join(f"--- {log.name}:\n" + "\n".join(log.read_text(errors="replace").splitlines()[-15:])
                     for log in logs if log.exists())


def _demo(cell, workdir, **kw):
    """run_demo; when it fails, the failure says what the nodes logged last (CI keeps no workdir), and
    why it failed both before and after the logs (CI shows the head and the tail of a long output)."""
    from dual_psd_calib.cli.demo import DemoError, run_demo
    try:
        return run_demo(cell, workdir=workdir, **kw)
    except DemoError as exc:
        tails = _log_tails(sorted(workdir.glob("*.log")))
        raise AssertionError(f"{exc}\n{tails}\n=== the demo failed: {exc}") from exc


def _assert_clean_exits(codes: dict, workdir) -> None:
    """Every node exited 0; if not, the failure holds the log tails of those that did not."""
    bad = {name: code for name, code in codes.items() if code != 0}
    if bad:
        tails = _log_tails(Path(workdir) / f"{name}.log" for name in bad)
        raise AssertionError(f"exit codes {codes}\n{tails}\n=== nodes that did not exit 0: {bad}")


def _small_cell(tmp_path, cell):
    """One placement, a 3 x 2 design: the default cell cut down for the end-to-end tests."""
    from dual_psd_calib.sim.simcell import load_cell
    raw = yaml.safe_load(cell.path.read_text())
    raw["placements"] = raw["placements"][:1]
    raw["design"] = {"s_m": [-0.12, 0.0, 0.12], "phi_rad": [-1.5707963267948966, 0.0]}
    raw["robot_model"] = str(cell.path.parent / "irb120.yaml")
    small = tmp_path / "small_cell.yaml"
    small.write_text(yaml.safe_dump(raw))
    return load_cell(small)


def test_end_to_end_small_cell_through_the_serial_driver(tmp_path, cell):
    """demo --psd serial: fake_psd_device writes frames to a pty, psd_driver reads them in mode serial."""
    said = []
    doc = _demo(_small_cell(tmp_path, cell), tmp_path / "run", say=said.append, psd="serial", optimise_design=True)
    assert doc["psd"] == "serial" and doc["result"]["converged"] and doc["result"]["n_joint_sets"] == 6
    # The aimer chose the design from the first aimed pose, said so, and the bag records it.
    assert any("optimised design (A)" in m for m in said), said
    from dual_psd_calib.io.bag import read_custom_data
    campaign = json.loads(read_custom_data(doc["bag"])["dual_psd_calib.campaign"])
    assert campaign["design"]["optimised"] is True and len(campaign["design"]["s_m"]) == 3
    for j, err in doc["errors_deg"].items():
        assert abs(err) < max(0.02, 5 * doc["predicted_std_deg"][j]), (j, err)
    assert set(doc["exit_codes"]) >= {"fake_psd_device", "psd_driver"}
    _assert_clean_exits(doc["exit_codes"], tmp_path / "run")


def test_end_to_end_small_cell(tmp_path, cell):
    """The graph in separate processes calibrates a one-placement cell and recovers its offsets."""
    doc = _demo(_small_cell(tmp_path, cell), tmp_path / "run", say=lambda _m: None)
    assert doc["result"]["converged"] and doc["result"]["n_joint_sets"] == 6
    # sim_robot ran strict (a real driver's check): the aimer's and the jog's streams never tripped it,
    # and no two consecutive set points were more than one period's motion apart.
    assert doc["rejected_commands"] == 0
    assert 0 < doc["largest_command_step_rad"] <= doc["command_step_limit_rad"] * (1 + 1e-6)
    for j, err in doc["errors_deg"].items():
        assert abs(err) < max(0.02, 5 * doc["predicted_std_deg"][j]), (j, err)
    _assert_clean_exits(doc["exit_codes"], tmp_path / "run")
    json.dumps(doc, allow_nan=False)
    live = doc["result"]
    # The demo subscribed to the markers and robot_description: the cell and the calibrated arm
    # (10 joints: 6 revolute, 4 fixed).
    assert doc["markers"]["residuals"] == 2 * 6 and doc["markers"]["fitted_lines"] == 1, doc["markers"]
    assert doc["markers"]["beam_now"] == 2 and doc["robot_description_joints"] == 10

    # The recorder's bag holds the experiment: identify offline gives the live result ...
    from dual_psd_calib.cli.main import main
    from dual_psd_calib.cli.replay import replay_identify
    from dual_psd_calib.io.bag import read_custom_data, summarize
    bag = Path(doc["bag"])
    info = summarize(bag)
    counts = {t.topic: t.count for t in info.topics}
    assert counts["/calibration/joint_sets"] == 6 and counts["/joint_states"] > 1000, counts
    assert counts["/psd1/spot"] > 1000 and counts["/forward_position_controller/commands"] > 10, counts
    custom = read_custom_data(bag)
    assert info.recovered == "" and "design" in custom["dual_psd_calib.cell"]
    campaign = json.loads(custom["dual_psd_calib.campaign"])                 # from the aimer, over /aimer/campaign
    assert campaign["design"]["s_m"] == [-0.12, 0.0, 0.12] and campaign["aimer_parameters"]["spot_samples"] == 5
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["identify", str(bag), "--json"]) == 0
    offline = json.loads(buf.getvalue())
    for j, v in live["offsets_rad"].items():
        assert abs(offline["offsets_rad"][j] - v) <= 1e-12, (j, offline["offsets_rad"][j], v)
    assert offline["std_deg"] == pytest.approx(live["std_deg"], rel=1e-9)

    # ... and so does the live calibration_service, fresh, fed by bag_replay (at 4x).
    rep = replay_identify(bag, rate=4.0, workdir=tmp_path / "replay", say=lambda _m: None)
    assert rep["result"]["n_joint_sets"] == 6
    for j, v in live["offsets_rad"].items():
        assert abs(rep["result"]["offsets_rad"][j] - v) <= 1e-12, (j, rep["result"]["offsets_rad"][j], v)
    _assert_clean_exits(rep["exit_codes"], tmp_path / "replay")


def test_end_to_end_small_dh_error_cell_full_scope(tmp_path, cell):
    """Issue 11: the graph on a robot off its DH table (one placement of the packaged DH-error cell, a
    3 x 3 design): calibration_service with model_scope full recovers the offsets and passes its adequacy
    test; the offsets-only fit of the same joint sets is reported beside it."""
    from dual_psd_calib.sim.simcell import load_cell
    raw = yaml.safe_load((cell.path.parent / "sim_cell_dh_errors.yaml").read_text())
    raw["placements"] = raw["placements"][:1]
    raw["design"] = {"s_m": [-0.12, 0.0, 0.12], "phi_rad": [-1.5707963267948966, 0.0, 1.5707963267948966]}
    raw["robot_model"] = str(cell.path.parent / "irb120.yaml")
    small = tmp_path / "small_dh_cell.yaml"
    small.write_text(yaml.safe_dump(raw))
    doc = _demo(load_cell(small), tmp_path / "run", say=lambda _m: None, model_scope="full")
    r = doc["result"]
    assert r["model_scope"] == "full" and r["converged"] and r["n_joint_sets"] == 9 and r["adequacy"]["passed"]
    for j, err in doc["errors_deg"].items():
        assert abs(err) < 5 * doc["predicted_std_deg"][j], (j, err)
    off = doc["offsets_only"]
    assert off is not None and set(off["errors_deg"]) == set(doc["errors_deg"]) and "passed" in off["adequacy"]
    _assert_clean_exits(doc["exit_codes"], tmp_path / "run")
