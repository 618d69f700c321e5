"""psd_driver mode serial over a real pseudo-terminal: frames, bad lines, unplug/replug, 2 kHz."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from feeds import SerialDriver
from rclpy.qos import QoSProfile, ReliabilityPolicy

from dual_psd_calib.core.sensors import QuadrantPSD
from dual_psd_calib.device.fake import PtyDevice, corrupt, sample_line

DEEP = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)


def test_psd2_and_quadrant_frames_give_the_right_spots(ros, tmp_path, rng):
    drv = SerialDriver(ros, tmp_path)
    drv.wait_open()
    sent = [(rng.uniform(-5e-3, 5e-3, 2), rng.uniform(-5e-3, 5e-3, 2)) for _ in range(50)]
    for i, (a, b) in enumerate(sent):
        drv.dev.write(sample_line("psd2", i, a, b))
    drv.dev.write(sample_line("psd2", 50, (1e-6, 1e-6), (float("nan"), 0.0)))    # PSD2 dark: NaN
    assert ros.spin_until(lambda: len(drv.s1) >= 51 and len(drv.s2) >= 51, 10), (len(drv.s1), len(drv.s2))
    for (a, b), m1, m2 in zip(sent, drv.s1, drv.s2):
        assert abs(m1[1] - a[0]) < 1e-9 and abs(m1[2] - a[1]) < 1e-9
        assert abs(m2[1] - b[0]) < 1e-9 and abs(m2[2] - b[1]) < 1e-9
        assert m1[0] == m2[0]                                      # one stamp per sample
    assert all(s2[0] > s1[0] for s1, s2 in zip(drv.s1, drv.s1[1:]))   # strictly increasing
    assert math.isnan(drv.s2[50][1]) and math.isnan(drv.s2[50][2]) and drv.s1[50][1] == pytest.approx(1e-6)
    assert ros.procs.stop_all() == {"psd_driver": 0}


def test_quadrant_frames(ros, tmp_path, rng):
    q1 = QuadrantPSD(spot_radius_m=1.2e-3, gap_m=2e-5, gains=(1.0, 1.04, 0.98, 1.01))
    q2 = QuadrantPSD(spot_radius_m=0.9e-3)
    drv = SerialDriver(ros, tmp_path, "-p", "frame_format:=quadrant", "-p", "psd1_spot_radius_m:=0.0012",
                       "-p", "psd1_gap_m:=2.0e-5", "-p", "psd1_gains:=[1.0,1.04,0.98,1.01]",
                       "-p", "psd2_spot_radius_m:=0.0009", "-p", "min_intensity:=10.0")
    drv.wait_open()
    sent = [(rng.uniform(-4e-4, 4e-4, 2), rng.uniform(-3e-4, 3e-4, 2)) for _ in range(30)]
    for i, (a, b) in enumerate(sent):
        drv.dev.write(sample_line("quadrant", i, a, b, quadrant1=q1, quadrant2=q2))
    drv.dev.write(sample_line("quadrant", 30, (1e-4, 0), (1e-4, 0), intensity=5.0, quadrant1=q1, quadrant2=q2))
    drv.dev.write(sample_line("psd2", 31, (0, 0), (0, 0)))              # the other format: dropped, counted
    assert ros.spin_until(lambda: len(drv.s1) >= 31 and len(drv.s2) >= 31, 10)
    for (a, b), m1, m2 in zip(sent, drv.s1, drv.s2):
        assert np.allclose(m1[1:], a, atol=1e-9, rtol=0) and np.allclose(m2[1:], b, atol=1e-9, rtol=0)
    assert all(math.isnan(v) for v in drv.s1[30][1:] + drv.s2[30][1:])     # too little light: NaN
    assert ros.spin_until(lambda: drv.diag.get("dropped_wrong_format") == "1", 5), drv.diag
    assert ros.procs.stop_all() == {"psd_driver": 0}


def test_bad_lines_are_counted_by_cause_and_never_become_spots(ros, tmp_path, rng):
    drv = SerialDriver(ros, tmp_path)
    drv.wait_open()
    good = bad = 0
    for i in range(2000):
        line = sample_line("psd2", i, (i * 1e-9, 7e-6), (-i * 1e-9, -7e-6))
        if rng.random() < 0.3:
            damaged = corrupt(line, rng)
            if damaged.rstrip(b"\r\n") != line.rstrip(b"\r\n"):
                bad += drv.dev.write(damaged)               # counted only if the pty took it
                continue
        good += drv.dev.write(line)
        if i % 10 == 0:
            time.sleep(0.005)       # ~2000 lines/s, as a device streams (a burst can outrun the spot topics' queues)
    assert ros.spin_until(lambda: int(drv.diag.get("frames_ok", 0)) >= good
                          and int(drv.diag.get("lines_dropped", 0)) > 0.8 * bad, 10), (drv.diag, good, bad)
    ros.spin_until(lambda: False, 1.2)                      # one more diagnostics round
    d = drv.diag
    assert int(d["frames_ok"]) == good == len(drv.s1), (d, good, len(drv.s1))
    # Every spot published is one the device sent intact (x1 = i nm, y1 = 7 um exactly).
    for _, x, y in drv.s1:
        assert y == pytest.approx(7e-6, abs=1e-12) and abs(x * 1e9 - round(x * 1e9)) < 1e-6
    causes = {k: int(v) for k, v in d.items() if k.startswith("dropped_")}
    assert sum(causes.values()) == int(d["lines_dropped"]) and len(causes) >= 4, d
    # A damaged line can glue itself to the next one (a lost newline is not among the damages here),
    # so every bad line is one drop, give or take the ones the oracle-free count cannot see.
    assert bad * 0.9 <= int(d["lines_dropped"]) <= bad, (d, bad)
    assert int(d["sequence_gaps"]) > 0                      # the dropped lines left gaps in the sequence
    log = ros.procs.log("psd_driver")
    assert log.count("dropped") <= 3, log                   # rate-limited: no line per bad input
    assert ros.procs.stop_all() == {"psd_driver": 0}


def test_unplug_and_replug_recovers_without_stale_spots(ros, tmp_path):
    drv = SerialDriver(ros, tmp_path)
    drv.wait_open()
    stop = threading.Event()
    seq = [0]

    def stream():                                           # a 500 Hz device, across unplug and replug
        while not stop.is_set():
            drv.dev.write(sample_line("psd2", seq[0], (seq[0] * 1e-9, 0.0), (0.0, 0.0)))
            seq[0] += 1
            time.sleep(0.002)
    writer = threading.Thread(target=stream, daemon=True)
    writer.start()
    try:
        assert ros.spin_until(lambda: len(drv.s1) > 200, 10)
        unplugged_at = time.monotonic()
        drv.dev.unplug()
        n_at_unplug = seq[0]
        assert ros.spin_until(lambda: drv.diag.get("port_state") == "error" and drv.level == 2, 5), drv.diag
        assert time.monotonic() - unplugged_at < 2.5
        ros.spin_until(lambda: False, 0.5)
        before = [x for _, x, _ in drv.s1]
        replugged_at = time.monotonic()
        drv.dev.replug()                                     # a new /dev/pts/N, the link moved to it
        assert ros.spin_until(lambda: len(drv.s1) > len(before) + 50, 5), drv.diag
        # Back within 2 s: the first spot after the replug.
        stamps_after = [t for t, x, _ in drv.s1[len(before):]]
        assert stamps_after and (stamps_after[0] * 1e-9 - time.time()) + (time.monotonic() - replugged_at) < 2.0
        # No stale spot in between: every spot after the gap is a sample written after the replug.
        assert all(round(x * 1e9) >= n_at_unplug for _, x, _ in drv.s1[len(before):])
        assert int(drv.diag.get("reconnects", 0)) >= 1 or ros.spin_until(
            lambda: int(drv.diag.get("reconnects", 0)) >= 1, 3)
        assert drv.diag["port_state"] == "open"
    finally:
        stop.set()
        writer.join(2)
    assert ros.procs.stop_all() == {"psd_driver": 0}


def test_missing_port_is_an_error_until_the_device_appears(ros, tmp_path):
    drv = SerialDriver(ros, tmp_path, start_device=False)
    assert ros.spin_until(lambda: drv.diag.get("port_state") == "error", 8), drv.diag
    assert drv.level == 2 and "cannot open" in drv.message and drv.proc.poll() is None
    drv.dev = PtyDevice(drv.link)                            # plugged in later
    drv.wait_open(timeout=5)
    drv.dev.write(sample_line("psd2", 0, (1e-6, 2e-6), (3e-6, 4e-6)))
    assert ros.spin_until(lambda: len(drv.s1) == 1, 5)
    log = ros.procs.log("psd_driver")
    assert log.count("cannot open") <= 2, log               # one line per change of state, not per retry
    assert ros.procs.stop_all() == {"psd_driver": 0}


def test_2khz_for_10_s_loses_no_valid_frame(ros, tmp_path):
    drv = SerialDriver(ros, tmp_path)
    drv.wait_open()
    n = 20_000
    lines = [sample_line("psd2", i, (i * 1e-9, 1e-6), (0.0, -1e-6)) for i in range(n)]
    t0 = time.monotonic()

    def stream():
        for i, line in enumerate(lines):
            due = t0 + i / 2000.0
            while time.monotonic() < due:
                time.sleep(0.0002)
            drv.dev.write(line, wait_s=1.0)            # flow control: a full pty waits, never drops
    writer = threading.Thread(target=stream, daemon=True)
    writer.start()
    ros.spin_until(lambda: not writer.is_alive(), 60)          # taking the spots as they come
    wall = time.monotonic() - t0
    assert not writer.is_alive() and drv.dev.dropped == 0
    # The driver parsed every frame, none missing in its sequence (its own count, the claim under test) ...
    assert ros.spin_until(lambda: int(drv.diag.get("frames_ok", 0)) == n, 30), drv.diag
    assert drv.diag["sequence_gaps"] == "0", drv.diag
    # ... and published them in order. Whether this test process's Python callback keeps up with 4000 msg/s
    # is the machine's load, not the driver: of what arrived, nothing is out of order or invented.
    ros.spin_until(lambda: len(drv.s1) >= n and len(drv.s2) >= n, 10)
    got = [round(x * 1e9) for _, x, _ in drv.s1]
    assert got == sorted(set(got)) and set(got) <= set(range(n)) and len(got) > 0.9 * n, len(got)
    assert wall >= (n - 1) / 2000.0, wall                            # paced at 2 kHz, not faster
    assert ros.procs.stop_all() == {"psd_driver": 0}


@pytest.mark.parametrize("frame_format", ["psd2", "quadrant"])
def test_fake_device_drives_the_serial_driver_like_mode_sim(ros, tmp_path, cell, frame_format):
    """dual-psd-calib fake-device -> pty -> psd_driver mode serial: the spots of the virtual PSD to 1e-9 m."""
    import os
    import signal
    import subprocess
    import sys

    from sensor_msgs.msg import JointState

    from dual_psd_calib.nodes.common import STREAM
    from dual_psd_calib.sim.virtual_psd import VirtualPSD
    link = tmp_path / "psd_port"
    fake = subprocess.Popen([sys.executable, "-m", "dual_psd_calib.cli.main", "fake-device", "--link", str(link),
                             "--format", frame_format, "--rate", "200", "--ros-args", "-p", "noise_m:=0.0"],
                            env=ros.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        first = fake.stdout.readline()
        assert first.startswith("fake PSD device on /dev/pts/") and str(link) in first, first
        drv = SerialDriver(ros, tmp_path, "-p", f"frame_format:={frame_format}", start_device=False)
        drv.wait_open()
        pl = cell.placements[0]
        q_true = cell.first_aimed_pose(pl) + np.array([0, 2e-4, -1e-4, 3e-4, 0, 0])    # spots a bit off centre
        expected1, expected2 = VirtualPSD(cell, pl.label, noise_m=0.0).measure(q_true)
        pub = ros.node.create_publisher(JointState, "sim/true_joint_states", STREAM)
        names = [f"joint_{i}" for i in range(1, 7)]
        ros.node.create_timer(0.02, lambda: pub.publish(JointState(name=names, position=[float(v) for v in q_true])))
        def settled():
            if len(drv.s1) < 50 or len(drv.s2) < 50:
                return False
            both = {t: (x, y) for t, x, y in drv.s2[-100:]}     # the recent ones: O(1) per callback
            lit = [(t, x, y) for t, x, y in drv.s1[-20:] if np.isfinite(x) and t in both and np.isfinite(both[t][0])]
            return len(lit) >= 10
        assert ros.spin_until(settled, 15), (len(drv.s1), drv.diag)
        by_stamp = {t: (x, y) for t, x, y in drv.s2}
        t, x1, y1 = [m for m in drv.s1 if m[0] in by_stamp][-1]
        x2, y2 = by_stamp[t]
        assert abs(x1 - expected1[0]) < 1e-9 and abs(y1 - expected1[1]) < 1e-9, ((x1, y1), expected1)
        assert abs(x2 - expected2[0]) < 1e-9 and abs(y2 - expected2[1]) < 1e-9, ((x2, y2), expected2)
        assert np.hypot(*expected1) > 1e-5                                          # not a trivial centre
        assert drv.diag.get("lines_dropped") == "0", drv.diag
    finally:
        if fake.poll() is None:
            fake.send_signal(signal.SIGINT)
            try:
                fake.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(fake.pid, signal.SIGKILL)
                fake.wait(5)
    assert fake.returncode == 0, fake.stdout.read()
    assert not link.exists()                                  # the link is removed with the device
    assert ros.procs.stop_all() == {"psd_driver": 0}
