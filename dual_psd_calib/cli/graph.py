"""Start the node graph as separate processes on a private ROS domain, and always stop it.

Used by ``dual-psd-calib demo`` and by the end-to-end tests.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

NODES = ("sim_robot", "psd_driver", "recorder", "calibration_service", "aimer")


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (or, in a command line tool, SIGINT) to the process that runs a graph: unwinds as
    Ctrl-C does, so the graph is stopped; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


# The signal a Terminated was raised for, until the code that acts on it takes it (termination_taken). The
# interpreter prints and drops an exception that a signal handler raises while a finaliser (__del__) runs
# ("Exception ignored in ..."), and the program goes on as if no signal had come: seen once, a SIGTERM to
# `demo` lost in an rclpy Future's __del__. Until taken, the signal is delivered again every second.
_pending: list[int] = []
_pending_lock = threading.Lock()
REDELIVER_S = 1.0
# The first signal a Terminated was raised for, kept after it is taken: see termination_received.
_received: list[int] = []
# What stop_on_termination takes. A command line tool adds SIGINT (take_ctrl_c_too); a test harness that runs a
# graph in its own process keeps its Ctrl-C.
_taken_signals = [signal.SIGTERM, signal.SIGHUP]


def _terminated(signum, _frame):
    with _pending_lock:
        first = not _pending
        if first:
            _pending.append(signum)
        if not _received:
            _received.append(signum)
    if first:
        threading.Thread(target=_redeliver, args=(signum,), name="redeliver-signal", daemon=True).start()
    raise Terminated(signum)


def _redeliver(signum: int) -> None:
    while True:
        time.sleep(REDELIVER_S)
        with _pending_lock:
            if not _pending:
                return
            os.kill(os.getpid(), signum)


def termination_taken() -> None:
    """A Terminated reached the code that stops things (Graph.stop, the CLI's edge): deliver it no more."""
    with _pending_lock:
        _pending.clear()


def termination_received() -> int | None:
    """The first SIGINT/SIGTERM/SIGHUP that raised :class:`Terminated` in this process (taken or not), else None.

    C code that a Terminated is raised under can turn it into another error: rclpy's take of a message
    runs the message's Python ``__init__``, and pybind11 makes what that raises a RuntimeError ("Unable
    to convert call argument '0' to Python object"). The CLI's edge asks this to tell that from a bug.
    """
    with _pending_lock:
        return _received[0] if _received else None


def take_ctrl_c_too() -> None:
    """For a command line tool: stop_on_termination takes SIGINT as well (Ctrl-C, delivered again when it
    is dropped, and known at the edge by termination_received)."""
    if signal.SIGINT not in _taken_signals:
        _taken_signals.insert(0, signal.SIGINT)


def stop_on_termination() -> None:
    """Make SIGTERM and SIGHUP (and SIGINT, see take_ctrl_c_too) raise :class:`Terminated` (in the main
    thread; elsewhere they cannot be caught).

    The nodes run in sessions of their own (a Ctrl-C on the terminal must reach only the CLI, which
    stops them in order), so nothing else stops them when the CLI is terminated: its ``finally`` must run.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in _taken_signals:
        signal.signal(sig, _terminated)
    global _unraisable_before
    if sys.unraisablehook is not _quiet_when_terminated:
        _unraisable_before, sys.unraisablehook = sys.unraisablehook, _quiet_when_terminated


_unraisable_before = sys.__unraisablehook__


def _quiet_when_terminated(unraisable) -> None:
    """sys.unraisablehook: a dropped Terminated says nothing (it is delivered again); anything else as before."""
    if isinstance(unraisable.exc_value, Terminated):
        return
    _unraisable_before(unraisable)


DOMAIN_RANGE_ENV = "DUAL_PSD_CALIB_DOMAINS"


def pick_domain_id() -> int:
    """A random ROS_DOMAIN_ID, from ``$DUAL_PSD_CALIB_DOMAINS`` ("lo-hi") when set, else 1-100.

    Two test runs on one machine given disjoint ranges cannot hear each other's graphs."""
    lo, hi = 1, 100
    spec = os.environ.get(DOMAIN_RANGE_ENV, "").strip()
    if spec:
        try:
            lo, hi = (int(x) for x in spec.split("-"))
        except ValueError:
            raise ValueError(f"{DOMAIN_RANGE_ENV}={spec!r}: expected 'lo-hi', e.g. 31-60") from None
        if not 0 <= lo <= hi <= 232:
            raise ValueError(f"{DOMAIN_RANGE_ENV}={spec!r}: domain ids go from 0 to 232 on localhost")
    return random.SystemRandom().randint(lo, hi)


def private_ros_env(log_dir: Path, domain_id: int | None = None) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else pick_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_LOG_DIR"] = str(log_dir)
    env.setdefault("HOME", str(log_dir))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _param(name: str, value) -> list[str]:
    if isinstance(value, bool):
        v = "true" if value else "false"
    elif isinstance(value, (list, tuple)):
        v = "[" + ",".join(repr(float(x)) for x in value) + "]"
    elif isinstance(value, float):
        v = repr(value)
    else:
        v = str(value)
    return ["-p", f"{name}:={v}"]


@dataclass
class Graph:
    """The running processes of one graph; ``stop()`` is idempotent and always reaps.

    ``handle_signals``: SIGTERM/SIGHUP (and Ctrl-C, in a command line tool) to this process unwind it so
    that the graph is stopped (set by :meth:`create`; a test harness keeps its runner's Ctrl-C).
    """

    workdir: Path
    env: dict
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    handle_signals: bool = False

    @classmethod
    def create(cls, workdir: str | Path | None = None, domain_id: int | None = None) -> "Graph":
        wd = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="dual_psd_calib_"))
        wd.mkdir(parents=True, exist_ok=True)
        (wd / "ros_log").mkdir(exist_ok=True)
        stop_on_termination()
        return cls(wd, private_ros_env(wd / "ros_log", domain_id), handle_signals=True)

    @property
    def domain_id(self) -> int:
        return int(self.env["ROS_DOMAIN_ID"])

    def start(self, node: str, params: dict | None = None, remaps: dict | None = None, *,
              args: Sequence[str] = (), name: str | None = None) -> subprocess.Popen:
        """Start ``dual_psd_calib.nodes.<node>`` with ``params``, ``remaps`` and further ROS ``args``;
        its output goes to ``<workdir>/<name>.log`` (``name``: default the node's)."""
        name = name or node
        ros_args = []
        for k, v in (params or {}).items():
            ros_args += _param(k, v)
        for a, b in (remaps or {}).items():
            ros_args += ["-r", f"{a}:={b}"]
        log = open(self.log_path(name), "w")
        cmd = [sys.executable, "-m", f"dual_psd_calib.nodes.{node}", "--ros-args", *ros_args, *args]
        p = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.procs[name] = p
        return p

    def log_path(self, name: str) -> Path:
        return self.workdir / f"{name}.log"

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def log_tail(self, node: str, lines: int = 5) -> str:
        path = self.log_path(node)
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""

    def stop(self, grace_s: float = 5.0) -> dict[str, int]:
        if not self.handle_signals:
            return self._stop(grace_s)
        # A second Ctrl-C or SIGTERM while stopping must not cut the stop short (the nodes run in sessions
        # of their own: nothing else would stop them). The stop takes at most grace_s and a SIGKILL.
        if threading.current_thread() is threading.main_thread():
            for sig in _taken_signals:
                signal.signal(sig, signal.SIG_IGN)
        termination_taken()
        try:
            return self._stop(grace_s)
        finally:
            stop_on_termination()

    def stop_one(self, p: subprocess.Popen, grace_s: float = 10.0) -> int:
        """SIGINT to one process of the graph, SIGKILL to its group after ``grace_s``; its exit code."""
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        return _reap(p, grace_s)

    def _stop(self, grace_s: float) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        return {n: _reap(p, max(0.0, deadline - time.monotonic())) for n, p in self.procs.items()}


def _reap(p: subprocess.Popen, timeout_s: float) -> int:
    """Wait for a process; past ``timeout_s`` SIGKILL its process group. Its exit code."""
    try:
        p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(5)
    return p.returncode
