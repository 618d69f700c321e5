"""The rclpy side of ``dual-psd-calib watch``: subscriptions that feed a :class:`~dual_psd_calib.cli.watch.Watcher`.

No executor and no callbacks: like the markers' view (:mod:`.markers`), each frame takes what is
waiting. The streams (joint states, spots: hundreds of hertz) are best effort with depth 1, so
they hear best-effort and reliable publishers alike and the middleware keeps only the newest
message; a frame costs one message per stream, not one per sample. The aimer's progress and
/diagnostics are events: reliable, and every message is taken. Ages come from the middleware's
reception time of each message (this machine's clock), not from the senders' stamps.
"""

from __future__ import annotations

import os
import re
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.exceptions import NameValidationException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from ..errors import InputError
from .common import _rcl_text, never_called, take_waiting
from .markers import NEWEST

EVENTS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)


class WatchFeed:
    """A hidden node (``_dual_psd_calib_watch_<pid>``) with the watch's subscriptions; :meth:`poll` feeds them
    into ``watcher``'s methods. ``topics``: joint_states, psd1, psd2, progress, diagnostics (names as
    given, resolved against ``namespace`` and the --ros-args remaps)."""

    def __init__(self, namespace: str, topics: dict[str, str], ros_args: list[str] | None = None):
        self.context = rclpy.context.Context()
        try:
            # Our own signal handling (Ctrl-C, SIGTERM): rclpy's would shut the context down under the loop.
            rclpy.init(args=["dual-psd-calib", *(ros_args or [])], context=self.context,
                       signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.RCLError as exc:
            raise InputError(_rcl_text(exc)) from None
        try:
            self.node = rclpy.create_node(f"_dual_psd_calib_watch_{os.getpid()}", context=self.context,
                                          namespace=namespace, start_parameter_services=False,
                                          enable_rosout=False)
            self._subs = {
                "joint_states": self.node.create_subscription(JointState, topics["joint_states"], never_called, NEWEST),
                "psd1": self.node.create_subscription(PointStamped, topics["psd1"], never_called, NEWEST),
                "psd2": self.node.create_subscription(PointStamped, topics["psd2"], never_called, NEWEST),
                "progress": self.node.create_subscription(String, topics["progress"], never_called, EVENTS),
                "diagnostics": self.node.create_subscription(DiagnosticArray, topics["diagnostics"], never_called,
                                                             EVENTS),
            }
        except (NameValidationException, _rclpy.RCLError, ValueError, TypeError) as exc:   # a bad namespace or name
            self.close()
            # rclpy's text points at the bad character on a line of its own: one line, without the caret.
            raise InputError(re.sub(r"\s*\^\s*$", "", _rcl_text(exc))) from None
        except Exception:
            self.close()
            raise

    def topic_names(self) -> dict[str, str]:
        """The resolved names (namespace and remaps applied), as the screen shows them."""
        return {k: s.topic_name for k, s in self._subs.items()}

    @staticmethod
    def _take(sub, newest_only: bool):
        """(message, arrival time on time.monotonic()) of what waits on ``sub``."""
        out = take_waiting(sub)
        if newest_only:
            out = out[-1:]
        now_mono, now_ns = time.monotonic(), time.time_ns()
        taken = []
        for msg, info in out:
            received = (info.get("received_timestamp") or 0) if isinstance(info, dict) else 0
            # The middleware's reception time when it gives one, else now (at most a frame late).
            t = now_mono - max(0.0, (now_ns - received) * 1e-9) if received else now_mono
            taken.append((msg, t))
        return taken

    def poll(self, watcher) -> None:
        for msg, t in self._take(self._subs["joint_states"], True):
            watcher.joint_state(msg.name, msg.position, msg.velocity, t)
        for k in (0, 1):
            for msg, t in self._take(self._subs[f"psd{k + 1}"], True):
                watcher.spot(k, msg.point.x, msg.point.y, t)
        for msg, t in self._take(self._subs["progress"], False):
            watcher.progress(msg.data, t)
        for msg, t in self._take(self._subs["diagnostics"], False):
            watcher.diagnostics([(s.name, s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level),
                                  s.message, [(kv.key, kv.value) for kv in s.values]) for s in msg.status], t)

    def close(self) -> None:
        node = getattr(self, "node", None)
        if node is not None:
            node.destroy_node()
            self.node = None
        rclpy.try_shutdown(context=self.context)
