"""Issue 13: faults and bad input found by an adversarial run. One test (or more) per finding, named itemNN."""

import os
from pathlib import Path

import numpy as np
import pytest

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
    from dual_psd_calib.core.simcell import simulate_campaign
    from dual_psd_calib.io.bag import write_joint_sets
    from dual_psd_calib.report.html import build_report
    bag = write_joint_sets(tmp_path / "bag", simulate_campaign(cell, np.random.default_rng(2)).joint_sets)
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
