"""A rosbag2 bag written while an experiment runs, durable at every commit.

rosbags' Writer keeps a sqlite3 bag in one transaction (an MCAP bag in a
memory chunk) and writes metadata.yaml only at close(). A recorder that is
killed would leave nothing readable. :class:`LiveBag` wraps the Writer and
adds :meth:`LiveBag.commit`: the storage is committed (sqlite3) or the chunk
written out (MCAP) and fsync'd, and metadata.yaml is rewritten atomically
with the counts so far, in the form rosbags writes at close. After a commit
returns, everything written before it survives a SIGKILL or a power cut;
:func:`dual_psd_calib.io.bagfile.open_bag` reads such a bag.

The bag directory is new: ``<directory>/<prefix>_<UTC time>`` with ``_2``,
``_3``, ... if that exists. Nothing existing is ever written to.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Mapping
from datetime import datetime, timezone
from io import StringIO
from pathlib import Path

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.serde import SerdeError
from ruamel.yaml import YAML

from ..core.checks import plain_name
from ..errors import BagError, DataError, InputError, one_line
from . import rosbags_compat as compat
from .bagfile import typestore

__all__ = ["LiveBag", "STORAGES", "checked_custom_data", "qos"]

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
VERSION = 9                         # rosbag2 format of ROS 2 Jazzy
_INFINITE = QosTime(sec=9223372036, nsec=854775807)
_ERRORS = (WriterError, SerdeError, *compat.SQLITE_ERRORS, OSError, ValueError, KeyError)


def qos(*, latched: bool, depth: int) -> Qos:
    """The offered QoS recorded with a topic: reliable; transient-local when latched."""
    return Qos(
        history=QosHistory.KEEP_LAST, depth=int(depth), reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        deadline=_INFINITE, lifespan=_INFINITE, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE, avoid_ros_namespace_conventions=False)


def checked_custom_data(custom_data: Mapping[str, str] | None) -> dict[str, str]:
    """A copy of ``custom_data``; DataError unless every key and value is a string (rosbag2 metadata)."""
    custom = dict(custom_data or {})
    for key, value in custom.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise DataError(f"custom_data {key!r}: keys and values must be strings")
    return custom


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class LiveBag:
    """A new rosbag2 bag in ``directory``; write, commit, close.

    Args:
        directory: where the bag directory is created (must exist).
        storage: ``sqlite3`` or ``mcap``.
        custom_data: string metadata stored in metadata.yaml (and the storage).
        prefix: the bag directory's name starts with this.
        now: the time in the name (default: now, UTC).

    Raises:
        BagError: unknown storage, or the bag cannot be created.
        DataError: custom data that are not strings.
    """

    def __init__(self, directory: str | Path, *, storage: str = "sqlite3",
                 custom_data: Mapping[str, str] | None = None, prefix: str = "calib",
                 now: datetime | None = None):
        plugin = STORAGES.get(storage)
        if plugin is None:
            raise BagError(f"bag storage {storage!r}: unknown (use sqlite3 or mcap)")
        custom = checked_custom_data(custom_data)
        prefix = plain_name("the bag prefix", prefix)       # the bag stays inside ``directory``
        self.storage = storage
        base = Path(directory)
        stamp = (now or datetime.now(timezone.utc)).strftime("%Y%m%dT%H%M%SZ")
        self._writer = None
        for k in range(1, 1000):
            path = base / (f"{prefix}_{stamp}" + (f"_{k}" if k > 1 else ""))
            if path.exists() or path.is_symlink():
                continue
            writer = Writer(path, version=VERSION, storage_plugin=plugin)
            try:
                writer.open()           # mkdir without exist_ok: a race with another writer fails here
            except WriterError:
                continue
            except _ERRORS as exc:
                if path.is_dir():       # made by open(), whose storage then failed (a full disk): ours
                    shutil.rmtree(path, ignore_errors=True)
                raise BagError(f"bag {path}: cannot create: {one_line(exc)}") from exc
            compat.check_new_writer(writer, path, _ERRORS)
            self._writer = writer
            break
        if self._writer is None:
            raise BagError(f"bag {base}/{prefix}_{stamp}: 999 bags of that name exist already")
        self.path: Path = self._writer.path
        compat.write_chunk_crcs(self._writer)
        for key, value in custom.items():
            self._writer.set_custom_data(key, value)
        self._topics: dict[str, object] = {}
        self._dirty = False
        self.closed = False
        # A commit that failed leaves an MCAP writer holding what it could not write (in its chunk
        # and its file buffer), to be written by any later flush: such a bag is cut back to its
        # last commit and takes no more (``broken``); the caller starts a new one.
        self.broken = False
        self._durable = 0                # MCAP: the file's length at the last commit
        try:
            _fsync_dir(base)
            self.commit()               # a readable (empty) bag from the start
        except BagError:
            self.abort()
            shutil.rmtree(self.path, ignore_errors=True)     # ours, and nothing in it was committed
            raise

    # ------------------------------------------------------------------ writing

    def add_topic(self, name: str, msgtype: str, *, latched: bool = False, depth: int = 100) -> str:
        """Register a topic (idempotent); returns ``name`` for :meth:`write`."""
        if name in self._topics:
            return name
        try:
            conn = self._writer.add_connection(name, msgtype, typestore=typestore(),
                                               offered_qos_profiles=[qos(latched=latched, depth=depth)])
        except _ERRORS as exc:
            raise BagError(f"bag {self.path}: cannot add topic {name} ({msgtype}): {one_line(exc)}") from exc
        self._topics[name] = conn
        self._dirty = True
        return name

    def write(self, topic: str, time_ns: int, data: bytes) -> None:
        """Append one serialized (CDR) message; durable at the next :meth:`commit`."""
        try:
            self._writer.write(self._topics[topic], int(time_ns), data)
        except KeyError:
            raise BagError(f"bag {self.path}: topic {topic} was not added") from None
        except _ERRORS as exc:
            raise BagError(f"bag {self.path}: cannot write to {topic}: {one_line(exc)}") from exc
        self._dirty = True

    def write_many(self, topic: str, rows: list[tuple[int, bytes]]) -> None:
        """Append ``(time_ns, data)`` rows to ``topic``; durable at the next :meth:`commit`.

        For sqlite3 one executemany instead of a call per row (4x fewer
        microseconds per message: the recorder's budget at 20 000 msg/s);
        the Writer's counts and time span are kept as its write() keeps them.
        """
        if not rows:
            return
        conn = self._topics.get(topic)
        if conn is None:
            raise BagError(f"bag {self.path}: topic {topic} was not added")
        if self.storage != "sqlite3":
            for t, data in rows:
                self.write(topic, t, data)
            return
        if self.closed:
            raise BagError(f"bag {self.path}: closed")
        try:
            compat.insert_many(self._writer, conn.id, rows)
        except _ERRORS as exc:
            raise BagError(f"bag {self.path}: cannot write to {topic}: {one_line(exc)}") from exc
        self._dirty = True

    def set_custom_data(self, key: str, value: str) -> None:
        """Add or replace one custom data entry (in metadata.yaml from the next commit)."""
        checked_custom_data({key: value})
        self._writer.set_custom_data(key, value)
        self._dirty = True

    @property
    def counts(self) -> dict[str, int]:
        counts = compat.counts(self._writer)
        return {name: counts[conn.id] for name, conn in self._topics.items()}

    # ---------------------------------------------------------------- durability

    def commit(self) -> None:
        """Make everything written so far durable, and metadata.yaml match it."""
        if self.closed or self.broken:
            raise BagError(f"bag {self.path}: {'closed' if self.closed else 'a commit failed; it takes no more'}")
        if not self._dirty and (self.path / "metadata.yaml").exists():
            return
        try:
            compat.commit_storage(self._writer)
            tmp = self.path / "metadata.yaml.tmp"
            with tmp.open("w", encoding="utf-8") as fh:
                fh.write(self.metadata_text())
                fh.flush()
                os.fsync(fh.fileno())
            tmp.replace(self.path / "metadata.yaml")
            _fsync_dir(self.path)
        except _ERRORS as exc:
            if self.storage == "mcap":
                self._cut_back()
            raise BagError(f"bag {self.path}: cannot commit: {one_line(exc)}") from exc
        if self.storage == "mcap":
            self._durable = compat.storage_offset(self._writer)
        self._dirty = False

    def _cut_back(self) -> None:
        """MCAP after a failed commit: the file back to its last commit; nothing more reaches it."""
        self.broken = True
        with contextlib.suppress(OSError, ValueError):
            fd = compat.storage_fd(self._writer)
            with contextlib.suppress(OSError):
                os.ftruncate(fd, self._durable)
                os.fsync(fd)
            # The writer's pending bytes (and whatever it writes at abort) go nowhere from now on.
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)

    def metadata_text(self) -> str:
        """metadata.yaml as rosbags' Writer.close() writes it, for what is written so far."""
        info = compat.metadata_info(self._writer)
        yaml = YAML(typ="safe")
        yaml.default_flow_style = False
        out = StringIO()
        yaml.dump(info, out)
        return out.getvalue()

    def close(self) -> None:
        """Close: rosbags writes the final metadata (and the MCAP summary). Idempotent."""
        if self.closed:
            return
        if self.broken:                 # its metadata.yaml is that of the last commit: keep it
            self.abort()
            return
        self.closed = True
        try:
            self._writer.close()
        except _ERRORS as exc:
            raise BagError(f"bag {self.path}: cannot close: {one_line(exc)}") from exc

    def abort(self) -> None:
        """Stop writing without a final commit (what is committed stays)."""
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(*_ERRORS):
            self._writer.abort()

    def __enter__(self) -> "LiveBag":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def experiment_metadata(*, model_file: str | Path | None, cell_file: str | Path | None = None,
                        joint_names=(), parameters: Mapping[str, object] | None = None) -> dict[str, str]:
    """The custom data a recorded experiment carries: software, robot model, campaign design, settings.

    Keys are prefixed ``dual_psd_calib.``; the model and the cell are stored
    as their YAML text, so the bag is self-contained.

    Raises:
        InputError: the model or cell file cannot be read.
    """
    import getpass
    import json
    import platform

    from .. import __version__
    from ..resources import config_path

    def text(path, what):
        try:
            return Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{what} {path}: cannot read: {one_line(exc)}") from None

    model_path = Path(model_file) if model_file else config_path("irb120.yaml")
    data = {
        "dual_psd_calib.version": __version__,
        "dual_psd_calib.started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "dual_psd_calib.host": platform.node(),
        "dual_psd_calib.joint_names": json.dumps(list(joint_names)),
        "dual_psd_calib.robot_model_file": str(model_path),
        "dual_psd_calib.robot_model": text(model_path, "robot model"),
    }
    try:
        data["dual_psd_calib.user"] = getpass.getuser()
    except (KeyError, OSError):        # no user name in a bare container
        pass
    if cell_file:
        data["dual_psd_calib.cell_file"] = str(cell_file)
        data["dual_psd_calib.cell"] = text(cell_file, "cell file")
    if parameters:
        data["dual_psd_calib.recorder_parameters"] = json.dumps(dict(parameters), sort_keys=True, default=str)
    return data
