"""psd_driver over real rclpy: a node process, joint states from the test, spots checked against VirtualPSD."""

from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from dual_psd_calib.nodes.common import STREAM
from dual_psd_calib.sim.virtual_psd import VirtualPSD

NAMES = [f"joint_{i}" for i in range(1, 7)]
# The test reads with a deep queue so that a busy test process loses nothing (compatible with STREAM).
DEEP = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)


def _key(m: PointStamped) -> tuple[int, int]:
    return m.header.stamp.sec, m.header.stamp.nanosec


def _sec(m: PointStamped) -> float:
    return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec


def _xy(m: PointStamped) -> np.ndarray:
    return np.array([m.point.x, m.point.y])


class Driver:
    """The psd_driver process plus the test's side of it: a joint-state feed and spot/diagnostic buffers."""

    def __init__(self, ros, *params: str):
        self.ros = ros
        self.proc = ros.procs.start("psd_driver", *params)
        node = ros.node
        self.s1: list[PointStamped] = []
        self.s2: list[PointStamped] = []
        self.diag: list[DiagnosticStatus] = []
        # The stamps seen on each topic, and how many of them on both (kept as they come: O(1) per message).
        self.k1: set[tuple[int, int]] = set()
        self.k2: set[tuple[int, int]] = set()
        self.n_both = 0
        node.create_subscription(PointStamped, "psd1/spot", lambda m: self._took(m, self.s1, self.k1, self.k2), DEEP)
        self.sub2 = node.create_subscription(PointStamped, "psd2/spot",
                                             lambda m: self._took(m, self.s2, self.k2, self.k1), DEEP)
        node.create_subscription(DiagnosticArray, "/diagnostics",
                                 lambda m: self.diag.extend(s for s in m.status if s.name.startswith("psd_driver")),
                                 10)
        self.pub = node.create_publisher(JointState, "sim/true_joint_states", STREAM)
        self.q: np.ndarray | None = None
        node.create_timer(0.02, self._feed)          # 50 Hz, well inside stale_timeout_s
        assert ros.spin_until(lambda: len(self.s1) > 0 and len(self.s2) > 0, 8.0), \
            "no spots from psd_driver:\n" + ros.procs.log("psd_driver")

    def _took(self, m: PointStamped, buf: list, keys: set, other: set) -> None:
        buf.append(m)
        k = _key(m)
        keys.add(k)
        self.n_both += k in other

    def clear(self) -> None:
        for c in (self.s1, self.s2, self.k1, self.k2):
            c.clear()
        self.n_both = 0

    def _feed(self) -> None:
        if self.q is not None:
            msg = JointState(name=NAMES, position=[float(v) for v in self.q])
            msg.header.stamp = self.ros.node.get_clock().now().to_msg()
            self.pub.publish(msg)

    def pairs(self) -> list[tuple[PointStamped, PointStamped]]:
        by_stamp = {_key(m): m for m in self.s2}
        return [(m, by_stamp[_key(m)]) for m in self.s1 if _key(m) in by_stamp]

    def settle(self, e1: np.ndarray, e2: np.ndarray, timeout: float = 5.0, n: int = 20):
        """Wait until the spots equal (e1, e2), then check the next ``n`` pairs; return them."""
        def matches(m1, m2):
            return np.allclose(_xy(m1), e1, rtol=0, atol=1e-12, equal_nan=True) and \
                np.allclose(_xy(m2), e2, rtol=0, atol=1e-12, equal_nan=True)

        # The wait looks at the newest spot of each stream only, in O(1): pairing the whole buffer after
        # every callback made the test fall behind a 500 Hz driver (CI saw 5 s of the previous pose's spots).
        self.clear()
        assert self.ros.spin_until(lambda: bool(self.s1) and bool(self.s2) and matches(self.s1[-1], self.s2[-1]),
                                   timeout), \
            f"spots never became {e1}, {e2}; last {[_xy(m) for m in (self.s1[-1:] + self.s2[-1:])]}"
        self.clear()
        # Until n samples have come on both topics: one topic's reader can still hold a backlog of older
        # spots the other has already delivered (the wait above looks at the newest of each only; a fresh
        # clone's run saw 3 common stamps in 21 of each).
        assert self.ros.spin_until(lambda: len(self.s1) > n and len(self.s2) > n and self.n_both > n, timeout)
        pairs = self.pairs()
        # Every psd1 spot has its psd2 twin with the same stamp (away from the edges of the window).
        k2 = sorted(_key(m) for m in self.s2)
        inner = [m for m in self.s1 if k2[0] <= _key(m) <= k2[-1]]
        assert len(pairs) >= len(inner) >= n - 2
        for m1, m2 in pairs:
            assert matches(m1, m2), (_xy(m1), _xy(m2), e1, e2)
            assert (m1.header.frame_id, m2.header.frame_id) == ("psd1", "psd2")
            assert m1.point.z == 0.0 and m2.point.z == 0.0
        stamps = [_key(m1) for m1, _ in pairs]
        assert len(set(stamps)) == len(stamps) and stamps == sorted(stamps)   # one stamp per sample
        return pairs


NAN2 = np.array([np.nan, np.nan])


def test_spots_follow_true_joint_states(ros, cell):
    pl = cell.placements[0]
    v = VirtualPSD(cell, pl.label, noise_m=0.0)
    drv = Driver(ros, "-p", "noise_m:=0.0", "-p", "rate_hz:=500.0", "-p", "stale_timeout_s:=0.3")
    # No joint state yet: NaN spots, never anything else, and ERROR on /diagnostics.
    drv.settle(NAN2, NAN2)
    assert ros.spin_until(lambda: len(drv.diag) > 0, 3.0)
    assert drv.diag[0].level == DiagnosticStatus.ERROR and "no joint states" in drv.diag[0].message
    # At the first aimed pose: both spots centred, exactly what VirtualPSD says.
    q = cell.first_aimed_pose(pl)
    drv.q = q
    e1, e2 = v.measure(q)
    np.testing.assert_allclose(np.r_[e1, e2], 0.0, atol=1e-12)
    drv.settle(e1, e2)
    # Slightly off the line: off-centre spots, still equal to VirtualPSD.
    q2 = q + np.array([2e-4, -3e-4, 1e-4, 5e-4, -4e-4, 3e-4])
    drv.q = q2
    e1, e2 = v.measure(q2)
    assert np.isfinite(np.r_[e1, e2]).all() and np.abs(np.r_[e1, e2]).max() > 1e-5
    drv.settle(e1, e2)
    # The feed stops: after stale_timeout_s the spots are NaN again, not the last ones.
    drv.q = None
    drv.settle(NAN2, NAN2)


def test_saturation_clips_readings(ros, cell):
    """A saturating sensor reports at most +-saturation_m, however far the spot really is."""
    pl = cell.placements[0]
    q = cell.first_aimed_pose(pl) + np.array([2e-4, -3e-4, 1e-4, 5e-4, -4e-4, 3e-4])
    e1, e2 = VirtualPSD(cell, pl.label, noise_m=0.0).measure(q)
    sat = 0.5 * float(np.abs(np.r_[e1, e2]).max())
    drv = Driver(ros, "-p", "noise_m:=0.0", "-p", f"saturation_m:={sat!r}")
    drv.q = q
    drv.settle(np.clip(e1, -sat, sat), np.clip(e2, -sat, sat))


def _rate(ros, drv, window: float = 2.0) -> float:
    """psd1 samples per second whose stamps fall in a ``window``: the node's rate as received."""
    drv.s1.clear()
    drv.diag.clear()
    assert ros.spin_until(lambda: len(drv.s1) > 0, 2.0)
    t0 = _sec(drv.s1[0]) + 0.05
    ros.spin_until(lambda: _sec(drv.s1[-1]) >= t0 + window, window + 2.0)
    stamps = np.array([_sec(m) for m in drv.s1])
    rate = np.count_nonzero((stamps >= t0) & (stamps < t0 + window)) / window
    print(f"psd1/spot receive rate: {rate:.0f} Hz; node: "
          + ", ".join(f"{kv.key}={kv.value}" for d in drv.diag for kv in d.values
                      if kv.key in ("publish_rate_hz", "dropped_samples")))
    return rate


def test_publish_rate_and_diagnostics(ros, cell):
    pl = cell.placements[0]
    drv = Driver(ros, "-p", "noise_m:=0.0", "-p", "rate_hz:=500.0")
    drv.q = cell.first_aimed_pose(pl)
    drv.settle(*VirtualPSD(cell, pl.label, noise_m=0.0).measure(drv.q))
    ros.node.destroy_subscription(drv.sub2)             # the rate is measured on psd1/spot alone
    rate = _rate(ros, drv)
    if rate < 400.0:                                     # a loaded machine: one more window
        rate = _rate(ros, drv)
    assert rate >= 400.0, rate
    assert drv.diag, "no diagnostics in 2 s"
    st = drv.diag[-1]
    values = {kv.key: kv.value for kv in st.values}
    assert st.level == DiagnosticStatus.OK, (st.message, values)
    assert values["mode"] == "sim" and values["placement"] == pl.label
    assert float(values["valid_fraction"]) == 1.0
    assert float(values["publish_rate_hz"]) >= 400.0
    assert float(values["joint_state_age_s"]) < 0.5


def _set(ros, **params):
    cli = ros.node.create_client(SetParameters, "/psd_driver/set_parameters")
    req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in params.items()])
    return ros.call(cli, req, timeout=5.0).results[0]


def test_placement_change_through_set_parameters(ros, cell):
    first, other = cell.placements[0], cell.placements[1]
    drv = Driver(ros, "-p", "noise_m:=0.0", "-p", "rate_hz:=500.0")
    # Fresh joint states but the beam far off the device: NaN spots and WARN (not ERROR).
    far = cell.first_aimed_pose(first) + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert np.isnan(np.r_[VirtualPSD(cell, first.label, noise_m=0.0).measure(far)]).all()
    drv.q = far
    drv.settle(NAN2, NAN2)
    assert ros.spin_until(lambda: any(d.level == DiagnosticStatus.WARN for d in drv.diag), 2.5), drv.diag
    assert "no valid spot" in next(d for d in drv.diag if d.level == DiagnosticStatus.WARN).message
    # Aimed at the other placement's line: off at the first placement, centred once switched.
    q = cell.first_aimed_pose(other)
    drv.q = q
    at_first = VirtualPSD(cell, first.label, noise_m=0.0).measure(q)
    at_other = VirtualPSD(cell, other.label, noise_m=0.0).measure(q)
    np.testing.assert_allclose(np.r_[at_other], 0.0, atol=1e-12)
    assert not np.allclose(np.r_[at_first], np.r_[at_other], atol=1e-6, equal_nan=True)
    drv.settle(*at_first)
    r = _set(ros, placement=other.label)
    assert r.successful, r.reason
    drv.settle(*at_other)
    r = _set(ros, placement="nowhere")
    assert not r.successful and "unknown placement 'nowhere'" in r.reason and other.label in r.reason
    drv.settle(*at_other)                      # the rejected label changed nothing
    assert _set(ros, rate_hz=0.0).successful is False    # out of range


@pytest.mark.parametrize("arg, text", [("frame_format:=nmea", "not one of"), ("port:=''", "parameter port: empty"),
                                       ("psd1_gains:=[1.0,1.0,1.0]", "gains must be 4 numbers"),
                                       ("psd2_gains:=[1.0,-1.0,1.0,1.0]", "gain B")])
def test_bad_serial_parameters_fail_with_one_line(ros, arg, text):
    p = ros.procs.start("psd_driver", "-p", "mode:=serial", "-p", arg)
    assert p.wait(timeout=8.0) == 2
    lines = [ln for ln in ros.procs.log("psd_driver").splitlines() if ln.strip()]
    assert len(lines) == 1 and text in lines[0], lines


def test_sigint_exits_zero(ros):
    drv = Driver(ros, "-p", "rate_hz:=500.0")
    assert drv.proc.poll() is None
    assert ros.procs.stop(drv.proc, timeout=5.0) == 0, ros.procs.log("psd_driver")


@pytest.mark.parametrize("arg, text", [("rate_hz:=0.0", "rate_hz"), ("rate_hz:=500", "float"),
                                       ("placement:=nowhere", "unknown placement")])
def test_bad_parameters_fail_with_one_line(ros, arg, text):
    p = ros.procs.start("psd_driver", "-p", arg)
    assert p.wait(timeout=8.0) == 2
    lines = [ln for ln in ros.procs.log("psd_driver").splitlines() if ln.strip()]
    assert len(lines) == 1 and text in lines[0], lines
