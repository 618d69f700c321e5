"""io.cdr: the fast PointStamped decoder agrees with rclpy's serializer, and refuses what is not one."""

import numpy as np
import pytest

from dual_psd_calib.io.cdr import CdrError, point_stamped

serialization = pytest.importorskip("rclpy.serialization")
from geometry_msgs.msg import PointStamped  # noqa: E402


@pytest.mark.parametrize("frame_id", ["", "p", "psd1", "psd2_", "a_longer_frame_id_of_21", "x" * 64])
def test_agrees_with_rclpy(frame_id, rng):
    for _ in range(50):
        m = PointStamped()
        m.header.frame_id = frame_id
        m.header.stamp.sec = int(rng.integers(0, 2**31 - 1))
        m.header.stamp.nanosec = int(rng.integers(0, 10**9))
        m.point.x, m.point.y, m.point.z = (float(v) for v in rng.normal(0, 1e-3, 3))
        stamp, x, y = point_stamped(serialization.serialize_message(m))
        assert stamp == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        assert (x, y) == (m.point.x, m.point.y)
    m.point.x = float("nan")
    assert np.isnan(point_stamped(serialization.serialize_message(m))[1])


def test_refuses_what_is_not_a_point_stamped():
    good = serialization.serialize_message(PointStamped())
    for bad in (b"", b"\x00\x01", good[:-20], b"\x07" + good[1:], good[:12] + b"\xff\xff\xff\x7f" + good[16:]):
        with pytest.raises(CdrError):
            point_stamped(bad)
