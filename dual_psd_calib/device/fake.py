"""A stand-in for the dual-PSD device: valid (or deliberately damaged) frames on a pseudo-terminal.

Plain Python, no ROS. :class:`PtyDevice` creates a pty pair and writes
lines to its master end; the driver opens the slave end like a real serial
port. With ``link`` a symlink points at the slave, and :meth:`replug`
makes a new pty and moves the link, as udev does when a USB device is
unplugged and plugged back. :func:`sample_line` formats one sample (the
quadrant format through the same quadrant model the driver inverts);
:func:`corrupt` damages a line the ways a serial line does.
"""

from __future__ import annotations

import errno
import math
import os
import secrets
import time
import tty
from pathlib import Path

import numpy as np

from ..core.sensors import QuadrantPSD
from ..errors import InputError
from .protocol import format_psd2, format_psq

__all__ = ["PtyDevice", "corrupt", "sample_line"]


def sample_line(frame_format: str, seq: int, spot1, spot2, *, intensity: float = 1000.0,
                quadrant1: QuadrantPSD | None = None, quadrant2: QuadrantPSD | None = None) -> bytes:
    """One line for spots (x, y) [m]; a NaN spot is sent as no light (intensity 0) at the centre."""
    def lit(s):
        return s is not None and math.isfinite(s[0]) and math.isfinite(s[1])
    if frame_format == "psd2":
        (x1, y1), i1 = (spot1, intensity) if lit(spot1) else ((0.0, 0.0), 0.0)
        (x2, y2), i2 = (spot2, intensity) if lit(spot2) else ((0.0, 0.0), 0.0)
        return format_psd2(seq, x1, y1, i1, x2, y2, i2)
    currents = []
    for s, q in ((spot1, quadrant1 or QuadrantPSD()), (spot2, quadrant2 or QuadrantPSD())):
        currents.append(tuple(float(c) for c in q.currents(s[0], s[1], intensity)) if lit(s) else (0.0,) * 4)
    return format_psq(seq, currents[0], currents[1])


def corrupt(line: bytes, rng: np.random.Generator) -> bytes:
    """A damaged copy of ``line``: a flipped bit, a lost or doubled byte, garbage, a cut or overlong line."""
    body = bytearray(line.rstrip(b"\r\n"))
    kind = int(rng.integers(0, 7))
    if kind == 0 and body:                                      # a flipped bit
        i = int(rng.integers(0, len(body)))
        body[i] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1 and len(body) > 1:                           # a lost byte
        del body[int(rng.integers(0, len(body)))]
    elif kind == 2 and body:                                    # a doubled byte
        i = int(rng.integers(0, len(body)))
        body.insert(i, body[i])
    elif kind == 3:                                             # binary garbage inside
        i = int(rng.integers(0, len(body) + 1))
        body[i:i] = rng.bytes(int(rng.integers(1, 8)))
    elif kind == 4 and body:                                    # cut short
        body = body[: int(rng.integers(0, len(body)))]
    elif kind == 5:                                             # no checksum
        body = body.split(b"*")[0]
    elif kind == 6:                                             # over-long
        body += b"0" * 300
    else:                                                       # nothing left to damage: garbage
        body = bytearray(rng.bytes(int(rng.integers(1, 8))))
    out = bytes(body).replace(b"\n", b"").replace(b"\r", b"")
    return out + b"\r\n"


class PtyDevice:
    """A pseudo-terminal the driver opens as its serial port; write lines with :meth:`write`.

    The master end is non-blocking: while nobody reads the port the pty's
    buffer fills and further lines are dropped (counted in ``dropped``), as
    a real device's output is lost with no host listening.
    """

    def __init__(self, link: str | Path | None = None):
        self.link = Path(link) if link else None
        self.dropped = 0
        self.written = 0
        self.waits = 0                            # times write(wait_s > 0) found the buffer full
        self.slave_path = ""
        if self.link is not None and (self.link.exists() or self.link.is_symlink()) \
                and not self._stale_pty_link(self.link):
            raise InputError(f"--link {self.link}: exists and is not a pty link; not replacing it "
                             "(choose another path)")
        self._open()

    @staticmethod
    def _stale_pty_link(path: Path) -> bool:
        """A symlink to a pseudo-terminal (one a killed device left behind): safe to move."""
        try:
            return path.is_symlink() and os.readlink(path).startswith("/dev/pts/")
        except OSError:
            return False

    def _ours(self) -> bool:
        """The link still points at our pty (nobody replaced it meanwhile)."""
        try:
            return self.link.is_symlink() and os.readlink(self.link) == self.slave_path
        except OSError:
            return False

    def _open(self) -> None:
        ours = self.link is not None and self.slave_path and self._ours()
        if self.link is not None and not ours and (self.link.exists() or self.link.is_symlink()) \
                and not self._stale_pty_link(self.link):
            raise InputError(f"--link {self.link}: replaced by something else meanwhile; not touching it")
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_path = os.ttyname(slave)
        os.close(slave)                           # the driver opens it by name
        os.set_blocking(self.master, False)
        if self.link is not None:
            # A fresh name, created exclusively (symlink fails if it exists): nothing of anyone else's
            # is replaced, and only what was created here is ever removed.
            tmp = self.link.with_name(f".{self.link.name}.new{secrets.token_hex(4)}")
            tmp.symlink_to(self.slave_path)
            try:
                tmp.replace(self.link)            # atomic: the driver never sees a missing link
            except OSError:
                tmp.unlink()
                raise

    @property
    def path(self) -> str:
        """What the driver should open: the link if there is one, else the slave device."""
        return str(self.link) if self.link is not None else self.slave_path

    def write(self, data: bytes, wait_s: float = 0.0) -> bool:
        """Write one line; False (and counted) if the pty buffer is full or nobody has the port open.

        ``wait_s`` > 0: while the buffer is full, wait up to that long for the reader to drain it
        (a device with hardware flow control) instead of dropping the line.
        """
        master = self.master
        if master < 0:                            # unplugged
            self.dropped += 1
            return False
        deadline = time.monotonic() + wait_s
        while True:
            try:
                n = os.write(master, data)
                break
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK) and time.monotonic() < deadline:
                    self.waits += 1
                    time.sleep(0.0005)
                    continue
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO, errno.EBADF):
                    self.dropped += 1
                    return False
                raise
        if n < len(data):                         # a partial line would join the next: finish it
            rest = data[n:]
            while rest:
                try:
                    rest = rest[os.write(master, rest):]
                except BlockingIOError:
                    continue
                except OSError:                   # unplugged meanwhile
                    return False
        self.written += 1
        return True

    def unplug(self) -> None:
        """Close the master end: the driver's reads fail as on a pulled USB cable."""
        if self.master >= 0:
            os.close(self.master)
            self.master = -1

    def replug(self) -> None:
        """A new pty (another /dev/pts/N) and, with a link, the link moved to it."""
        self.unplug()
        self._open()

    def close(self) -> None:
        self.unplug()
        if self.link is not None and self._ours():   # never delete what replaced our link
            self.link.unlink()
