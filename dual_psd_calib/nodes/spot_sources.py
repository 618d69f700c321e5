"""The ROS side of psd_driver's (and fake_psd_device's) spot sources: parameters in, core sources built.

The sources themselves are plain Python: the virtual device of the sim cell
(:class:`~dual_psd_calib.sim.spot_source.SimSpotSource`) and the serial device
(:class:`~dual_psd_calib.device.serial_source.SerialSpotSource`). Here: their parameter tables, declared
and read, the joint-state subscription of the sim source, the node's clock and logger handed to them,
their run-time parameters through the node's parameter callbacks, their health as a diagnostic level.

The sim source samples on the node's clock (sim time with ``use_sim_time:=true``, followed when it is
set at run time); the serial source on the device's own time (a real device samples in real time),
stamped on the node's clock.
"""

from __future__ import annotations

from typing import Callable

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from ..core.sensors import QuadrantPSD
from ..core.timebase import Timebase
from ..device.sampling import Emit, SpotSource
from ..device.serial_source import SerialSpotSource
from ..device.spots import DeviceConfig
from ..errors import InputError
from ..sim.simcell import load_cell
from ..sim.spot_source import SimSpotSource
from .common import (
    ERROR,
    OK,
    SIM_TRUE_JOINT_STATES,
    STREAM_IN,
    ParameterSpec,
    ParameterTable,
    declare_table,
    declared,
    node_timebase,
    on_clock_change,
    value_problem,
)

#: The quadrant model of each PSD (frame_format quadrant): psd_driver's serial source reads the currents
#: with it, fake_psd_device writes them with it.
QUADRANT_MODEL: ParameterTable = tuple(spec for k in (1, 2) for spec in (
    ParameterSpec(f"psd{k}_spot_radius_m", 1e-3, f"quadrant model of PSD{k}: 1/e^2 spot radius [m] "
                  "(frame_format quadrant)", lo=1e-6, hi=0.05, read_only=True),
    ParameterSpec(f"psd{k}_gap_m", 0.0, f"quadrant model of PSD{k}: gap between quadrants [m]", lo=0.0, hi=0.01,
                  read_only=True),
    ParameterSpec(f"psd{k}_gains", [1.0, 1.0, 1.0, 1.0], f"quadrant model of PSD{k}: relative gains of quadrants "
                  "A, B, C, D", read_only=True),
    ParameterSpec(f"psd{k}_half_width_m", 5e-3, f"quadrant model of PSD{k}: half side of the active area [m]",
                  lo=1e-5, hi=0.1, read_only=True),
))


def quadrant_models(p: dict) -> tuple[QuadrantPSD, QuadrantPSD]:
    """PSD1's and PSD2's quadrant model from the values of :data:`QUADRANT_MODEL`."""
    return tuple(QuadrantPSD(spot_radius_m=p[f"psd{k}_spot_radius_m"], gap_m=p[f"psd{k}_gap_m"],
                             gains=tuple(p[f"psd{k}_gains"]), half_width_m=p[f"psd{k}_half_width_m"])
                 for k in (1, 2))


#: The serial line of the real device (contract), read by :func:`serial_source`.
SERIAL_SOURCE: ParameterTable = (
    ParameterSpec("port", "/dev/ttyUSB0", "serial device path (mode serial)", read_only=True),
    ParameterSpec("baudrate", 115200, "serial baud rate (mode serial)", lo=1, hi=10_000_000, read_only=True),
    ParameterSpec("frame_format", "psd2", "serial frame format (mode serial)", choices=("psd2", "quadrant"),
                  read_only=True),
    ParameterSpec("min_intensity", 1.0, "a spot whose sum signal (or sum of quadrant currents) is below this is "
                  "invalid: NaN (mode serial)", lo=0.0, hi=1e12),
    ParameterSpec("reconnect_period_s", 0.5, "retry opening a lost or missing port this often [s] (mode serial)",
                  lo=0.05, hi=1.0, read_only=True),
    ParameterSpec("silence_timeout_s", 0.5, "port open but no valid frame for this long: ERROR [s] (mode serial)",
                  lo=0.01, hi=60.0),
) + QUADRANT_MODEL

# The sim source's table in two parts: the cell first, as the cell it names gives joint_names its default
# (the model's names; in the table, for the params files, the packaged cell's).
_SIM_CELL: ParameterTable = (
    ParameterSpec("cell_file", "", "sim cell YAML ('' = the packaged config/sim_cell.yaml)", read_only=True),
)
_SIM_SPOTS: ParameterTable = (
    ParameterSpec("placement", "", "device placement label of the sim cell ('' = the first; may be changed at "
                  "run time)"),
    ParameterSpec("noise_m", -1.0, "PSD reading noise, 1-sigma per axis [m] (< 0 = the cell's psd_noise_m)",
                  lo=-1.0, hi=1e-3),
    ParameterSpec("rate_hz", 500.0, "spot publish rate [Hz]", lo=1.0, hi=5000.0),
    ParameterSpec("stale_timeout_s", 0.5, "a joint state older than this gives NaN spots [s]", lo=1e-3, hi=60.0),
    ParameterSpec("joint_states_topic", SIM_TRUE_JOINT_STATES, "joint states the virtual PSD sees (sim: the "
                  "arm's true, noise-free positions)", read_only=True),
    ParameterSpec("seed", -1, "seed of the PSD noise (-1 = from the cell's seed)", lo=-1, hi=2**31 - 1,
                  read_only=True),
    ParameterSpec("saturation_m", 0.0, "readings clip at +-this [m] (0 = no saturation)", lo=0.0, hi=0.1,
                  read_only=True),
    ParameterSpec("joint_names", list(load_cell().model.joint_names), "the six joint names, in model order",
                  read_only=True),
)
#: The virtual dual-PSD of the sim cell, declared by :func:`sim_source`.
SIM_SOURCE: ParameterTable = _SIM_CELL + _SIM_SPOTS


def node_log(node: Node) -> Callable[[str, str], None]:
    """A core source's ``log(level, text)`` onto the node's logger.

    One call site per severity: rclpy's logger refuses a second severity from the same line."""
    logger = node.get_logger()

    def log(level: str, text: str) -> None:
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)
    return log


def node_clock_ns(node: Node) -> Callable[[], int]:
    """The node's clock [ns]: sim time with use_sim_time:=true, else the system clock."""
    clock = node.get_clock()
    return lambda: clock.now().nanoseconds


class NodeSource:
    """A core spot source on a node.

    ``check_parameters`` / ``apply_parameters`` are the node's set-parameters callbacks: a change of
    one of the source's run-time parameters (or of ``extra_runtime``, the node's own) is checked against
    its declaration and by the source, then applied; a change of any other declared parameter is
    refused (e.g. a serial one in mode sim), so a change is never accepted and then ignored.

    ``time`` is the clock the source samples on (its rate is per second of it): the steady clock, unless
    the source is on the node's clock; replaced, not changed, when that clock changes.
    """

    def __init__(self, node: Node, source: SpotSource, extra_runtime: frozenset[str] = frozenset(),
                 time: Timebase | None = None):
        self._node = node
        self.source = source
        self.time = Timebase.steady() if time is None else time
        self.mode = source.mode
        self.runtime_parameters = frozenset(source.runtime_parameters) | frozenset(extra_runtime)

    def start(self) -> None:
        self.source.start()

    def close(self) -> None:
        self.source.close()

    def expected_rate_hz(self) -> float | None:
        return self.source.expected_rate_hz()

    def status(self) -> tuple[int, str, dict]:
        """(level, message, values) for /diagnostics."""
        h = self.source.health()
        return (OK if h.ok else ERROR), h.message, dict(h.values)

    def check_parameters(self, params: list[Parameter]) -> SetParametersResult:
        specs = declared(self._node)
        for p in params:
            if p.name in self.runtime_parameters:
                reason = value_problem(specs[p.name], p.value) if p.name in specs else ""
                reason = reason and f"parameter {p.name}: {reason}"
                if not reason and p.name in self.source.runtime_parameters:
                    reason = self.source.problem(p.name, p.value)
                if reason:
                    return SetParametersResult(successful=False, reason=reason)
            elif p.name in specs:
                return SetParametersResult(successful=False, reason=(
                    f"parameter {p.name} cannot be changed at run time in mode {self.mode}; restart the node "
                    "with the new value"))
        return SetParametersResult(successful=True)

    def apply_parameters(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name in self.source.runtime_parameters:
                self.source.set(p.name, p.value)


def sim_source(node: Node, emit: Emit, extra_runtime: frozenset[str] = frozenset()) -> NodeSource:
    """The virtual dual-PSD of the sim cell, looking at the arm's true joint positions (its parameters,
    :data:`SIM_SOURCE`, declared on ``node``; its joint states subscribed), sampled on the node's clock."""
    cell = load_cell(declare_table(node, _SIM_CELL)["cell_file"] or None)
    p = declare_table(node, _SIM_SPOTS, defaults={"joint_names": list(cell.model.joint_names)})
    tb = node_timebase(node)
    source = SimSpotSource(cell, emit, placement=p["placement"], noise_m=p["noise_m"], rate_hz=p["rate_hz"],
                           stale_timeout_s=p["stale_timeout_s"], joint_names=p["joint_names"], seed=p["seed"],
                           saturation_m=p["saturation_m"], clock_ns=node_clock_ns(node), timebase=tb,
                           log=node_log(node), topic=node.resolve_topic_name(p["joint_states_topic"]),
                           alive=node.context.ok)
    node.create_subscription(JointState, p["joint_states_topic"],
                             lambda m: source.on_joint_state(m.name, m.position), STREAM_IN)
    ns = NodeSource(node, source, extra_runtime, time=tb)

    def clock_changed() -> None:
        ns.time = node_timebase(node)
        source.use_timebase(ns.time)
    on_clock_change(node, clock_changed)
    return ns


def serial_source(node: Node, emit: Emit, p: dict) -> NodeSource:
    """The real device on a serial port, from the values of :data:`SERIAL_SOURCE` (declared by psd_driver
    in every mode)."""
    try:
        quads = quadrant_models(p)
        config = DeviceConfig(frame_format=p["frame_format"], min_intensity=p["min_intensity"],
                              quadrant1=quads[0], quadrant2=quads[1])
    except InputError as exc:
        raise InputError(f"psd_driver serial parameters: {exc}") from None
    port = str(p["port"])
    if not port:
        raise InputError("parameter port: empty (the serial device path, e.g. /dev/ttyUSB0)")
    source = SerialSpotSource(config, port, int(p["baudrate"]), emit, retry_s=float(p["reconnect_period_s"]),
                              silence_timeout_s=float(p["silence_timeout_s"]), clock_ns=node_clock_ns(node),
                              log=node_log(node), alive=node.context.ok)
    return NodeSource(node, source)


#: mode -> factory(node, emit, psd_driver's parameter values) of its spot source (the sim source declares
#: its own parameters, only in its mode: their defaults depend on the cell)
SOURCES: dict[str, Callable[[Node, Emit, dict], NodeSource]] = {
    "sim": lambda node, emit, _p: sim_source(node, emit), "serial": serial_source}
