"""Bags and messages the tests write, independently of the package's writers.

rosbags directly (its own typestore and Writer, none of ``write_joint_sets``' checks) for bags; rclpy's
serializer (what the recorder writes) for single messages. One place, so every test file builds its
broken and good bags the same way.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from dual_psd_calib.io.bag import JOINT_SETS_TOPIC, JOINT_STATE_TYPE, typestore

POINT_STAMPED_TYPE = "geometry_msgs/msg/PointStamped"
NAMES = tuple(f"joint_{i}" for i in range(1, 7))


def _plugin(storage) -> StoragePlugin:
    if isinstance(storage, StoragePlugin):
        return storage
    return {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]


def _header(stamp_ns: int, frame_id: str):
    t = typestore().types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                    frame_id=frame_id)


def joint_state(names, positions, *, frame_id: str = "placement_a", stamp_ns: int = 1_000):
    """A rosbags JointState (no velocities or efforts)."""
    return typestore().types[JOINT_STATE_TYPE](
        header=_header(stamp_ns, frame_id),
        name=list(names),
        position=np.array(positions, dtype=np.float64),  # a contiguous copy, as CDR needs
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )


def point_stamped(x: float, y: float, *, frame_id: str = "psd1", stamp_ns: int = 0):
    """A rosbags PointStamped at (x, y, 0)."""
    t = typestore().types
    return t[POINT_STAMPED_TYPE](header=_header(stamp_ns, frame_id),
                                 point=t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0))


def write_topics(path: Path, topics: dict, *, storage="sqlite3") -> Path:
    """A bag of ``{topic: (msgtype, [(log_time_ns, message), ...])}``, written with rosbags directly."""
    ts = typestore()
    with Writer(path, version=9, storage_plugin=_plugin(storage)) as writer:
        for topic, (msgtype, rows) in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=ts)
            for t_ns, msg in rows:
                writer.write(conn, int(t_ns), ts.serialize_cdr(msg, msgtype))
    return path


def write_raw(path: Path, messages, *, topic: str = JOINT_SETS_TOPIC, msgtype: str = JOINT_STATE_TYPE,
              storage=StoragePlugin.SQLITE3, times_ns=None) -> Path:
    """A bag of ``messages`` on one topic (log times ``times_ns``, default 1000, 1001, ...), with rosbags
    directly, bypassing write_joint_sets' checks."""
    messages = list(messages)
    times = times_ns if times_ns is not None else [1_000 + i for i in range(len(messages))]
    return write_topics(path, {topic: (msgtype, list(zip(times, messages)))}, storage=storage)


def write_joint_set_rows(path: Path, rows, names=NAMES, *, storage="sqlite3") -> Path:
    """A bag of joint sets from ``(label, stamp_ns, q)`` rows (log time: the stamp, + the row's index)."""
    rows = list(rows)
    msgs = [joint_state(names, q, frame_id=label, stamp_ns=stamp) for label, stamp, q in rows]
    return write_raw(path, msgs, storage=storage, times_ns=[stamp + i for i, (_, stamp, _) in enumerate(rows)])


# -- rclpy's messages (imported when used: the bag writers above need no ROS) ----------------------------

def ros_joint_state(q, label: str, stamp_ns: int, names=NAMES):
    """An rclpy JointState, as the recorder publishes a joint set."""
    from sensor_msgs.msg import JointState
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    m.header.frame_id = label
    m.name = list(names)
    m.position = [float(v) for v in q]
    return m


def joint_state_cdr(q, label: str, stamp_ns: int, names=NAMES) -> bytes:
    """A JointState serialized by rclpy (rmw_fastrtps), as the recorder writes it."""
    from rclpy.serialization import serialize_message
    return serialize_message(ros_joint_state(q, label, stamp_ns, names))


def spot_cdr(x: float, y: float) -> bytes:
    """A PointStamped of PSD1 serialized by rclpy."""
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message
    m = PointStamped()
    m.header.frame_id = "psd1"
    m.point.x, m.point.y = float(x), float(y)
    return serialize_message(m)


def unclosed_mcap(path: Path, rows, names=NAMES) -> Path:
    """A bag at ``path`` of joint sets from ``(label, stamp_ns, q)`` rows whose recording was interrupted
    after its last commit (a recorder killed): a copy of a live MCAP bag (io.live_bag.LiveBag) taken
    before it is closed, so without the MCAP summary."""
    import shutil

    from dual_psd_calib.io.live_bag import LiveBag
    writer_dir = path.with_name(path.name + ".writer")
    writer_dir.mkdir()
    bag = LiveBag(writer_dir, storage="mcap")
    bag.add_topic(JOINT_SETS_TOPIC, JOINT_STATE_TYPE, latched=True, depth=1000)
    ts = typestore()
    for label, stamp, q in rows:
        bag.write(JOINT_SETS_TOPIC, stamp, ts.serialize_cdr(joint_state(names, q, frame_id=label, stamp_ns=stamp),
                                                            JOINT_STATE_TYPE))
    bag.commit()
    shutil.copytree(bag.path, path)
    bag.abort()
    return path
