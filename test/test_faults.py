"""Issue 13: faults and bad input found by an adversarial run. One test (or more) per finding, named itemNN."""

import contextlib
import os
import time
from pathlib import Path

import numpy as np
import pytest
from cells import simulated

from dual_psd_calib.errors import InputError

# -- 1. fake-device --link never replaces or deletes what it did not create ------------------------------

def test_item01_fake_device_link_refuses_an_existing_file_and_never_deletes_it(tmp_path):
    from dual_psd_calib.device.fake import PtyDevice
    link = tmp_path / "port"
    link.write_text("precious")
    (tmp_path / "port.new").write_text("also precious")
    with pytest.raises(InputError, match="exists"):
        PtyDevice(link)
    assert link.read_text() == "precious" and (tmp_path / "port.new").read_text() == "also precious"
    # a link it made is its own: replug moves it, close removes it; a file put in its place survives close
    other = tmp_path / "port2"
    dev = PtyDevice(other)
    assert other.is_symlink() and os.readlink(other) == dev.slave_path
    dev.replug()
    assert os.readlink(other) == dev.slave_path
    other.unlink()
    other.write_text("someone else's")
    dev.close()
    assert other.read_text() == "someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["port", "port.new", "port2"]


def test_item01_fake_device_link_replaces_a_stale_pty_link(tmp_path):
    from dual_psd_calib.device.fake import PtyDevice
    link = tmp_path / "port"
    link.symlink_to("/dev/pts/999999")               # left by a device that was killed
    dev = PtyDevice(link)
    try:
        assert os.readlink(link) == dev.slave_path
    finally:
        dev.close()
    assert not link.exists() and not link.is_symlink()


# -- 2. report --output never deletes a .DIR.partial it did not create ------------------------------------

def test_item02_report_leaves_an_existing_partial_directory_alone(tmp_path, cell):
    from dual_psd_calib.io.bag import write_joint_sets
    from dual_psd_calib.report.html import build_report
    bag = write_joint_sets(tmp_path / "bag", simulated(cell, 2).joint_sets)
    partial = tmp_path / ".out.partial"
    partial.mkdir()
    (partial / "keep.txt").write_text("mine")
    (tmp_path / ".out2.partial").symlink_to(partial)
    index = build_report(bag, tmp_path / "out", cell.model, folds=2)
    assert index.is_file() and (partial / "keep.txt").read_text() == "mine"
    index2 = build_report(bag, tmp_path / "out2", cell.model, folds=2)
    assert index2.is_file() and (tmp_path / ".out2.partial").is_symlink()
    # nothing else left beside the reports
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.partial", ".out2.partial", "bag", "out", "out2"]


# -- 3. write_new never deletes a temporary it did not create ---------------------------------------------

def test_item03_write_new_keeps_a_foreign_temporary_and_writes(tmp_path):
    from dual_psd_calib.io.results import write_new
    squat = tmp_path / f".result.yaml.tmp{os.getpid()}"
    squat.write_text("not mine")
    p = write_new(tmp_path / "result.yaml", "new text\n")
    assert p.read_text() == "new text\n" and squat.read_text() == "not mine"
    assert sorted(x.name for x in tmp_path.iterdir()) == [squat.name, "result.yaml"]
    with pytest.raises(InputError, match="exists already"):
        write_new(tmp_path / "result.yaml", "other\n")
    assert p.read_text() == "new text\n" and squat.read_text() == "not mine"
    assert len(list(tmp_path.iterdir())) == 2


# -- 4, 7, 8. one rule for unusable and duplicated joint sets: skipped with a warning, live and offline ---

def _raw_bag(path, cell, rows, *, storage="sqlite3"):
    """A bag of the given (label, stamp_ns, q) rows, written with rosbags directly (no checks)."""
    from bags import write_joint_set_rows
    return write_joint_set_rows(path, rows, cell.model.joint_names, storage=storage)


@pytest.fixture(scope="module")
def campaign_rows(cell):
    js = simulated(cell, 2).joint_sets
    return [(label, 1_700_000_000_000_000_000 + 1_000_000_000 * j, q)
            for j, (label, q) in enumerate(zip(js.placements, js.q_rad))]


def _cli(*args):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "dual_psd_calib.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_item04_07_bad_sets_in_a_bag_are_skipped_with_a_warning_not_the_whole_bag(tmp_path, cell, campaign_rows):
    import json
    rows = [list(r) for r in campaign_rows]
    rows[3][2] = np.where(np.arange(6) == 2, np.inf, rows[3][2])        # the overflowed mean of 1e308 readings
    rows[7][2] = np.where(np.arange(6) == 1, 50.0, rows[7][2])          # finite, but no joint position
    rows[11][2] = rows[11][2] + 1000.0                                  # item 7: every reading +1000 rad
    bag = _raw_bag(tmp_path / "bag", cell, rows)
    good = _raw_bag(tmp_path / "good", cell, [r for i, r in enumerate(campaign_rows) if i not in (3, 7, 11)])
    p = _cli("identify", bag, "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["n_joint_sets"] == len(rows) - 3
    text = " ".join(res["warnings"])
    for k, frag in ((4, "joint_3 reading inf is not finite"), (8, "joint_2 reading 50 rad is outside the joint limits"),
                    (12, "outside the joint limits")):
        assert f"joint set {k} of {len(rows)}" in text and frag in text, text
    assert p.stderr.count("warning:") == 3
    # the same offsets as the bag without those sets
    ref = json.loads(_cli("identify", good, "--json").stdout)
    assert res["offsets_rad"] == pytest.approx(ref["offsets_rad"], abs=1e-12)
    info = _cli("bag", "info", bag)
    assert info.returncode == 0, info.stderr
    assert f"joint sets: {len(rows) - 3} in" in info.stdout and info.stdout.count("warning: joint set") == 3


def test_item04_bad_sets_that_leave_too_few_exit_3(tmp_path, cell, campaign_rows):
    rows = [[label, stamp, np.asarray(q) + (1000.0 if i >= 2 else 0.0)]
            for i, (label, stamp, q) in enumerate(campaign_rows[:6])]
    bag = _raw_bag(tmp_path / "bag", cell, rows)
    for cmd in (("identify", bag), ("validate", bag), ("report", bag, "--output", tmp_path / "rep")):
        p = _cli(*cmd)
        assert p.returncode == 3, (cmd, p.stdout, p.stderr)
        assert "skipped" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "rep").exists()


def test_item08_duplicated_joint_sets_are_counted_once_and_reported(tmp_path, cell, campaign_rows):
    import json

    from dual_psd_calib.io.bag import read_joint_sets
    bag = _raw_bag(tmp_path / "bag", cell, list(campaign_rows) + list(campaign_rows))
    once = _raw_bag(tmp_path / "once", cell, list(campaign_rows))
    p = _cli("identify", bag, "--json")
    assert p.returncode == 0, p.stderr
    res, ref = json.loads(p.stdout), json.loads(_cli("identify", once, "--json").stdout)
    n = len(campaign_rows)
    assert res["n_joint_sets"] == n and sum("duplicate" in w for w in res["warnings"]) == n
    assert res["std_deg"] == pytest.approx(ref["std_deg"], rel=1e-9)     # not sqrt(2) too small
    assert len(read_joint_sets(bag)) == n
    # The same stamp and label but other readings is not a duplicate: both are used.
    label, stamp, q = campaign_rows[0]
    twin = _raw_bag(tmp_path / "twin", cell, list(campaign_rows) + [(label, stamp, np.asarray(q) + 1e-4)])
    assert len(read_joint_sets(twin)) == n + 1
    assert res["offsets_rad"] == pytest.approx(ref["offsets_rad"], abs=1e-12)


def test_item08_replay_of_a_bag_with_duplicates_identifies_each_set_once(tmp_path, cell, campaign_rows):
    import json

    from dual_psd_calib.cli.replay import replay_identify
    from dual_psd_calib.core.jointsets import JointSets
    from dual_psd_calib.io.bag import write_joint_sets
    rows = list(campaign_rows[:8])
    # rows twice, on a latched topic (write_joint_sets offers transient-local): 16 messages, 8 joint sets
    js = JointSets(np.array([q for _, _, q in rows * 2]), tuple(r[0] for r in rows * 2),
                   joint_names=cell.model.joint_names, stamps_ns=tuple(r[1] for r in rows * 2))
    bag = write_joint_sets(tmp_path / "bag", js)
    ref = json.loads(_cli("identify", bag, "--json").stdout)
    rep = replay_identify(bag, rate=20.0, workdir=tmp_path / "replay", say=lambda _m: None, timeout_s=90)
    assert rep["result"]["n_joint_sets"] == 8 == ref["n_joint_sets"]
    assert rep["result"]["offsets_rad"] == pytest.approx(ref["offsets_rad"], abs=1e-12)


def _record_when_ready(ros, rec, settle):
    """/recorder/record, asked again (up to 5 times) while it refuses only because its data are late or its
    settle window is not full yet (the codes, not the prose)."""
    from std_srvs.srv import Trigger

    from dual_psd_calib.core.refusals import Refusal, code_of
    for _ in range(5):
        settle(ros, 0.35)
        r = ros.call(rec, Trigger.Request())
        if code_of(r.message) not in (Refusal.STALE, Refusal.WINDOW):
            return r
    return r


def test_item04_recorder_refuses_readings_outside_the_limits_or_overflowing(ros, tmp_path):
    from feeds import Feeder, settle
    from std_srvs.srv import Trigger

    from dual_psd_calib.io.bag import read_joint_sets
    out = tmp_path / "runs"
    ros.procs.start("recorder", "-p", f"output_dir:={out}", "-p", "spot_max_age_s:=0.6",
                    "-p", "joint_states_max_age_s:=0.6", "-p", "settle_window_s:=0.2")
    feeder = Feeder(ros.node, np.random.default_rng(3))
    feeder.noise = 0.0
    rec = ros.node.create_client(Trigger, "/recorder/record")
    assert rec.wait_for_service(timeout_sec=10)

    def record(q):
        feeder.q = np.asarray(q, dtype=float)
        return _record_when_ready(ros, rec, settle)
    q0 = feeder.q.copy()
    r = record(np.where(np.arange(6) == 2, 1e308, q0))
    assert not r.success and "joint_3" in r.message and "not finite" in r.message, r.message
    r = record(np.where(np.arange(6) == 1, 50.0, q0))
    assert not r.success and "joint_2 reading 50 rad is outside the joint limits" in r.message, r.message
    r = record(q0)
    assert r.success, r.message
    ros.procs.stop_all()
    (bag,) = list(out.glob("calib_*"))
    data = read_joint_sets(bag)
    assert len(data) == 1 and np.abs(data.q_rad[0] - q0).max() < 1e-9


# -- 5. a set refused on a full disk never reaches the bag later --------------------------------------------

@pytest.fixture
def small_fs(tmp_path):
    """A 4 MiB tmpfs (root only; skipped elsewhere), and a function that fills it up / frees it."""
    import subprocess
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    filler = mnt / "filler"

    def fill(full: bool):
        if not full:
            filler.unlink(missing_ok=True)
            return
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        try:
            for size in (65536, 4096, 512, 1):
                while True:
                    try:
                        os.write(fd, b"\0" * size)
                    except OSError:
                        break
        finally:
            os.close(fd)
    try:
        yield mnt, fill
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_item05_live_bag_set_refused_on_a_full_disk_is_not_in_the_bag(small_fs, storage):
    from bags import joint_state

    from dual_psd_calib.errors import BagError
    from dual_psd_calib.io.bag import JOINT_STATE_TYPE, read_joint_sets, typestore
    from dual_psd_calib.io.live_bag import LiveBag
    mnt, fill = small_fs
    ts = typestore()

    def cdr(k):
        return bytes(ts.serialize_cdr(joint_state([f"joint_{i}" for i in range(1, 7)], np.full(6, 0.01 * k),
                                                  stamp_ns=1_000 + k), JOINT_STATE_TYPE))
    acknowledged, bags = [], []
    bag = LiveBag(mnt, storage=storage)
    bags.append(bag.path)
    bag.add_topic("/calibration/joint_sets", JOINT_STATE_TYPE, latched=True)
    for k in range(1, 9):
        if k == 3:
            fill(True)
        if k == 6:
            fill(False)
        try:
            if bag is None:
                bag = LiveBag(mnt, storage=storage, prefix=f"calib{k}")
                bags.append(bag.path)
                bag.add_topic("/calibration/joint_sets", JOINT_STATE_TYPE, latched=True)
            bag.write("/calibration/joint_sets", 1_000 + k, cdr(k))
            bag.commit()
            acknowledged.append(k)
        except BagError:
            if bag is not None and getattr(bag, "broken", False):
                bag.abort()
                bag = None
    bag.close()
    assert 1 in acknowledged and 8 in acknowledged and 3 not in acknowledged, acknowledged
    found = []
    for path in bags:
        try:
            found += [round(q[0] / 0.01) for q in read_joint_sets(path).q_rad]
        except BagError:
            pass
    assert sorted(found) == acknowledged


# -- 6. a damaged bag is an error, not a quiet wrong answer ---------------------------------------------

def test_item06_a_db3_cut_short_is_an_error(tmp_path, cell, campaign_rows):
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows)
    (db,) = bag.glob("*.db3")
    db.write_bytes(db.read_bytes()[:-17])
    p = _cli("identify", bag)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "cut short" in p.stderr and p.stderr.count("\n") == 1, p.stderr


@pytest.mark.parametrize("writer", ["live", "offline"])
def test_item06_a_flipped_byte_in_an_mcap_chunk_is_an_error(tmp_path, cell, campaign_rows, writer):
    import struct

    from dual_psd_calib.core.jointsets import JointSets
    from dual_psd_calib.errors import BagError
    from dual_psd_calib.io.bag import JOINT_STATE_TYPE, read_joint_sets, typestore, write_joint_sets
    from dual_psd_calib.io.live_bag import LiveBag
    js = JointSets(np.array([q for _, _, q in campaign_rows]), tuple(r[0] for r in campaign_rows),
                   joint_names=cell.model.joint_names, stamps_ns=tuple(r[1] for r in campaign_rows))
    if writer == "offline":
        bag = write_joint_sets(tmp_path / "bag", js, storage="mcap")
    else:                                                  # the recorder's bags: committed set by set
        from bags import joint_state
        live = LiveBag(tmp_path, storage="mcap")
        live.add_topic("/calibration/joint_sets", JOINT_STATE_TYPE, latched=True)
        ts = typestore()
        for label, stamp, q in campaign_rows:
            live.write("/calibration/joint_sets", stamp, bytes(ts.serialize_cdr(
                joint_state(cell.model.joint_names, q, frame_id=label, stamp_ns=stamp), JOINT_STATE_TYPE)))
            live.commit()
        live.close()
        bag = live.path
    assert len(read_joint_sets(bag)) == len(campaign_rows)
    (f,) = bag.glob("*.mcap")
    raw = bytearray(f.read_bytes())
    at = raw.find(struct.pack("<d", campaign_rows[5][2][3]))
    assert at > 0
    raw[at + 7] ^= 0x01                                    # joint_4 of set 6, sign bit-ish: a plausible reading
    f.write_bytes(bytes(raw))
    with pytest.raises(BagError, match="fails its CRC check"):
        read_joint_sets(bag)


# -- 10. report exits as identify / validate do for the same result ---------------------------------------

def test_item10_report_exit_codes_match_identify_and_validate(tmp_path, cell, campaign_rows):
    from dual_psd_calib.core import paper
    from dual_psd_calib.io.bag import write_joint_sets
    js = paper.readings(paper.exact_table2_true_angles(cell.model)[[0, 3, 6]])
    bag = write_joint_sets(tmp_path / "t3", js)
    ident = _cli("identify", bag, "--estimate-mount")
    rep = _cli("report", bag, "--output", tmp_path / "rep", "--estimate-mount")
    assert ident.returncode == 3 and rep.returncode == 3, (ident.returncode, rep.returncode, rep.stderr)
    assert (tmp_path / "rep" / "index.html").is_file()          # the report says why it is not usable
    good = _raw_bag(tmp_path / "good", cell, campaign_rows)
    val = _cli("validate", good, "--folds", "0")
    rep0 = _cli("report", good, "--output", tmp_path / "rep0", "--folds", "0")
    assert val.returncode == 2 and rep0.returncode == 2, (val.returncode, rep0.returncode, rep0.stdout)
    assert rep0.stderr.count("\n") == 1 and "folds" in rep0.stderr and not (tmp_path / "rep0").exists()


# -- 14. bad input is exit 2 (or 3 for a fit that cannot be made), one line, never "internal error" -----

def test_item14_identical_joint_sets_exit_3_for_identify_validate_and_report(tmp_path, cell, campaign_rows):
    label, stamp, q = campaign_rows[0]
    rows = [(label, stamp + k, q) for k in range(6)]                 # distinct stamps: not duplicates
    bag = _raw_bag(tmp_path / "same", cell, rows)
    for cmd in (("identify", bag), ("validate", bag, "--folds", "2"), ("report", bag, "--output", tmp_path / "r")):
        p = _cli(*cmd)
        assert p.returncode == 3, (cmd, p.returncode, p.stderr)
        assert "internal error" not in p.stderr and "Traceback" not in p.stderr, p.stderr


# -- 11. a spot outside the PSD's active area is no spot ------------------------------------------------

def test_item11_spot_outside_the_active_area_is_nan_and_counted(ros, tmp_path):
    import math

    from feeds import SerialDriver

    from dual_psd_calib.device.fake import sample_line
    from dual_psd_calib.device.protocol import checksum, parse_line
    from dual_psd_calib.device.spots import DeviceConfig, frame_spots

    def line(body):                                    # positions in um, written as a device might
        return b"$" + body + b"*%02X\r\n" % checksum(body)
    absurd = line(b"PSD2,1,1e308,0,1000,0,1e12,1000")             # 1e302 m and 1e6 m
    drops = {}
    s1, s2 = frame_spots(parse_line(line(b"PSD2,1,1e308,0,1000,1000,-1000,1000")), DeviceConfig(), drops)
    assert math.isnan(s1[0]) and math.isnan(s1[1]) and s2 == pytest.approx((1e-3, -1e-3)) and drops == {"off_area": 1}
    drv = SerialDriver(ros, tmp_path)
    drv.wait_open()
    drv.dev.write(sample_line("psd2", 0, (1e-3, 2e-3), (0.0, 0.0)))
    drv.dev.write(absurd)                                                     # valid checksum, absurd spots
    drv.dev.write(sample_line("psd2", 2, (5.001e-3, 0.0), (0.0, -4.999e-3)))  # just off / just on a 5 mm half side
    assert ros.spin_until(lambda: len(drv.s1) >= 3 and len(drv.s2) >= 3, 10), (len(drv.s1), len(drv.s2))
    assert all(math.isnan(v) for v in drv.s1[1][1:] + drv.s2[1][1:] + drv.s1[2][1:])
    assert drv.s2[2][2] == pytest.approx(-4.999e-3) and drv.s1[0][1] == pytest.approx(1e-3)
    assert ros.spin_until(lambda: drv.diag.get("dropped_off_area") == "3", 5), drv.diag
    assert ros.procs.stop_all() == {"psd_driver": 0}


# -- 12. SIGTERM / SIGHUP to demo or replay stop the graph as Ctrl-C does -----------------------------------

def _children(pid):
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _alive(pid):
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("command, sig", [("replay", "SIGTERM"), ("replay", "SIGHUP"), ("demo", "SIGTERM"),
                                          ("demo", "SIGINT")])
def test_item12_sigterm_or_sighup_to_replay_or_demo_stops_its_nodes(tmp_path, cell, campaign_rows, command, sig):
    import signal
    import subprocess
    import sys
    import time
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows)
    # TMPDIR: the work directory the command makes (and keeps, with its logs and bags) is the test's.
    env = dict(os.environ, ROS_LOG_DIR=str(tmp_path / "log"), TMPDIR=str(tmp_path))
    args = ["replay", str(bag), "--rate", "0.05"] if command == "replay" else ["demo"]
    n_nodes = 2 if command == "replay" else 5
    p = subprocess.Popen([sys.executable, "-m", "dual_psd_calib.cli.main", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    nodes = []
    try:
        end = time.monotonic() + 60
        while len(_children(p.pid)) < n_nodes and time.monotonic() < end and p.poll() is None:
            time.sleep(0.2)
        nodes = _children(p.pid)
        assert len(nodes) == n_nodes, (nodes, p.poll())
        time.sleep(2.0)                              # the client is up and waiting for joint sets
        p.send_signal(getattr(signal, sig))
        out, err = p.communicate(timeout=30)
        end = time.monotonic() + 10
        while any(_alive(n) for n in nodes) and time.monotonic() < end:
            time.sleep(0.1)
        assert not any(_alive(n) for n in nodes), [n for n in nodes if _alive(n)]
        assert p.returncode == 128 + getattr(signal, sig), (p.returncode, err)
        assert ("interrupted" if sig == "SIGINT" else "terminated") in err and "Traceback" not in err, err
        assert len(list(tmp_path.glob("dual_psd_calib_*"))) == 1
    finally:
        if p.poll() is None:
            p.kill()
        for n in nodes:                              # what leaked (a node is its own process group)
            if _alive(n):
                os.killpg(n, signal.SIGKILL)


@pytest.mark.parametrize("sig, said", [("SIGTERM", "terminated"), ("SIGINT", "interrupted")])
def test_item12_a_signal_that_rclpy_turns_into_a_runtimeerror_still_stops(tmp_path, sig, said):
    """A SIGTERM (or Ctrl-C) while rclpy takes a message lands in the message's Python __init__, and pybind11
    turns the Terminated raised there into RuntimeError "Unable to convert call argument '0'" (once, to demo
    in CI: exit 1, "internal error"). The CLI's edge knows the signal came: it is the stop, 128 + signal."""
    import signal
    import subprocess
    import sys
    import textwrap

    from dual_psd_calib.cli.graph import pick_domain_id
    script = tmp_path / "taken.py"
    script.write_text(textwrap.dedent("""
        import sys, time
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String
        from dual_psd_calib.cli.graph import stop_on_termination, take_ctrl_c_too
        from dual_psd_calib.cli.main import run_command

        def take():
            stop_on_termination()                            # as Graph.create does, in the command
            ctx = rclpy.context.Context()
            rclpy.init(context=ctx, domain_id=int(sys.argv[1]))
            ex = None
            try:
                node = rclpy.create_node("taker", context=ctx)
                got = []
                node.create_subscription(String, "t", got.append, 10)
                node.create_publisher(String, "t", 10).publish(String(data="x"))
                ex = SingleThreadedExecutor(context=ctx)
                ex.add_node(node)
                init = String.__init__
                def slow_init(self, **kw):                   # rclpy's take builds the message here
                    print("taking", flush=True)
                    time.sleep(5.0)                          # the SIGTERM comes here
                    init(self, **kw)
                String.__init__ = slow_init
                end = time.monotonic() + 10
                while not got and time.monotonic() < end:
                    ex.spin_once(timeout_sec=0.1)
                print("taken" if got else "nothing came", flush=True)
                return 0
            finally:
                if ex is not None:                           # a failure before it must not hide behind a NameError
                    ex.shutdown()
                rclpy.try_shutdown(context=ctx)

        take_ctrl_c_too()                                    # as main() does for a program
        sys.exit(run_command("demo", take))
    """))
    env = dict(os.environ, ROS_LOG_DIR=str(tmp_path / "log"), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    p = subprocess.Popen([sys.executable, str(script), str(pick_domain_id())], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout.readline().strip() == "taking"
        p.send_signal(getattr(signal, sig))
        out, err = p.communicate(timeout=30)
        assert p.returncode == 128 + getattr(signal, sig), (out, err)
        assert err.strip() == f"dual-psd-calib demo: {said}", err
        assert out == "", out
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_a_node_whose_shutdown_hangs_says_where_before_the_graph_kills_it(tmp_path):
    """common.run arms watch_shutdown when its spin ends: a process still up after it (a thread stuck, also in
    the interpreter's finalisation) writes each thread's stack to stderr, its log; a quick exit writes nothing."""
    import subprocess
    import sys
    import textwrap
    script = tmp_path / "stuck.py"
    script.write_text(textwrap.dedent("""
        import sys, threading, time
        from dual_psd_calib.nodes.common import watch_shutdown
        def stuck_in_publish():
            time.sleep(float(sys.argv[1]))      # a thread the interpreter waits for at exit
        threading.Thread(target=stuck_in_publish).start()
        watch_shutdown(0.5)
    """))
    hung = subprocess.run([sys.executable, str(script), "2.0"], capture_output=True, text=True, timeout=30)
    assert hung.returncode == 0 and "Timeout (0:00:00.500000)!" in hung.stderr, hung.stderr
    assert "in stuck_in_publish" in hung.stderr, hung.stderr
    quick = subprocess.run([sys.executable, str(script), "0.1"], capture_output=True, text=True, timeout=30)
    assert quick.returncode == 0 and quick.stderr == "", quick.stderr


_BUSY_NODE = """
import os, signal, sys, time
from rclpy.node import Node
from dual_psd_calib.nodes.common import run

class Busy(Node):
    def __init__(self):
        super().__init__("busy_" + str(os.getpid()))
        if sys.argv[1] == "signal_while_built":
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)                           # rclpy's handler takes the context down meanwhile
        self.create_timer(0.02, self.work)            # (here on a context that is down)
        print("spinning", flush=True)

    def work(self):
        t = time.monotonic()
        while time.monotonic() - t < 0.018:           # the main thread is in a callback 90 % of the time
            pass

sys.exit(run(Busy, [], events=sys.argv[2] == "events"))
"""


@contextlib.contextmanager
def _as_from_a_terminal(argv, env):
    """A child process with SIGINT at its default, as a terminal or a graph starts it (a background job
    of a shell would start with it ignored); output in p.stdout; killed and reaped if still running."""
    import signal
    import subprocess
    p = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.parametrize("when, executor", [("signal_while_spinning", "events"), ("signal_while_spinning", "single"),
                                            ("signal_while_built", "single")])
def test_sigint_stops_a_node_without_a_word(tmp_path, when, executor):
    """SIGINT (as a graph or a terminal sends it) to a node whose main thread is busy in a callback, or still
    building the node: exit 0 and nothing in its log. Python's default handler, which rclpy's chains to,
    raised KeyboardInterrupt inside the callback: the EventsExecutor logged it as FATAL with a traceback
    (the recorder, at a graph's stop); a node still being built said 'fatal: ... context is invalid', exit 2."""
    import signal
    import sys
    script = tmp_path / "busy.py"
    script.write_text(_BUSY_NODE)
    from dual_psd_calib.cli.graph import private_ros_env
    (tmp_path / "log").mkdir()
    env = private_ros_env(tmp_path / "log")
    with _as_from_a_terminal([sys.executable, str(script), when, executor], env) as p:
        if when == "signal_while_spinning":
            assert p.stdout.readline().strip() == "spinning"
            time.sleep(1.0)
            p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
    assert "Traceback" not in out and "FATAL" not in out and "Interrupt" not in out and "fatal" not in out, out


_STUCK_NODE = """
import os, signal, sys, time
from rclpy.node import Node
from dual_psd_calib.nodes import common
from dual_psd_calib.nodes.common import run

common.SHUTDOWN_REPORT_S = 0.5

class Stuck(Node):
    def __init__(self):
        super().__init__("stuck_" + str(os.getpid()))
        self.create_timer(0.05, self.never_returns)

    def never_returns(self):
        print("stuck", flush=True)
        while True:                       # e.g. a wait on a clock that stands still
            time.sleep(0.05)

sys.exit(run(Stuck, []))
"""


def test_a_node_whose_spin_does_not_end_at_sigint_leaves_where_in_its_log(tmp_path):
    """The shutdown report is armed by the SIGINT itself, not only when the spin ends: a node stuck in a
    callback after a stop writes its threads' stacks before a graph's SIGKILL (psd_driver was killed so
    twice, with no trace: the report came only after the spin, which never ended)."""
    import signal
    import sys

    from dual_psd_calib.cli.graph import private_ros_env
    script = tmp_path / "stuck.py"
    script.write_text(_STUCK_NODE)
    (tmp_path / "log").mkdir()
    with _as_from_a_terminal([sys.executable, str(script)], private_ros_env(tmp_path / "log")) as p:
        assert p.stdout.readline().strip() == "stuck"
        p.send_signal(signal.SIGINT)
        time.sleep(2.0)
        assert p.poll() is None                       # still stuck: the graph would kill it now
        p.kill()
        out, _ = p.communicate(timeout=30)
    assert "Timeout (0:00:00.500000)!" in out, out
    assert "in never_returns" in out, out


def test_a_node_that_crashes_leaves_where_in_its_log(tmp_path):
    """common.run calls report_crashes first: a segfault (in rclpy or DDS, say) still kills the process,
    but the stacks of its threads are in stderr, its log, instead of nothing."""
    import signal
    import subprocess
    import sys
    script = tmp_path / "crash.py"
    script.write_text("import ctypes\nfrom dual_psd_calib.nodes.common import report_crashes\n"
                      "def in_a_callback():\n    ctypes.string_at(0)\nreport_crashes()\nin_a_callback()\n")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=30)
    assert out.returncode == -signal.SIGSEGV, out
    assert "Fatal Python error: Segmentation fault" in out.stderr and "in in_a_callback" in out.stderr, out.stderr


def test_item12_a_sigterm_dropped_in_a_finaliser_is_delivered_again(tmp_path):
    """The interpreter drops what a signal handler raises while a __del__ runs (once a SIGTERM to demo was
    lost so, in an rclpy Future's, and demo ran on): until the code that stops things takes it, the signal
    comes again."""
    import signal
    import subprocess
    import sys
    import textwrap
    script = tmp_path / "dropped.py"
    script.write_text(textwrap.dedent("""
        import time
        from dual_psd_calib.cli.graph import Terminated, stop_on_termination, termination_taken
        stop_on_termination()

        class Slow:
            def __del__(self):
                print("finalising", flush=True)
                time.sleep(2.0)                  # the SIGTERM comes here

        try:
            Slow()
            print("went on", flush=True)
            time.sleep(30.0)
            print("never terminated", flush=True)
        except Terminated as exc:
            termination_taken()
            print("terminated", exc.signum, flush=True)
            time.sleep(2.5)                      # taken: nothing comes again
            print("done", flush=True)
    """))
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "finalising"
        time.sleep(0.3)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
        # The first was dropped ("went on"), silently: no "Exception ignored in" traceback for the user.
        assert out.split() == ["went", "on", "terminated", str(int(signal.SIGTERM)), "done"], (out, err)
        assert err == "", err
        assert p.returncode == 0, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# -- 13. an unparsable --params-file or -p override: one line, exit 2, on every node ----------------------

NODES = ("aimer", "bag_replay", "calibration_service", "fake_psd_device", "psd_driver", "recorder", "sim_robot")


@pytest.mark.parametrize("node", NODES)
def test_item13_unparsable_ros_arguments_give_one_line_and_exit_2(tmp_path, node):
    import subprocess
    import sys
    bad = tmp_path / "bad.yaml"
    bad.write_text("bad: [1, 2\n")
    env = dict(os.environ, ROS_LOG_DIR=str(tmp_path / "log"))
    for args in (["--params-file", str(bad)], ["-p", "x:=[1,"], ["--params-file", str(tmp_path / "none.yaml")]):
        p = subprocess.run([sys.executable, "-m", f"dual_psd_calib.nodes.{node}", "--ros-args", *args],
                           capture_output=True, text=True, timeout=60, env=env)
        assert p.returncode == 2, (args, p.returncode, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in p.stderr and node in lines[0], (args, p.stderr)
        assert ("params file" in lines[0] or "override" in lines[0]) and "/project/src" not in lines[0], lines


@pytest.mark.parametrize("change, fragment", [
    ('doc["design"] = [1, 2]', "'design' must be a mapping"),
    ('doc["design"]["s_m"] = 0.1', "'s_m' must be a non-empty list"),
    ('doc["design"]["s_m"] = ["a", "b", "c"]', "'s_m' must be a non-empty list"),
    ('doc["seed"] = "abc"', "'seed' must be a whole number"),
    ('doc["seed"] = -5', "'seed' must be a whole number"),
    ('doc["noise"] = [1]', "'noise' must be a mapping"),
])
def test_item14_cell_yaml_with_wrong_types_exits_2_with_one_line(tmp_path, change, fragment):
    import shutil

    import yaml

    from dual_psd_calib.resources import config_path
    doc = yaml.safe_load(config_path("sim_cell.yaml").read_text())
    exec(change)
    shutil.copy(config_path(doc["robot_model"]), tmp_path / doc["robot_model"])
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(doc))
    p = _cli("simulate", "--cell", tmp_path / "cell.yaml")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and fragment in p.stderr, p.stderr


def test_item14_negative_seed_and_absurd_model_exit_2(tmp_path, cell, campaign_rows):
    from dual_psd_calib.resources import config_path
    p = _cli("simulate", "--seed", "-1")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--seed" in p.stderr, p.stderr
    big = tmp_path / "big.yaml"
    text = config_path("irb120.yaml").read_text()
    big.write_text(text.replace("0.270", "1e300", 1))
    assert "1e300" in big.read_text()
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows)
    for cmd in (("identify", bag), ("validate", bag), ("report", bag, "--output", tmp_path / "r")):
        p = _cli(*cmd, "--model", big)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "a_m" in p.stderr, (cmd, p.stderr)


def test_item14_report_on_a_full_disk_exits_2_and_leaves_nothing(small_fs, cell, campaign_rows):
    mnt, fill = small_fs
    bag = _raw_bag(mnt / "bag", cell, campaign_rows)
    fill(True)
    p = _cli("report", bag, "--output", mnt / "rep")
    fill(False)
    assert p.returncode == 2 and "No space left" in p.stderr and p.stderr.count("\n") == 1, p.stderr
    assert sorted(x.name for x in mnt.iterdir()) == ["bag"]


# -- 15. replay of a bag without latched QoS metadata --------------------------------------------------

def test_item15_replay_of_a_bag_without_qos_metadata_gets_every_set(tmp_path, cell, campaign_rows):
    import json

    from dual_psd_calib.cli import replay
    from dual_psd_calib.io.bagfile import open_bag
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows[:9])         # rosbags' default: no offered QoS
    with open_bag(bag) as b:
        assert not b.topic("/calibration/joint_sets").latched
    assert replay.bag_span_s(bag) == pytest.approx(8.0 + 8e-9)
    ref = json.loads(_cli("identify", bag, "--json").stdout)
    rep = replay.replay_identify(bag, rate=10.0, workdir=tmp_path / "replay", say=lambda _m: None)
    assert rep["result"]["n_joint_sets"] == 9 and rep["wall_s"] < 8.0 / 10 + replay.MARGIN_S
    assert rep["result"]["offsets_rad"] == pytest.approx(ref["offsets_rad"], abs=1e-12)


# -- 16. a failed bag write cleans up what it created ---------------------------------------------------

def test_item16_simulate_bag_on_a_full_disk_leaves_nothing_and_the_retry_works(small_fs):
    from dual_psd_calib.errors import BagError
    from dual_psd_calib.io.live_bag import LiveBag
    mnt, fill = small_fs
    fill(True)
    p = _cli("simulate", "--bag", mnt / "sim")
    with pytest.raises(BagError):
        LiveBag(mnt / "", storage="sqlite3")                 # the recorder's bags too
    left = sorted(x.name for x in mnt.iterdir())
    fill(False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert left == ["filler"], left
    p = _cli("simulate", "--bag", mnt / "sim")
    assert p.returncode == 0, p.stderr


# -- 17. what is read from a bag's metadata, and copied into a result, is bounded ------------------------

def _with_custom_yaml(bag, custom_yaml):
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    assert "custom_data" not in text or "custom_data: null" in text or "custom_data: {}" in text, text
    text = text.replace("  custom_data: null\n", "").replace("  custom_data: {}\n", "")
    meta.write_text(text.rstrip("\n") + "\n  custom_data:\n" + custom_yaml)


def test_item17_a_yaml_alias_bomb_in_custom_data_is_not_expanded(tmp_path, cell, campaign_rows):
    import time
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows)
    levels = ['    l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n']
    levels += [f"    l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]\n" for i in range(1, 9)]
    bomb = "".join(levels)
    assert len(bomb) < 1200
    _with_custom_yaml(bag, bomb + '    note: "a string entry"\n    long: "' + "x" * 200_000 + '"\n')
    t0 = time.monotonic()
    p = _cli("identify", bag, "--output", tmp_path / "result.yaml")
    wall = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    size = (tmp_path / "result.yaml").stat().st_size
    assert size < 100_000, size
    text = (tmp_path / "result.yaml").read_text()
    assert "a string entry" in text and "not a string: left out" in text and "more characters, left out" in text
    info = _cli("bag", "info", bag)
    assert info.returncode == 0 and len(info.stdout) < 100_000
    assert wall < 60, wall                        # a guard against expansion only, not a speed test


def test_item17_metadata_with_many_aliases_is_refused(tmp_path, cell, campaign_rows):
    from dual_psd_calib.errors import BagError
    from dual_psd_calib.io.bag import read_custom_data
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows)
    _with_custom_yaml(bag, "    a: &a x\n" + "".join(f"    k{i}: *a\n" for i in range(2000)))
    with pytest.raises(BagError, match="aliases"):
        read_custom_data(bag)


# -- 18. nothing written outside output_dir, no file copied that is not a model, no file read outside a bag --

@pytest.mark.parametrize("param", ["bag_prefix:=../escaped", "placement_prefix:=a/b", "bag_prefix:=/tmp/x",
                                   "model_file:=/etc/passwd"])
def test_item18_recorder_refuses_paths_as_prefixes_and_non_models(ros, tmp_path, param):
    out = tmp_path / "out"
    out.mkdir()
    p = ros.procs.start("recorder", "-p", f"output_dir:={out}", "-p", param)
    assert p.wait(30) == 2, ros.procs.log("recorder")
    log = ros.procs.log("recorder")
    assert "Traceback" not in log and param.split(":=")[0].split("_")[0] in log, log
    assert list(out.iterdir()) == [] and not (tmp_path / "escaped").exists()


def test_item18_live_bag_prefix_is_a_plain_name(tmp_path):
    from dual_psd_calib.io.live_bag import LiveBag
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="plain name"):
        LiveBag(tmp_path / "out", prefix="../up")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out"] and not list((tmp_path / "out").iterdir())


def test_item18_storage_paths_outside_the_bag_are_refused(tmp_path, cell, campaign_rows):
    import yaml

    from dual_psd_calib.errors import BagError
    from dual_psd_calib.io.bag import read_joint_sets
    outside = _raw_bag(tmp_path / "other", cell, campaign_rows)
    (db,) = outside.glob("*.db3")
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows[:3])
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    for name in (f"../other/{db.name}", str(db)):
        meta["rosbag2_bagfile_information"]["relative_file_paths"] = [name]
        (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
        with pytest.raises(BagError, match="outside the bag"):
            read_joint_sets(bag)
        p = _cli("identify", bag)
        assert p.returncode == 2 and "outside the bag" in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_item18_bag_info_escapes_terminal_sequences(tmp_path, cell, campaign_rows):
    evil = "\x1b]0;owned\x07\x1b[2J"
    rows = [(evil if i < 4 else label, stamp, q) for i, (label, stamp, q) in enumerate(campaign_rows)]
    bag = _raw_bag(tmp_path / "bag", cell, rows)
    p = _cli("bag", "info", bag)
    assert p.returncode == 0, p.stderr
    assert "\x1b" not in p.stdout and "\x07" not in p.stdout
    assert "\\x1b]0;owned\\x07\\x1b[2J: 4" in p.stdout, p.stdout


# -- 19. texts that say what is wrong; CR-only line endings ------------------------------------------------

def test_item19_corrupt_bag_texts_say_what_is_wrong(tmp_path, cell, campaign_rows):
    from dual_psd_calib.errors import BagError
    from dual_psd_calib.io.bag import read_joint_sets
    bag = _raw_bag(tmp_path / "bag", cell, campaign_rows)
    meta = bag / "metadata.yaml"
    good = meta.read_bytes()
    meta.write_bytes(good[:40] + b"\x89\xff" + good[42:])
    with pytest.raises(BagError) as info:
        read_joint_sets(bag)
    assert "codec" not in str(info.value) and "not UTF-8" in str(info.value), info.value
    # Python's own texts for a record cut short are replaced by what it means for the bag (the storage and
    # decoding errors READ_ERRORS lets through; a TypeError is a bug of ours and is not dressed up as one)
    import struct

    from dual_psd_calib.io.bagfile import READ_ERRORS, read_problem
    for exc in (IndexError("index out of range"), EOFError("Ran out of input"),
                struct.error("unpack requires a buffer of 8 bytes")):
        assert isinstance(exc, READ_ERRORS)
        text = read_problem(exc)
        assert "cut short or damaged" in text and "unpack" not in text and "Ran out" not in text, text
    assert not isinstance(TypeError("'NoneType' object is not subscriptable"), READ_ERRORS)


def test_item19_a_huge_spot_offset_is_printed_short():
    from dual_psd_calib.core.recording import SpotMonitor
    m = SpotMonitor(5e-6, 0.5, window_s=0.1)
    for k in range(5):
        m.add(0.02 * k, (1e302, 0.0), (0.0, 0.0))
    v = m.centred(0.09)
    assert not v and "1e+308 um off centre" in v.reason and len(v.reason) < 200, v.reason


def test_item19_zero_incident_direction_is_one_clear_error(tmp_path):
    import shutil

    import yaml

    from dual_psd_calib.resources import config_path
    doc = yaml.safe_load(config_path("sim_cell.yaml").read_text())
    doc["placements"][0]["incident_direction"] = [0, 0, 0]
    shutil.copy(config_path(doc["robot_model"]), tmp_path / doc["robot_model"])
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(doc))
    p = _cli("simulate", "--cell", tmp_path / "cell.yaml")
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "non-zero" in p.stderr and "Warning" not in p.stderr and "move the device" not in p.stderr, p.stderr


def test_item19_demo_dead_node_error_is_one_line(tmp_path):
    import subprocess
    import sys

    from dual_psd_calib.cli.demo import DemoError, GraphClient
    from dual_psd_calib.cli.graph import Graph
    g = Graph.create(tmp_path / "g")
    # a "node" that says three lines and dies
    (g.workdir / "dead.log").write_text("first\nsecond line\nthird: fatal\n")
    g.procs["dead"] = subprocess.Popen([sys.executable, "-c", "raise SystemExit(2)"])
    g.procs["dead"].wait()
    client = GraphClient(g, float("inf"))
    try:
        with pytest.raises(DemoError) as info:
            client.spin_until(lambda: False, "nothing")
    finally:
        client.close()
        g.stop()
    text = str(info.value)
    assert "\n" not in text and "node dead exited (code 2)" in text and "third: fatal" in text, text


def test_item19_cr_only_line_endings_are_lines_too():
    from dual_psd_calib.device.fake import sample_line
    from dual_psd_calib.device.protocol import LineSplitter, parse_line
    frames = [sample_line("psd2", i, (i * 1e-6, 0.0), (0.0, -i * 1e-6)).rstrip(b"\r\n") for i in range(6)]
    for ending in (b"\r", b"\n", b"\r\n"):
        stream = b"".join(f + ending for f in frames)
        for cut in range(len(stream) + 1):                       # every split into two reads
            sp = LineSplitter()
            lines = sp.feed(stream[:cut]) + sp.feed(stream[cut:])
            assert [parse_line(x).seq for x in lines] == list(range(6)), (ending, cut, lines)
    sp = LineSplitter()                                           # mixed endings, one byte at a time
    stream = frames[0] + b"\r" + frames[1] + b"\r\n" + frames[2] + b"\n" + frames[3] + b"\r"
    lines = [x for b in stream for x in sp.feed(bytes([b]))]
    assert [parse_line(x).seq for x in lines] == [0, 1, 2, 3]


def test_item19_serial_driver_reads_a_cr_only_device(ros, tmp_path):
    from feeds import SerialDriver

    from dual_psd_calib.device.fake import sample_line
    drv = SerialDriver(ros, tmp_path)
    drv.wait_open()
    for i in range(20):
        drv.dev.write(sample_line("psd2", i, (i * 1e-6, 0.0), (0.0, 0.0)).rstrip(b"\r\n") + b"\r")
    assert ros.spin_until(lambda: len(drv.s1) >= 20, 10), (len(drv.s1), drv.diag)
    assert [round(x * 1e6) for _, x, _ in drv.s1] == list(range(20))
    assert ros.procs.stop_all() == {"psd_driver": 0}


# -- 9. every run-time parameter change is validated and applied, or refused with a reason ------------------

def _param_clients(ros, node):
    from rcl_interfaces.srv import DescribeParameters, ListParameters, SetParameters
    c = {k: ros.node.create_client(t, f"/{node}/{k}") for k, t in
         (("list_parameters", ListParameters), ("set_parameters", SetParameters),
          ("describe_parameters", DescribeParameters))}
    for x in c.values():
        assert x.wait_for_service(timeout_sec=20)
    return c


def _set(ros, clients, name, value):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    return ros.call(clients["set_parameters"], req).results[0]


def _declared(ros, clients):
    from rcl_interfaces.srv import DescribeParameters, ListParameters
    names = [n for n in ros.call(clients["list_parameters"], ListParameters.Request()).result.names
             if n not in ("use_sim_time", "start_type_description_service")]
    desc = ros.call(clients["describe_parameters"], DescribeParameters.Request(names=names)).descriptors
    return {d.name: d for d in desc}


SERVICE_CHANGES = {        # name: (a valid new value, an invalid one)
    "estimate_mount": (True, "yes"), "method": ("paper", "bogus"), "sigma_q_rad": (2e-5, float("nan")),
    "sigma_psd_m": (3e-6, -1.0), "psd1_clearance_m": (0.2, 0.0), "separation_m": (0.07, 20.0),
    "loss": ("linear", "bogus"), "loss_scale": (2.0, 1000.0), "min_joint_sets": (1000, 1),
    "output_dir": (None, "/proc/no_such_dir/x"), "model_scope": ("offsets", "bogus"),
}


def test_item09_calibration_service_parameters_at_run_time(ros, tmp_path, cell):
    import json
    import time

    from bags import ros_joint_state as joint_set_msg
    from oracles import exact_sets
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from dual_psd_calib.nodes.common import LATCHED
    out, new_out = tmp_path / "results", tmp_path / "elsewhere"
    ros.procs.start("calibration_service", "-p", f"output_dir:={out}")
    clients = _param_clients(ros, "calibration_service")
    declared = _declared(ros, clients)
    assert set(declared) == set(SERVICE_CHANGES) | {"model_file", "base_frame"}, sorted(declared)
    for name, value in (("model_file", "/etc/passwd"), ("base_frame", "world")):
        r = _set(ros, clients, name, value)
        assert not r.successful and "read-only" in r.reason.lower(), (name, r.reason)
    for name, (good, bad) in SERVICE_CHANGES.items():
        r = _set(ros, clients, name, bad)
        assert not r.successful and r.reason, (name, bad)
        r = _set(ros, clients, name, str(new_out) if name == "output_dir" else good)
        assert r.successful, (name, r.reason)
    r = _set(ros, clients, "loss", "huber")                  # valid alone, not with method paper
    assert not r.successful and "symmetric" in r.reason, r.reason
    # applied: min_joint_sets 1000 refuses; then 3 identifies, with the new method/loss, into the new directory
    data = exact_sets(cell, np.asarray(cell.offsets_rad), cell.model.laser, placements=1)
    pub = ros.node.create_publisher(JointState, "/calibration/joint_sets", LATCHED)
    for j, (q, label) in enumerate(zip(data.q_rad, data.placements)):
        pub.publish(joint_set_msg(q, label, 1_700_000_000_000_000_000 + j * 10_000_000))
    results = []
    ros.node.create_subscription(String, "/calibration/result", lambda m: results.append(json.loads(m.data)),
                                 LATCHED)
    identify = ros.node.create_client(Trigger, "/calibration/identify")
    time.sleep(1.0)
    r = ros.call(identify, Trigger.Request())
    assert not r.success and "at least 1000" in r.message, r.message
    for name, value in (("min_joint_sets", 3), ("estimate_mount", False)):
        assert _set(ros, clients, name, value).successful
    r = ros.call(identify, Trigger.Request(), timeout=60)
    assert r.success, r.message
    assert ros.spin_until(lambda: results, 10)
    assert results[-1]["method"] == "paper" and results[-1]["loss"] == "linear"
    assert results[-1]["parameters"] == ["delta_2", "delta_3", "delta_4", "delta_5", "delta_6"]
    assert list(new_out.glob("calibration_*.yaml")) and not list(out.glob("calibration_*.yaml"))
    ros.procs.stop_all()


RECORDER_CHANGES = {
    "spot_tolerance_m": (1e-6, 1.0), "still_tolerance_rad": (1e-4, 0.0), "settle_window_s": (0.25, 100.0),
    "spot_max_age_s": (0.7, -1.0), "joint_states_max_age_s": (0.7, 1e9),
    "still_velocity_tolerance_rad_s": (0.5, float("inf")),
}
RECORDER_FIXED = {"output_dir": "/tmp", "storage": "bogus", "record_streams": False, "flush_period_s": 0.2,
                  "queue_depth": 100, "bag_prefix": "x", "model_file": "/etc/passwd", "cell_file": "",
                  "placement_prefix": "p", "joint_names": ["a"], "position_command_topic": "x",
                  "trajectory_command_topic": "y"}


def test_item09_recorder_parameters_at_run_time(ros, tmp_path):
    from feeds import Feeder, settle
    from std_srvs.srv import Trigger
    ros.procs.start("recorder", "-p", f"output_dir:={tmp_path / 'bags'}", "-p", "spot_max_age_s:=0.6",
                    "-p", "joint_states_max_age_s:=0.6", "-p", "settle_window_s:=0.2")
    clients = _param_clients(ros, "recorder")
    declared = _declared(ros, clients)
    assert set(declared) == set(RECORDER_CHANGES) | set(RECORDER_FIXED), sorted(declared)
    for name, value in RECORDER_FIXED.items():
        r = _set(ros, clients, name, value)
        assert not r.successful and r.reason, (name, value)
    feeder = Feeder(ros.node, np.random.default_rng(4))
    feeder.spot1 = np.array([3e-6, 0.0])                     # 3 um off: within the default 5 um
    rec = ros.node.create_client(Trigger, "/recorder/record")
    assert rec.wait_for_service(timeout_sec=10)

    def record():
        return _record_when_ready(ros, rec, settle)
    r = record()
    assert r.success, r.message
    for name, (good, bad) in RECORDER_CHANGES.items():
        r = _set(ros, clients, name, bad)
        assert not r.successful and r.reason, (name, bad)
        r = _set(ros, clients, name, good)
        assert r.successful, (name, r.reason)
    r = record()                                             # spot_tolerance_m is now 1 um
    assert not r.success and "PSD1" in r.message and "tolerance 1.0 um" in r.message, r.message
    assert _set(ros, clients, "spot_tolerance_m", 5e-6).successful
    r = record()
    assert r.success, r.message
    ros.procs.stop_all()


def test_item09_psd_driver_refuses_what_its_mode_does_not_apply(ros, tmp_path):
    ros.procs.start("psd_driver", "-p", "rate_hz:=100.0")
    clients = _param_clients(ros, "psd_driver")
    for name, value in (("min_intensity", 5.0), ("silence_timeout_s", 2.0)):    # serial-mode parameters
        r = _set(ros, clients, name, value)
        assert not r.successful and "mode sim" in r.reason, (name, r.reason)
    assert not _set(ros, clients, "rate_hz", float("nan")).successful
    assert _set(ros, clients, "rate_hz", 200.0).successful
    assert ros.procs.stop_all() == {"psd_driver": 0}


def test_item05_recorder_on_a_full_disk_acknowledges_exactly_what_is_in_its_bags(ros, small_fs):
    from feeds import Feeder, settle
    from std_srvs.srv import Trigger

    from dual_psd_calib.io.bag import read_joint_sets
    mnt, fill = small_fs
    out = mnt / "bags"
    ros.procs.start("recorder", "-p", f"output_dir:={out}", "-p", "storage:=mcap", "-p", "record_streams:=false",
                    "-p", "spot_max_age_s:=0.6", "-p", "joint_states_max_age_s:=0.6", "-p", "settle_window_s:=0.2")
    feeder = Feeder(ros.node, np.random.default_rng(6))
    feeder.noise = 0.0
    rec = ros.node.create_client(Trigger, "/recorder/record")
    assert rec.wait_for_service(timeout_sec=10)
    acknowledged, refused = [], 0
    for k in range(9):
        if k == 3:
            fill(True)
        if k == 6:
            fill(False)
        feeder.q = feeder.q.copy()
        feeder.q[0] = 0.01 * (k + 1)
        for _ in range(5):
            settle(ros, 0.35)
            r = ros.call(rec, Trigger.Request())
            if not any(w in r.message for w in ("stale", "not full", "too few joint_states")):
                break
        if r.success:
            acknowledged.append(k + 1)
        else:
            assert "not recorded" in r.message, r.message
            refused += 1
    assert ros.procs.stop_all() == {"recorder": 0}
    assert refused >= 3 and acknowledged[:3] == [1, 2, 3] and acknowledged[-1] == 9, (acknowledged, refused)
    found = []
    for bag in sorted(out.glob("calib_*")):
        found += [round(q[0] / 0.01) for q in read_joint_sets(bag).q_rad]
    assert sorted(found) == acknowledged, (found, acknowledged)


AIMER_CHANGES = {        # name: (a valid new value, an invalid one)
    "gain": (0.8, 2.0), "damping_m_per_rad": (2e-3, -1.0), "tolerance_m": (3e-6, 0.0), "max_iterations": (12, 0),
    "max_step_rad": (0.01, 1.0), "probe_step_rad": (1e-3, 0.5), "move_step_rad": (0.2, 0.0),
    "drift_limit_m": (2e-3, 1.0), "limit_margin_rad": (0.02, -0.1), "design_s_m": ([-0.1, 0.0, 0.1], [float("nan")]),
    "design_phi_rad": ([-1.0, 0.0, 1.0], []), "design_optimise": (True, "yes"), "design_criterion": ("D", "E"),
    "spot_samples": (8, 0), "stable_tolerance_m": (5e-6, 0.0), "arrive_tolerance_rad": (2e-4, 1.0),
    "still_velocity_rad_s": (3e-3, -1.0), "move_timeout_s": (20.0, 0.0), "spot_timeout_s": (3.0, 0.0),
    "record_settle_s": (0.3, -1.0), "velocity_scale": (0.2, 1.5), "acceleration_scale": (0.6, 0.0),
    "min_poses_per_placement": (4, 0), "auto_acquire": (False, 1), "acquire_radius_m": (0.02, 1.0),
    "acquire_angle_rad": (0.04, 1.0), "acquire_standoff_m": (0.4, 0.0), "predict_moves": (False, "yes"),
}
AIMER_FIXED = {"model_file": "/etc/passwd", "command_interface": "trajectory", "record_service": "x",
               "command_rate_hz": 100.0, "position_command_topic": "x", "trajectory_command_topic": "y"}


def test_item09_aimer_parameters_at_run_time(ros):
    """Every aimer parameter is read-only or checked when set; an accepted one is used (the campaign JSON)."""
    import json

    from std_msgs.msg import String

    from dual_psd_calib.nodes.common import LATEST
    ros.procs.start("aimer")
    clients = _param_clients(ros, "aimer")
    declared = _declared(ros, clients)
    assert set(declared) == set(AIMER_CHANGES) | set(AIMER_FIXED), sorted(declared)
    for name, value in AIMER_FIXED.items():
        r = _set(ros, clients, name, value)
        assert not r.successful and r.reason, (name, value)
    for name, (good, bad) in AIMER_CHANGES.items():
        r = _set(ros, clients, name, bad)
        assert not r.successful and r.reason, (name, bad)
        r = _set(ros, clients, name, good)
        assert r.successful, (name, r.reason)
    campaign = []
    ros.node.create_subscription(String, "/aimer/campaign", lambda m: campaign.append(json.loads(m.data)), LATEST)
    assert ros.spin_until(lambda: campaign, 10.0)
    doc = campaign[-1]
    assert doc["design"]["s_m"] == [-0.1, 0.0, 0.1] and doc["aimer_parameters"]["max_iterations"] == 12
    assert doc["aimer_parameters"]["velocity_scale"] == 0.2


@pytest.mark.parametrize("override", ["design_s_m:=[]", "design_phi_rad:=[nan]", "velocity_scale:=2.0",
                                      "acquire_radius_m:=abc"])
def test_item13_aimer_bad_overrides_exit_2_with_one_line(tmp_path, override):
    import subprocess
    import sys

    from rostest import ros_env
    p = subprocess.run([sys.executable, "-m", "dual_psd_calib.nodes.aimer", "--ros-args", "-p", override],
                       env=ros_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.returncode, p.stderr[-800:])
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
