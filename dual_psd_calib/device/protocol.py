"""The dual-PSD device's serial protocol: split the byte stream into lines, parse and check frames.

Plain Python, no ROS. One ASCII line per sample, NMEA-style (contract):

    $PSD2,<seq>,<x1>,<y1>,<sum1>,<x2>,<y2>,<sum2>*HH      positions [um], sums >= 0
    $PSQ,<seq>,<a1>,<b1>,<c1>,<d1>,<a2>,<b2>,<c2>,<d2>*HH  quadrant photocurrents >= 0

``HH`` is the XOR of every byte between ``$`` and ``*`` in two hex digits;
lines end in ``\\r\\n`` (``\\n`` accepted). :func:`parse_line` returns a frame
or raises :class:`FrameError` whose ``cause`` is one of :data:`CAUSES`; the
driver counts drops by cause. :class:`LineSplitter` turns chunks of bytes
into lines and drops (and counts) over-long ones without ever joining bytes
of two lines. :class:`SequenceTracker` counts samples lost between frames.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

__all__ = [
    "CAUSES", "MAX_LINE_BYTES", "FrameError", "LineSplitter", "PositionFrame", "QuadrantFrame",
    "SequenceTracker", "checksum", "format_psd2", "format_psq", "parse_line",
]

MAX_LINE_BYTES = 256           # contract: a longer line is dropped
SEQ_MODULO = 65536
UM = 1e-6

#: why a line was dropped (the keys of the driver's counters)
CAUSES = (
    "too_long",        # over MAX_LINE_BYTES
    "binary",          # a byte that is not printable ASCII
    "no_start",        # does not start with '$'
    "no_checksum",     # no '*HH' at the end
    "bad_checksum",    # HH does not match
    "unknown_type",    # neither $PSD2 nor $PSQ
    "field_count",     # wrong number of fields for its type
    "not_numeric",     # a field that is not a number (seq: not an unsigned integer < 65536)
    "not_finite",      # nan / inf
    "out_of_range",    # a negative sum or current
    "wrong_format",    # a valid frame of the type the driver is not configured for
    "off_area",        # a spot outside its PSD's active area (the spot is published as NaN, the other kept)
)


class FrameError(ValueError):
    """A line that is not a valid frame; ``cause`` is one of CAUSES."""

    def __init__(self, cause: str, detail: str = ""):
        super().__init__(f"{cause}: {detail}" if detail else cause)
        self.cause = cause


class PositionFrame(NamedTuple):
    """A ``$PSD2`` sample: spot positions [m] in each PSD's frame and their sum signals."""

    seq: int
    x1_m: float
    y1_m: float
    sum1: float
    x2_m: float
    y2_m: float
    sum2: float


class QuadrantFrame(NamedTuple):
    """A ``$PSQ`` sample: photocurrents (A, B, C, D) of each PSD."""

    seq: int
    currents1: tuple[float, float, float, float]
    currents2: tuple[float, float, float, float]


_TYPES = {b"PSD2": 7, b"PSQ": 9}          # type -> field count after the type (seq + values)
_HEX = b"0123456789ABCDEFabcdef"
_PRINTABLE = bytes(range(0x20, 0x7F))


def checksum(body: bytes) -> int:
    """XOR of the bytes of ``body`` (what is between '$' and '*')."""
    # Fold the bytes as one integer, halving its width each step: 3x faster than a byte loop.
    n = int.from_bytes(body, "little")
    width = len(body)
    while width > 1:
        half = (width + 1) >> 1
        n = (n & _MASKS[half]) ^ (n >> _SHIFTS[half]) if half < _N_MASKS else \
            (n & ((1 << (8 * half)) - 1)) ^ (n >> (8 * half))
        width = half
    return n


_N_MASKS = MAX_LINE_BYTES // 2 + 2
_MASKS = tuple((1 << (8 * h)) - 1 for h in range(_N_MASKS))
_SHIFTS = tuple(8 * h for h in range(_N_MASKS))


# A number field may only hold these characters, so float() cannot take " 1", "1_0" or "nan".
_NUMERIC_CHARS = b"0123456789.+-eE,"
_NON_FINITE = re.compile(rb"[-+]?(?:nan|inf|infinity)", re.IGNORECASE)


def _numbers(fields: list[bytes], rest: bytes) -> list[float]:
    """The fields as finite floats; ``rest`` is the text they were split from (for a one-pass check)."""
    if rest.translate(None, _NUMERIC_CHARS):
        for f in fields:                               # the rare bad line: say which field and why
            if f.translate(None, _NUMERIC_CHARS[:-1]):
                cause = "not_finite" if _NON_FINITE.fullmatch(f) else "not_numeric"
                raise FrameError(cause, f[:20].decode("ascii", "replace"))
    try:
        values = [float(f) for f in fields]
    except ValueError:
        bad = next(f for f in fields if not _is_float(f))
        raise FrameError("not_numeric", bad[:20].decode("ascii", "replace")) from None
    if not all(map(math.isfinite, values)):            # 1e999
        raise FrameError("not_finite", "overflow")
    return values


def _is_float(f: bytes) -> bool:
    try:
        float(f)
    except ValueError:
        return False
    return True


def _seq(field: bytes) -> int:
    if not field.isdigit() or len(field) > 5:
        raise FrameError("not_numeric", f"sequence {field[:20].decode('ascii', 'replace')!r}")
    seq = int(field)
    if seq >= SEQ_MODULO:
        raise FrameError("not_numeric", f"sequence {seq} >= {SEQ_MODULO}")
    return seq


def parse_line(line: bytes) -> PositionFrame | QuadrantFrame:
    """One frame from one line (with or without its line ending). Raises FrameError."""
    if line.endswith(b"\n"):
        line = line[:-2] if line.endswith(b"\r\n") else line[:-1]
    elif line.endswith(b"\r"):                 # a device that ends its lines with CR alone
        line = line[:-1]
    if len(line) > MAX_LINE_BYTES:
        raise FrameError("too_long", f"{len(line)} bytes")
    if line.translate(None, _PRINTABLE):
        raise FrameError("binary")
    if not line.startswith(b"$"):
        raise FrameError("no_start")
    star = len(line) - 3
    if star < 1 or line[star] != 0x2A or line[star + 1] not in _HEX or line[star + 2] not in _HEX:
        raise FrameError("no_checksum")
    body = line[1:star]
    if checksum(body) != int(line[star + 1:], 16):
        raise FrameError("bad_checksum")
    fields = body.split(b",")
    n = _TYPES.get(fields[0])
    if n is None:
        raise FrameError("unknown_type", fields[0][:10].decode("ascii", "replace"))
    if len(fields) != n + 1:
        raise FrameError("field_count", f"{len(fields) - 1} fields after {fields[0].decode()}, expected {n}")
    seq = _seq(fields[1])
    v = _numbers(fields[2:], body[len(fields[0]) + len(fields[1]) + 2:])
    if n == 7:
        if v[2] < 0 or v[5] < 0:
            raise FrameError("out_of_range", "negative sum")
        # / 1e6 (exact divisor): the double nearest to the decimal in metres, as float('12.5e-6') gives.
        return PositionFrame(seq, v[0] / 1e6, v[1] / 1e6, v[2], v[3] / 1e6, v[4] / 1e6, v[5])
    if min(v) < 0:
        raise FrameError("out_of_range", "negative photocurrent")
    return QuadrantFrame(seq, (v[0], v[1], v[2], v[3]), (v[4], v[5], v[6], v[7]))


def _frame(body: str) -> bytes:
    raw = body.encode("ascii")
    return b"$" + raw + b"*%02X\r\n" % checksum(raw)


def format_psd2(seq: int, x1_m: float, y1_m: float, sum1: float, x2_m: float, y2_m: float, sum2: float) -> bytes:
    """A ``$PSD2`` line (with CRLF) for positions in metres (written in um, 1e-6 um resolution)."""
    return _frame(f"PSD2,{seq % SEQ_MODULO},{x1_m / UM:.6f},{y1_m / UM:.6f},{sum1:.4f},"
                  f"{x2_m / UM:.6f},{y2_m / UM:.6f},{sum2:.4f}")


def format_psq(seq: int, currents1, currents2) -> bytes:
    """A ``$PSQ`` line (with CRLF) for the (A, B, C, D) photocurrents of each PSD."""
    values = ",".join(f"{float(c):.9g}" for c in (*currents1, *currents2))
    return _frame(f"PSQ,{seq % SEQ_MODULO},{values}")


class LineSplitter:
    """Chunks of bytes in, complete lines out; over-long lines are dropped and counted.

    A line longer than MAX_LINE_BYTES (without its ending) is discarded up to
    its newline, so no bytes of two lines are ever joined. ``reset()`` forgets
    a partial line (after a reconnect: the bytes before the gap are not the
    start of the line after it).
    """

    def __init__(self, max_bytes: int = MAX_LINE_BYTES):
        self.max_bytes = max_bytes
        self._buf = bytearray()
        self._discarding = False
        self._after_cr = False                # the last chunk ended in CR: a LF first in the next is its CRLF
        self.too_long = 0

    def reset(self) -> None:
        self._buf.clear()
        self._discarding = False
        self._after_cr = False

    def feed(self, data: bytes) -> list[bytes]:
        """The complete lines in ``data`` (and what came before it), each ending in LF, CRLF or CR alone."""
        lines = []
        start = 0
        n = len(data)
        limit = self.max_bytes + 2            # room for "\r\n"
        if self._after_cr and data[:1] == b"\n":
            start = 1
        self._after_cr = False
        # The next CR and LF, each searched for once as the scan passes it (LF-only data has no CR:
        # searching for it again at every line would scan the rest of the chunk each time).
        cr = data.find(b"\r", start)
        nl = data.find(b"\n", start)
        while True:
            if cr < 0 and nl < 0:
                rest = data[start:]
                if not self._discarding:
                    self._buf += rest
                    if len(self._buf) > limit:
                        self._buf.clear()
                        self._discarding = True
                        self.too_long += 1
                return lines
            if nl < 0 or 0 <= cr < nl:        # a line ended by CR: CRLF, or CR alone
                if cr + 1 < n:
                    end = cr + 2 if data[cr + 1] == 0x0A else cr + 1
                else:
                    end = cr + 1
                    self._after_cr = True     # its LF, if any, comes in the next chunk
            else:
                end = nl + 1
            piece = data[start:end]
            start = end
            if 0 <= cr < start:
                cr = data.find(b"\r", start)
            if 0 <= nl < start:
                nl = data.find(b"\n", start)
            if self._discarding:
                self._discarding = False          # the end of the over-long line
                continue
            if self._buf:
                self._buf += piece
                line = bytes(self._buf)
                self._buf.clear()
            else:
                line = piece
            if len(line) > limit:
                self.too_long += 1
                continue
            lines.append(line)


class SequenceTracker:
    """Counts samples lost between frames from their 16-bit sequence numbers.

    ``update(seq)`` returns how many sequence numbers were skipped since the
    previous frame (0 when consecutive). A jump backwards by less than half
    the range is taken as a device restart (counted in ``restarts``, not as
    a gap); ``reset()`` after a reconnect.
    """

    def __init__(self):
        self._last: int | None = None
        self.gaps = 0           # gap events
        self.missing = 0        # sequence numbers skipped in total
        self.restarts = 0

    def reset(self) -> None:
        self._last = None

    def update(self, seq: int) -> int:
        last, self._last = self._last, seq
        if last is None:
            return 0
        step = (seq - last) % SEQ_MODULO
        if step == 1:
            return 0
        if step == 0 or step > SEQ_MODULO // 2:
            self.restarts += 1
            return 0
        self.gaps += 1
        self.missing += step - 1
        return step - 1
