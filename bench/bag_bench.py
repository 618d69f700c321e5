"""Benchmarks of recording and replay (part of `make bench`).

- bag writing in the core: LiveBag (with a commit every 10 000 messages) vs
  rosbags' plain Writer (one transaction), same messages, same run;
- recording over ROS: the recorder node in its process, a publisher process
  sending PointStamped on /psd1/spot and /psd2/spot at a fixed total rate;
  recorded vs published, per rate;
- replay: bag_replay on a 5 s bag of 1 kHz streams at rate 1, 10 and as
  fast as it goes; bag seconds per wall second and the worst lag.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from dual_psd_calib.cli.graph import Graph

BLASTER = textwrap.dedent("""
    import sys, time
    import rclpy
    from geometry_msgs.msg import PointStamped
    from dual_psd_calib.nodes.common import STREAM
    rate, seconds = float(sys.argv[1]), float(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node("spot_blaster")
    pubs = [node.create_publisher(PointStamped, t, STREAM) for t in ("/psd1/spot", "/psd2/spot")]
    end = time.monotonic() + 30
    while min(p.get_subscription_count() for p in pubs) < 1 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(1.0)
    m = PointStamped()
    k = 0
    t0 = time.perf_counter()
    while True:
        t = time.perf_counter() - t0
        if t > seconds:
            break
        due = int(t * rate)
        while k < due:
            m.point.x = float(k)
            pubs[k % 2].publish(m)
            k += 1
        time.sleep(0.0002)
    wall = time.perf_counter() - t0
    print(k, wall, flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()
""")


def write_core(n: int = 200_000) -> dict:
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer

    from dual_psd_calib.io.bagfile import typestore
    from dual_psd_calib.io.live_bag import LiveBag
    data = serialize_message(PointStamped())
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for storage, plugin in (("sqlite3", StoragePlugin.SQLITE3), ("mcap", StoragePlugin.MCAP)):
            w = Writer(Path(tmp) / f"plain_{storage}", version=9, storage_plugin=plugin)
            w.open()
            c = w.add_connection("/psd1/spot", "geometry_msgs/msg/PointStamped", typestore=typestore())
            t0 = time.perf_counter()
            for i in range(n):
                w.write(c, i, data)
            w.close()
            plain = n / (time.perf_counter() - t0)
            bag = LiveBag(tmp, storage=storage, prefix=f"live_{storage}")
            bag.add_topic("/psd1/spot", "geometry_msgs/msg/PointStamped")
            t0 = time.perf_counter()
            for i in range(n):
                bag.write("/psd1/spot", i, data)
                if i % 10_000 == 9_999:
                    bag.commit()
            bag.close()
            live = n / (time.perf_counter() - t0)
            out[storage] = {"live_msg_s": live, "plain_rosbags_msg_s": plain, "ratio": live / plain}
    return out


def record_over_ros(rate_hz: float, seconds: float = 5.0, storage: str = "sqlite3") -> dict:
    from dual_psd_calib.io.bag import summarize
    graph = Graph.create()
    try:
        graph.start("recorder", {"output_dir": str(graph.workdir / "bags"), "storage": storage})
        p = subprocess.run([sys.executable, "-c", BLASTER, str(rate_hz), str(seconds)], env=graph.env,
                           capture_output=True, text=True, timeout=120)
        time.sleep(1.0)
    finally:
        codes = graph.stop(grace_s=15.0)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-500:])
    published, wall = p.stdout.split()
    published = int(published)
    bag = next((graph.workdir / "bags").glob("calib_*"))
    counts = {t.topic: t.count for t in summarize(bag).topics}
    recorded = counts.get("/psd1/spot", 0) + counts.get("/psd2/spot", 0)
    shutil.rmtree(graph.workdir, ignore_errors=True)
    return {"requested_msg_s": rate_hz, "published_msg_s": published / float(wall), "published": published,
            "recorded": recorded, "dropped": published - recorded, "storage": storage,
            "recorder_exit": codes.get("recorder")}


def _make_replay_bag(directory: Path, seconds: float = 5.0, rate_hz: float = 1000.0) -> Path:
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from dual_psd_calib.io.live_bag import LiveBag
    bag = LiveBag(directory)
    for t in ("/psd1/spot", "/psd2/spot"):
        bag.add_topic(t, "geometry_msgs/msg/PointStamped")
    bag.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    js = JointState()
    js.name = [f"joint_{i}" for i in range(1, 7)]
    js.position = [0.0] * 6
    spot = serialize_message(PointStamped())
    joints = serialize_message(js)
    t0 = 1_700_000_000 * 10 ** 9
    for i in range(int(seconds * rate_hz)):
        t = t0 + int(i * 1e9 / rate_hz)
        bag.write("/psd1/spot", t, spot)
        bag.write("/psd2/spot", t, spot)
        bag.write("/joint_states", t, joints)
    bag.close()
    return bag.path


def replay_speed(rates=(1.0, 10.0, 1000.0)) -> list[dict]:
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        bag = _make_replay_bag(Path(tmp))
        for rate in rates:
            graph = Graph.create()
            try:
                p = subprocess.run([sys.executable, "-m", "dual_psd_calib.nodes.bag_replay", str(bag), "--rate",
                                    str(rate), "--exit-at-end", "--ros-args", "-p", "start_delay_s:=0.0"],
                                   env=graph.env, capture_output=True, text=True, timeout=300)
            finally:
                graph.stop()
            m = re.search(r"replayed (\d+) messages \(([\d.]+) s of bag\) in ([\d.]+) s; max lag ([\d.]+) ms",
                          p.stdout + p.stderr)
            if p.returncode != 0 or not m:
                raise RuntimeError((p.stdout + p.stderr)[-500:])
            n, bag_s, wall_s, lag = int(m[1]), float(m[2]), float(m[3]), float(m[4])
            out.append({"rate": rate, "messages": n, "bag_s": bag_s, "wall_s": wall_s,
                        "speed": bag_s / wall_s, "speed_over_rate": bag_s / wall_s / rate,
                        "msg_s": n / wall_s, "max_lag_ms": lag})
            shutil.rmtree(graph.workdir, ignore_errors=True)
    return out
