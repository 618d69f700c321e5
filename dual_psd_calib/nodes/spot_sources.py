"""The ROS side of psd_driver's (and fake_psd_device's) spot sources: parameters in, core sources built.

The sources themselves are plain Python: the virtual device of the sim cell
(:class:`~dual_psd_calib.sim.spot_source.SimSpotSource`) and the serial device
(:class:`~dual_psd_calib.device.serial_source.SerialSpotSource`). Here: their parameters declared and
read, the joint-state subscription of the sim source, the node's clock and logger handed to them,
their run-time parameters through the node's parameter callbacks, their health as a diagnostic level.
"""

from __future__ import annotations

from typing import Callable

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from ..core.sensors import QuadrantPSD
from ..device.sampling import Emit, SpotSource
from ..device.serial_source import SerialSpotSource
from ..device.spots import DeviceConfig
from ..errors import InputError
from ..sim.simcell import load_cell
from ..sim.spot_source import SimSpotSource
from .common import ERROR, OK, SIM_TRUE_JOINT_STATES, STREAM_IN, declare, declared, value_problem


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
    """

    def __init__(self, node: Node, source: SpotSource, extra_runtime: frozenset[str] = frozenset()):
        self._node = node
        self.source = source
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
    """The virtual dual-PSD of the sim cell, looking at the arm's true joint positions (its parameters
    declared on ``node``, its joint states subscribed)."""
    cell_file = declare(node, "cell_file", "", "sim cell YAML ('' = the packaged config/sim_cell.yaml)",
                        read_only=True)
    cell = load_cell(cell_file or None)
    placement = declare(node, "placement", "", "device placement label of the sim cell ('' = the first; "
                        "may be changed at run time)")
    noise = declare(node, "noise_m", -1.0, "PSD reading noise, 1-sigma per axis [m] "
                    "(< 0 = the cell's psd_noise_m)", lo=-1.0, hi=1e-3)
    rate = declare(node, "rate_hz", 500.0, "spot publish rate [Hz]", lo=1.0, hi=5000.0)
    stale = declare(node, "stale_timeout_s", 0.5, "a joint state older than this gives NaN spots [s]",
                    lo=1e-3, hi=60.0)
    topic = declare(node, "joint_states_topic", SIM_TRUE_JOINT_STATES, "joint states the virtual PSD "
                    "sees (sim: the arm's true, noise-free positions)", read_only=True)
    seed = declare(node, "seed", -1, "seed of the PSD noise (-1 = from the cell's seed)", lo=-1,
                   hi=2**31 - 1, read_only=True)
    sat = declare(node, "saturation_m", 0.0, "readings clip at +-this [m] (0 = no saturation)",
                  lo=0.0, hi=0.1, read_only=True)
    names = declare(node, "joint_names", list(cell.model.joint_names), "the six joint names, in "
                    "model order", read_only=True)
    source = SimSpotSource(cell, emit, placement=placement, noise_m=noise, rate_hz=rate, stale_timeout_s=stale,
                           joint_names=names, seed=seed, saturation_m=sat, clock_ns=node_clock_ns(node),
                           log=node_log(node), topic=node.resolve_topic_name(topic), alive=node.context.ok)
    node.create_subscription(JointState, topic, lambda m: source.on_joint_state(m.name, m.position), STREAM_IN)
    return NodeSource(node, source, extra_runtime)


def serial_source(node: Node, emit: Emit) -> NodeSource:
    """The real device on a serial port, from the parameters psd_driver declared."""
    def get(name):
        return node.get_parameter(name).value
    try:
        quads = [QuadrantPSD(spot_radius_m=get(f"psd{k}_spot_radius_m"), gap_m=get(f"psd{k}_gap_m"),
                             gains=tuple(get(f"psd{k}_gains")), half_width_m=get(f"psd{k}_half_width_m"))
                 for k in (1, 2)]
        config = DeviceConfig(frame_format=get("frame_format"), min_intensity=get("min_intensity"),
                              quadrant1=quads[0], quadrant2=quads[1])
    except InputError as exc:
        raise InputError(f"psd_driver serial parameters: {exc}") from None
    port = str(get("port"))
    if not port:
        raise InputError("parameter port: empty (the serial device path, e.g. /dev/ttyUSB0)")
    source = SerialSpotSource(config, port, int(get("baudrate")), emit, retry_s=float(get("reconnect_period_s")),
                              silence_timeout_s=float(get("silence_timeout_s")), clock_ns=node_clock_ns(node),
                              log=node_log(node))
    return NodeSource(node, source)


#: mode -> factory(node, emit) of its spot source
SOURCES: dict[str, Callable[[Node, Emit], NodeSource]] = {"sim": sim_source, "serial": serial_source}
