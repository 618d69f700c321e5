"""Where a node process starts: the console scripts (``ros2 run dual_psd_calib <node>``) and
``python -m dual_psd_calib.nodes.entry <node> [--ros-args ...]`` (how ``cli.graph`` starts them).

A node spends up to a second importing rclpy, numpy and its own modules before ``rclpy.init``. A SIGINT
then (a Ctrl-C just after ``ros2 run``, a graph stopped while it starts) raised KeyboardInterrupt inside
some import: a traceback in the node's log and no exit code of ours. Here SIGINT's Python handler is
at first one that only remembers the stop; the node's ``run`` (nodes.common) asks ``stop_requested`` once
rclpy is up and stops there, quietly, with exit code 0, as for a SIGINT at any later moment.

No rclpy, numpy or node module is imported at this module's top: that is its point.
"""

from __future__ import annotations

import faulthandler
import importlib
import signal
import sys
import threading

#: The node executables (setup.py installs one console script each, calling the function of that name here).
NODES = ("sim_robot", "psd_driver", "aimer", "recorder", "calibration_service", "bag_replay", "fake_psd_device")

#: A node still running this long after a SIGINT, or after its spin ended, writes where each of its threads
#: is to stderr (its log): below the 5 s a graph gives before SIGKILL. Armed at the signal too, not only
#: when the spin ends: twice psd_driver was killed with no trace, its spin not ended.
SHUTDOWN_REPORT_S = 4.0

_stop = threading.Event()


def watch_shutdown(after_s: float | None = None) -> None:
    """From now on: if this process has not ended within ``after_s`` (default SHUTDOWN_REPORT_S), dump every
    thread's stack to stderr.

    faulthandler's own watchdog thread, in C: it also reports a hang where the main thread holds the GIL
    in the middleware (seen in rclpy's destroy_node), or in the interpreter's finalisation, after run()
    has returned, where no Python thread runs any more."""
    faulthandler.dump_traceback_later(SHUTDOWN_REPORT_S if after_s is None else after_s, exit=False)


def _remember_stop(_signum, _frame) -> None:
    """SIGINT's Python handler of a node started here: the stop is kept for ``run`` to act on (while the
    node imports), and the shutdown report armed. rclpy's handler chains to it once rclpy is up."""
    _stop.set()
    watch_shutdown()


def stop_requested() -> bool:
    """Whether a SIGINT came while the node was starting (before rclpy's own handler took SIGINT over)."""
    return _stop.is_set()


def start(node: str) -> int:
    """Import the node ``dual_psd_calib.nodes.<node>`` and run its main(); 0 if stopped while importing."""
    # Only where SIGINT has Python's default handler: one ignored on start (a background job of a shell)
    # or someone else's stays as it is.
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _remember_stop)
    module = importlib.import_module(f"{__package__}.{node}")
    if _stop.is_set():
        return 0
    code = module.main()
    return 0 if code is None else code


# The console scripts, one function each.
def sim_robot() -> int:
    return start("sim_robot")


def psd_driver() -> int:
    return start("psd_driver")


def aimer() -> int:
    return start("aimer")


def recorder() -> int:
    return start("recorder")


def calibration_service() -> int:
    return start("calibration_service")


def bag_replay() -> int:
    return start("bag_replay")


def fake_psd_device() -> int:
    return start("fake_psd_device")


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1].startswith("-"):
        print("usage: python -m dual_psd_calib.nodes.entry <node> [arguments of the node]", file=sys.stderr)
        sys.exit(2)
    name = sys.argv.pop(1)              # the node's own arguments follow, as on its console script
    if name not in NODES:
        print(f"[entry] fatal: no node '{name}' in dual_psd_calib", file=sys.stderr)
        sys.exit(2)
    sys.exit(start(name))
