"""config/<node>.params.yaml, generated from what each node declares (name, default, description, range).

The declarations in the nodes are the one table; the packaged params files are written from them
(``python -m dual_psd_calib.nodes.params_files`` rewrites them, ``--check`` only compares), and a
test checks that the files match, so a file cannot drift from its node.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import tempfile
import textwrap
from pathlib import Path

from .common import ParameterSpec, declared

# node name: (module, class). Every executable node of the package.
NODES = {
    "sim_robot": ("dual_psd_calib.nodes.sim_robot", "SimRobot"),
    "psd_driver": ("dual_psd_calib.nodes.psd_driver", "PSDDriver"),
    "fake_psd_device": ("dual_psd_calib.nodes.fake_psd_device", "FakePSDDevice"),
    "aimer": ("dual_psd_calib.nodes.aimer", "AimerNode"),
    "recorder": ("dual_psd_calib.nodes.recorder", "Recorder"),
    "calibration_service": ("dual_psd_calib.nodes.calibration_service", "CalibrationService"),
    "bag_replay": ("dual_psd_calib.nodes.bag_replay", "BagReplay"),
}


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


def render(name: str, specs: dict[str, ParameterSpec]) -> str:
    """The params file of node ``name``: every parameter at its default, its description as a comment."""
    out = [f"# Parameters of the {name} node, at their defaults (SI units). Generated from the node's",
           "# declarations by `python -m dual_psd_calib.nodes.params_files`: edit the node, not this file.",
           f"#   ros2 run dual_psd_calib {name} --ros-args --params-file {name}.params.yaml",
           "# Keyed /**/<node>: it applies under any namespace.",
           f"/**/{name}:", "  ros__parameters:"]
    for pname, spec in specs.items():
        text = spec.description.rstrip(".")
        text = (text + "." if text else "") + _range(spec) + (" Read-only (set at start-up)." if spec.read_only else "")
        out += ["    # " + line for line in textwrap.wrap(text, 100)]
        out.append(f"    {pname}: {_value(spec.default)}")
    return "\n".join(out) + "\n"


def node_specs(name: str, context, workdir: Path) -> dict[str, ParameterSpec]:
    """What node ``name`` declares: it is constructed (in ``context``, overrides only where it cannot start
    without them) and destroyed again."""
    from rclpy.parameter import Parameter
    module, cls = NODES[name]
    overrides = []
    if name == "bag_replay":                        # it needs a bag to start: a small one
        import numpy as np

        from ..core.jointsets import JointSets
        from ..io.bag import write_joint_sets
        bag = workdir / "bag"
        if not bag.exists():
            write_joint_sets(bag, JointSets(np.zeros((3, 6)), ("p",) * 3))
        overrides.append(Parameter("bag", value=str(bag)))
    if name in ("recorder", "calibration_service"):
        overrides.append(Parameter("output_dir", value=str(workdir / name)))
    node = getattr(importlib.import_module(module), cls)(context=context, parameter_overrides=overrides)
    try:
        specs = dict(declared(node))
    finally:
        if hasattr(node, "shutdown"):
            node.shutdown()
        node.destroy_node()
    return specs


def main(argv: list[str] | None = None) -> int:
    import rclpy
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(Path(__file__).resolve().parents[2] / "config"),
                        help="the directory of the params files (default: the package's config/)")
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when a file differs")
    args = parser.parse_args(argv)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=[])
    differ = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for name in NODES:
                text = render(name, node_specs(name, ctx, Path(tmp)))
                path = Path(args.config) / f"{name}.params.yaml"
                if not path.is_file() or path.read_text() != text:
                    differ.append(path.name)
                    if not args.check:
                        path.write_text(text)
    finally:
        rclpy.try_shutdown(context=ctx)
    print(("differ: " if args.check else "written: ") + (", ".join(differ) or "none"))
    return 1 if args.check and differ else 0


if __name__ == "__main__":
    sys.exit(main())
