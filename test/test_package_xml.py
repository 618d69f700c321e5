"""package.xml: every third-party module imported at run time has a valid rosdep key declared."""

import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Top-level import name -> the rosdep key that provides it (ROS packages are their own keys).
ROSDEP_KEY = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "ruamel": "python3-ruamel.yaml",
    "serial": "python3-serial",
    "matplotlib": "python3-matplotlib",
    "rosbags": "python3-rosbags-pip",
    "rclpy": "rclpy",
    "launch": "launch",
    "launch_ros": "launch_ros",
    "ament_index_python": "ament_index_python",
    **{m: m for m in ("builtin_interfaces", "diagnostic_msgs", "geometry_msgs", "rcl_interfaces",
                      "rosgraph_msgs", "visualization_msgs", "sensor_msgs", "std_msgs", "std_srvs",
                      "trajectory_msgs")},
}
# Names that look like keys but that rosdep does not resolve (it stops at them): the PyPI name
# of rosbags, the build type named as a build tool, and the setup.py spellings.
INVALID_KEYS = {"rosbags", "ament_python", "pyyaml", "PyYAML", "pyserial", "ruamel.yaml", "python3-ruamel-yaml",
                "python3-rosbags"}


def _guarded(tree: ast.AST) -> set[int]:
    """Line numbers of imports inside ``try: ... except ImportError`` (optional at run time)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
                isinstance(h.type, ast.Name) and h.type.id in ("ImportError", "ModuleNotFoundError")
                for h in node.handlers):
            for inner in node.body:
                lines.update(n.lineno for n in ast.walk(inner) if isinstance(n, (ast.Import, ast.ImportFrom)))
    return lines


def run_time_imports() -> dict[str, str]:
    """Top-level third-party modules imported by the package and its launch files -> one file importing it."""
    found: dict[str, str] = {}
    files = sorted((ROOT / "dual_psd_calib").rglob("*.py")) + sorted((ROOT / "launch").glob("*.py"))
    assert len(files) > 20
    for f in files:
        tree = ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
        optional = _guarded(tree)
        for node in ast.walk(tree):
            if node.lineno in optional if isinstance(node, (ast.Import, ast.ImportFrom)) else True:
                continue
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if node.level == 0 and node.module else []
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top != "dual_psd_calib":
                    found.setdefault(top, str(f.relative_to(ROOT)))
    return found


def declared(package_xml: Path = ROOT / "package.xml") -> dict[str, list[str]]:
    root = ET.parse(package_xml).getroot()
    out: dict[str, list[str]] = {}
    for el in root:
        if el.tag.endswith("depend"):
            out.setdefault(el.text.strip(), []).append(el.tag)
    return out


def undeclared(package_xml: Path, imports) -> dict[str, str]:
    """Import name -> rosdep key, for the imports ``package_xml`` declares no run-time dependency for."""
    deps = declared(package_xml)
    return {m: ROSDEP_KEY[m] for m in imports if not {"exec_depend", "depend"} & set(deps.get(ROSDEP_KEY[m], []))}


def test_every_run_time_import_has_a_declared_dependency():
    imports = run_time_imports()
    assert {"numpy", "rclpy", "rosbags", "ruamel", "launch_ros"} <= set(imports)   # the walk sees the package
    assert "apsw" not in imports            # imported only under try/except ImportError (rosbags brings it)
    unknown = {m: f for m, f in imports.items() if m not in ROSDEP_KEY}
    assert not unknown, f"imported at run time, no rosdep key known here (add it to ROSDEP_KEY): {unknown}"
    missing = undeclared(ROOT / "package.xml", imports)
    assert not missing, f"package.xml lacks <exec_depend> for: {missing}"


def test_no_declared_key_is_a_known_invalid_one():
    deps = declared()
    assert not INVALID_KEYS & set(deps), sorted(INVALID_KEYS & set(deps))
    assert "buildtool_depend" not in {tag for tags in deps.values() for tag in tags}, \
        "an ament_python package needs no build tool dependency (ament_python is not a rosdep key)"


def test_a_missing_dependency_is_found(tmp_path):
    """The check can fail: package.xml without ruamel's key, or with it only as a test dependency."""
    text = (ROOT / "package.xml").read_text()
    for k, changed in enumerate([text.replace("<exec_depend>python3-ruamel.yaml</exec_depend>", ""),
                                 text.replace("<exec_depend>python3-ruamel.yaml</exec_depend>",
                                              "<test_depend>python3-ruamel.yaml</test_depend>")]):
        assert changed != text
        (tmp_path / f"package{k}.xml").write_text(changed)
        assert undeclared(tmp_path / f"package{k}.xml", run_time_imports()) == {"ruamel": "python3-ruamel.yaml"}


def test_no_dependency_is_declared_twice():
    deps = declared()
    twice = {key: tags for key, tags in deps.items() if len(tags) != len(set(tags))}
    assert not twice, twice


# Top-level import name -> the PyPI distribution that provides it (for pip installs: setup.py).
PYPI_NAME = {"numpy": "numpy", "scipy": "scipy", "yaml": "PyYAML", "ruamel": "ruamel.yaml", "serial": "pyserial",
             "matplotlib": "matplotlib", "rosbags": "rosbags"}


def test_setup_py_requires_every_non_ros_run_time_import():
    """A pip install (no rosdep) gets what the package imports too: ruamel.yaml is imported, not only rosbags'."""
    tree = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
    reqs = next(kw.value for node in ast.walk(tree) if isinstance(node, ast.Call)
                for kw in node.keywords if kw.arg == "install_requires")
    names = {ast.literal_eval(el).split(">")[0].split("<")[0].split("=")[0].strip() for el in reqs.elts}
    imports = run_time_imports()
    wanted = {PYPI_NAME[m] for m in imports if ROSDEP_KEY[m].startswith("python3-")}
    assert wanted == set(PYPI_NAME.values())          # the walk sees them all
    assert wanted <= names, sorted(wanted - names)
