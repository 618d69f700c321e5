"""io.live_bag + io.bagfile: a bag durable at every commit, read back after a SIGKILL, in the form ros2 bag expects."""

import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
import yaml
from bags import joint_state_cdr, spot_cdr

from dual_psd_calib.errors import BagError, DataError
from dual_psd_calib.io.bag import read_joint_sets, summarize
from dual_psd_calib.io.bagfile import decode_cdr, open_bag, typestore
from dual_psd_calib.io.live_bag import LiveBag

NAMES = [f"joint_{i}" for i in range(1, 7)]
JS_TOPIC = "/calibration/joint_sets"
SPOT_TOPIC = "/psd1/spot"


def test_decode_accepts_rclpy_padding_that_rosbags_rejects():
    data = joint_state_cdr(np.arange(6) * 0.1, "p1", 5)
    with pytest.raises(Exception, match="size mismatch"):
        typestore().deserialize_cdr(data, "sensor_msgs/msg/JointState")
    m = decode_cdr(data, "sensor_msgs/msg/JointState")
    assert list(m.name) == NAMES and np.array_equal(m.position, np.arange(6) * 0.1)
    assert m.header.frame_id == "p1" and m.header.stamp.nanosec == 5
    with pytest.raises(Exception):
        decode_cdr(data + bytes(16), "sensor_msgs/msg/JointState")      # more than padding: refused
    with pytest.raises(Exception):
        decode_cdr(b"\x07\x07\x00\x00" + data[4:], "sensor_msgs/msg/JointState")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_checkpoint_metadata_is_what_rosbags_writes_at_close(tmp_path, storage):
    bag = LiveBag(tmp_path, storage=storage, custom_data={"k": "v"})
    bag.add_topic(JS_TOPIC, "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.add_topic(SPOT_TOPIC, "geometry_msgs/msg/PointStamped")
    for k in range(3):
        bag.write(SPOT_TOPIC, 10 + k, spot_cdr(k * 1e-6, 0))
    bag.write(JS_TOPIC, 20, joint_state_cdr(np.zeros(6), "p1", 20))
    bag.commit()
    ours = yaml.safe_load((bag.path / "metadata.yaml").read_text())
    bag.close()
    theirs = yaml.safe_load((bag.path / "metadata.yaml").read_text())
    assert ours == theirs
    assert theirs["rosbag2_bagfile_information"]["message_count"] == 4


def test_bag_names_are_unique_and_nothing_is_overwritten(tmp_path):
    when = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
    a = LiveBag(tmp_path, now=when)
    b = LiveBag(tmp_path, now=when)
    assert a.path.name == "calib_20260102T030405Z" and b.path.name == "calib_20260102T030405Z_2"
    (tmp_path / "calib_20260102T030405Z_3").write_text("someone's file")
    c = LiveBag(tmp_path, now=when)
    assert c.path.name == "calib_20260102T030405Z_4"
    assert (tmp_path / "calib_20260102T030405Z_3").read_text() == "someone's file"
    for x in (a, b, c):
        x.close()
    with pytest.raises(BagError, match="unknown"):
        LiveBag(tmp_path, storage="rosbag1")
    with pytest.raises(DataError):
        LiveBag(tmp_path, custom_data={"k": 1})
    with pytest.raises(BagError, match="cannot create"):
        LiveBag(tmp_path / "a_file_not_a_dir" if (tmp_path / "a_file_not_a_dir").write_text("x") else tmp_path)


def test_an_empty_run_is_a_readable_bag_with_no_joint_sets(tmp_path):
    bag = LiveBag(tmp_path)
    bag.add_topic(JS_TOPIC, "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.commit()
    with pytest.raises(BagError, match="no joint sets"):
        read_joint_sets(bag.path)
    bag.close()
    assert summarize(bag.path).joint_sets_per_placement == {}


def test_sqlite3_bag_has_the_schema_ros2_bag_expects(tmp_path):
    bag = LiveBag(tmp_path, custom_data={"dual_psd_calib.version": "x"})
    bag.add_topic(JS_TOPIC, "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.add_topic(SPOT_TOPIC, "geometry_msgs/msg/PointStamped")
    bag.write(JS_TOPIC, 5, joint_state_cdr(np.zeros(6), "p1", 5))
    bag.write(SPOT_TOPIC, 6, spot_cdr(0, 0))
    bag.close()
    meta = yaml.safe_load((bag.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "sqlite3"
    assert meta["relative_file_paths"] == [f"{bag.path.name}.db3"]
    assert meta["custom_data"] == {"dual_psd_calib.version": "x"}
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    js = topics[JS_TOPIC]["topic_metadata"]
    assert js["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert js["type_description_hash"] == typestore().hash_rihs01("sensor_msgs/msg/JointState")
    assert js["type_description_hash"].startswith("RIHS01_")
    con = sqlite3.connect(bag.path / f"{bag.path.name}.db3")
    try:
        cols = [r[1] for r in con.execute("PRAGMA table_info(topics)")]
        assert cols == ["id", "name", "type", "serialization_format", "offered_qos_profiles",
                        "type_description_hash"]
        rows = {r[0]: r[1:] for r in con.execute(
            "SELECT name, type, serialization_format, type_description_hash FROM topics")}
        assert rows[JS_TOPIC] == ("sensor_msgs/msg/JointState", "cdr", js["type_description_hash"])
        assert con.execute("SELECT schema_version FROM schema").fetchone()[0] == 4
        defs = dict(con.execute("SELECT topic_type, type_description_hash FROM message_definitions"))
        assert defs["geometry_msgs/msg/PointStamped"] == typestore().hash_rihs01("geometry_msgs/msg/PointStamped")
        assert con.execute("SELECT count(*) FROM messages").fetchone()[0] == 2
        version, text = con.execute("SELECT metadata_version, metadata FROM metadata").fetchone()
        assert version == 9 and yaml.safe_load(text)["message_count"] == 2
    finally:
        con.close()


def test_mcap_live_bag_is_read_by_the_mcap_libraries(tmp_path):
    mcap_reader = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_ros2.decoder")
    bag = LiveBag(tmp_path, storage="mcap")
    bag.add_topic(JS_TOPIC, "sensor_msgs/msg/JointState", latched=True, depth=1000)
    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    for k in range(3):
        bag.write(JS_TOPIC, 100 + k, joint_state_cdr(q + k, f"p{k}", 100 + k))
        bag.commit()                              # one chunk per commit, as the recorder does
    bag.close()
    with open(next(bag.path.glob("*.mcap")), "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        got = [(ch.topic, m.log_time, msg) for _, ch, m, msg in reader.iter_decoded_messages()]
    assert [(t, lt) for t, lt, _ in got] == [(JS_TOPIC, 100), (JS_TOPIC, 101), (JS_TOPIC, 102)]
    for k, (_, _, msg) in enumerate(got):
        assert list(msg.name) == NAMES and msg.header.frame_id == f"p{k}"
        assert np.array_equal(np.array(msg.position), q + k)


KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    sys.path.insert(0, {test_dir!r})
    from bags import joint_state_cdr, spot_cdr
    from dual_psd_calib.io.live_bag import LiveBag
    bag = LiveBag({out!r}, storage={storage!r})
    bag.add_topic("/calibration/joint_sets", "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.add_topic("/psd1/spot", "geometry_msgs/msg/PointStamped")
    for k in range(4):
        for i in range(500):
            bag.write("/psd1/spot", k * 10**9 + i * 10**6, spot_cdr(i * 1e-9, k * 1e-9))
        bag.write("/calibration/joint_sets", k * 10**9 + 600 * 10**6,
                  joint_state_cdr(np.full(6, 0.01 * k), "placement_1", k * 10**9 + 600 * 10**6))
        bag.commit()
    for i in range(300):          # written, never committed: may be lost
        bag.write("/psd1/spot", 5 * 10**9 + i, spot_cdr(0, 0))
    print(bag.path, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_everything_committed_survives_sigkill(tmp_path, storage):
    script = KILLED_WRITER.format(test_dir=str(Path(__file__).parent), out=str(tmp_path), storage=storage)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr
    path = Path(p.stdout.strip())
    data = read_joint_sets(path)
    assert len(data) == 4 and data.placements == ("placement_1",) * 4
    assert np.array_equal(data.q_rad[:, 0], [0.0, 0.01, 0.02, 0.03])
    info = summarize(path)
    spots = {t.topic: t.count for t in info.topics}["/psd1/spot"]
    assert 2000 <= spots <= 2300, spots
    if storage == "mcap":
        assert "interrupted" in info.recovered
    with open_bag(path) as b:
        assert {t.name for t in b.topics} == {JS_TOPIC, SPOT_TOPIC}
        assert b.topic(JS_TOPIC).latched and not b.topic(SPOT_TOPIC).latched
    # Reading never changed the bag.
    before = {f.name: f.stat().st_size for f in path.iterdir()}
    read_joint_sets(path)
    assert {f.name: f.stat().st_size for f in path.iterdir()} == before


HALF_DONE_TRANSACTION = textwrap.dedent("""
    import os, signal, sqlite3, sys
    con = sqlite3.connect(sys.argv[1])
    con.execute("PRAGMA cache_size=1")        # spill: pages go into the database before the commit
    con.execute("BEGIN")
    con.execute("DELETE FROM messages")
    for i in range(2000):
        con.execute("INSERT INTO messages (topic_id, timestamp, data) VALUES (1, ?, ?)", (i, os.urandom(300)))
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_writer_killed_inside_a_transaction_leaves_the_last_commit_readable(tmp_path):
    """A hot journal beside the database: the reader rolls it back in a copy, the bag is not touched."""
    bag = LiveBag(tmp_path)
    bag.add_topic(JS_TOPIC, "sensor_msgs/msg/JointState", latched=True, depth=1000)
    for k in range(3):
        bag.write(JS_TOPIC, k + 1, joint_state_cdr(np.full(6, 0.1 * k), "p", k + 1))
    bag.commit()
    bag.abort()
    db = next(bag.path.glob("*.db3"))
    p = subprocess.run([sys.executable, "-c", HALF_DONE_TRANSACTION, str(db)], capture_output=True, timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr
    journal = db.with_name(db.name + "-journal")
    assert journal.stat().st_size > 0
    before = (db.read_bytes(), journal.read_bytes())
    data = read_joint_sets(bag.path)
    assert len(data) == 3 and np.allclose(data.q_rad[:, 0], [0.0, 0.1, 0.2])
    assert summarize(bag.path).recovered
    assert (db.read_bytes(), journal.read_bytes()) == before          # the bag itself untouched


BUSY_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {test_dir!r})
    from bags import joint_state_cdr, spot_cdr
    from dual_psd_calib.io.live_bag import LiveBag
    bag = LiveBag({out!r}, storage="sqlite3")
    bag.add_topic("/calibration/joint_sets", "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.add_topic("/psd1/spot", "geometry_msgs/msg/PointStamped")
    bag.commit()
    print(bag.path, flush=True)
    k = 0
    while not sys.stdin.closed and k < 4000:
        for i in range(200):
            bag.write("/psd1/spot", k * 10**9 + i * 10**6, spot_cdr(i * 1e-9, k * 1e-9))
        bag.write("/calibration/joint_sets", k * 10**9 + 600 * 10**6,
                  joint_state_cdr(np.full(6, 0.001 * k), "placement_1", k * 10**9 + 600 * 10**6))
        bag.commit()
        k += 1
        time.sleep(0.005)
""")


def test_a_bag_read_while_it_is_written_gives_a_committed_prefix_every_time(tmp_path):
    """rosbags reads sqlite3 without locks: in place, a read during a commit saw a malformed database.
    Every read here, while a writer commits every few ms, gives the sets of some commit, in order."""
    script = BUSY_WRITER.format(test_dir=str(Path(__file__).parent), out=str(tmp_path))
    p = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        path = Path(p.stdout.readline().strip())
        seen = []
        deadline = time.monotonic() + 60
        while len(seen) < 40 and time.monotonic() < deadline and p.poll() is None:
            try:
                data = read_joint_sets(path)
            except BagError as exc:      # before the first joint set is committed: none in the bag yet
                assert not seen and "no joint sets" in str(exc), exc
                continue
            k = np.rint(data.q_rad[:, 0] / 0.001).astype(int)
            assert np.array_equal(k, np.arange(len(k))), k          # a prefix of what was written, whole
            seen.append(len(k))
        assert len(seen) == 40 and seen == sorted(seen) and seen[-1] > seen[0], seen
    finally:
        p.stdin.close()
        p.kill()
        p.wait(10)


def test_a_journal_deleted_between_listing_and_reading_is_no_journal(tmp_path, monkeypatch):
    """A writer's commit deletes its -journal between the reader's listing and its stat (a fresh clone's run
    saw FileNotFoundError escape there): no journal, no error."""
    from dual_psd_calib.io import bagfile
    (tmp_path / "b.db3").write_bytes(b"")
    gone = tmp_path / "b.db3-journal"
    monkeypatch.setattr(Path, "glob", lambda self, pat: iter([gone]) if pat == "*.db3-journal" else iter([]))
    assert not gone.exists()
    assert bagfile._has_journal(tmp_path) is False
