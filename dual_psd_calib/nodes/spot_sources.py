"""The spot sources of psd_driver (and fake_psd_device): the virtual device of the sim cell, and the
serial device. The ROS side of a source (its subscription, its timer thread, its diagnostics) lives
here, apart from the node that publishes what they emit.

A source is a small class that calls ``emit(spot1, spot2, stamp_ns)`` once per sample (from a timer
or a reader thread), reports its own health through ``status()``, validates/applies its run-time
parameters, and is closed at shutdown; the node owns the publishers, the shared stamp, the rate and
validity statistics and ``/diagnostics``.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from ..core.joint_state import JointStateError, JointStateMap
from ..core.sensors import QuadrantPSD
from ..device.protocol import CAUSES, FrameError, SequenceTracker, parse_line
from ..device.serial_link import SerialLink
from ..device.spots import DeviceConfig, frame_spots
from ..errors import InputError
from ..sim.simcell import SimCell, load_cell
from ..sim.virtual_psd import VirtualPSD
from .common import ERROR, OK, SIM_TRUE_JOINT_STATES, STREAM_IN, declare, declared, value_problem

_NAN2 = np.array([math.nan, math.nan])

#: emit(spot1 (2,), spot2 (2,), stamp_ns=None): publish one sample; stamp_ns = its time on the node's
#: clock [ns] (None: now)
Emit = Callable[..., None]
# Sim: a timer tick that comes late publishes the samples it missed (stamped at their scheduled
# times, never in the future), up to this much backlog; a longer stall drops the backlog.
MAX_BACKLOG_S = 0.05


class SampleTimer:
    """A periodic timer on the steady clock, in its own thread.

    Why not ``node.create_timer``: under the MultiThreadedExecutor of ``common.run`` a 500 Hz rclpy
    timer is dispatched late by 5-100 ms at a time (the executor thread re-submits pending work and
    holds the GIL for whole switch intervals): measured 30-460 Hz of 500 on a loaded 2-core machine,
    where this thread holds 500 Hz (a late wake-up publishes the samples it owes, see MAX_BACKLOG_S).
    ``callback()`` does the work due and returns the monotonic time it wants to be called next;
    ``stop()`` ends the thread.
    """

    def __init__(self, node: Node, callback: Callable[[], float], name: str):
        self._node = node
        self._callback = callback
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        due = time.monotonic()
        last_error = ""
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            try:
                due = self._callback()
            except Exception as exc:            # noqa: BLE001 -- a sampling thread must not die silently
                if self._stop.is_set() or not self._node.context.ok():
                    return                      # shutting down: the publishers are gone
                if str(exc) != last_error:
                    self._node.get_logger().error(f"sampling failed: {type(exc).__name__}: {exc}")
                    last_error = str(exc)
                due = time.monotonic() + 0.1

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)


class SpotSource:
    """Interface of a spot source: it calls ``emit(spot1 (2,), spot2 (2,), stamp_ns=None)`` once per sample
    [m], NaN = invalid, from one thread at a time (its timer or its reader thread)."""

    mode = ""
    #: parameters this source lets the user change at run time
    runtime_parameters: frozenset[str] = frozenset()

    def start(self) -> None:
        """Start producing samples (called once the node is complete)."""

    def expected_rate_hz(self) -> float | None:
        """The rate the source should reach (None: set by the device)."""
        return None

    def status(self) -> tuple[int, str, dict]:
        """(level, message, values) for /diagnostics."""
        return OK, "", {}

    def validate(self, name: str, value) -> str | None:
        """A reason to reject a run-time change of a parameter, or None."""
        return None

    def apply(self, name: str, value) -> None:
        """Apply an accepted run-time change."""

    def check_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """The node's on-set-parameters callback for this source's run-time parameters.

        A parameter of the node that this source does not change at run time (e.g. a serial one in
        mode sim) is refused: a change is never accepted and then ignored.
        """
        specs = declared(self._node)
        for p in params:
            if p.name in self.runtime_parameters:
                reason = value_problem(specs[p.name], p.value) if p.name in specs else ""
                reason = reason and f"parameter {p.name}: {reason}"
                reason = reason or self.validate(p.name, p.value)
                if reason:
                    return SetParametersResult(successful=False, reason=reason)
            elif p.name in specs:
                return SetParametersResult(successful=False, reason=(
                    f"parameter {p.name} cannot be changed at run time in mode {self.mode}; restart the node "
                    "with the new value"))
        return SetParametersResult(successful=True)

    def apply_parameters(self, params: list[Parameter]) -> None:
        """The node's post-set-parameters callback: apply this source's accepted changes."""
        for p in params:
            if p.name in self.runtime_parameters:
                self.apply(p.name, p.value)

    def close(self) -> None:
        """Stop producing samples (timers, threads, ports)."""


class SimSource(SpotSource):
    """The virtual dual-PSD of the sim cell, looking at the arm's true joint positions."""

    mode = "sim"
    runtime_parameters = frozenset({"placement", "noise_m", "rate_hz", "stale_timeout_s"})

    def __init__(self, node: "Node", emit: Emit):
        self._node = node
        self._emit = emit
        cell_file = declare(node, "cell_file", "", "sim cell YAML ('' = the packaged config/sim_cell.yaml)",
                             read_only=True)
        self.cell: SimCell = load_cell(cell_file or None)
        self.labels = tuple(p.label for p in self.cell.placements)
        placement = declare(node, "placement", "", "device placement label of the sim cell ('' = the first; "
                             "may be changed at run time)")
        reason = self.validate("placement", placement)
        if reason:
            raise InputError(f"parameter placement: {reason}")
        self._noise_param = declare(node, "noise_m", -1.0, "PSD reading noise, 1-sigma per axis [m] "
                                     "(< 0 = the cell's psd_noise_m)", lo=-1.0, hi=1e-3)
        self.rate_hz = declare(node, "rate_hz", 500.0, "spot publish rate [Hz]", lo=1.0, hi=5000.0)
        self.stale_timeout_s = declare(node, "stale_timeout_s", 0.5, "a joint state older than this gives "
                                        "NaN spots [s]", lo=1e-3, hi=60.0)
        self.topic = declare(node, "joint_states_topic", SIM_TRUE_JOINT_STATES, "joint states the virtual PSD "
                              "sees (sim: the arm's true, noise-free positions)", read_only=True)
        seed = declare(node, "seed", -1, "seed of the PSD noise (-1 = from the cell's seed)", lo=-1,
                        hi=2**31 - 1, read_only=True)
        sat = declare(node, "saturation_m", 0.0, "readings clip at +-this [m] (0 = no saturation)",
                       lo=0.0, hi=0.1, read_only=True)
        self._saturation = sat if sat > 0 else None
        names = declare(node, "joint_names", list(self.cell.model.joint_names), "the six joint names, in "
                         "model order", read_only=True)
        if len(names) != 6 or len(set(names)) != 6 or not all(names):
            raise InputError(f"parameter joint_names: needs 6 distinct non-empty names, got {list(names)}")
        self.joint_names = tuple(names)
        self._rng = np.random.default_rng(self.cell.seed if seed < 0 else seed)
        self.vpsd = self._virtual(placement, self._noise_param)

        # Latest usable joint state: (q (6,), monotonic receive time); one reference, swapped atomically.
        self._latest: tuple[np.ndarray, float] | None = None
        self._joints = JointStateMap(self.joint_names)
        self.n_rejected = 0
        self.reject_reason = ""
        self._state = "none"          # none | fresh | stale: for one log line per change
        self._sub = node.create_subscription(JointState, self.topic, self._on_joint_state, STREAM_IN)
        self._next: float | None = None   # monotonic time of the next sample due
        self._last_stamp_ns = 0
        self.n_dropped = 0                # samples given up after a stall longer than MAX_BACKLOG_S
        self._lock = threading.Lock()     # sampling vs. run-time parameter changes
        self._timer: SampleTimer | None = None

    def _virtual(self, placement: str, noise_param: float) -> VirtualPSD:
        noise = None if noise_param < 0 else noise_param
        return VirtualPSD(self.cell, placement or None, noise_m=noise, rng=self._rng, saturation_m=self._saturation)

    # -- joint states ----------------------------------------------------

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            q = self._joints.positions(msg.name, msg.position)
        except JointStateError as exc:
            self._reject(str(exc))
            return
        self._latest = (q, time.monotonic())

    def _reject(self, reason: str) -> None:
        self.n_rejected += 1
        if reason != self.reject_reason:
            self._node.get_logger().warning(f"ignoring joint states on {self._sub.topic_name}: {reason}")
        self.reject_reason = reason

    def age_s(self) -> float | None:
        latest = self._latest
        return None if latest is None else time.monotonic() - latest[1]

    # -- sampling --------------------------------------------------------

    def _tick(self) -> float:
        """Publish the sample(s) due (one, unless the thread woke late); return when the next is due."""
        with self._lock:
            return self._sample()

    def _sample(self) -> float:
        now = time.monotonic()
        period = 1.0 / self.rate_hz
        if self._next is None:
            self._next = now
        if now < self._next:
            return self._next
        k = int((now - self._next) // period) + 1  # samples whose scheduled time has passed
        if (k - 1) * period > MAX_BACKLOG_S:        # a long stall: drop the backlog, do not burst
            self.n_dropped += k - 1
            self._next = now
            k = 1
        sched = self._next + period * np.arange(k)
        self._next += k * period
        latest = self._latest
        if latest is None or now - latest[1] > self.stale_timeout_s:
            s1 = s2 = np.broadcast_to(_NAN2, (k, 2))
            self._note("none" if latest is None else "stale")
        else:
            # One measure() call per tick: vectorised over the samples due.
            s1, s2 = self.vpsd.measure(latest[0] if k == 1 else np.broadcast_to(latest[0], (k, 6)))
            s1, s2 = np.reshape(s1, (k, 2)), np.reshape(s2, (k, 2))
            self._note("fresh")
        # Stamp each sample at its scheduled time, on the node's clock (read next to the steady one),
        # strictly increasing whatever the jitter between the two reads.
        mono, ros_ns = time.monotonic(), self._node.get_clock().now().nanoseconds
        for i in range(k):
            stamp = max(ros_ns - int((mono - sched[i]) * 1e9), self._last_stamp_ns + 1)
            self._last_stamp_ns = stamp
            self._emit(s1[i], s2[i], stamp)
        return self._next

    def _note(self, state: str) -> None:
        if state == self._state:
            return
        self._state = state
        log = self._node.get_logger()
        if state == "stale":
            log.warning(f"joint states on {self._sub.topic_name} older than {self.stale_timeout_s} s: "
                        "publishing NaN spots")
        elif state == "fresh":
            log.info(f"joint states on {self._sub.topic_name}: publishing spots")

    # -- SpotSource ------------------------------------------------------

    def start(self) -> None:
        self._timer = SampleTimer(self._node, self._tick, "psd_sim_sampler")

    def expected_rate_hz(self) -> float | None:
        return self.rate_hz

    def status(self) -> tuple[int, str, dict]:
        age = self.age_s()
        values = {"placement": self.vpsd.label, "noise_m": self.vpsd.noise_m,
                  "joint_states_topic": self._sub.topic_name,
                  "joint_state_age_s": "never" if age is None else f"{age:.3f}",
                  "rejected_joint_states": self.n_rejected, "dropped_samples": self.n_dropped}
        if age is None:
            msg = f"no joint states on {self._sub.topic_name}"
            if self.reject_reason:
                msg += f" (ignored {self.n_rejected}: {self.reject_reason})"
            return ERROR, msg, values
        if age > self.stale_timeout_s:
            return ERROR, f"joint states stale ({age:.2f} s > {self.stale_timeout_s} s)", values
        return OK, "", values

    def validate(self, name: str, value) -> str | None:
        if name == "placement" and value and value not in self.labels:
            return f"unknown placement '{value}' (have: {', '.join(self.labels)})"
        if name == "noise_m" and not math.isfinite(value):
            return "noise_m must be finite"
        return None

    def apply(self, name: str, value) -> None:
        with self._lock:
            self._apply(name, value)

    def _apply(self, name: str, value) -> None:
        log = self._node.get_logger()
        if name == "placement":
            pl = self.vpsd.set_placement(value or None)
            log.info(f"placement: {pl.label}")
        elif name == "noise_m":
            self._noise_param = float(value)
            self.vpsd = self._virtual(self.vpsd.label, self._noise_param)
            log.info(f"PSD noise: {self.vpsd.noise_m:g} m")
        elif name == "stale_timeout_s":
            self.stale_timeout_s = float(value)
        elif name == "rate_hz":
            self.rate_hz = float(value)
            self._next = None
            log.info(f"publish rate: {self.rate_hz:g} Hz")

    def close(self) -> None:
        if self._timer is not None:
            self._timer.stop()


class SerialSource(SpotSource):
    """The real device on a serial port: one sample per valid line, stamped at reception.

    Parsing, spot decoding and the port's life are the plain modules of
    ``dual_psd_calib.device``; this class counts, reports and emits.
    """

    mode = "serial"
    runtime_parameters = frozenset({"min_intensity", "silence_timeout_s"})
    WARN_PERIOD_S = 5.0

    def __init__(self, node: "Node", emit: Emit):
        self._node = node
        self._emit = emit
        get = lambda name: node.get_parameter(name).value  # noqa: E731
        try:
            quads = [QuadrantPSD(spot_radius_m=get(f"psd{k}_spot_radius_m"), gap_m=get(f"psd{k}_gap_m"),
                                 gains=tuple(get(f"psd{k}_gains")), half_width_m=get(f"psd{k}_half_width_m"))
                     for k in (1, 2)]
            self.config = DeviceConfig(frame_format=get("frame_format"), min_intensity=get("min_intensity"),
                                       quadrant1=quads[0], quadrant2=quads[1])
        except InputError as exc:
            raise InputError(f"psd_driver serial parameters: {exc}") from None
        self.port = str(get("port"))
        if not self.port:
            raise InputError("parameter port: empty (the serial device path, e.g. /dev/ttyUSB0)")
        self.silence_timeout_s = float(get("silence_timeout_s"))
        self.drops: dict[str, int] = {c: 0 for c in CAUSES}
        self.frames = 0
        self.seq = SequenceTracker()
        self._last_stamp_ns = 0
        self._last_frame = None                    # monotonic time of the last valid frame
        self._reported = (0, 0)                     # (drops, frames) at the last warning
        self._last_warning = 0.0
        clock = node.get_clock()
        self.link = SerialLink(self.port, int(get("baudrate")), self._on_line, on_state=self._on_state,
                               retry_s=float(get("reconnect_period_s")),
                               clock_ns=lambda: clock.now().nanoseconds)

    def _on_line(self, line: bytes, t_ns: int) -> None:
        try:
            frame = parse_line(line)
            s1, s2 = frame_spots(frame, self.config, self.drops)
        except FrameError as exc:
            self.drops[exc.cause] += 1
            return
        self.seq.update(frame.seq)
        stamp = max(t_ns, self._last_stamp_ns + 1)          # strictly increasing: one stamp per sample
        self._last_stamp_ns = stamp
        self._emit(s1, s2, stamp)
        self.frames += 1
        self._last_frame = time.monotonic()

    def _on_state(self, state: str, message: str) -> None:
        log = self._node.get_logger()
        if state == "open":
            self.seq.reset()
            log.info(f"serial port {self.port} open ({self.config.frame_format} frames)")
        else:
            log.error(f"{message}; retrying every {self.link.retry_s:g} s")

    def start(self) -> None:
        self.link.start()

    def status(self) -> tuple[int, str, dict]:
        st = self.link.status()
        drops = self._drop_counts(st)
        dropped = sum(drops.values())
        values = {"port": self.port, "port_state": st.state, "frame_format": self.config.frame_format,
                  "frames_ok": self.frames, "lines_dropped": dropped, "sequence_gaps": self.seq.gaps,
                  "samples_missing": self.seq.missing, "device_restarts": self.seq.restarts,
                  "reconnects": max(0, st.opens - 1), "port_failures": st.failures, "bytes_read": st.bytes_read}
        values.update({f"dropped_{c}": n for c, n in drops.items() if n})
        self._warn_drops(drops)
        if st.state != "open":
            return ERROR, st.message, values
        age = None if self._last_frame is None else time.monotonic() - self._last_frame
        if age is None or age > self.silence_timeout_s:
            text = "port open, no valid frame yet" if age is None else f"port open, no valid frame for {age:.1f} s"
            if dropped:
                text += f" ({dropped} lines dropped: {self._causes(drops)})"
            return ERROR, text, values
        return OK, "", values

    def _drop_counts(self, st) -> dict[str, int]:
        """Dropped lines by cause: the parser's, and the splitter's over-long ones (too_long too)."""
        drops = dict(self.drops)
        drops["too_long"] += st.too_long
        return drops

    @staticmethod
    def _causes(drops: dict[str, int]) -> str:
        return ", ".join(f"{c} {n}" for c, n in sorted(drops.items(), key=lambda kv: -kv[1]) if n)

    def _warn_drops(self, drops: dict[str, int]) -> None:
        """One warning per WARN_PERIOD_S at most, summing up what was dropped since the last one."""
        dropped = sum(drops.values())
        now = time.monotonic()
        if now - self._last_warning < self.WARN_PERIOD_S:
            return
        d0, f0 = self._reported
        if dropped > d0:
            self._node.get_logger().warning(
                f"dropped {dropped - d0} bad lines ({self.frames - f0} good) in the last "
                f"{now - self._last_warning if self._last_warning else self.WARN_PERIOD_S:.0f} s; in total: "
                f"{self._causes(drops)}")
            self._last_warning = now
            self._reported = (dropped, self.frames)

    def validate(self, name: str, value) -> str | None:
        if name == "min_intensity" and not (math.isfinite(value) and value >= 0):
            return "min_intensity must be >= 0"
        return None

    def apply(self, name: str, value) -> None:
        if name == "min_intensity":
            self.config = DeviceConfig(frame_format=self.config.frame_format, min_intensity=float(value),
                                       quadrant1=self.config.quadrant1, quadrant2=self.config.quadrant2)
        elif name == "silence_timeout_s":
            self.silence_timeout_s = float(value)

    def close(self) -> None:
        self.link.stop()


#: mode -> factory(node, emit) of its spot source
SOURCES: dict[str, Callable[[Node, Emit], SpotSource]] = {"sim": SimSource, "serial": SerialSource}


