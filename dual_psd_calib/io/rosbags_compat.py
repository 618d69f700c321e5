"""Everything dual_psd_calib reaches in rosbags beyond its documented API, in one place.

rosbags' public API writes a bag and closes it. Two things need more: a bag
that is durable at every commit (:class:`dual_psd_calib.io.live_bag.LiveBag`:
the sqlite3 transaction is committed, the MCAP chunk written out, and
metadata.yaml rewritten in the form ``Writer.close()`` writes), and a CRC-32
in every MCAP chunk (rosbags writes 0). Both use attributes of rosbags'
``Writer`` and of its storage writers that rosbags may change in any release.

So they are read only here, and :func:`check_writer` checks, on every writer
before it is used, that each one exists with the kind expected; anything else
raises :class:`DependencyError` naming the rosbags version and the attribute,
instead of a bag that silently loses its counts. :data:`TESTED` is the range
``setup.py`` pins (a test checks they agree).
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import sqlite3
import struct
import zlib
from collections.abc import Callable, Iterable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer

from ..errors import DependencyError

try:  # rosbags' own module since 0.10; not in rosbags.rosbag2.__all__
    from rosbags.rosbag2.metadata import dump_qos_v9
except ImportError:  # pragma: no cover - exercised only with an incompatible rosbags
    dump_qos_v9 = None

try:  # rosbags >= 0.11 reads sqlite3 storage through apsw, older ones through sqlite3
    import apsw

    SQLITE_ERRORS: tuple[type[BaseException], ...] = (sqlite3.Error, apsw.Error)
except ImportError:  # pragma: no cover
    SQLITE_ERRORS = (sqlite3.Error,)

__all__ = ["ROSBAGS_VERSION", "SQLITE_ERRORS", "TESTED", "check_new_writer", "check_writer", "commit_storage", "counts",
           "insert_many", "metadata_info", "storage_fd", "storage_offset", "write_chunk_crcs"]

TESTED = ">=0.11.9,<0.12"           # the versions this module was checked against (patch releases of 0.11.9)
try:
    ROSBAGS_VERSION = version("rosbags")
except PackageNotFoundError:  # pragma: no cover - a source checkout of rosbags without metadata
    ROSBAGS_VERSION = "(unknown version)"


def _fail(where: str, problem: str) -> DependencyError:
    return DependencyError(f"rosbags {ROSBAGS_VERSION} is not compatible with dual_psd_calib (tested: rosbags"
                           f"{TESTED}): {where} {problem}; install a rosbags in the tested range")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_file(v: object) -> bool:
    return all(callable(getattr(v, m, None)) for m in ("write", "tell", "seek", "flush", "fileno"))


# (attribute, what it must be, the test). The Writer's own, then its storage's per plugin.
_Spec = tuple[str, str, Callable[[object], bool]]
_WRITER: tuple[_Spec, ...] = (
    ("counts", "a dict of message counts by connection id", lambda v: isinstance(v, dict)),
    ("min_timestamp", "an int [ns]", _is_int),
    ("max_timestamp", "an int [ns]", _is_int),
    ("connections", "a list of connections", lambda v: isinstance(v, list)),
    ("custom_data", "a dict", lambda v: isinstance(v, dict)),
    ("version", "an int (the rosbag2 format)", _is_int),
    ("storage_plugin", "a StoragePlugin", lambda v: isinstance(v, StoragePlugin)),
)
_STORAGE: dict[StoragePlugin, tuple[_Spec, ...]] = {
    StoragePlugin.SQLITE3: (
        ("path", "a path", lambda v: isinstance(v, Path)),
        ("conn", "a sqlite3 connection", lambda v: isinstance(v, sqlite3.Connection)),
        ("cursor", "a sqlite3 cursor", lambda v: isinstance(v, sqlite3.Cursor)),
    ),
    StoragePlugin.MCAP: (
        ("path", "a path", lambda v: isinstance(v, Path)),
        ("bio", "a file (write, tell, seek, flush, fileno)", _is_file),
        ("chunk", "a pending chunk with an in-memory buffer .bio",
         lambda v: isinstance(getattr(v, "bio", None), io.BytesIO)),
        ("close_chunk", "a method", callable),
        ("compression", "a str", lambda v: isinstance(v, str)),
    ),
}
_MISSING = object()


def _check(obj: object, owner: str, specs: Iterable[_Spec]) -> None:
    for name, kind, ok in specs:
        value = getattr(obj, name, _MISSING)
        if value is _MISSING:
            raise _fail(f"{owner}.{name}", f"does not exist (expected {kind})")
        if not ok(value):
            raise _fail(f"{owner}.{name}", f"is {type(value).__name__} (expected {kind})")


def check_writer(writer: Writer) -> None:
    """Raise DependencyError unless the opened ``writer`` has every attribute this module uses, of its kind."""
    if dump_qos_v9 is None:
        raise _fail("rosbags.rosbag2.metadata.dump_qos_v9", "does not exist (expected a function)")
    _check(writer, "Writer", _WRITER)
    store = getattr(writer, "storage", None)
    if store is None:
        raise _fail("Writer.storage", "is None after open() (expected the storage writer)")
    specs = _STORAGE.get(writer.storage_plugin)
    if specs is None:
        raise _fail("Writer.storage_plugin", f"is {writer.storage_plugin!r} (expected SQLITE3 or MCAP)")
    _check(store, f"Writer.storage ({type(store).__name__})", specs)


def check_new_writer(writer: Writer, path: Path, errors: tuple[type[BaseException], ...]) -> None:
    """:func:`check_writer` on a writer just opened at ``path`` (ours, empty): on DependencyError it is
    aborted (ignoring ``errors`` of its storage) and the bag directory removed before the error goes on."""
    try:
        check_writer(writer)
    except DependencyError:
        with contextlib.suppress(*errors):
            writer.abort()
        shutil.rmtree(path, ignore_errors=True)
        raise


# ------------------------------------------------------------------ the uses

def counts(writer: Writer) -> dict[int, int]:
    """Messages written so far, by connection id (a copy)."""
    return dict(writer.counts)


def insert_many(writer: Writer, connection_id: int, rows: list[tuple[int, bytes]]) -> None:
    """sqlite3: append ``(time_ns, data)`` rows in one executemany, keeping the counts and time span
    as ``Writer.write`` keeps them (raises sqlite3/apsw errors as the Writer does)."""
    writer.storage.cursor.executemany("INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)",
                                      [(connection_id, int(t), data) for t, data in rows])
    writer.counts[connection_id] += len(rows)
    writer.min_timestamp = min(writer.min_timestamp, min(int(t) for t, _ in rows))
    writer.max_timestamp = max(writer.max_timestamp, max(int(t) for t, _ in rows))


def commit_storage(writer: Writer) -> None:
    """Everything written so far on disk: the sqlite3 transaction committed (which fsyncs), or the pending
    MCAP chunk written out and the file flushed and fsync'd."""
    store = writer.storage
    if writer.storage_plugin == StoragePlugin.SQLITE3:
        store.conn.commit()           # synchronous=FULL, sqlite3's default: commit fsyncs
        return
    if store.chunk.bio.tell():
        store.close_chunk()
    store.bio.flush()
    os.fsync(store.bio.fileno())


def storage_offset(writer: Writer) -> int:
    """MCAP: the length of the storage file written so far."""
    return writer.storage.bio.tell()


def storage_fd(writer: Writer) -> int:
    """MCAP: the file descriptor of the storage file."""
    return writer.storage.bio.fileno()


def metadata_info(writer: Writer) -> dict:
    """metadata.yaml's content as ``Writer.close()`` writes it (format 9, no compression), for what is
    written so far."""
    storage_file = writer.storage.path.name
    count = sum(writer.counts.values())
    start = writer.min_timestamp if count else 0
    duration = max(0, writer.max_timestamp - writer.min_timestamp) if count else 0
    return {
        "rosbag2_bagfile_information": {
            "version": writer.version,
            "storage_identifier": writer.storage_plugin.name.lower(),
            "relative_file_paths": [storage_file],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": c.topic,
                        "type": c.msgtype,
                        "serialization_format": c.ext.serialization_format,
                        "offered_qos_profiles": dump_qos_v9(c.ext.offered_qos_profiles),
                        "type_description_hash": c.digest,
                    },
                    "message_count": writer.counts[c.id],
                }
                for c in writer.connections
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [{
                "path": storage_file,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }],
            "custom_data": writer.custom_data or None,
            "ros_distro": "rosbags",
        },
    }


def write_chunk_crcs(writer: Writer) -> None:
    """Make an opened MCAP ``writer`` write each (uncompressed) chunk's CRC-32, where rosbags writes 0.

    With the CRC a reader (``open_bag``) tells a damaged chunk from a good one; without it a flipped
    byte reads as another number. Nothing for sqlite3 or a compressed MCAP writer.
    """
    if writer.storage_plugin != StoragePlugin.MCAP or writer.storage.compression != "":
        return
    store = writer.storage
    close_chunk = store.close_chunk

    def close_chunk_with_crc() -> None:
        bio = store.bio
        start = bio.tell()
        crc = zlib.crc32(store.chunk.bio.getbuffer())
        close_chunk()
        end = bio.tell()
        bio.seek(start + 9 + 24)          # opcode, length; start, end, uncompressed size: the CRC
        bio.write(struct.pack("<I", crc))
        bio.seek(end)
    store.close_chunk = close_chunk_with_crc
