"""config/<node>.params.yaml, generated from each node's parameter table (name, default, description, range).

Every node declares its parameters from one table, ``PARAMETERS`` in its module
(:func:`~.common.declare_table`); the packaged params files are written from the tables, without
starting a node (``python -m dual_psd_calib.nodes.params_files`` rewrites them, ``--check`` only
compares), and tests check that the files match the tables and each node declares its table, so a
file cannot drift from its node.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import textwrap
from pathlib import Path

from .common import ParameterSpec, ParameterTable

# node name: (module, class). Every executable node of the package; the module's PARAMETERS is its table.
NODES = {
    "sim_robot": ("dual_psd_calib.nodes.sim_robot", "SimRobot"),
    "psd_driver": ("dual_psd_calib.nodes.psd_driver", "PSDDriver"),
    "fake_psd_device": ("dual_psd_calib.nodes.fake_psd_device", "FakePSDDevice"),
    "aimer": ("dual_psd_calib.nodes.aimer", "AimerNode"),
    "recorder": ("dual_psd_calib.nodes.recorder", "Recorder"),
    "calibration_service": ("dual_psd_calib.nodes.calibration_service", "CalibrationService"),
    "bag_replay": ("dual_psd_calib.nodes.bag_replay", "BagReplay"),
}


def table(name: str) -> ParameterTable:
    """The parameter table of node ``name``: what it declares with its defaults."""
    return importlib.import_module(NODES[name][0]).PARAMETERS


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if not math.isfinite(v):
            return json.dumps(str(v))
        text = repr(float(v))
        mantissa, _, exp = text.partition("e")
        # YAML 1.1 (PyYAML, rcl) reads 2e-06 as a string: the mantissa needs its point.
        return text if not exp or "." in mantissa else f"{mantissa}.0e{exp}"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return "[]"                                   # a typed empty array (rclpy Parameter.Type)


def _range(spec: ParameterSpec) -> str:
    if spec.lo is not None and spec.hi is not None and not isinstance(spec.default, bool):
        return f" Range {spec.lo:g} .. {spec.hi:g}."
    return ""


def render(name: str, specs: ParameterTable) -> str:
    """The params file of node ``name``: every parameter at its default, its description as a comment."""
    out = [f"# Parameters of the {name} node, at their defaults (SI units). Generated from the node's",
           "# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.",
           f"#   ros2 run dual_psd_calib {name} --ros-args --params-file {name}.params.yaml",
           "# Keyed /**/<node>: it applies under any namespace.",
           f"/**/{name}:", "  ros__parameters:"]
    for spec in specs:
        text = spec.text.rstrip(".")
        text = (text + "." if text else "") + _range(spec) + (" Read-only (set at start-up)." if spec.read_only else "")
        out += ["    # " + line for line in textwrap.wrap(text, 100)]
        out.append(f"    {spec.name}: {_value(spec.default)}")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(Path(__file__).resolve().parents[2] / "config"),
                        help="the directory of the params files (default: the package's config/)")
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when a file differs")
    args = parser.parse_args(argv)
    differ = []
    for name in NODES:
        text = render(name, table(name))
        path = Path(args.config) / f"{name}.params.yaml"
        if not path.is_file() or path.read_text() != text:
            differ.append(path.name)
            if not args.check:
                path.write_text(text)
    print(("differ: " if args.check else "written: ") + (", ".join(differ) or "none"))
    return 1 if args.check and differ else 0


if __name__ == "__main__":
    sys.exit(main())
