"""Joint sets in rosbag2 bags: round trips, and every broken bag -> BagError."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from bags import joint_state, write_raw
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.errors import BagError, DataError, InputError
from dual_psd_calib.io.bag import (
    JOINT_SETS_TOPIC,
    JOINT_STATE_TYPE,
    read_custom_data,
    read_joint_sets,
    summarize,
    typestore,
    write_joint_sets,
)

NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
STORAGES = ["sqlite3", "mcap"]


def make_joint_sets(n: int = 7, *, stamps: bool = True) -> JointSets:
    rng = np.random.default_rng(42)
    # Full-precision doubles, so "equal" really means bit-exact.
    q = rng.uniform(-np.pi, np.pi, size=(n, 6)) + rng.normal(scale=1e-9, size=(n, 6))
    placements = tuple("placement_a" if j < 4 else "placement_b" for j in range(n))
    stamps_ns = tuple(1_700_000_000_123_456_789 + 2_500_000_000 * j for j in range(n)) if stamps else ()
    return JointSets(q_rad=q, placements=placements, joint_names=NAMES, stamps_ns=stamps_ns)


def storage_file(bag: Path) -> Path:
    (file,) = [p for p in bag.iterdir() if p.suffix in (".db3", ".mcap")]
    return file


def tree_digest(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def expect_bag_error(call, *substrings: str) -> BagError:
    with pytest.raises(BagError) as info:
        call()
    text = str(info.value)
    assert "\n" not in text
    for sub in substrings:
        assert sub in text, text
    return info.value


# --- round trips -----------------------------------------------------------

@pytest.mark.parametrize("storage", STORAGES)
def test_round_trip(tmp_path: Path, storage: str) -> None:
    js = make_joint_sets()
    custom = {"cell": "irb120-bench", "operator": "ä ö – unicode", "empty": ""}
    bag = write_joint_sets(tmp_path / "bag", js, storage=storage, custom_data=custom)
    assert bag == tmp_path / "bag"
    assert (bag / "metadata.yaml").is_file()
    assert storage_file(bag).suffix == {"sqlite3": ".db3", "mcap": ".mcap"}[storage]

    back = read_joint_sets(bag)
    assert back.q_rad.dtype == np.float64
    assert np.array_equal(back.q_rad, js.q_rad)  # exact, not approx
    assert back.placements == js.placements
    assert back.placement_labels == ("placement_a", "placement_b")
    assert back.stamps_ns == js.stamps_ns
    assert back.joint_names == NAMES
    assert read_custom_data(bag) == custom


@pytest.mark.parametrize("storage", STORAGES)
def test_written_topic_is_latched_and_recorded_at_its_stamps(tmp_path: Path, storage: str) -> None:
    js = make_joint_sets()
    bag = write_joint_sets(tmp_path / "bag", js, storage=storage)
    with Reader(bag) as reader:
        (conn,) = reader.connections
        assert (conn.topic, conn.msgtype, conn.msgcount) == (JOINT_SETS_TOPIC, JOINT_STATE_TYPE, 7)
        (qos,) = conn.ext.offered_qos_profiles
        assert qos.reliability == QosReliability.RELIABLE
        assert qos.durability == QosDurability.TRANSIENT_LOCAL
        assert qos.depth >= len(js)
        assert [t for _, t, _ in reader.messages()] == list(js.stamps_ns)


@pytest.mark.parametrize("storage", STORAGES)
def test_read_single_storage_file(tmp_path: Path, storage: str) -> None:
    js = make_joint_sets()
    bag = write_joint_sets(tmp_path / "bag", js, storage=storage, custom_data={"k": "v"})
    file = storage_file(bag)
    back = read_joint_sets(file)
    assert np.array_equal(back.q_rad, js.q_rad)
    assert back.placements == js.placements and back.stamps_ns == js.stamps_ns
    assert read_custom_data(file) == {"k": "v"}


def test_single_mcap_file_without_metadata_yaml_beside_it(tmp_path: Path) -> None:
    js = make_joint_sets()
    bag = write_joint_sets(tmp_path / "bag", js, storage="mcap")
    alone = tmp_path / "alone.mcap"
    alone.write_bytes(storage_file(bag).read_bytes())
    assert np.array_equal(read_joint_sets(alone).q_rad, js.q_rad)


def test_joint_names_in_another_order_are_reordered(tmp_path: Path) -> None:
    js = make_joint_sets(3)
    order = [5, 3, 1, 0, 2, 4]
    messages = [
        joint_state([NAMES[i] for i in order], js.q_rad[j, order], stamp_ns=js.stamps_ns[j])
        for j in range(3)
    ]
    # A different order in every message: each one is mapped on its own.
    messages[1] = joint_state(NAMES[::-1], js.q_rad[1, ::-1], stamp_ns=js.stamps_ns[1])
    bag = write_raw(tmp_path / "bag", messages)

    back = read_joint_sets(bag, joint_names=NAMES)
    assert back.joint_names == NAMES
    assert np.array_equal(back.q_rad, js.q_rad)

    # Without joint_names, the first message's order rules.
    first = read_joint_sets(bag)
    assert first.joint_names == tuple(NAMES[i] for i in order)
    assert np.array_equal(first.q_rad, js.q_rad[:, order])


def test_other_topics_are_ignored_and_topic_is_selectable(tmp_path: Path) -> None:
    ts = typestore()
    js = make_joint_sets(2)
    with Writer(tmp_path / "bag", version=9) as writer:
        noise = writer.add_connection("/joint_states", JOINT_STATE_TYPE, typestore=ts)
        sets = writer.add_connection("/my/sets", JOINT_STATE_TYPE, typestore=ts)
        for j in range(2):
            writer.write(noise, 10 * j + 1, ts.serialize_cdr(
                joint_state(NAMES, np.zeros(6), frame_id="x"), JOINT_STATE_TYPE))
            writer.write(sets, 10 * j + 2, ts.serialize_cdr(
                joint_state(NAMES, js.q_rad[j], frame_id=js.placements[j]), JOINT_STATE_TYPE))
    back = read_joint_sets(tmp_path / "bag", topic="/my/sets")
    assert np.array_equal(back.q_rad, js.q_rad)
    expect_bag_error(lambda: read_joint_sets(tmp_path / "bag"),
                     "topic /calibration/joint_sets not found (topics: /joint_states, /my/sets)")


def test_write_without_stamps_keeps_order_with_increasing_stamps(tmp_path: Path) -> None:
    js = make_joint_sets(5, stamps=False)
    back = read_joint_sets(write_joint_sets(tmp_path / "bag", js))
    assert np.array_equal(back.q_rad, js.q_rad)
    assert len(back.stamps_ns) == 5
    assert all(b > a for a, b in zip(back.stamps_ns, back.stamps_ns[1:]))


@pytest.mark.parametrize("storage", STORAGES)
def test_write_keeps_order_of_equal_or_decreasing_stamps(tmp_path: Path, storage: str) -> None:
    js = make_joint_sets(4)
    js = JointSets(js.q_rad, js.placements, NAMES, stamps_ns=(50, 50, 20, 10))
    back = read_joint_sets(write_joint_sets(tmp_path / "bag", js, storage=storage))
    assert np.array_equal(back.q_rad, js.q_rad)
    assert back.stamps_ns == (50, 50, 20, 10)  # header stamps untouched


def test_read_custom_data_is_empty_without_any(tmp_path: Path) -> None:
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets())
    assert read_custom_data(bag) == {}
    assert read_custom_data(storage_file(bag)) == {}


# --- writing refuses ---------------------------------------------------------

@pytest.mark.parametrize("storage", STORAGES)
def test_write_refuses_existing_bag_and_leaves_it_unchanged(tmp_path: Path, storage: str) -> None:
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets(), storage=storage, custom_data={"a": "1"})
    before = tree_digest(bag)
    other = make_joint_sets(3)
    expect_bag_error(lambda: write_joint_sets(bag, other, storage=storage),
                     str(bag), "exists already; not overwriting")
    assert tree_digest(bag) == before
    assert len(read_joint_sets(bag)) == 7


def test_write_refuses_existing_file_and_empty_directory(tmp_path: Path) -> None:
    (tmp_path / "file").write_bytes(b"keep me")
    (tmp_path / "empty").mkdir()
    for target in (tmp_path / "file", tmp_path / "empty"):
        expect_bag_error(lambda: write_joint_sets(target, make_joint_sets()), "exists already")
    assert (tmp_path / "file").read_bytes() == b"keep me"
    assert list((tmp_path / "empty").iterdir()) == []


def test_write_rejects_bad_arguments_before_creating_anything(tmp_path: Path) -> None:
    js = make_joint_sets()
    expect_bag_error(lambda: write_joint_sets(tmp_path / "a", js, storage="rosbag1"), "unknown storage")
    with pytest.raises(DataError, match="custom_data"):
        write_joint_sets(tmp_path / "b", js, custom_data={"n": 3})  # type: ignore[dict-item]
    with pytest.raises(DataError, match="joint set 2 of 2 has a blank placement label"):
        write_joint_sets(tmp_path / "d", JointSets(np.zeros((2, 6)), ("p", " ")))
    five = JointSets(np.zeros((2, 5)), ("p", "p"), joint_names=NAMES[:5])
    with pytest.raises(DataError, match="6 distinct names"):
        write_joint_sets(tmp_path / "c", five)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_half_written_bag(tmp_path: Path) -> None:
    # 2**62 ns is past what builtin_interfaces/Time's int32 seconds can hold.
    js = JointSets(np.zeros((2, 6)), ("p", "p"), NAMES, stamps_ns=(1, 2**62))
    err = expect_bag_error(lambda: write_joint_sets(tmp_path / "bag", js), "cannot write")
    assert err.__cause__ is not None
    assert not (tmp_path / "bag").exists()


# --- broken bags -------------------------------------------------------------

def test_missing_path(tmp_path: Path) -> None:
    expect_bag_error(lambda: read_joint_sets(tmp_path / "nope"),
                     str(tmp_path / "nope"), "no such file or directory")
    expect_bag_error(lambda: read_custom_data(tmp_path / "nope"), "no such file or directory")


def test_directory_without_metadata_yaml(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "d.db3").write_bytes(b"")
    expect_bag_error(lambda: read_joint_sets(tmp_path / "d"),
                     "not a rosbag2 directory: no metadata.yaml")
    expect_bag_error(lambda: read_custom_data(tmp_path / "d"), "no metadata.yaml")


def test_file_of_unknown_kind(tmp_path: Path) -> None:
    (tmp_path / "bag.txt").write_text("hello")
    expect_bag_error(lambda: read_joint_sets(tmp_path / "bag.txt"), "not a rosbag2 bag")


@pytest.mark.parametrize("content", [
    b"rosbag2_bagfile_information: {version: 9, [unclosed\n  : :\n",  # invalid YAML
    b"just a string\n",  # valid YAML, not a mapping
    b"",  # empty
    b"rosbag2_bagfile_information:\n  version: 9\n",  # keys missing
    bytes(range(256)) * 4,  # binary, not UTF-8
])
def test_garbage_metadata_yaml(tmp_path: Path, content: bytes) -> None:
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets())
    (bag / "metadata.yaml").write_bytes(content)
    err = expect_bag_error(lambda: read_joint_sets(bag), str(bag), "cannot read")
    assert err.__cause__ is not None


def test_garbage_metadata_yaml_for_custom_data(tmp_path: Path) -> None:
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets())
    (bag / "metadata.yaml").write_bytes(b"rosbag2_bagfile_information: {version: 9, [unclosed\n")
    expect_bag_error(lambda: read_custom_data(bag), "cannot read metadata")
    (bag / "metadata.yaml").write_bytes(b"rosbag2_bagfile_information: {custom_data: [1, 2]}\n")
    expect_bag_error(lambda: read_custom_data(bag), "custom_data is not a mapping")


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("damage", ["truncate", "random"])
def test_corrupt_storage_file(tmp_path: Path, storage: str, damage: str) -> None:
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets(40), storage=storage)
    file = storage_file(bag)
    size = file.stat().st_size
    if damage == "truncate":
        with file.open("r+b") as f:
            f.truncate(size // 2)
    else:
        file.write_bytes(np.random.default_rng(7).bytes(size))
    for target in (bag, file):
        err = expect_bag_error(lambda: read_joint_sets(target), str(target), "cannot read")
        assert err.__cause__ is not None


def test_corrupt_storage_fuzz_raises_only_our_errors(tmp_path: Path) -> None:
    """Random damage to a bag either still reads, or fails as BagError/DataError."""
    rng = np.random.default_rng(2024)
    failures = 0
    for storage in STORAGES:
        bag = write_joint_sets(tmp_path / storage, make_joint_sets(), storage=storage)
        file = storage_file(bag)
        good = file.read_bytes()
        for trial in range(40):
            data = bytearray(good)
            if trial % 2:
                data = data[: int(rng.integers(0, len(data)))]
            else:
                for _ in range(int(rng.integers(1, 20))):
                    data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
            file.write_bytes(bytes(data))
            for call in (read_joint_sets, read_custom_data):
                for target in (bag, file):
                    try:
                        call(target)
                    except (BagError, DataError) as err:
                        assert "\n" not in str(err)
                        failures += 1
    assert failures > 0  # the damage did hit something


def test_wrong_message_type_on_topic(tmp_path: Path) -> None:
    msg = typestore().types["std_msgs/msg/String"](data="hello")
    for storage in (StoragePlugin.SQLITE3, StoragePlugin.MCAP):
        bag = write_raw(tmp_path / storage.name, [msg], msgtype="std_msgs/msg/String", storage=storage)
        expect_bag_error(
            lambda: read_joint_sets(bag),
            f"topic {JOINT_SETS_TOPIC} has type std_msgs/msg/String, expected sensor_msgs/msg/JointState")


def test_topic_missing(tmp_path: Path) -> None:
    bag = write_raw(tmp_path / "bag", [joint_state(NAMES, np.zeros(6))], topic="/joint_states")
    expect_bag_error(lambda: read_joint_sets(bag),
                     f"bag {bag}: topic /calibration/joint_sets not found (topics: /joint_states)")


@pytest.mark.parametrize("storage", STORAGES)
def test_topic_without_messages(tmp_path: Path, storage: str) -> None:
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    bag = write_raw(tmp_path / "raw", [], storage=plugin)
    expect_bag_error(lambda: read_joint_sets(bag), f"bag {bag}: no joint sets on /calibration/joint_sets")
    # write_joint_sets of zero joint sets makes the same kind of bag.
    empty = JointSets(np.zeros((0, 6)), ())
    bag2 = write_joint_sets(tmp_path / "ours", empty, storage=storage)
    expect_bag_error(lambda: read_joint_sets(bag2), "no joint sets on /calibration/joint_sets")


GOOD = joint_state(NAMES, np.linspace(0.1, 0.6, 6))


@pytest.mark.parametrize("bad, fragments", [
    (joint_state(NAMES[:5], np.zeros(5)), ["joint set 2 of 2", "expected"]),
    (joint_state(NAMES, np.zeros(5)), ["joint set 2 of 2", "5 positions for 6 joint names"]),
    # (non-finite positions are skipped with a warning, not refused: test_faults.py item 4)
    (joint_state(NAMES, np.zeros(6), frame_id=""), ["joint set 2 of 2", "empty header.frame_id"]),
    (joint_state(NAMES, np.zeros(6), frame_id="  "), ["joint set 2 of 2", "empty header.frame_id"]),
    (joint_state((*NAMES[:5], "wrist"), np.zeros(6)), ["joint set 2 of 2", "wrist", "expected"]),
    (joint_state((*NAMES[:5], "joint_1"), np.zeros(6)), ["joint set 2 of 2", "duplicate joint names"]),
])
def test_bad_second_message(tmp_path: Path, bad, fragments: list[str]) -> None:
    bag = write_raw(tmp_path / "bag", [GOOD, bad])
    expect_bag_error(lambda: read_joint_sets(bag), str(bag), *fragments)


def test_five_joint_names_in_every_message(tmp_path: Path) -> None:
    bag = write_raw(tmp_path / "bag", [joint_state(NAMES[:5], np.zeros(5))] * 3)
    expect_bag_error(lambda: read_joint_sets(bag), "joint set 1 of 3", "5 joint names", "expected 6")


def test_a_message_without_joint_names_is_refused_by_the_common_rule(tmp_path: Path) -> None:
    """Six positions without names: JointStateMap's rule and words (a joint set names its joints), with
    the model's order given or taken from the first message; before, "6 positions for 0 joint names"."""
    unnamed = joint_state((), np.zeros(6))
    bag = write_raw(tmp_path / "first", [unnamed, GOOD])
    for wanted in (None, NAMES):
        expect_bag_error(lambda: read_joint_sets(bag, joint_names=wanted), "joint set 1 of 2",
                         "6 positions without joint names (need 6 named joints)")
    bag = write_raw(tmp_path / "second", [GOOD, unnamed])
    expect_bag_error(lambda: read_joint_sets(bag), "joint set 2 of 2", "6 positions without joint names")


def test_requested_joint_names_not_in_bag(tmp_path: Path) -> None:
    bag = write_raw(tmp_path / "bag", [GOOD])
    wanted = ("j1", "j2", "j3", "j4", "j5", "j6")
    expect_bag_error(lambda: read_joint_sets(bag, joint_names=wanted),
                     "joint set 1 of 1", "expected ['j1', 'j2', 'j3', 'j4', 'j5', 'j6']")


def test_requested_joint_names_must_be_six_distinct(tmp_path: Path) -> None:
    bag = write_raw(tmp_path / "bag", [GOOD])
    for wanted in (NAMES[:5], (*NAMES[:5], "joint_1")):
        with pytest.raises(DataError, match="6 distinct names"):
            read_joint_sets(bag, joint_names=wanted)


def test_corrupt_message_payload(tmp_path: Path) -> None:
    ts = typestore()
    with Writer(tmp_path / "bag", version=9) as writer:
        conn = writer.add_connection(JOINT_SETS_TOPIC, JOINT_STATE_TYPE, typestore=ts)
        writer.write(conn, 1, ts.serialize_cdr(GOOD, JOINT_STATE_TYPE))
        writer.write(conn, 2, ts.serialize_cdr(GOOD, JOINT_STATE_TYPE)[:30])
    err = expect_bag_error(lambda: read_joint_sets(tmp_path / "bag"), "joint set 2 of 2", "cannot decode")
    assert err.__cause__ is not None


def test_bag_errors_are_input_errors() -> None:
    # The CLI maps InputError to exit code 2 (contract: bad input).
    assert issubclass(BagError, InputError) and BagError.exit_code == 2


def test_mcap_chunk_with_an_impossible_compression_length_is_a_bag_error(tmp_path: Path) -> None:
    """A damaged chunk header is named (rosbags reads the chunk through the summary's index and would
    not notice); the check's parse error once escaped as a BufferError (the mmap could not close)."""
    import struct
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets(), storage="mcap")
    file = storage_file(bag)
    data = bytearray(file.read_bytes())
    pos = 8
    while data[pos] != 0x06:                                  # the first chunk record
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    assert struct.unpack_from("<I", data, pos + 9 + 24)[0] != 0   # it has a CRC (so it is checked)
    struct.pack_into("<I", data, pos + 9 + 28, 0xFFFFFF00)       # compression name runs past the chunk
    file.write_bytes(bytes(data))
    for target in (bag, file):
        expect_bag_error(lambda: read_joint_sets(target), str(target), f"cannot read: {file.name} is damaged: "
                         f"the mcap chunk at byte {pos} is damaged: its header gives lengths past its end")


def _mcap_records(data: bytes) -> dict[int, int]:
    """Top-level records of an intact mcap file: start -> opcode."""
    import struct
    out, pos = {}, 8
    while pos + 9 <= len(data) - 8:
        op, size = struct.unpack_from("<BQ", data, pos)
        out[pos] = op
        pos += 9 + size
    return out


def test_mcap_summary_record_with_an_impossible_length_is_named(tmp_path: Path) -> None:
    """rosbags would allocate what the damaged length says (MemoryError)."""
    import struct
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets(), storage="mcap")
    file = storage_file(bag)
    data = bytearray(file.read_bytes())
    (summary,) = struct.unpack_from("<Q", data, len(data) - 37 + 9)
    assert _mcap_records(bytes(data)).get(summary) is not None
    struct.pack_into("<Q", data, summary + 1, 1 << 46)
    file.write_bytes(bytes(data))
    expect_bag_error(lambda: read_joint_sets(bag), f"{file.name} is damaged: the record at byte {summary} gives "
                     f"a length ({1 << 46} bytes) past the end of the file")


def test_mcap_chunk_index_that_does_not_match_its_chunk_is_named(tmp_path: Path) -> None:
    """rosbags says only "Chunk size mismatch"; the index is the damaged part."""
    import struct
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets(), storage="mcap")
    file = storage_file(bag)
    data = bytearray(file.read_bytes())
    index = next(pos for pos, op in _mcap_records(bytes(data)).items() if op == 0x08)
    (n,) = struct.unpack_from("<I", data, index + 9 + 32)
    at = index + 9 + 36 + n + 8                                 # the compression string
    (c,) = struct.unpack_from("<I", data, at)
    (uncompressed,) = struct.unpack_from("<Q", data, at + 4 + c + 8)
    struct.pack_into("<Q", data, at + 4 + c + 8, uncompressed + 100)
    file.write_bytes(bytes(data))
    expect_bag_error(lambda: read_joint_sets(bag), f"{file.name} is damaged: the chunk index at byte {index} "
                     "does not match its chunk")


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("where,value,problem", [
    (("duration", "nanoseconds"), [1], "duration.nanoseconds is [1] (list), not a whole number >= 0"),
    (("starting_time", "nanoseconds_since_epoch"), "x", "starting_time.nanoseconds_since_epoch is 'x' (str)"),
    (("files",), 1.5, "files is 1.5 (float), not a list"),
    (("topics_with_message_count", 0, "topic_metadata", "name"), None, "topic 1: name is empty, not a text"),
    (("topics_with_message_count", 0, "message_count"), "x", "topic 1: message_count is 'x' (str)"),
    (("topics_with_message_count", 0, "topic_metadata", "offered_qos_profiles", 0, "depth"), [3],
     "topic 1: offered_qos_profiles is"),
])
def test_metadata_entries_of_the_wrong_type_are_named(tmp_path: Path, storage: str, where, value, problem) -> None:
    """rosbags computes with these unchecked (TypeError, or a ValueError from int() of a count)."""
    import yaml
    bag = write_joint_sets(tmp_path / "bag", make_joint_sets(), storage=storage)
    meta = bag / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    node = doc["rosbag2_bagfile_information"]
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = value
    meta.write_text(yaml.safe_dump(doc))
    for call in (read_joint_sets, summarize, read_custom_data):
        expect_bag_error(lambda: call(bag), f"bag {bag}: invalid metadata.yaml: {problem}")
