"""The packaged params files are the nodes' parameter tables: generated from them, and checked here;
and each node declares exactly its table."""

from pathlib import Path

import pytest
import yaml

from dual_psd_calib.nodes.params_files import NODES, render, table

CONFIG = Path(__file__).resolve().parent.parent / "config"


@pytest.mark.parametrize("name", sorted(NODES))
def test_params_file_matches_the_table(name):
    specs = table(name)
    text = (CONFIG / f"{name}.params.yaml").read_text()
    assert text == render(name, specs), (f"config/{name}.params.yaml differs from {name}'s parameter table: "
                                         "run python -m dual_psd_calib.nodes.params_files")
    # And it is what rclpy reads: every value at its declared default, keyed for any namespace.
    raw = yaml.safe_load(text)
    assert list(raw) == [f"/**/{name}"]
    values = raw[f"/**/{name}"]["ros__parameters"]
    assert list(values) == [spec.name for spec in specs]            # one row per name
    assert all(spec.description for spec in specs), [spec.name for spec in specs if not spec.description]
    for spec in specs:
        default = spec.default if isinstance(spec.default, (bool, int, float, str, list, tuple)) else []
        v = values[spec.name]
        if isinstance(default, float):
            assert isinstance(v, float) and v == pytest.approx(default, rel=1e-15), spec.name   # not a string
        else:
            assert v == (list(default) if isinstance(default, tuple) else default), spec.name


def _declared_by(name, context, workdir: Path, overrides=()):
    """What node ``name`` declares (ParameterSpecs, in order), constructed in ``context`` (with overrides only
    where it cannot start without them) and destroyed again; and that it has no parameter besides these (one
    declared past declare_table would be missing from its params file without a word) and rclpy's own."""
    import importlib

    import numpy as np
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from dual_psd_calib.core.jointsets import JointSets
    from dual_psd_calib.io.bag import write_joint_sets
    from dual_psd_calib.nodes.common import declared
    overrides = list(overrides)
    if name == "bag_replay":                        # it needs a bag to start: a small one
        bag = workdir / "bag"
        write_joint_sets(bag, JointSets(np.zeros((3, 6)), ("p",) * 3))
        overrides.append(Parameter("bag", value=str(bag)))
    if name in ("recorder", "calibration_service"):
        overrides.append(Parameter("output_dir", value=str(workdir / name)))
    bare = Node("bare", context=context)
    rclpy_own = set(bare.list_parameters([], 0).names)
    bare.destroy_node()
    module, cls = NODES[name]
    node = getattr(importlib.import_module(module), cls)(context=context, parameter_overrides=overrides)
    try:
        specs = declared(node)
        assert set(node.list_parameters([], 0).names) - rclpy_own == set(specs)
        return list(specs.values())
    finally:
        if hasattr(node, "shutdown"):
            node.shutdown()
        node.destroy_node()


@pytest.mark.parametrize("name", sorted(NODES))
def test_node_declares_its_table(ros, tmp_path, name):
    assert _declared_by(name, ros.context, tmp_path) == list(table(name))


def test_psd_driver_declares_the_sim_source_only_in_mode_sim(ros, tmp_path):
    from rclpy.parameter import Parameter

    from dual_psd_calib.nodes.psd_driver import DRIVER
    serial = _declared_by("psd_driver", ros.context, tmp_path, [
        Parameter("mode", value="serial"), Parameter("port", value=str(tmp_path / "no_such_port"))])
    assert serial == list(DRIVER)


def test_sim_source_joint_names_default_to_the_cells_model(ros, tmp_path):
    """A default that depends on what the node loaded: the joint names of the cell_file's robot model."""
    from rclpy.parameter import Parameter

    from dual_psd_calib.resources import config_path
    names = [f"axis_{i}" for i in range(1, 7)]
    model = yaml.safe_load(config_path("irb120.yaml").read_text())
    (tmp_path / "arm.yaml").write_text(yaml.safe_dump({**model, "joint_names": names}))
    cell = yaml.safe_load(config_path("sim_cell.yaml").read_text())
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump({**cell, "robot_model": "arm.yaml"}))
    specs = {s.name: s for s in _declared_by("fake_psd_device", ros.context, tmp_path,
                                              [Parameter("cell_file", value=str(tmp_path / "cell.yaml"))])}
    assert specs["joint_names"].default == names
    assert {s.name: s for s in table("fake_psd_device")}["joint_names"].default == [f"joint_{i}" for i in range(1, 7)]


def test_render_marks_read_only_and_ranges():
    from dual_psd_calib.nodes.common import ParameterSpec
    text = render("x", (ParameterSpec("a", 2e-6, "a tolerance [m]", lo=1e-9, hi=1.0, read_only=True),
                        ParameterSpec("b", True, "a switch"),
                        ParameterSpec("c", "p", "a choice", choices=("p", "q"))))
    assert "a: 2.0e-06" in text and "Range 1e-09 .. 1." in text and "Read-only" in text and "b: true" in text
    assert "# a choice (one of: p, q)." in text
