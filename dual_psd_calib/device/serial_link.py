"""The serial port's life: open, read lines in a thread, lose the port, get it back.

Plain Python + pyserial, no ROS. :class:`SerialLink` owns a reader thread
that opens ``port`` (retrying every ``retry_s`` while it cannot), reads
whatever bytes are there, splits them into lines and hands each complete
line to ``on_line(line, t_ns)`` with the time the bytes were received. When
the device goes away (a read error, the port vanishing) it closes the port,
forgets the partial line, reports it and starts retrying; when the device is
back it resumes by itself. Reading never blocks the caller.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..errors import one_line
from .protocol import LineSplitter
from .sampling import CallbackFailures

__all__ = ["LinkStatus", "SerialLink"]


@dataclass(frozen=True)
class LinkStatus:
    """A snapshot for diagnostics."""

    state: str                 # "opening" | "open" | "error"
    message: str               # why not open, when not
    opens: int                 # successful opens so far (1 = never reconnected)
    failures: int              # open failures + losses of the port
    bytes_read: int
    too_long: int              # lines dropped by the splitter for length
    since_s: float             # time in this state


def _serial_open(port: str, baudrate: int):
    import serial  # pyserial: only needed for a real port
    return serial.Serial(port, baudrate, timeout=0.05, exclusive=True)


def _port_errors() -> tuple[type[BaseException], ...]:
    try:
        import serial
        return (serial.SerialException, OSError, ValueError)
    except ImportError:  # pragma: no cover
        return (OSError, ValueError)


class SerialLink:
    """Reads lines from a serial port in a thread, reconnecting when the port goes away.

    Args:
        port: device path (a symlink such as /dev/serial/by-id/... survives replugging).
        baudrate: line speed.
        on_line: called from the reader thread with each complete line and its reception time.
        on_state: called from the reader thread on every state change (state, message).
        retry_s: wait between open attempts (the contract asks for at least one per second).
        clock_ns: reception timestamps (default time.time_ns).
        opener: ``opener(port, baudrate)`` -> an object with read(n), in_waiting, close() (tests).
        on_error: called with an exception ``on_line`` raised (once per distinct message); the reader
            goes on with the next line. When ``alive()`` is false the reader ends instead, quietly: its
            owner is shutting down (a node's context goes down at SIGINT before the node stops this
            thread, and a publish then fails).
    """

    def __init__(self, port: str, baudrate: int, on_line: Callable[[bytes, int], None], *,
                 on_state: Callable[[str, str], None] | None = None, retry_s: float = 0.5,
                 clock_ns: Callable[[], int] = time.time_ns, opener=_serial_open,
                 on_error: Callable[[BaseException], None] | None = None, alive: Callable[[], bool] = lambda: True):
        self.port = port
        self.baudrate = int(baudrate)
        self._on_line = on_line
        self._on_state = on_state or (lambda state, message: None)
        self.retry_s = float(retry_s)
        self._clock_ns = clock_ns
        self._opener = opener
        self._failures = CallbackFailures(on_error, alive)
        self._errors = _port_errors()
        self._splitter = LineSplitter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="psd_serial_reader", daemon=True)
        self._lock = threading.Lock()
        self._state = ("opening", "not opened yet")
        self._since = time.monotonic()
        self.opens = 0
        self.failures = 0
        self.bytes_read = 0

    # ------------------------------------------------------------------ API

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def status(self) -> LinkStatus:
        with self._lock:
            state, message = self._state
            since = time.monotonic() - self._since
        return LinkStatus(state, message, self.opens, self.failures, self.bytes_read, self._splitter.too_long,
                          since)

    # --------------------------------------------------------------- thread

    def _set(self, state: str, message: str) -> None:
        with self._lock:
            changed = self._state != (state, message)
            if self._state[0] != state:
                self._since = time.monotonic()
            self._state = (state, message)
        if changed:
            self._on_state(state, message)

    def _run(self) -> None:
        port = None
        while not self._stop.is_set():
            if port is None:
                try:
                    port = self._opener(self.port, self.baudrate)
                except self._errors as exc:
                    self.failures += 1
                    self._set("error", f"cannot open {self.port}: {one_line(exc)}")
                    self._stop.wait(self.retry_s)
                    continue
                self.opens += 1
                self._splitter.reset()                 # no line joins bytes from before the (re)open
                self._set("open", "")
            try:
                data = port.read(max(1, port.in_waiting))
            except self._errors as exc:
                self.failures += 1
                self._set("error", f"{self.port} lost: {one_line(exc)}")
                _close(port)
                port = None                            # the reopen resets the splitter
                self._stop.wait(self.retry_s)
                continue
            if not data:
                continue
            t_ns = self._clock_ns()
            self.bytes_read += len(data)
            for line in self._splitter.feed(data):
                if not self._handle(line, t_ns):
                    self._stop.set()
                    break
        if port is not None:
            _close(port)

    @property
    def line_errors(self) -> int:
        """Lines whose handling raised (the reader went on)."""
        return self._failures.count

    def _handle(self, line: bytes, t_ns: int) -> bool:
        """on_line(line); False when it failed because the owner is going away (the reader then ends)."""
        try:
            self._on_line(line, t_ns)
        except Exception as exc:            # noqa: BLE001 -- the reader thread must not die of one line
            return self._failures.take(exc, self._stop.is_set())
        return True


def _close(port) -> None:
    try:
        port.close()
    except Exception:  # noqa: BLE001 - closing a port that is already gone
        pass
