"""Joint sets in rosbag2 bags: read them for identification, write them.

A bag is a rosbag2 directory (sqlite3 or mcap storage, with metadata.yaml)
or a single ``.mcap`` / ``.db3`` storage file. The joint sets are the
``sensor_msgs/msg/JointState`` messages on ``/calibration/joint_sets``: six
names, six positions [rad], ``header.stamp`` = time of recording,
``header.frame_id`` = device placement label.

Every problem with a bag is raised as one-line :class:`BagError` naming the
bag and the cause; no rosbags, sqlite, YAML or struct exception escapes.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Writer, WriterError
from rosbags.serde import SerdeError

from ..core.identification import IdentificationConfig, IdentificationResult, identify_screened
from ..core.joint_state import JointStateError, JointStateMap
from ..core.jointsets import JointSetFilter, JointSets
from ..errors import BagError, DataError, one_line, printable
from . import rosbags_compat as compat
from .bagfile import READ_ERRORS, bounded_yaml, check_bag_path, decode_cdr, open_bag, read_problem, typestore
from .cdr import CdrError, point_stamped
from .live_bag import STORAGES, checked_custom_data, qos

__all__ = [
    "JOINT_SETS_TOPIC",
    "JOINT_STATE_TYPE",
    "N_JOINTS",
    "BagSummary",
    "Screened",
    "identify_bag",
    "read_custom_data",
    "read_joint_sets",
    "read_screened",
    "summarize",
    "typestore",
    "write_joint_sets",
]

JOINT_SETS_TOPIC = "/calibration/joint_sets"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
N_JOINTS = 6

_WRITE_ERRORS: tuple[type[BaseException], ...] = (
    WriterError,
    SerdeError,
    *compat.SQLITE_ERRORS,
    OSError,
    ValueError,
    struct.error,
)
_NS = 1_000_000_000


def _check_joint_names(joint_names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(joint_names)
    if any(not isinstance(n, str) or not n for n in names):
        raise DataError(f"joint names must be non-empty strings, got {list(names)}")
    if len(names) != N_JOINTS or len(set(names)) != N_JOINTS:
        raise DataError(f"joint names must be {N_JOINTS} distinct names, got {list(names)}")
    return names


def read_joint_sets(
    path: str | Path,
    *,
    topic: str = JOINT_SETS_TOPIC,
    joint_names: Sequence[str] | None = None,
    notes: list[str] | None = None,
    limits: tuple[Sequence[float], Sequence[float]] | None = None,
    skipped: list[str] | None = None,
) -> JointSets:
    """Read the joint sets recorded on ``topic`` in the bag at ``path``.

    Positions are ordered as ``joint_names``; by default, the order of the
    names in the first message. Every message must name the same six
    joints (in any order), one position each, all finite, and carry a
    non-empty placement label in ``header.frame_id``. ``notes``: if given,
    how an interrupted recording was read is appended to it (see open_bag).

    A set that is no joint set of the arm (a non-finite reading; with ``limits`` = the model's
    (lower, upper) [rad], a reading outside them) or a duplicate of an earlier one is skipped, by
    the rule of the live service (core.jointsets.JointSetFilter), and why is appended to
    ``skipped``: one bad set never costs the whole bag. If every set is skipped, the result is
    empty (zero joint sets), for the caller to refuse as too few.

    Raises:
        BagError: the bag is missing, unreadable or corrupt, the topic is
            missing, of another type or empty, or a message breaks the
            joint-set contract.
        DataError: ``joint_names`` is not six distinct names.
    """
    p = Path(path)
    expected = _check_joint_names(joint_names) if joint_names is not None else None
    with open_bag(p) as bag:
        return joint_sets_of(bag, topic=topic, joint_names=expected, notes=notes, limits=limits, skipped=skipped)


def joint_sets_of(bag, *, topic: str = JOINT_SETS_TOPIC, joint_names: Sequence[str] | None = None,
                  notes: list[str] | None = None, limits=None, skipped: list[str] | None = None) -> JointSets:
    """:func:`read_joint_sets` on a bag already open (an ``open_bag`` BagFile), for a caller that reads
    more of it: one open, one snapshot of a live bag."""
    p = bag.path
    expected = _check_joint_names(joint_names) if joint_names is not None else None
    matching = [t for t in bag.topics if t.name == topic]
    if not matching:
        topics = ", ".join(sorted({t.name for t in bag.topics})) or "none"
        raise BagError(f"bag {p}: topic {topic} not found (topics: {topics})")
    for t in matching:
        if t.msgtype != JOINT_STATE_TYPE:
            raise BagError(f"bag {p}: topic {topic} has type {t.msgtype}, expected {JOINT_STATE_TYPE}")
    # Raw records first: a corrupt storage fails here, a corrupt
    # message fails below with its index.
    raw = [data for _, _, data in bag.messages([topic])]
    if notes is not None and bag.recovered:
        notes.append(bag.recovered)
    return _joint_sets(p, raw, topic, expected, limits, skipped)


@dataclass(frozen=True)
class Screened:
    """A bag's joint sets read for a model (:func:`read_screened`), and what the reading said of them."""

    data: JointSets
    skipped: tuple[str, ...]          # each set left out, and why (the live service's rule)
    recovered: tuple[str, ...]        # how an interrupted recording was read (open_bag); () if it was closed

    @property
    def notes(self) -> list[str]:
        """The interrupted recording, in the words of a result's warnings."""
        return [f"the bag was not closed ({note}): the result uses the joint sets recorded before the interruption"
                for note in self.recovered]


def read_screened(path: str | Path, model) -> Screened:
    """The joint sets of a bag for ``model`` (RobotModel): its joint order, and its limits screening
    out sets that are no readings of the arm; with why each skipped one was skipped and how an
    interrupted recording was read."""
    skipped: list[str] = []
    recovered: list[str] = []
    data = read_joint_sets(path, joint_names=model.joint_names, notes=recovered,
                           limits=(model.lower_rad, model.upper_rad), skipped=skipped)
    return Screened(data, tuple(skipped), tuple(recovered))


def identify_bag(path: str | Path, model, config: IdentificationConfig | None = None,
                 scope: str = "offsets") -> tuple[Screened, IdentificationResult]:
    """The identification of a bag's joint sets, the one way identify, validate and the report make it:
    :func:`read_screened`, then core.identification.identify_screened; the skipped sets and an
    interrupted recording are warnings of the result."""
    screened = read_screened(path, model)
    res = identify_screened(model, screened.data, list(screened.skipped), config, scope)
    res.warnings.extend(screened.notes)
    return screened, res


def _joint_sets(p: Path, raw: list[bytes], topic: str, expected: tuple[str, ...] | None,
                limits=None, skipped: list[str] | None = None) -> JointSets:
    """The joint sets of the CDR JointState records ``raw``, checked against the contract.

    The names are mapped by core.joint_state.JointStateMap (exact: six named joints, one position
    each), the rules and words of every node; without ``expected``, the first message's order.
    """
    if not raw:
        raise BagError(f"bag {p}: no joint sets on {topic}")
    joints = JointStateMap(expected, exact=True) if expected is not None else None
    keep: JointSetFilter | None = None
    rows: list[np.ndarray] = []
    labels: list[str] = []
    stamps: list[int] = []
    for index, data in enumerate(raw, start=1):
        where = f"bag {p}: joint set {index} of {len(raw)} on {topic}"
        try:
            msg = decode_cdr(data, JOINT_STATE_TYPE)
            names = [str(n) for n in msg.name]
            position = np.asarray(msg.position, dtype=np.float64)
            label = str(msg.header.frame_id)
            stamp = int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec)
        except (SerdeError, struct.error, IndexError, ValueError) as exc:
            raise BagError(f"{where}: cannot decode: {read_problem(exc)}") from exc
        try:
            if joints is None:
                joints = JointStateMap.of_message(names, position.size, N_JOINTS)
            # index, not positions: a non-finite reading is the filter's to skip, not an error of the bag.
            row = position[joints.index(names, position.size)]
        except JointStateError as exc:
            raise BagError(f"{where}: {exc}") from None
        if not label.strip():
            raise BagError(f"{where}: empty header.frame_id (the placement label)")
        if keep is None:
            keep = JointSetFilter(joints.joint_names, *(limits or (None, None)))
        problem = keep.check(stamp, label, row)
        if problem:
            if skipped is not None:
                skipped.append(f"joint set {index} of {len(raw)} ({printable(label)}) skipped: {problem}")
            continue
        rows.append(row)
        labels.append(label)
        stamps.append(stamp)

    assert joints is not None  # raw is non-empty, so the loop set it
    return JointSets(
        q_rad=np.vstack(rows) if rows else np.zeros((0, len(joints.joint_names))), placements=tuple(labels),
        joint_names=joints.joint_names,
        stamps_ns=tuple(stamps))


def write_joint_sets(
    path: str | Path,
    joint_sets: JointSets,
    *,
    storage: str = "sqlite3",
    custom_data: Mapping[str, str] | None = None,
    topic: str = JOINT_SETS_TOPIC,
) -> Path:
    """Write ``joint_sets`` as a new rosbag2 bag (format version 9) at ``path``.

    One JointState per joint set, on a reliable, transient-local connection.
    The record time of each message is its stamp; records are kept in order
    (each at least 1 ns after the previous one) so a reader sees them in the
    order given. Without stamps, the current time plus 1 µs per joint set is
    used, in the header as well.

    Returns:
        The bag directory.

    Raises:
        BagError: ``path`` exists already (nothing is touched), unknown
            ``storage``, or the bag cannot be written.
        DataError: not six distinct joint names, or non-string custom data.
    """
    p = Path(path)
    if p.exists() or p.is_symlink():
        raise BagError(f"bag {p}: exists already; not overwriting")
    plugin = STORAGES.get(storage)
    if plugin is None:
        raise BagError(f"bag {p}: unknown storage {storage!r} (use sqlite3 or mcap)")
    names = _check_joint_names(joint_sets.joint_names)
    # The reader rejects blank labels; refuse to write a bag it cannot read.
    if blank := [j + 1 for j, label in enumerate(joint_sets.placements) if not label.strip()]:
        raise DataError(f"joint set {blank[0]} of {len(joint_sets)} has a blank placement label")
    custom = checked_custom_data(custom_data)

    n = len(joint_sets)
    if joint_sets.stamps_ns:
        stamps = list(joint_sets.stamps_ns)
    else:
        now = time.time_ns()
        stamps = [now + 1000 * j for j in range(n)]
    records: list[int] = []
    for stamp in stamps:
        records.append(max(stamp, records[-1] + 1 if records else 0))

    store = typestore()
    joint_state = store.types[JOINT_STATE_TYPE]
    header = store.types["std_msgs/msg/Header"]
    time_msg = store.types["builtin_interfaces/msg/Time"]
    empty = np.zeros(0, dtype=np.float64)

    writer: Writer | None = None
    opened = False
    try:
        writer = Writer(p, version=9, storage_plugin=plugin)
        try:
            writer.open()
        except WriterError:           # p appeared meanwhile: not ours, not touched
            raise
        except _WRITE_ERRORS:
            opened = p.is_dir()       # created by open(), whose storage then failed (a full disk): ours
            raise
        opened = True
        compat.check_new_writer(writer, p, _WRITE_ERRORS)
        compat.write_chunk_crcs(writer)
        for key, value in custom.items():
            writer.set_custom_data(key, value)
        conn = writer.add_connection(
            topic, JOINT_STATE_TYPE, typestore=store,
            offered_qos_profiles=[qos(latched=True, depth=max(n, 1))])
        for j in range(n):
            sec, nanosec = divmod(stamps[j], _NS)
            msg = joint_state(
                header=header(stamp=time_msg(sec=sec, nanosec=nanosec),
                              frame_id=joint_sets.placements[j]),
                name=list(names),
                position=np.array(joint_sets.q_rad[j], dtype=np.float64),
                velocity=empty,
                effort=empty,
            )
            writer.write(conn, records[j], store.serialize_cdr(msg, JOINT_STATE_TYPE))
        writer.close()
    except _WRITE_ERRORS as exc:
        if writer is not None and opened:
            # Leave no half-written bag behind; the directory is ours, created by open().
            with contextlib.suppress(*_WRITE_ERRORS):
                writer.abort()
            shutil.rmtree(p, ignore_errors=True)
        raise BagError(f"bag {p}: cannot write: {one_line(exc)}") from exc
    return p


def read_custom_data(path: str | Path) -> dict[str, str]:
    """The ``custom_data`` of the bag's rosbag2 metadata; ``{}`` if it has none.

    For a directory this is metadata.yaml; for a single storage file, the
    metadata rosbag2 embeds in it (the mcap ``rosbag2`` metadata record, the
    sqlite3 ``metadata`` table).

    Raises:
        BagError: the bag is missing or its metadata is unreadable.
    """
    p = Path(path)
    check_bag_path(p)
    try:
        if p.is_dir():
            info = bounded_yaml((p / "metadata.yaml").read_text(encoding="utf-8"))
        elif p.suffix == ".mcap":
            info = _mcap_metadata(p)
        else:
            info = _db3_metadata(p)
    except READ_ERRORS as exc:
        raise BagError(f"bag {p}: cannot read metadata: {read_problem(exc)}") from exc
    if info is None:
        return {}
    if isinstance(info, dict) and "rosbag2_bagfile_information" in info:
        info = info["rosbag2_bagfile_information"]
    if not isinstance(info, dict):
        raise BagError(f"bag {p}: invalid metadata: not a mapping")
    custom = info.get("custom_data") or {}
    if not isinstance(custom, dict):
        raise BagError(f"bag {p}: invalid metadata: custom_data is not a mapping")
    # rosbag2's custom data is strings to strings: anything else (a nested structure, perhaps an
    # alias bomb that str() would expand a billion-fold) is not copied anywhere.
    return {k: (v if isinstance(v, str) else NOT_A_STRING) for k, v in custom.items() if isinstance(k, str)}


NOT_A_STRING = "(not a string: left out)"


def _mcap_metadata(p: Path) -> object:
    """The YAML in the ``rosbag2`` metadata record of an mcap file, or None."""

    def string(buf: bytes, pos: int) -> tuple[str, int]:
        (size,) = struct.unpack_from("<I", buf, pos)
        end = pos + 4 + size
        if end > len(buf):
            raise ValueError("mcap string runs past its record")
        return buf[pos + 4:end].decode("utf-8"), end

    file_size = p.stat().st_size
    with p.open("rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ValueError("not an mcap file (bad magic)")
        while head := f.read(9):
            op, size = struct.unpack("<BQ", head)
            if op == 0x02:  # footer
                break
            if size > file_size - f.tell():
                raise ValueError(f"mcap record at offset {f.tell() - 9} runs past the end")
            if op != 0x0C:  # not a metadata record: skip it
                f.seek(size, 1)
                continue
            body = f.read(size)
            name, pos = string(body, 0)
            if name != "rosbag2":
                continue
            (map_size,) = struct.unpack_from("<I", body, pos)
            pos += 4
            end = pos + map_size
            while pos < end:
                key, pos = string(body, pos)
                value, pos = string(body, pos)
                if key == "serialized_metadata":
                    return bounded_yaml(value)
    return None


def _db3_metadata(p: Path) -> object:
    """The YAML in the ``metadata`` table of a sqlite3 storage file, or None."""
    con = sqlite3.connect(f"file:{p}?mode=ro&immutable=1", uri=True)
    try:
        has_table = con.execute(
            "SELECT 1 FROM sqlite_master WHERE type='table' AND name='metadata'").fetchone()
        if not has_table:
            return None
        row = con.execute("SELECT metadata FROM metadata ORDER BY id DESC LIMIT 1").fetchone()
    finally:
        con.close()
    return bounded_yaml(row[0]) if row else None


SPOT_TOPICS = ("/psd1/spot", "/psd2/spot")
POINT_TYPE = "geometry_msgs/msg/PointStamped"


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class SpotSummary:
    topic: str
    count: int
    valid_fraction: float
    mean_radius_m: float | None       # mean distance from the centre of the valid spots
    max_radius_m: float | None


@dataclass(frozen=True)
class BagSummary:
    """What ``dual-psd-calib bag info`` shows of a bag."""

    path: str
    storage: str
    start_ns: int | None
    end_ns: int | None
    topics: tuple[TopicSummary, ...]
    joint_sets_per_placement: dict[str, int]
    spots: tuple[SpotSummary, ...]
    custom_data: dict[str, str]
    recovered: str = ""               # how an interrupted recording was read ("" if it was closed)
    skipped: tuple[str, ...] = ()     # joint sets not counted, and why (read_joint_sets' rule)

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) / _NS

    def to_dict(self) -> dict:
        return {
            "path": self.path, "storage": self.storage, "start_ns": self.start_ns, "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "topics": [vars(t) for t in self.topics],
            "joint_sets": sum(self.joint_sets_per_placement.values()),
            "placements": dict(self.joint_sets_per_placement),
            "spots": [vars(s) for s in self.spots],
            "custom_data": dict(self.custom_data),
            "recovered": self.recovered,
            "skipped_joint_sets": list(self.skipped),
        }


def summarize(path: str | Path, limits=None) -> BagSummary:
    """Topics, time span, joint sets per placement and spot statistics of a bag.

    Raises BagError for a missing, unreadable or corrupt bag. The joint-set
    topic, if present, must hold valid joint sets (the same checks as
    :func:`read_joint_sets`, which also skips the same sets, given the model's ``limits``); a
    bag without it is summarised all the same.
    """
    p = Path(path)
    spot_xy: dict[str, list[tuple[float, float]]] = {t: [] for t in SPOT_TOPICS}
    joint_set_records: list[bytes] = []
    with open_bag(p) as bag:
        counts = {(t.name, t.msgtype): 0 for t in bag.topics}
        start = end = None
        for t, stamp, data in bag.messages():          # one pass over the bag
            counts[(t.name, t.msgtype)] += 1
            start = stamp if start is None or stamp < start else start
            end = stamp if end is None or stamp > end else end
            if t.name in SPOT_TOPICS and t.msgtype == POINT_TYPE:
                try:
                    _, x, y = point_stamped(data)
                except CdrError as exc:
                    raise BagError(f"bag {p}: a message on {t.name} cannot be decoded: {read_problem(exc)}") from exc
                spot_xy[t.name].append((x, y))
            elif t.name == JOINT_SETS_TOPIC and t.msgtype == JOINT_STATE_TYPE:
                joint_set_records.append(data)
        storage, recovered = bag.storage, bag.recovered
    per_placement: dict[str, int] = {}
    skipped: list[str] = []
    if joint_set_records:
        for label in _joint_sets(p, joint_set_records, JOINT_SETS_TOPIC, None, limits, skipped).placements:
            per_placement[label] = per_placement.get(label, 0) + 1
    spots = []
    for topic, xy in spot_xy.items():
        if not xy:
            continue
        a = np.asarray(xy)
        ok = np.isfinite(a).all(axis=1)
        r = np.hypot(a[ok, 0], a[ok, 1])
        spots.append(SpotSummary(topic, len(a), float(ok.mean()),
                                 float(r.mean()) if r.size else None, float(r.max()) if r.size else None))
    return BagSummary(
        path=str(p), storage=storage, start_ns=start, end_ns=end,
        topics=tuple(TopicSummary(t, m, n) for (t, m), n in sorted(counts.items())),
        joint_sets_per_placement=per_placement, spots=tuple(spots), custom_data=read_custom_data(p),
        recovered=recovered, skipped=tuple(skipped))
