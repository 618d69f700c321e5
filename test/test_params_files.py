"""The packaged params files are the nodes' own declarations: generated from them, and checked here."""

from pathlib import Path

import pytest
import yaml

from dual_psd_calib.nodes.params_files import NODES, node_specs, render

CONFIG = Path(__file__).resolve().parent.parent / "config"


@pytest.mark.parametrize("name", sorted(NODES))
def test_params_file_matches_the_node(ros, tmp_path, name):
    specs = node_specs(name, ros.context, tmp_path)
    text = (CONFIG / f"{name}.params.yaml").read_text()
    assert text == render(name, specs), (f"config/{name}.params.yaml differs from {name}'s declarations: "
                                         "run python -m dual_psd_calib.nodes.params_files")
    # And it is what rclpy reads: every value at its declared default, keyed for any namespace.
    raw = yaml.safe_load(text)
    assert list(raw) == [f"/**/{name}"]
    values = raw[f"/**/{name}"]["ros__parameters"]
    assert set(values) == set(specs)
    for pname, spec in specs.items():
        default = spec.default if isinstance(spec.default, (bool, int, float, str, list, tuple)) else []
        v = values[pname]
        if isinstance(default, float):
            assert isinstance(v, float) and v == pytest.approx(default, rel=1e-15), pname   # not a string
        else:
            assert v == (list(default) if isinstance(default, tuple) else default), pname


def test_render_marks_read_only_and_ranges():
    from dual_psd_calib.nodes.common import ParameterSpec
    text = render("x", {"a": ParameterSpec(2e-6, 1e-9, 1.0, None, True, "a tolerance [m]"),
                        "b": ParameterSpec(True, None, None, None, False, "a switch")})
    assert "a: 2.0e-06" in text and "Range 1e-09 .. 1." in text and "Read-only" in text and "b: true" in text
