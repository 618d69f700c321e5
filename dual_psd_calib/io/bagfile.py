"""Opening a rosbag2 bag for reading, including one a crashed recorder left behind.

:func:`open_bag` yields a :class:`BagFile`: the topics (name, type, offered
QoS, count) and an iterator over the raw records ``(topic, time_ns, data)``
in time order. It reads through rosbags, with two recovery paths:

- a sqlite3 bag with a ``-journal`` or ``-wal`` file beside its database
  (the writer was killed inside a transaction), or one written to in the last
  few seconds (a recorder may be writing it now): the storage files are copied
  to a temporary directory (under a shared lock, which a live writer's commit
  waits for) and opened there with sqlite3, which rolls a journal back (or
  applies the WAL) to the last commit; the bag itself is never modified.
  rosbags opens sqlite3 bags ``immutable`` (without locks), so reading a bag
  in place while it is written can see a commit half done;
- an MCAP file without its summary section (the writer was killed before
  close): its records are read sequentially up to the last complete one.

:func:`decode_cdr` decodes a message with rosbags, but accepts up to
``_MAX_PADDING`` bytes left over, where rosbags' own deserializer rejects
more than 3. rmw_fastrtps (Fast CDR 2, ROS 2 Jazzy) aligns before a primitive
sequence even when it is empty and pads the end; rosbags aligns only before
non-empty ones. A JointState with empty velocity and effort, as the recorder
publishes, comes out 8 bytes longer than rosbags expects. The fields up to
the first empty sequence (header, name, position) decode the same either way;
they are all a joint set is read for.

Every failure is a one-line :class:`BagError` naming the bag.
"""

from __future__ import annotations

import contextlib
import functools
import shutil
import sqlite3
import struct
import tempfile
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from ..errors import BagError, one_line, printable
from .rosbags_compat import SQLITE_ERRORS

__all__ = ["BagFile", "BagTopic", "READ_ERRORS", "bounded_yaml", "check_bag_path", "read_problem", "decode_cdr",
           "open_bag", "typestore"]

# What reading a broken bag raises inside rosbags, sqlite3/apsw, PyYAML and our own MCAP and CDR
# parsing: storage and decoding errors only. KeyError/IndexError/ValueError: malformed records and
# metadata (UnicodeDecodeError is a ValueError); OverflowError: a length no file can have. Not
# TypeError, AttributeError or MemoryError, which would hide bugs: the damage that made rosbags raise
# those (a metadata entry of another type, an MCAP length past the end of the file, a chunk index that
# does not match its chunk) is checked for before rosbags reads, and named.
READ_ERRORS: tuple[type[BaseException], ...] = (
    ReaderError, SerdeError, *SQLITE_ERRORS, OSError, EOFError, yaml.YAMLError, KeyError, IndexError,
    ValueError, OverflowError, struct.error,
)
STORAGE_SUFFIXES = (".mcap", ".db3")
_MCAP_MAGIC = b"\x89MCAP0\r\n"
# Alignment before two empty float64 sequences (4 + 4) and the final padding to 8 (7).
_MAX_PADDING = 15


@functools.cache
def typestore() -> Typestore:
    """The rosbags typestore for ROS 2 Jazzy (built once, shared)."""
    return get_typestore(Stores.ROS2_JAZZY)


def decode_cdr(data: bytes | memoryview, msgtype: str) -> object:
    """Deserialize CDR ``data`` of ``msgtype`` (a rosbags message object).

    Raises SerdeError (or struct.error/ValueError) on malformed data, also
    when more than ``_MAX_PADDING`` bytes are left over.
    """
    if len(data) < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise SerdeError("invalid or unsupported CDR encapsulation")
    store = typestore()
    msgdef = store.get_msgdef(msgtype)
    func = msgdef.deserialize_cdr_le if data[1] else msgdef.deserialize_cdr_be
    message, pos = func(memoryview(data)[4:], 0, msgdef.cls, store)
    if len(data) - 4 - pos > _MAX_PADDING:
        raise SerdeError(f"CDR message size mismatch for {msgtype!r}: {len(data) - 4 - pos} bytes left over")
    return message


MAX_METADATA_BYTES = 16 << 20        # metadata.yaml of a bag: counts, topics, QoS, custom data (a few kB)
MAX_ALIASES = 1000                   # rosbag2 writes none; a few from another writer's YAML library


def read_problem(exc: BaseException) -> str:
    """What a low-level error while reading a bag says about the bag, in words (then the detail, short).

    Python's own texts ("'utf-8' codec can't decode byte 0x89", "ord() expected a character",
    "'NoneType' object is not subscriptable") name no problem of the bag.
    """
    detail = one_line(exc)
    if isinstance(exc, UnicodeDecodeError):
        return f"text that is not UTF-8 (byte {exc.start}): the file is damaged or not what it should be"
    if isinstance(exc, yaml.YAMLError):
        mark = getattr(exc, "problem_mark", None)
        return "not valid YAML" + (f" at line {mark.line + 1}" if mark is not None else "") + \
            f" ({getattr(exc, 'problem', None) or 'damaged'})"
    if isinstance(exc, (IndexError, EOFError, struct.error)):
        return f"a record is cut short or damaged ({type(exc).__name__})"
    if isinstance(exc, OverflowError):
        return "a record gives an impossible length: the file is damaged"
    if isinstance(exc, KeyError):
        return f"a required entry is missing: {detail}"
    return detail


def bounded_yaml(text: str) -> object:
    """yaml.safe_load of bag metadata, refused (ValueError) when oversized or full of aliases."""
    if len(text) > MAX_METADATA_BYTES:
        raise ValueError(f"metadata of {len(text)} bytes (more than {MAX_METADATA_BYTES})")
    aliases = sum(isinstance(e, yaml.AliasEvent) for e in yaml.parse(text, Loader=yaml.SafeLoader))
    if aliases > MAX_ALIASES:
        raise ValueError(f"metadata with {aliases} YAML aliases (more than {MAX_ALIASES})")
    return yaml.safe_load(text)


def check_bag_path(p: Path) -> None:
    """Reject what rosbags' Reader would fail on with a less helpful message."""
    if not p.exists():
        raise BagError(f"bag {p}: no such file or directory")
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise BagError(f"bag {p}: not a rosbag2 directory: no metadata.yaml")
        _check_storage_paths(p)
    elif p.suffix not in STORAGE_SUFFIXES:
        raise BagError(
            f"bag {p}: not a rosbag2 bag (expected a directory with metadata.yaml, a .mcap or a .db3 file)")


def _check_storage_paths(p: Path) -> None:
    """The storage files metadata.yaml names are inside the bag (a bag must not make us read elsewhere)."""
    try:
        info = bounded_yaml((p / "metadata.yaml").read_text(encoding="utf-8"))
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise BagError(f"bag {p}: cannot read metadata: {read_problem(exc)}") from exc
    if isinstance(info, dict):
        info = info.get("rosbag2_bagfile_information", info)
    if isinstance(info, dict):
        if problem := _metadata_problem(info):
            raise BagError(f"bag {p}: invalid metadata.yaml: {problem}")
    files = info.get("relative_file_paths") if isinstance(info, dict) else None
    inside = p.resolve()
    for name in files if isinstance(files, list) else []:
        target = (p / str(name)).resolve()
        if Path(str(name)).is_absolute() or inside not in target.parents:
            raise BagError(f"bag {p}: metadata names a storage file outside the bag: {printable(str(name))}")


def _kind(value: object) -> str:
    return "empty" if value is None else f"{printable(repr(value))[:40]} ({type(value).__name__})"


def _metadata_problem(info: dict) -> str:
    """'' if the entries rosbags' Reader reads from metadata.yaml have their types (where present: a
    missing one is rosbags' KeyError, which it reports); else which one is wrong. rosbags computes
    with them unchecked (a TypeError, or a number read as a topic name)."""
    def count(value) -> bool:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0

    for outer, inner in (("duration", "nanoseconds"), ("starting_time", "nanoseconds_since_epoch")):
        if outer in info:
            entry = info[outer]
            if not isinstance(entry, dict):
                return f"{outer} is {_kind(entry)}, not a mapping"
            if inner in entry and not count(entry[inner]):
                return f"{outer}.{inner} is {_kind(entry[inner])}, not a whole number >= 0"
    for key in ("message_count", "version"):
        if key in info and not count(info[key]):
            return f"{key} is {_kind(info[key])}, not a whole number >= 0"
    for key in ("relative_file_paths", "files", "topics_with_message_count"):
        if key in info and not isinstance(info[key], list):
            return f"{key} is {_kind(info[key])}, not a list"
    for key in ("storage_identifier", "compression_format", "compression_mode"):
        if info.get(key) is not None and not isinstance(info[key], str):
            return f"{key} is {_kind(info[key])}, not a text"
    for k, name in enumerate(info.get("relative_file_paths") or []):
        if not isinstance(name, str):
            return f"relative_file_paths entry {k + 1} is {_kind(name)}, not a file name"
    for k, entry in enumerate(info.get("topics_with_message_count") or [], start=1):
        meta = entry.get("topic_metadata") if isinstance(entry, dict) else None
        if not isinstance(meta, dict):
            return f"topic {k}: no topic_metadata mapping"
        for key in ("name", "type", "serialization_format", "type_description_hash"):
            if key in meta and not isinstance(meta[key], str):
                return f"topic {k}: {key} is {_kind(meta[key])}, not a text"
        if "message_count" in entry and not count(entry["message_count"]):
            return f"topic {k}: message_count is {_kind(entry['message_count'])}, not a whole number >= 0"
        qos = meta.get("offered_qos_profiles", [])
        if not isinstance(qos, (list, str)) or (isinstance(qos, list) and not all(
                isinstance(q, dict) and count(q.get("depth", 0)) for q in qos)):
            return f"topic {k}: offered_qos_profiles is {_kind(qos)}, not a list of QoS profiles"
    return ""


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag, as recorded."""

    name: str
    msgtype: str
    count: int                   # messages on it (as far as the storage tells before reading)
    latched: bool                # offered transient-local: a replay must latch it too
    depth: int                   # offered history depth (0: not recorded)


@dataclass
class BagFile:
    """An open bag: its topics and its records."""

    path: Path
    storage: str                             # "sqlite3" or "mcap"
    topics: tuple[BagTopic, ...]
    recovered: str                           # "" or how it was recovered (for a note to the user)
    _messages: object                        # callable(topic names or None) -> iterator

    def topic(self, name: str) -> BagTopic | None:
        return next((t for t in self.topics if t.name == name), None)

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[tuple[BagTopic, int, bytes]]:
        """``(topic, record time [ns], CDR data)`` in time order, of ``topics`` (default: all)."""
        try:
            yield from self._messages(None if topics is None else set(topics))
        except BagError:
            raise
        except READ_ERRORS as exc:
            raise BagError(f"bag {self.path}: cannot read: {read_problem(exc)}") from exc


def _storage_of(p: Path) -> str:
    if p.is_file():
        return "mcap" if p.suffix == ".mcap" else "sqlite3"
    return "mcap" if any(p.glob("*.mcap")) else "sqlite3"


def _qos_of_rosbags(profiles) -> tuple[bool, int]:
    latched = any(q.durability == QosDurability.TRANSIENT_LOCAL for q in profiles)
    depth = max((int(q.depth) for q in profiles), default=0)
    return latched, depth


def _qos_of_yaml(text: str) -> tuple[bool, int]:
    """Offered QoS from the YAML text rosbag2 stores with a topic (v8 and v9 forms)."""
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return False, 0
    if not isinstance(profiles, list):
        return False, 0
    latched = False
    depth = 0
    for q in profiles:
        if not isinstance(q, dict):
            continue
        durability = q.get("durability")
        latched |= durability in ("transient_local", 1)
        with contextlib.suppress(TypeError, ValueError):
            depth = max(depth, int(q.get("depth", 0)))
    return latched, depth


@contextlib.contextmanager
def open_bag(path: str | Path) -> Iterator[BagFile]:
    """Open the bag at ``path`` for reading (see the module docstring for recovery)."""
    p = Path(path)
    check_bag_path(p)
    storage = _storage_of(p)
    with contextlib.ExitStack() as stack:
        if storage == "sqlite3" and p.is_dir() and (_has_journal(p) or _written_lately(p)):
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="dual_psd_calib_recover_")))
            source = _snapshot_sqlite(p, tmp / p.name) or _recover_sqlite(p, tmp / p.name)
            recovered = ""
            if _has_journal(source):
                recovered = "a write was interrupted; read the last committed state"
                _roll_back(p, source)
        else:
            source = p
            recovered = ""
        _check_storage_integrity(source, storage, p)
        try:
            reader = stack.enter_context(Reader(source))
        except READ_ERRORS as exc:
            if storage == "mcap" and _mcap_file(p) is not None and not _mcap_complete(_mcap_file(p)):
                yield _recovered_mcap(p, _mcap_file(p), exc)
                return
            raise BagError(f"bag {p}: cannot read: {read_problem(exc)}") from exc
        topics = []
        by_conn = {}
        for c in reader.connections:
            latched, depth = _qos_of_rosbags(getattr(c.ext, "offered_qos_profiles", []) or [])
            t = BagTopic(c.topic, c.msgtype, int(c.msgcount), latched, depth)
            by_conn[c.id] = t
            topics.append(t)

        def messages(names):
            conns = [c for c in reader.connections if names is None or c.topic in names]
            if not conns:
                return
            for conn, t, data in reader.messages(conns):
                yield by_conn[conn.id], t, data

        yield BagFile(p, storage, tuple(topics), recovered, messages)


# ------------------------------------------------------------ integrity

def _check_storage_integrity(p: Path, storage: str, name: Path) -> None:
    """Damage the storage layer itself would not notice: a torn sqlite3 page, an MCAP chunk whose CRC fails."""
    files = [p] if p.is_file() else sorted(p.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
    for f in files:
        try:
            if storage == "sqlite3":
                if not (p.is_dir() and _has_journal(p)):      # a hot journal restores its pages
                    _check_sqlite_pages(f)
            else:
                _check_mcap_crcs(f)
        except _Damaged as exc:
            raise BagError(f"bag {name}: cannot read: {f.name} is damaged: {exc}") from exc
        except (OSError, ValueError, struct.error):
            pass                                             # reported by the reader below, as before


class _Damaged(ValueError):
    pass


def _chunk_crc_problem(body, body_start: int) -> str:
    """'' if the chunk record ``body`` is whole and has no CRC (0) or a matching one; else what is wrong."""
    where = f"the mcap chunk at byte {body_start - 9}"
    if len(body) < 40:
        return f"{where} is shorter than its header"
    uncompressed, crc, n = struct.unpack_from("<QII", body, 16)
    at = 32 + n
    if at + 8 > len(body) or at + 8 + struct.unpack_from("<Q", body, at)[0] > len(body):
        return f"{where} is damaged: its header gives lengths past its end"
    (rec_size,) = struct.unpack_from("<Q", body, at)
    if bytes(body[32:at]):                                   # compressed: the CRC is of what it expands to
        return ""
    records = body[at + 8:at + 8 + rec_size]
    if crc and zlib.crc32(records) != crc:
        return f"{where} fails its CRC check"
    if uncompressed != rec_size:
        return f"{where} is damaged: it gives {uncompressed} bytes of records and holds {rec_size}"
    cpos = 0                                                 # rosbags reads records up to that size
    while cpos < rec_size:
        if cpos + 9 > rec_size or cpos + 9 + struct.unpack_from("<Q", records, cpos + 1)[0] > rec_size:
            return f"{where} is damaged: a record at byte {cpos} of its records runs past its end"
        cpos += 9 + struct.unpack_from("<Q", records, cpos + 1)[0]
    return ""


def _check_mcap_crcs(f: Path) -> None:
    """Every chunk of an MCAP file is whole and matches its CRC (when it has one); in a closed file
    (footer magic at the end) the records also run exactly up to the footer, and the footer and the
    chunk indexes point at records. rosbags allocates whatever length a damaged field gives
    (MemoryError) and reads on past the end (TypeError); this names the damage instead. A record cut
    off at the end of an unclosed file is the recovery's business."""
    import mmap
    with f.open("rb") as fh:
        if fh.seek(0, 2) < 17:
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
            data = memoryview(m)
            try:
                closed = len(data) >= 8 + 37 and bytes(data[-8:]) == _MCAP_MAGIC
                records: dict[int, tuple[int, int]] = {}           # start -> (opcode, length)
                pos = 8
                while pos + 9 <= len(data):
                    op, size = struct.unpack_from("<BQ", data, pos)
                    start = pos + 9
                    if start + size > len(data):
                        if closed:
                            raise _Damaged(f"the record at byte {pos} gives a length ({size} bytes) past the end "
                                           "of the file")
                        return
                    records[pos] = (op, size)
                    if op == 0x02:
                        break
                    if op == 0x06:
                        body = data[start:start + size]
                        try:
                            problem = _chunk_crc_problem(body, start)
                        finally:
                            # A struct.error's traceback would hold this view: the mmap could not close
                            # while it is exported (BufferError).
                            body.release()
                        if problem:
                            raise _Damaged(problem)
                    pos = start + size
                if closed:
                    if pos != len(data) - 37 or records.get(pos, (0,))[0] != 0x02:
                        raise _Damaged(f"its records do not end at its footer (byte {len(data) - 37})")
                    _check_mcap_summary(data, pos, records)
            finally:
                data.release()


def _check_mcap_summary(data, footer: int, records: dict[int, tuple[int, int]]) -> None:
    """The footer points at a record, and each chunk index at its chunk, with the chunk's own sizes."""
    summary, offsets = struct.unpack_from("<QQ", data, footer + 9)
    for name, at in (("summary", summary), ("summary offset", offsets)):
        if at and at not in records:
            raise _Damaged(f"its footer gives the {name} section at byte {at}, where no record starts")
    if not summary:
        return
    for pos, (op, size) in records.items():
        if pos < summary or op != 0x08:
            continue
        body = data[pos + 9:pos + 9 + size]
        try:
            chunk_at, chunk_length = struct.unpack_from("<QQ", body, 16)
            (n,) = struct.unpack_from("<I", body, 32)
            at = 36 + n + 8
            (n,) = struct.unpack_from("<I", body, at)
            compression = bytes(body[at + 4:at + 4 + n])
            compressed, uncompressed = struct.unpack_from("<QQ", body, at + 4 + n)
        except struct.error:
            raise _Damaged(f"the chunk index at byte {pos} is cut short") from None
        finally:
            body.release()
        chunk = records.get(chunk_at)
        if chunk is None or chunk[0] != 0x06 or 9 + chunk[1] != chunk_length:
            raise _Damaged(f"the chunk index at byte {pos} points at no chunk (byte {chunk_at})")
        c_uncompressed, _, c_n = struct.unpack_from("<QII", data, chunk_at + 9 + 16)
        (c_compressed,) = struct.unpack_from("<Q", data, chunk_at + 9 + 32 + c_n)
        if (compression, compressed, uncompressed) != (bytes(data[chunk_at + 9 + 32:chunk_at + 9 + 32 + c_n]),
                                                       c_compressed, c_uncompressed):
            raise _Damaged(f"the chunk index at byte {pos} does not match its chunk (byte {chunk_at})")


def _check_sqlite_pages(f: Path) -> None:
    """A sqlite3 file is whole pages, as many as its header says (when that count is valid)."""
    size = f.stat().st_size
    with f.open("rb") as fh:
        head = fh.read(100)
    if len(head) < 100 or not head.startswith(b"SQLite format 3\0"):
        return                                               # not sqlite: the reader says so
    (page,) = struct.unpack_from(">H", head, 16)
    page = 65536 if page == 1 else page
    if page < 512 or size % page:
        raise _Damaged(f"its size ({size} bytes) is not a whole number of {page}-byte pages: "
                       "the file was cut short (a torn last page)")
    (pages,) = struct.unpack_from(">I", head, 28)
    if head[24:28] == head[92:96] and pages and size < pages * page:  # the header's count is current
        raise _Damaged(f"it has {size // page} of its {pages} pages: the file was cut short")


# ---------------------------------------------------------------- sqlite3

def _has_journal(p: Path) -> bool:
    for pat in ("*.db3-journal", "*.db3-wal"):
        for f in p.glob(pat):
            try:
                if f.stat().st_size > 0:
                    return True
            except FileNotFoundError:        # listed, then deleted by a commit: no journal now
                pass
    return False


LIVE_S = 5.0            # a sqlite3 bag written to this recently may have a writer: read a snapshot


def _newest_write_ns(p: Path) -> int:
    newest = 0
    for pat in ("*.db3", "*.db3-journal", "*.db3-wal", "*.db3-shm"):
        for f in p.glob(pat):
            try:
                newest = max(newest, f.stat().st_mtime_ns)
            except FileNotFoundError:        # a journal deleted at a commit
                pass
    return newest


def _written_lately(p: Path) -> bool:
    return time.time_ns() - _newest_write_ns(p) < LIVE_S * 1e9


def _snapshot_sqlite(p: Path, dst: Path) -> Path | None:
    """The bag's files copied to ``dst`` as of its last commit: the copy is taken holding a shared lock,
    which no writer can commit through (its commit waits; Python's sqlite3 waits up to 5 s). Byte for byte,
    so the integrity checks see the file as it is. None when a read-only connection cannot open it (a hot
    journal left by a killed writer needs a rollback, a damaged file): see _recover_sqlite."""
    try:
        dst.mkdir(parents=True)
        if (p / "metadata.yaml").is_file():           # replaced atomically by a live writer's commit
            shutil.copy2(p / "metadata.yaml", dst / "metadata.yaml")
        for db in sorted(p.glob("*.db3")):
            con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0, isolation_level=None)
            try:
                con.execute("BEGIN")
                con.execute("PRAGMA schema_version").fetchone()     # reads the header: the shared lock, held
                shutil.copy2(db, dst / db.name)
                con.execute("COMMIT")
            finally:
                con.close()
    except (OSError, sqlite3.Error, ValueError):      # ValueError: sqlite3 decoding a damaged file's text
        shutil.rmtree(dst, ignore_errors=True)
        return None
    return dst


def _recover_sqlite(p: Path, dst: Path) -> Path:
    """Copy the bag to ``dst`` for _roll_back: a bag the read-only snapshot could not open (a hot journal
    left by a killed writer, which nothing writes any more; or a damaged file, reported from the copy)."""
    try:
        shutil.copytree(p, dst)
    except OSError as exc:
        raise BagError(f"bag {p}: cannot copy it to read: {one_line(exc)}") from exc
    return dst


def _roll_back(p: Path, copy: Path) -> None:
    """Let sqlite3 roll back (or apply) the copy's journal to the last commit."""
    try:
        for db in copy.glob("*.db3"):
            con = sqlite3.connect(str(db))
            try:
                con.execute("SELECT count(*) FROM sqlite_master").fetchone()
            finally:
                con.close()
    except sqlite3.Error as exc:
        raise BagError(f"bag {p}: cannot recover an interrupted write: {one_line(exc)}") from exc


# ------------------------------------------------------------------- mcap

def _mcap_file(p: Path) -> Path | None:
    if p.is_file():
        return p
    files = sorted(p.glob("*.mcap"))
    return files[0] if len(files) == 1 else None


def _mcap_complete(f: Path) -> bool:
    """Does the file end in the footer magic (i.e. was it closed)?"""
    try:
        with f.open("rb") as fh:
            fh.seek(0, 2)
            if fh.tell() < 2 * len(_MCAP_MAGIC):
                return False
            fh.seek(-len(_MCAP_MAGIC), 2)
            return fh.read() == _MCAP_MAGIC
    except OSError:
        return True          # let the normal path report it


def _string(buf: memoryview, pos: int) -> tuple[str, int]:
    (size,) = struct.unpack_from("<I", buf, pos)
    end = pos + 4 + size
    if end > len(buf):
        raise ValueError("mcap string runs past its record")
    return bytes(buf[pos + 4:end]).decode("utf-8"), end


def mcap_records(f: Path) -> Iterator[tuple[int, memoryview]]:
    """The top-level records ``(opcode, body)`` of an mcap file, up to the last complete one.

    Records inside uncompressed chunks are yielded in place of the chunk.
    """
    data = memoryview(f.read_bytes())
    if bytes(data[:8]) != _MCAP_MAGIC:
        raise ValueError("not an mcap file (bad magic)")
    pos = 8
    while pos + 9 <= len(data):
        op, size = struct.unpack_from("<BQ", data, pos)
        body_start = pos + 9
        if body_start + size > len(data):
            return          # a record cut off by the crash: stop at the last complete one
        body = data[body_start:body_start + size]
        pos = body_start + size
        if op == 0x02:  # footer
            return
        if op == 0x06:  # chunk: start, end, uncompressed size, crc, compression, records
            compression, at = _string(body, 28)
            (rec_size,) = struct.unpack_from("<Q", body, at)
            records = body[at + 8:at + 8 + rec_size]
            if compression:
                raise ValueError(f"compressed ({compression}) mcap chunks cannot be recovered")
            if problem := _chunk_crc_problem(body, body_start):
                raise _Damaged(problem)
            cpos = 0
            while cpos + 9 <= len(records):
                cop, csize = struct.unpack_from("<BQ", records, cpos)
                if cpos + 9 + csize > len(records):
                    raise ValueError("mcap chunk record runs past its chunk")
                yield cop, records[cpos + 9:cpos + 9 + csize]
                cpos += 9 + csize
        else:
            yield op, body


def _recovered_mcap(p: Path, f: Path, cause: BaseException) -> BagFile:
    """Read an mcap file that lacks its summary (the writer did not close it)."""
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, bool, int]] = {}
    rows: list[tuple[int, int, bytes]] = []
    counts: dict[int, int] = {}
    try:
        for op, body in mcap_records(f):
            if op == 0x03:  # schema: id, name, encoding, data
                (sid,) = struct.unpack_from("<H", body, 0)
                name, _ = _string(body, 2)
                schemas[sid] = name
            elif op == 0x04:  # channel: id, schema id, topic, message encoding, metadata
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, at = _string(body, 4)
                _, at = _string(body, at)
                (map_size,) = struct.unpack_from("<I", body, at)
                at += 4
                end = at + map_size
                qos = ""
                while at < end:
                    key, at = _string(body, at)
                    value, at = _string(body, at)
                    if key == "offered_qos_profiles":
                        qos = value
                latched, depth = _qos_of_yaml(qos)
                channels[cid] = (topic, schemas.get(sid, ""), latched, depth)
                counts.setdefault(cid, 0)
            elif op == 0x05:  # message: channel, sequence, log time, publish time, data
                cid, _, log_time = struct.unpack_from("<HIQ", body, 0)
                if cid in channels:
                    rows.append((log_time, cid, bytes(body[22:])))
                    counts[cid] += 1
    except (ValueError, struct.error, UnicodeDecodeError, OSError) as exc:
        raise BagError(f"bag {p}: cannot read: {read_problem(exc)}") from exc
    if not channels:
        raise BagError(f"bag {p}: cannot read: {read_problem(cause)} (and an incomplete mcap file with no "
                       "channels)") from cause
    rows.sort(key=lambda r: r[0])
    topics = {cid: BagTopic(topic, msgtype, counts[cid], latched, depth)
              for cid, (topic, msgtype, latched, depth) in channels.items()}

    def messages(names):
        for t, cid, data in rows:
            if names is None or topics[cid].name in names:
                yield topics[cid], t, data

    return BagFile(p, "mcap", tuple(topics.values()), "the recording was interrupted; read up to the last "
                   "complete record", messages)
