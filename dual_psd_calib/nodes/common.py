"""What every node of the graph shares: parameters with descriptors, QoS,
diagnostics, and a main() with a clean shutdown on SIGINT/SIGTERM."""

from __future__ import annotations

import array
import faulthandler
import math
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..core.timebase import Timebase
from ..errors import CalibError, InputError, one_line

# Default names of the contract. Relative, so that a namespace or a remap moves them.
JOINT_STATES = "joint_states"
PSD1_SPOT = "psd1/spot"
PSD2_SPOT = "psd2/spot"
POSITION_COMMANDS = "forward_position_controller/commands"
TRAJECTORY_COMMANDS = "joint_trajectory_controller/joint_trajectory"
JOINT_SETS = "calibration/joint_sets"
OFFSETS = "calibration/offsets"
IDENTIFY = "calibration/identify"
DIAGNOSTICS = "/diagnostics"
# The aimer's campaign (design and servo settings, JSON), latched: the recorder stores it in the bag.
CAMPAIGN = "aimer/campaign"
# Simulation only: the noise-free joint positions, so the virtual PSD sees
# where the simulated arm really is (the readings on /joint_states are noisy).
SIM_TRUE_JOINT_STATES = "sim/true_joint_states"

# Joint sets and offsets are latched: a late subscriber gets all of them.
LATCHED = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The newest value only, latched (campaign, result, offsets).
LATEST = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)
STREAM = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
# What stream subscriptions (joint states, spots) ask for: best effort matches best-effort publishers
# (SensorDataQoS, what most sensor drivers use) and reliable ones alike; a RELIABLE subscription hears
# only reliable publishers.
# Deep: best effort drops what a busy reader has not taken when its queue is full, and a lost half of a
# spot pair (PSD1 and PSD2 arrive as two messages) loses the pair. 1000 is 4 s at 250 Hz.
STREAM_IN = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR, DiagnosticStatus.STALE)


@dataclass(frozen=True)
class ParameterSpec:
    """One row of a node's parameter table: its name, default (so its type), description, range
    (``lo``..``hi``, numbers), choices (strings) and whether it is read-only (set at start-up)."""

    name: str
    default: object
    description: str = ""
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False

    @property
    def text(self) -> str:
        """The description the node declares (and the params file shows): the choices appended."""
        return self.description + (f" (one of: {', '.join(self.choices)})" if self.choices else "")


#: A node's parameters, in the order it declares them (and its params file lists them). Tables that
#: several nodes share (a spot source's, the quadrant model) are concatenated with ``+``.
ParameterTable = tuple[ParameterSpec, ...]


def declared(node: Node) -> dict[str, ParameterSpec]:
    """The parameters declared with :func:`declare_table` on ``node``, by name."""
    return node.__dict__.setdefault("_dual_psd_calib_parameters", {})


def _element_ok(example, v) -> bool:
    """v is an element of the kind of ``example`` (an int counts as a float; a bool as nothing else)."""
    if isinstance(example, bool) or isinstance(v, bool):
        return isinstance(example, bool) and isinstance(v, bool)
    if isinstance(example, float):
        return isinstance(v, (int, float))
    return isinstance(v, type(example))


def value_problem(spec: ParameterSpec, value) -> str:
    """Why ``value`` is not a value of the parameter ``spec`` describes ('' if it is one).

    The one check of a value against its declaration, at start-up and for a run-time change:
    the type of the default, a finite number within [lo, hi], one of the choices.
    """
    d = spec.default
    if isinstance(d, bool):
        ok = isinstance(value, bool)
    elif isinstance(d, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(d, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(d, str):
        ok = isinstance(value, str)
    elif isinstance(d, (list, tuple)):
        # rclpy hands array parameters over as array.array (doubles, integers) or lists.
        ok = isinstance(value, (list, tuple, array.array)) and all(_element_ok(d[0], v) for v in value) \
            if d else isinstance(value, (list, tuple, array.array))
    else:
        ok = True
    if not ok:
        return f"{value!r} is not a {type(d).__name__}" + (f" of {type(d[0]).__name__}" if isinstance(
            d, (list, tuple)) and d else "")
    if isinstance(d, (int, float)) and not isinstance(d, bool):
        if not math.isfinite(float(value)):
            return f"{value!r} is not a finite number"
        if spec.lo is not None and spec.hi is not None and not spec.lo <= value <= spec.hi:
            return f"{value!r} is outside [{spec.lo:g}, {spec.hi:g}]"
    if spec.choices is not None and value not in spec.choices:
        return f"'{value}' is not one of {', '.join(spec.choices)}"
    return ""


def declare_table(node: Node, table: ParameterTable, defaults: Mapping[str, object] | None = None) -> dict:
    """Declare every parameter of ``table`` on ``node`` and return their values by name.

    ``defaults``: in place of the table's, for a default that depends on what the node has loaded
    (the sim cell's joint names); the table keeps the one its params file shows. A bad override
    (wrong type, out of range, not one of the choices) raises a one-line InputError.
    """
    defaults = dict(defaults or {})
    if unknown := set(defaults) - {spec.name for spec in table}:
        raise ValueError(f"defaults for parameters not in the table: {sorted(unknown)}")
    return {spec.name: _declare(node, replace(spec, default=defaults[spec.name]) if spec.name in defaults else spec)
            for spec in table}


def _declare(node: Node, spec: ParameterSpec):
    """Declare one parameter with its descriptor (description, range, read-only) and return its value."""
    name, default, lo, hi = spec.name, spec.default, spec.lo, spec.hi
    d = ParameterDescriptor(description=spec.text, read_only=spec.read_only)
    if lo is not None and hi is not None:
        if isinstance(default, bool):
            pass
        elif isinstance(default, int):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif isinstance(default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    declared(node)[name] = spec
    try:
        value = node.declare_parameter(name, default, d).value
    except ParameterException as exc:
        # A bad override (wrong type, out of range): one line instead of rclpy's traceback.
        text = str(exc)
        if text.endswith(f": {name}"):
            text = text[: -len(name) - 2]
        text = text.split("Reason: ", 1)[-1]
        if isinstance(default, float) and "'INTEGER'" in text:
            text += f" (write it as a float, e.g. {float(default)!r})"
        raise InputError(f"parameter {name}: {text}") from None
    if value is None and isinstance(default, (list, tuple, Parameter.Type)):
        # rclpy reads an override "[]" as no value at all, and so a typed empty array (declared by its
        # Parameter.Type) that nothing overrides.
        value = []
    if spec.choices is not None and (problem := value_problem(spec, value)):
        raise InputError(f"parameter {name}: {problem}")
    return value


def warn_unknown_parameters(node: Node) -> list[str]:
    """One warning line per parameter given to the node (params file, -p) that it does not declare.

    rclpy keeps such overrides without a word; a misspelt name in a params file would silently leave
    the default in force. (rclpy has no public accessor for the overrides: read its attribute if there.)
    """
    given = getattr(node, "_parameter_overrides", None) or {}
    unknown = sorted(n for n in given if not node.has_parameter(n))
    for name in unknown:
        node.get_logger().warning(f"parameter '{name}' is not one of this node's; ignored (misspelt?)")
    return unknown


class RuntimeParameters:
    """Run-time parameter changes of a node, one way for every node that uses it.

    Every parameter declared with :func:`declare_table` is read-only, or in ``runtime``: a change is
    checked against its declaration (:func:`value_problem`), then by ``validate(changes)`` (the
    node's own rule, e.g. one that relates several values; returns a reason or ''), and refused
    with the reason (SetParametersResult(successful=False)); accepted, it is handed to
    ``apply(changes)`` and used from the next operation on. A parameter that is neither is refused,
    so a change is never accepted and then ignored.
    """

    def __init__(self, node: Node, runtime: Sequence[str], apply: Callable[[dict], None],
                 validate: Callable[[dict], str] | None = None):
        self.node = node
        self.runtime = frozenset(runtime)
        unknown = self.runtime - set(declared(node))
        if unknown:
            raise ValueError(f"run-time parameters not declared: {sorted(unknown)}")
        self._apply, self._validate = apply, validate
        node.add_on_set_parameters_callback(self._check)
        node.add_post_set_parameters_callback(self._applied)

    def _changes(self, params) -> dict:
        specs = declared(self.node)
        return {p.name: p.value for p in params if p.name in specs}

    def _check(self, params) -> SetParametersResult:
        changes = self._changes(params)
        specs = declared(self.node)
        for name, value in changes.items():
            if name not in self.runtime:
                return SetParametersResult(successful=False, reason=(
                    f"parameter {name} cannot be changed at run time; restart the node with the new value"))
            if problem := value_problem(specs[name], value):
                return SetParametersResult(successful=False, reason=f"parameter {name}: {problem}")
        if changes and self._validate is not None:
            try:
                problem = self._validate(changes)
            except CalibError as exc:
                problem = str(exc)
            if problem:
                return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _applied(self, params) -> None:
        changes = self._changes(params)
        if changes:
            self._apply(changes)
            self.node.get_logger().info("parameters changed: " + ", ".join(f"{k} = {v!r}" for k, v in changes.items()))

    def current(self, changes: dict | None = None) -> dict:
        """Every declared parameter's value, with ``changes`` applied (for ``validate``)."""
        values = {name: self.node.get_parameter(name).value for name in declared(self.node)}
        values.update(changes or {})
        return values


class CalibNode(Node):
    """A node whose subscription callbacks cannot kill it.

    Every callback goes through one guard: an exception in it drops that message, is logged
    (at most one line per 5 s) and counted per topic; :class:`Diagnostics` reports the counts
    (WARN while new ones come in). A malformed message from another process is the sender's
    fault, never a reason for this node to exit.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.callback_errors: dict[str, int] = {}
        self.last_callback_error = ""

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        return super().create_subscription(msg_type, topic, self._guarded(topic, callback), qos_profile, **kwargs)

    def _guarded(self, topic: str, callback):
        def guarded(msg):
            try:
                callback(msg)
            except Exception as exc:        # noqa: BLE001 - the guard is for exactly what nobody foresaw
                self.callback_errors[topic] = self.callback_errors.get(topic, 0) + 1
                self.last_callback_error = f"{topic}: {type(exc).__name__}: {one_line(exc)}"
                self.get_logger().error(f"dropped a message on {self.last_callback_error}",
                                        throttle_duration_sec=5.0)
        return guarded


class Diagnostics:
    """Publishes one DiagnosticStatus per registered check on /diagnostics, at a fixed rate."""

    def __init__(self, node: Node, period_s: float = 1.0, hardware_id: str = "", clock=None):
        """``clock``: what the timer runs on (default the node's clock: sim time with use_sim_time);
        the stamps are always on the node's clock."""
        self._node = node
        self._checks: list[tuple[str, Callable[[], tuple[int, str, dict]]]] = []
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        self._hw = hardware_id or node.get_name()
        self._timer = node.create_timer(period_s, self.publish, clock=clock)

    def add(self, name: str, check: Callable[[], tuple[int, str, dict]]) -> None:
        self._checks.append((f"{self._node.get_name()}: {name}", check))

    def publish(self) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        errors = dict(getattr(self._node, "callback_errors", {}))
        new_errors = sum(errors.values()) - getattr(self, "_errors_seen", 0)
        self._errors_seen = sum(errors.values())
        for name, check in self._checks:
            level, text, values = check()
            if errors:
                values = {**values, "callback errors (messages dropped)": sum(errors.values()),
                          "last callback error": self._node.last_callback_error}
                if new_errors and (level if isinstance(level, int) else level[0]) < WARN[0]:
                    level, text = WARN, f"{text}; {new_errors} message(s) dropped by a failing callback"
            msg.status.append(DiagnosticStatus(
                level=bytes([level]) if isinstance(level, int) else level, name=name, message=text,
                hardware_id=self._hw, values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()]))
        self._pub.publish(msg)


def node_timebase(node: Node) -> Timebase:
    """The node's clock as a timebase: sim time with use_sim_time:=true, else the steady clock.

    The sim timebase reads 0 (not started) once the node's clock is off sim time: use_sim_time set false
    at run time, until the post-set callback replaces it (read as sim time, the system clock would be a
    jump of decades)."""
    if node.get_parameter("use_sim_time").value:
        clock = node.get_clock()
        return Timebase(lambda: clock.now().nanoseconds if clock.ros_time_is_active else 0, sim=True)
    return Timebase.steady()


def on_clock_change(node: Node, callback: Callable[[], None]) -> None:
    """``callback()`` after ``use_sim_time`` is set at run time: rclpy has switched the node's clock
    (in its own on-set callback) by then, so the callback reads the clock now in force."""
    node.add_post_set_parameters_callback(
        lambda params: callback() if any(p.name == "use_sim_time" for p in params) else None)


def take_waiting(sub) -> list[tuple]:
    """Every (message, MessageInfo) waiting on ``sub``, oldest first, taken without spinning: for
    subscriptions nothing spins, read at a display's rate instead of a callback per message."""
    out = []
    with sub.handle:
        while (got := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
            out.append(got)
    return out


def never_called(_msg) -> None:
    """The callback of a subscription read with take_waiting: nothing spins it."""


def side_node(parent: Node, suffix: str, **kwargs) -> Node:
    """A helper node of ``parent``'s process, hidden ('_' names are not listed by `ros2 node list`), named
    after it: ``_<parent>_<suffix>`` in its namespace. Global remaps (-r joint_states:=...) apply to it,
    except a global ``__node:=`` (``ros2 run ... -r __node:=x``), which would give both nodes one name:
    rcl then shares one rosout publisher between them, and destroying one of them at shutdown aborted
    the process (``terminate called without an active exception``)."""
    name = f"_{parent.get_name()}_{suffix}"
    return rclpy.create_node(name, context=parent.context, namespace=parent.get_namespace(),
                             cli_args=["--ros-args", "-r", f"__node:={name}"], **kwargs)


# How long a context shut down by a signal may still read as running (see run).
_SHUTDOWN_GRACE_S = 0.5


def _stays_running(grace_s: float, step_s: float = 0.01) -> bool:
    """Whether rclpy's default context is still running after grace_s (False as soon as it is down)."""
    end = time.monotonic() + grace_s
    while rclpy.ok():
        if time.monotonic() >= end:
            return True
        time.sleep(step_s)
    return False


def _rcl_text(exc: BaseException) -> str:
    """rcl's error on one line, without its C source locations (", at /project/src/parse.c:841")."""
    text = re.sub(r",? at /\S+:\d+", "", str(exc))
    return one_line(text.replace("failed to initialize rcl: ", "cannot use the ROS arguments: "))


def _init_quietly(args: list[str]) -> None:
    """rclpy.init; what rcl writes to stderr meanwhile is passed on only if it succeeds (on failure it
    repeats the error, on a line of its own, which _rcl_text already says)."""
    import tempfile
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            rclpy.init(args=args)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read()
    if text:
        sys.stderr.buffer.write(text)
        sys.stderr.flush()


def report_crashes() -> None:
    """A fatal signal (a segfault in rclpy or the middleware) writes where each thread was to stderr, the
    node's log, before the process dies of it (once sim_robot on sim time died so at SIGINT, silently)."""
    faulthandler.enable(all_threads=True)


#: A node still running this long after a SIGINT, or after its spin ended, writes where each of its threads
#: is to stderr (its log): below the 5 s a graph gives before SIGKILL. Armed at the signal too, not only
#: when the spin ends: twice psd_driver was killed with no trace, its spin not ended.
SHUTDOWN_REPORT_S = 4.0


def watch_shutdown(after_s: float | None = None) -> None:
    """From now on: if this process has not ended within ``after_s`` (default SHUTDOWN_REPORT_S), dump every
    thread's stack to stderr.

    faulthandler's own watchdog thread, in C: it also reports a hang where the main thread holds the GIL
    in the middleware (seen in rclpy's destroy_node), or in the interpreter's finalisation, after run()
    has returned, where no Python thread runs any more."""
    faulthandler.dump_traceback_later(SHUTDOWN_REPORT_S if after_s is None else after_s, exit=False)


def _sigint_is_rclpys(_signum, _frame) -> None:
    """SIGINT's Python handler in a node: it raises nothing (see leave_sigint_to_rclpy) and arms the
    shutdown report, which run arms again when the spin ends."""
    watch_shutdown()


def leave_sigint_to_rclpy() -> None:
    """Before rclpy.init: SIGINT stops the node by rclpy's handler alone.

    rclpy's handler shuts the context down (the spin then ends) and also calls the handler it found when
    it was installed. Python's default one raises KeyboardInterrupt wherever the main thread happens to
    be: inside a callback (the EventsExecutor logs it as FATAL, with a traceback: seen in the recorder's
    log at a graph's stop), inside rclpy's take of a message (which pybind11 turns into
    "Unable to convert call argument ..."), half way through the work of a timer. Given this no-op
    instead, SIGINT interrupts nothing. A SIGINT ignored on start (a background job of a shell) or a
    handler of someone else's stays as it is; SIGTERM never raised anything (its default is not chained).
    """
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _sigint_is_rclpys)


def run(node_cls: Callable[..., Node], args: list[str] | None = None, events: bool = False) -> int:
    """Spin a node until SIGINT/SIGTERM; configuration errors become one log line and exit code 2.

    ``events``: spin with rclpy's C++ EventsExecutor, which takes several
    times more messages per second than the SingleThreadedExecutor (the
    recorder, which subscribes to every stream).
    """
    name = getattr(node_cls, "NODE_NAME", getattr(node_cls, "__name__", "node"))
    report_crashes()
    leave_sigint_to_rclpy()
    try:
        _init_quietly(args if args is not None else sys.argv)
    except _rclpy.RCLError as exc:        # an unparsable --params-file or -p override
        print(f"[{name}] fatal: {_rcl_text(exc)}", file=sys.stderr)
        return 2
    node = None
    executor = None
    code = 0
    try:
        try:
            node = node_cls()
        except _rclpy.RCLError as exc:
            if not rclpy.ok():
                # A stop signal while the node was being built: its entities cannot be made on a context
                # that is down ("rcl node's context is invalid"). That is the stop, not a configuration error.
                raise ExternalShutdownException() from None
            raise InputError(_rcl_text(exc)) from None
        warn_unknown_parameters(node)
        # One thread: rclpy's multi-threaded executor costs several times more CPU per message (the aimer
        # runs its long services on a worker thread instead).
        if events:
            from rclpy.experimental import EventsExecutor
            executor = EventsExecutor()
        else:
            executor = SingleThreadedExecutor()
        executor.add_node(node)
        # rclpy's own signal handlers (installed by rclpy.init) shut the context down on SIGINT and
        # SIGTERM; spin() then ends, or raises ExternalShutdownException (KeyboardInterrupt: only where
        # SIGINT's Python handler is not ours, see leave_sigint_to_rclpy).
        if events:
            # The EventsExecutor's spin() serves no services here (rclpy Jazzy): spin it in steps.
            while rclpy.ok():
                executor.spin_once(timeout_sec=0.5)
        else:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except CalibError as exc:
        print(f"[{name}] fatal: {exc}", file=sys.stderr)
        code = exc.exit_code
    except RuntimeError as exc:
        # SIGINT shuts the context down under a running executor: taking a message at that moment can
        # fail inside rclpy ("Unable to convert call argument '0' ..." seen at shutdown under sim time:
        # the KeyboardInterrupt raised in the message's Python __init__, which pybind11 turns into a
        # RuntimeError), and the context can still read as running for a moment after. A context that
        # goes down within _SHUTDOWN_GRACE_S: the end of the spin; one that stays up: a fault of ours.
        if _stays_running(_SHUTDOWN_GRACE_S):
            print(f"[{name}] fatal: internal error: {one_line(exc)}", file=sys.stderr)
            code = 1
    finally:
        watch_shutdown()
        code = code or int(getattr(node, "exit_code", 0) or 0)      # a node that failed while running
        if node is not None:
            if hasattr(node, "shutdown"):
                node.shutdown()
            if executor is not None:
                executor.shutdown(timeout_sec=2.0)
            node.destroy_node()
        try:
            rclpy.try_shutdown()
        except _rclpy.RCLError as exc:
            # rclpy's own SIGINT handling shut the context down between try_shutdown's check and its
            # shutdown ("rcl_shutdown already called"): down is what was wanted. Anything else is ours.
            if "already called" not in str(exc):
                raise
    return code
