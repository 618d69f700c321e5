"""Stand-ins for the other processes of a graph, on the test's own node (a robot driver and PSD driver
feeding the recorder; a psd_driver on a pty with the test's subscribers; a simulator's /clock).
Shared by the test files."""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from dual_psd_calib.device.fake import PtyDevice
from dual_psd_calib.io.cdr import point_stamped
from dual_psd_calib.nodes.common import STREAM

NAMES = [f"joint_{i}" for i in range(1, 7)]
Q0 = np.array([0.05, 0.3, -0.2, 0.4, 0.6, -0.5])
DEEP = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
SIM0_NS = 5_000 * 1_000_000_000         # sim time starts at 5000 s: decades before the wall clock


class Feeder:
    """Fake robot driver (200 Hz) and PSD driver (500 Hz) on the test's node."""

    def __init__(self, node, rng):
        self.node, self.rng = node, rng
        self.q = Q0.copy()
        self.velocity = np.zeros(6)
        self.noise = 2e-6
        self.names = list(NAMES)
        self.spot1 = np.zeros(2)
        self.spot2 = np.zeros(2)
        self.spots_on = True
        self.stamp_lag_s = 0.0         # stamps this much before now: samples that queued on their way
        self.t0 = time.monotonic()
        self.js_pub = node.create_publisher(JointState, "/joint_states", STREAM)
        self.s1_pub = node.create_publisher(PointStamped, "/psd1/spot", STREAM)
        self.s2_pub = node.create_publisher(PointStamped, "/psd2/spot", STREAM)
        node.create_timer(1 / 200, self.joints)
        node.create_timer(1 / 500, self.spots)

    def _stamp(self):
        return (self.node.get_clock().now() - Duration(nanoseconds=int(self.stamp_lag_s * 1e9))).to_msg()

    def truth(self):
        return self.q + self.velocity * (time.monotonic() - self.t0)

    def joints(self):
        q = self.truth() + self.rng.normal(0, self.noise, 6)
        msg = JointState()
        msg.header.stamp = self._stamp()
        # Reversed order, plus an extra joint: the recorder must pick its six by name.
        order = [5, 4, 3, 2, 1, 0]
        msg.name = [self.names[i] for i in order] + ["gripper"]
        msg.position = [float(q[i]) for i in order] + [0.0]
        self.js_pub.publish(msg)

    def spots(self):
        if not self.spots_on:
            return
        stamp = self._stamp()
        for pub, s, frame in ((self.s1_pub, self.spot1, "psd1"), (self.s2_pub, self.spot2, "psd2")):
            m = PointStamped()
            m.header.stamp = stamp
            m.header.frame_id = frame
            noisy = s + self.rng.normal(0, 0.5e-6, 2)
            m.point.x, m.point.y = float(noisy[0]), float(noisy[1])
            pub.publish(m)


class SimClock:
    """/clock from the test's node at 250 Hz (wall): SIM0 + ``rate`` x wall time while running;
    standing (the same time, still published) while paused; nothing before ``running``."""

    def __init__(self, node, rate=0.25):
        self.rate = rate                          # sim seconds per wall second
        self.sim_ns = SIM0_NS
        self.running = self.paused = False
        self._last = time.monotonic()
        self.pub = node.create_publisher(Clock, "/clock", 10)
        node.create_timer(1 / 250, self._tick)

    def _tick(self):
        now = time.monotonic()
        if self.running and not self.paused:
            self.sim_ns += int((now - self._last) * self.rate * 1e9)
        self._last = now
        if self.running:
            c = Clock()
            c.clock.sec, c.clock.nanosec = divmod(self.sim_ns, 1_000_000_000)
            self.pub.publish(c)

    def now_ns(self) -> int:
        """Sim time now (between two ticks too)."""
        if not self.running or self.paused:
            return self.sim_ns
        return self.sim_ns + int((time.monotonic() - self._last) * self.rate * 1e9)


def settle(ros, seconds=0.35):
    end = time.monotonic() + seconds
    ros.spin_until(lambda: time.monotonic() > end, seconds + 1)


class SerialDriver:
    """psd_driver (mode serial) on a pty, the test's subscribers, and its latest diagnostics."""

    def __init__(self, ros, tmp_path, *params: str, start_device: bool = True):
        self.ros = ros
        self.dev = PtyDevice(tmp_path / "psd_port") if start_device else None
        self.link = tmp_path / "psd_port"
        self.s1: list[tuple[int, float, float]] = []       # (stamp ns, x, y), decoded from the raw bytes
        self.s2: list[tuple[int, float, float]] = []
        self.diag: dict[str, str] = {}
        self.level = None
        self.message = ""
        node = ros.node
        node.create_subscription(PointStamped, "psd1/spot", lambda d: self.s1.append(point_stamped(d)), DEEP,
                                 raw=True)
        node.create_subscription(PointStamped, "psd2/spot", lambda d: self.s2.append(point_stamped(d)), DEEP,
                                 raw=True)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.proc = ros.procs.start("psd_driver", "-p", "mode:=serial", "-p", f"port:={self.link}",
                                    "-p", "reconnect_period_s:=0.2", *params)

    def _on_diag(self, msg):
        for s in msg.status:
            if s.name.startswith("psd_driver"):
                self.diag = {kv.key: kv.value for kv in s.values}
                self.level = s.level[0] if isinstance(s.level, bytes) else s.level
                self.message = s.message

    def wait_open(self, timeout=10.0, opens=1):
        ok = self.ros.spin_until(lambda: self.diag.get("port_state") == "open"
                                 and int(self.diag.get("reconnects", -1)) >= opens - 1, timeout)
        assert ok, (self.diag, self.message, self.ros.procs.log("psd_driver"))
