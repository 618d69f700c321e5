"""The layout says what talks to what: the estimator never reads the simulator, the core never reads ROS."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "dual_psd_calib"
# Nodes that are the simulated cell (or build its device): the only ones that may read dual_psd_calib.sim.
SIM_NODES = {"sim_robot.py", "spot_sources.py"}


def _imports(path: Path) -> set[str]:
    """Every module a file imports, as absolute dotted names inside the package."""
    rel = path.relative_to(PKG.parent).with_suffix("").parts
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(rel[:-node.level]) if node.level <= len(rel) else []
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
    return out


def test_the_estimator_never_imports_the_simulator():
    offenders = []
    for sub in ("core", "io", "device", "report"):
        for f in (PKG / sub).rglob("*.py"):
            if any(m.startswith("dual_psd_calib.sim") for m in _imports(f)):
                offenders.append(str(f.relative_to(PKG)))
    for f in (PKG / "nodes").glob("*.py"):
        if f.name not in SIM_NODES and any(m.startswith("dual_psd_calib.sim") for m in _imports(f)):
            offenders.append(str(f.relative_to(PKG)))
    assert not offenders, offenders


def test_no_ros_below_the_nodes():
    ros = ("rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "std_srvs", "trajectory_msgs", "diagnostic_msgs",
           "rcl_interfaces", "builtin_interfaces", "visualization_msgs")
    offenders = []
    for sub in ("core", "io", "device", "report", "sim"):
        for f in (PKG / sub).rglob("*.py"):
            if any(m.split(".")[0] in ros for m in _imports(f)):
                offenders.append(str(f.relative_to(PKG)))
    assert not offenders, offenders


def test_the_checker_sees_relative_imports():
    """The checker itself: a relative import of the sim package from a core module would be caught."""
    mods = _imports(PKG / "sim" / "virtual_psd.py")
    assert "dual_psd_calib.sim.simcell" in mods and "dual_psd_calib.core.optics" in mods
