"""core.recording: stillness, centred spots, the crash-safe joint-set log, placement labels."""

import json
import os
from datetime import datetime, timezone

import numpy as np
import pytest

from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.core.recording import (JointSet, JointSetLog, LogWarning, PlacementLabels, SpotMonitor,
                                           StillnessDetector, read_log)
from dual_psd_calib.errors import DataError, InputError

NAMES = tuple(f"joint_{i}" for i in range(1, 7))
Q0 = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])


def feed_joints(det, t0, t1, rate, q_of_t, rng=None, noise=0.0):
    for t in np.arange(t0, t1, 1.0 / rate):
        q = q_of_t(t)
        if rng is not None:
            q = q + rng.normal(0, noise, 6)
        det.add(t, q)


# ---------------------------------------------------------------- stillness


def test_still_when_constant():
    det = StillnessDetector(0.3, 2e-5, joint_names=NAMES)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0)
    v = det.still(1.0)
    assert v and v.reason == ""
    assert np.allclose(det.mean(1.0), Q0)


def test_moving_is_not_still():
    det = StillnessDetector(0.3, 2e-5, joint_names=NAMES)
    vel = np.array([0, 0, 1e-3, 0, 0, 0])        # 1 mrad/s on joint_3
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0 + vel * t)
    v = det.still(1.0)
    assert not v
    assert "moving" in v.reason and "joint_3" in v.reason


def test_reading_noise_below_tolerance_is_still(rng):
    """Encoder noise at the sim's level (0.001 deg = 17.5 urad) is not motion; the mean averages it out."""
    det = StillnessDetector(0.3, 2e-5, joint_names=NAMES)
    for k in range(20):
        feed_joints(det, k, k + 1.0, 200, lambda t: Q0, rng, 1.745e-5)
        assert det.still(k + 1.0), det.still(k + 1.0).reason
    assert np.abs(det.mean(20.0) - Q0).max() < 1.5e-5


def test_window_not_full_then_full():
    det = StillnessDetector(0.3, 2e-5)
    assert det.still(0.0).reason == "no joint_states yet"
    feed_joints(det, 0.0, 0.1, 200, lambda t: Q0)
    v = det.still(0.1)
    assert not v and "not full" in v.reason
    feed_joints(det, 0.1, 0.35, 200, lambda t: Q0)
    assert det.still(0.35)


def test_stale_joint_states():
    det = StillnessDetector(0.3, 2e-5, max_age_s=0.2)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0)
    v = det.still(1.8)
    assert not v and "stale" in v.reason and "0.8 s old" in v.reason


def test_motion_that_stopped_inside_the_window():
    det = StillnessDetector(0.3, 2e-5)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0 + 1e-3 * min(t, 0.9))
    assert not det.still(1.0)
    feed_joints(det, 1.0, 1.4, 200, lambda t: Q0 + 9e-4)
    assert det.still(1.4)
    assert np.allclose(det.mean(1.4), Q0 + 9e-4)


def test_velocity_check():
    det = StillnessDetector(0.3, 2e-5, velocity_tol_rad_s=1e-3)
    for t in np.arange(0, 1, 0.005):
        det.add(t, Q0, velocity=[0, 0, 0, 0, 5e-3, 0])
    v = det.still(1.0)
    assert not v and "velocity" in v.reason
    for t in np.arange(1, 2, 0.005):
        det.add(t, Q0, velocity=np.zeros(6))
    assert det.still(2.0)


def test_lagging_reader_sees_a_full_window():
    """A node that is behind its stream (queue backlog) judges the window ending at its newest sample."""
    det = StillnessDetector(0.3, 2e-5, max_age_s=0.2)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0)
    assert det.still(1.15) and np.allclose(det.mean(1.15), Q0)
    mon = SpotMonitor(5e-6, 0.2, window_s=0.3)
    feed_spots(mon, 0, 1, 500, (1e-6, 0.0), (0.0, 1e-6))
    assert mon.centred(1.15) and np.allclose(mon.mean(1.15)[0], (1e-6, 0.0))


def test_clock_going_back_restarts():
    det = StillnessDetector(0.3, 2e-5)
    feed_joints(det, 10.0, 11.0, 200, lambda t: Q0)
    det.add(0.0, Q0)
    assert "not full" in det.still(0.0).reason


# -------------------------------------------------------------------- spots


def feed_spots(mon, t0, t1, rate, s1, s2, rng=None, noise=0.0):
    for t in np.arange(t0, t1, 1.0 / rate):
        a, b = np.asarray(s1, float), np.asarray(s2, float)
        if rng is not None:
            a, b = a + rng.normal(0, noise, 2), b + rng.normal(0, noise, 2)
        mon.add(t, a, b)


def test_spots_centred_with_noise(rng):
    mon = SpotMonitor(5e-6, 0.2, window_s=0.3)
    feed_spots(mon, 0, 1, 500, (0.5e-6, 0.0), (0.0, -0.8e-6), rng, 2e-6)
    assert mon.centred(1.0)
    m1, m2 = mon.mean(1.0)
    assert abs(m1[0] - 0.5e-6) < 0.5e-6 and abs(m2[1] + 0.8e-6) < 0.5e-6


def test_spot_reasons():
    mon = SpotMonitor(5e-6, 0.2)
    assert mon.centred(0.0).reason == "no spots yet"
    feed_spots(mon, 0, 1, 500, (12.3e-6, 0.0), (0.0, 0.0))
    assert mon.centred(1.0).reason == "PSD1 spot 12.3 um off centre (tolerance 5.0 um)"
    assert mon.centred(1.8).reason == "spots stale (0.8 s old)"
    feed_spots(mon, 1, 2, 500, (0.0, 0.0), (np.nan, np.nan))
    assert mon.centred(2.0).reason == "PSD2 spot invalid (NaN)"
    feed_spots(mon, 2, 2.1, 500, (0.0, 0.0), (0.0, 0.0))
    v = mon.centred(2.1)
    assert not v and "PSD2 spot invalid (NaN)" in v.reason       # still NaN within the window
    feed_spots(mon, 2.1, 2.5, 500, (0.0, 0.0), (0.0, 0.0))
    assert mon.centred(2.5)


def test_one_psd_missing_or_stale():
    mon = SpotMonitor(5e-6, 0.2)
    mon.add_one(1, 0.0, (0.0, 0.0))
    assert mon.centred(0.0).reason == "no PSD2 spot yet"
    mon.add_one(2, 0.0, (0.0, 0.0))
    mon.add_one(1, 1.0, (0.0, 0.0))
    assert mon.centred(1.0).reason == "PSD2 spot stale (1.0 s old)"


# ---------------------------------------------------------------------- log


def js(i, placement="placement_1"):
    return JointSet(NAMES, tuple(Q0 + 1e-3 * i), 1_000_000_000 + i, placement, spot1_m=(1e-7, -2e-7),
                    spot2_m=(0.0, 3e-7))


def test_log_append_is_fsynced(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd))[1])
    log = JointSetLog(tmp_path)
    before = len(synced)
    log.append(js(1))
    assert len(synced) == before + 1
    # Readable by another reader immediately, without closing.
    assert len(read_log(log.path)) == 1
    log.close()


def test_unique_run_directories(tmp_path):
    when = datetime(2025, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
    a = JointSetLog(tmp_path / "runs", now=when)
    b = JointSetLog(tmp_path / "runs", now=when)
    c = JointSetLog(tmp_path / "runs")
    assert len({a.run_dir, b.run_dir, c.run_dir}) == 3
    assert a.run_dir.name == "20250102T030405Z_001" and b.run_dir.name == "20250102T030405Z_002"
    a.append(js(1))
    a.close()
    # An existing run is never touched by a new log.
    d = JointSetLog(tmp_path / "runs", now=when)
    assert d.run_dir.name == "20250102T030405Z_003"
    assert len(read_log(a.run_dir)) == 1
    for x in (b, c, d):
        x.close()


def test_round_trip(tmp_path):
    with JointSetLog(tmp_path) as log:
        for i in range(5):
            log.append(js(i, "placement_1" if i < 3 else "placement_2"))
    data = read_log(log.path)
    assert isinstance(data, JointSets) and len(data) == 5
    assert data.joint_names == NAMES
    assert np.array_equal(data.q_rad[4], Q0 + 4e-3)          # exact: floats round-trip through JSON
    assert data.placements == ("placement_1",) * 3 + ("placement_2",) * 2
    assert data.stamps_ns == tuple(1_000_000_000 + i for i in range(5))
    line = json.loads(log.path.read_text().splitlines()[0])
    assert set(line) >= {"names", "positions", "stamp_ns", "placement"}


def test_reordered_names(tmp_path):
    with JointSetLog(tmp_path) as log:
        log.append(js(0))
        log.append(JointSet(NAMES[::-1], tuple((Q0 + 1e-3)[::-1]), 5, "placement_1"))
    data = read_log(log.run_dir)
    assert np.array_equal(data.q_rad[1], Q0 + 1e-3)


def test_truncated_last_line_is_skipped(tmp_path):
    with JointSetLog(tmp_path) as log:
        for i in range(3):
            log.append(js(i))
    with open(log.path, "a") as fh:
        fh.write('{"names": ["joint_1", "joi')          # the recorder died mid-line
    with pytest.warns(LogWarning, match="truncated"):
        data = read_log(log.path)
    assert len(data) == 3
    seen = []
    assert len(read_log(log.path, warn=seen.append)) == 3 and "line 4" in seen[0]


def test_malformed_middle_line_raises_with_line_number(tmp_path):
    with JointSetLog(tmp_path) as log:
        for i in range(3):
            log.append(js(i))
    lines = log.path.read_text().splitlines()
    lines[1] = lines[1].replace('"placement_1"', '""')
    log.path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="line 2"):
        read_log(log.path)
    lines[1] = "{not json"
    log.path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="line 2"):
        read_log(log.path)


@pytest.mark.parametrize("bad", [
    '{"names": ["a"], "positions": [1.0, 2.0], "stamp_ns": 1, "placement": "p"}',
    '{"names": ["joint_1","joint_2","joint_3","joint_4","joint_5","joint_6"], '
    '"positions": [1, 2, 3, 4, 5, NaN], "stamp_ns": 1, "placement": "p"}',
    '[1, 2, 3]',
])
def test_malformed_complete_last_line_raises(tmp_path, bad):
    with JointSetLog(tmp_path) as log:
        log.append(js(0))
    with open(log.path, "a") as fh:
        fh.write(bad + "\n")
    with pytest.raises(DataError, match="line 2"):
        read_log(log.path)


def test_empty_or_missing_log(tmp_path):
    with JointSetLog(tmp_path) as log:
        pass
    with pytest.raises(DataError, match="no joint sets"):
        read_log(log.path)
    with pytest.raises(DataError, match="no such"):
        read_log(tmp_path / "nope.jsonl")


def test_unwritable_directory(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError):
        JointSetLog(tmp_path / "file" / "runs")


# --------------------------------------------------------------- placements


def test_placement_labels():
    p = PlacementLabels("placement")
    assert p.current == "placement_1"
    assert p.next() == "placement_2" and p.current == "placement_2"
    assert PlacementLabels("stand").next() == "stand_2"
    with pytest.raises(InputError):
        PlacementLabels("  ")
