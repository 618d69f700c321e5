"""io.rosbags_compat: the rosbags internals we use exist with their kind, or we refuse loudly."""

import ast
from pathlib import Path

import numpy as np
import pytest
from packaging.specifiers import SpecifierSet
from packaging.version import Version
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.errors import DependencyError
from dual_psd_calib.io import rosbags_compat as compat
from dual_psd_calib.io.bag import write_joint_sets
from dual_psd_calib.io.live_bag import LiveBag

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
STORAGE_CLASS = {"sqlite3": Sqlite3Writer, "mcap": McapWriter}
# What live_bag/bag reach into (written out here, not read from the module's table, so that the
# table cannot lose an entry unnoticed).
WRITER_ATTRS = ("counts", "min_timestamp", "max_timestamp", "connections", "custom_data", "version",
                "storage_plugin")
STORAGE_ATTRS = {"sqlite3": ("path", "conn", "cursor"), "mcap": ("path", "bio", "chunk", "close_chunk", "compression")}


def _setup_requirement(name: str) -> str:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "install_requires":
            for req in ast.literal_eval(node.value):
                if req.startswith(name):
                    return req[len(name):]
    raise AssertionError(f"{name} is not in setup.py's install_requires")


def test_setup_pins_rosbags_to_the_tested_patch_releases():
    pin = SpecifierSet(_setup_requirement("rosbags"))
    assert pin == SpecifierSet(compat.TESTED)
    assert Version(compat.ROSBAGS_VERSION) in pin, "the installed rosbags is outside the range setup.py pins"
    installed = Version(compat.ROSBAGS_VERSION)
    major, minor, patch = installed.release[:3]
    assert f"{major}.{minor}.{patch + 1}" in pin                 # patch releases: allowed
    assert f"{major}.{minor + 1}.0" not in pin                   # the next minor release: not
    assert f"{major}.{minor}.{patch - 1}" not in pin if patch else True


def _opened(tmp_path, storage):
    w = Writer(tmp_path / f"bag_{storage}", version=9, storage_plugin=PLUGINS[storage])
    w.open()
    return w


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_the_installed_rosbags_passes(tmp_path, storage):
    w = _opened(tmp_path, storage)
    try:
        compat.check_writer(w)
    finally:
        w.close()


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("attr", WRITER_ATTRS)
def test_a_missing_writer_attribute_is_named(tmp_path, storage, attr):
    w = _opened(tmp_path, storage)
    try:
        delattr(w, attr)
        with pytest.raises(DependencyError) as err:
            compat.check_writer(w)
    finally:
        w.storage.abort()
    text = str(err.value)
    assert f"rosbags {compat.ROSBAGS_VERSION} is not compatible" in text
    assert f"Writer.{attr} does not exist" in text
    assert compat.TESTED in text and "\n" not in text


@pytest.mark.parametrize("storage,attr", [(s, a) for s, attrs in STORAGE_ATTRS.items() for a in attrs])
def test_a_missing_storage_attribute_is_named(tmp_path, storage, attr):
    w = _opened(tmp_path, storage)
    own = attr in vars(w.storage)
    saved = getattr(w.storage, attr)
    # Gone, as a rename in a new rosbags would leave it (a method lives on the class: shadowed by None).
    if own:
        delattr(w.storage, attr)
    else:
        setattr(w.storage, attr, None)
    try:
        owner = rf"Writer\.storage \({STORAGE_CLASS[storage].__name__}\)"
        expected = rf"rosbags {compat.ROSBAGS_VERSION} .*{owner}\.{attr} (does not exist|is)"
        with pytest.raises(DependencyError, match=expected):
            compat.check_writer(w)
    finally:
        if own:
            setattr(w.storage, attr, saved)
        else:
            delattr(w.storage, attr)
        w.abort()


@pytest.mark.parametrize("attr,value,kind", [("counts", [], "list"), ("min_timestamp", 0.5, "float"),
                                             ("storage_plugin", "sqlite3", "str")])
def test_an_attribute_of_another_kind_is_named(tmp_path, attr, value, kind):
    w = _opened(tmp_path, "sqlite3")
    setattr(w, attr, value)
    with pytest.raises(DependencyError, match=rf"Writer\.{attr} is {kind} \(expected "):
        compat.check_writer(w)
    w.storage.abort()


def _without_cursor(monkeypatch):
    init = Sqlite3Writer.__init__

    def init_then_rename(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self._cursor = self.__dict__.pop("cursor")      # what a rename in a new rosbags looks like
    monkeypatch.setattr(Sqlite3Writer, "__init__", init_then_rename)


def test_live_bag_refuses_an_incompatible_rosbags_and_leaves_nothing(tmp_path, monkeypatch):
    _without_cursor(monkeypatch)
    with pytest.raises(DependencyError, match=r"Writer\.storage \(Sqlite3Writer\)\.cursor does not exist"):
        LiveBag(tmp_path, storage="sqlite3")
    assert list(tmp_path.iterdir()) == []


def test_write_joint_sets_refuses_an_incompatible_rosbags_and_leaves_nothing(tmp_path, monkeypatch):
    _without_cursor(monkeypatch)
    sets = JointSets(q_rad=np.zeros((1, 6)), placements=("P1",), joint_names=tuple(f"j{i}" for i in range(6)))
    with pytest.raises(DependencyError, match=r"\.cursor does not exist"):
        write_joint_sets(tmp_path / "bag", sets)
    assert list(tmp_path.iterdir()) == []
