"""The real dual-PSD device on a serial port as a spot source: one sample per valid line.

Plain Python, no ROS. :class:`~.serial_link.SerialLink` reads lines in its thread (reconnecting by
itself); each line is parsed (:func:`~.protocol.parse_line`), turned into two spots with the device's
configuration (:func:`~.spots.frame_spots`) and emitted, stamped at reception; a line that is not a
valid frame is dropped and counted by cause, and the sequence numbers count samples lost on the way.
"""

from __future__ import annotations

import math
import time
from typing import Callable

from ..errors import one_line
from .protocol import CAUSES, FrameError, SequenceTracker, parse_line
from .sampling import Emit, Health, Log, SpotSource, quiet
from .serial_link import LinkStatus, SerialLink
from .spots import DeviceConfig, frame_spots

__all__ = ["SerialSpotSource"]


class SerialSpotSource(SpotSource):
    """The device on ``port``: frames in, ``emit(spot1, spot2, stamp_ns)`` out, every dropped line counted.

    Args:
        config: frame format, intensity threshold and quadrant models of the device.
        port, baudrate: the serial line.
        emit: called from the reader thread once per valid frame.
        retry_s: retry opening a lost or missing port this often [s].
        silence_timeout_s: port open but no valid frame for this long is unhealthy [s].
        clock_ns: reception stamps [ns] (a node's clock; default the system clock).
        steady: the steady clock [s] for silence and the warnings' period.
        log: ``log(level, text)``.
        opener: ``opener(port, baudrate)`` -> a port object (tests; default pyserial).
        alive: false once the owner is shutting down (see :class:`~.serial_link.SerialLink`).
    """

    mode = "serial"
    runtime_parameters = frozenset({"min_intensity", "silence_timeout_s"})
    WARN_PERIOD_S = 5.0

    def __init__(self, config: DeviceConfig, port: str, baudrate: int, emit: Emit, *, retry_s: float = 0.5,
                 silence_timeout_s: float = 0.5, clock_ns: Callable[[], int] = time.time_ns,
                 steady: Callable[[], float] = time.monotonic, log: Log = quiet, opener=None,
                 alive: Callable[[], bool] = lambda: True):
        self.config = config
        self.port = str(port)
        self._emit = emit
        self._steady, self._log = steady, log
        self.silence_timeout_s = float(silence_timeout_s)
        self.drops: dict[str, int] = {c: 0 for c in CAUSES}
        self.frames = 0
        self.before_clock = 0                      # lines received while the stamping clock read 0
        self.seq = SequenceTracker()
        self._last_stamp_ns = 0
        self._last_frame: float | None = None      # steady time of the last valid frame
        self._reported = (0, 0)                     # (drops, frames) at the last warning
        self._last_warning = 0.0
        self.link = SerialLink(self.port, int(baudrate), self.on_line, on_state=self._on_state,
                               retry_s=float(retry_s), clock_ns=clock_ns, alive=alive,
                               on_error=self._emit_failed, **({"opener": opener} if opener is not None else {}))

    def on_line(self, line: bytes, t_ns: int) -> bool:
        """One line from the device, received at ``t_ns``: emitted if it is a valid frame (True)."""
        if t_ns == 0:
            # A clock at 0 has not started (sim time before the first /clock): no time to stamp with.
            self.before_clock += 1
            return False
        try:
            frame = parse_line(line)
            s1, s2 = frame_spots(frame, self.config, self.drops)
        except FrameError as exc:
            self.drops[exc.cause] += 1
            return False
        self.seq.update(frame.seq)
        stamp = max(t_ns, self._last_stamp_ns + 1)          # strictly increasing: one stamp per sample
        self._last_stamp_ns = stamp
        self._emit(s1, s2, stamp)
        self.frames += 1
        self._last_frame = self._steady()
        return True

    def _emit_failed(self, exc: BaseException) -> None:
        self._log("error", f"handling a device line failed: {type(exc).__name__}: {one_line(exc)} "
                           "(the next lines are read)")

    def _on_state(self, state: str, message: str) -> None:
        if state == "open":
            self.seq.reset()
            self._log("info", f"serial port {self.port} open ({self.config.frame_format} frames)")
        else:
            self._log("error", f"{message}; retrying every {self.link.retry_s:g} s")

    def start(self) -> None:
        self.link.start()

    def drop_counts(self, status: LinkStatus | None = None) -> dict[str, int]:
        """Dropped lines by cause: the parser's, and the splitter's over-long ones (too_long too)."""
        drops = dict(self.drops)
        drops["too_long"] += (status or self.link.status()).too_long
        return drops

    def health(self) -> Health:
        st = self.link.status()
        drops = self.drop_counts(st)
        dropped = sum(drops.values())
        values = {"port": self.port, "port_state": st.state, "frame_format": self.config.frame_format,
                  "frames_ok": self.frames, "lines_dropped": dropped, "sequence_gaps": self.seq.gaps,
                  "samples_missing": self.seq.missing, "device_restarts": self.seq.restarts,
                  "reconnects": max(0, st.opens - 1), "port_failures": st.failures, "bytes_read": st.bytes_read}
        values.update({f"dropped_{c}": n for c, n in drops.items() if n})
        if self.before_clock:
            values["lines_before_clock"] = self.before_clock
        if self.link.line_errors:
            values["lines_failed"] = self.link.line_errors          # valid lines whose publishing raised
        self._warn_drops(drops)
        if st.state != "open":
            return Health(False, st.message, values)
        age = None if self._last_frame is None else self._steady() - self._last_frame
        if age is None or age > self.silence_timeout_s:
            text = "port open, no valid frame yet" if age is None else f"port open, no valid frame for {age:.1f} s"
            if dropped:
                text += f" ({dropped} lines dropped: {self._causes(drops)})"
            return Health(False, text, values)
        return Health(True, "", values)

    @staticmethod
    def _causes(drops: dict[str, int]) -> str:
        return ", ".join(f"{c} {n}" for c, n in sorted(drops.items(), key=lambda kv: -kv[1]) if n)

    def _warn_drops(self, drops: dict[str, int]) -> None:
        """One warning per WARN_PERIOD_S at most, summing up what was dropped since the last one."""
        dropped = sum(drops.values())
        now = self._steady()
        if now - self._last_warning < self.WARN_PERIOD_S:
            return
        d0, f0 = self._reported
        if dropped > d0:
            self._log("warning",
                      f"dropped {dropped - d0} bad lines ({self.frames - f0} good) in the last "
                      f"{now - self._last_warning if self._last_warning else self.WARN_PERIOD_S:.0f} s; in total: "
                      f"{self._causes(drops)}")
            self._last_warning = now
            self._reported = (dropped, self.frames)

    def problem(self, name: str, value) -> str | None:
        if name == "min_intensity" and not (math.isfinite(value) and value >= 0):
            return "min_intensity must be >= 0"
        if name == "silence_timeout_s" and not (math.isfinite(value) and value > 0):
            return "silence_timeout_s must be a positive number"
        return None

    def set(self, name: str, value) -> None:
        if name == "min_intensity":
            self.config = DeviceConfig(frame_format=self.config.frame_format, min_intensity=float(value),
                                       quadrant1=self.config.quadrant1, quadrant2=self.config.quadrant2)
        elif name == "silence_timeout_s":
            self.silence_timeout_s = float(value)

    def close(self) -> None:
        self.link.stop()
