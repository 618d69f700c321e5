"""Process-wide settings of the package's programs that fit (the calibration service, the CLI, the bench)."""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc's mallopt parameters: how much more the heap grows, and keeps, than an allocation needs; and
# the size from which an allocation is a mapping of its own (unmapped when freed, faulted in when made).
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
#: Allocations up to this size come from the heap [MiB] (glibc's largest; its default starts at 128 KiB
#: and grows with what is freed, but setting the pad stops that growth).
MMAP_THRESHOLD_MIB = 32
#: The heap top kept [MiB]. A fit of 1000 joint sets in the full model scope frees and allocates some
#: 7 MB of temporaries per linearisation; with glibc's default pad (128 KiB) the freed top goes back to
#: the system and every new temporary faults its pages in again: ~1 700 page faults a fit, 15-25 % of
#: its time. Kept, the pages are reused. The price: a process keeps what its heap once held (up to the
#: pad, plus freed chunks below its top), so only the programs that fit set it: the calibration
#: service, the CLI and the bench; not the drivers, the recorder or the aimer.
HEAP_TOP_PAD_MIB = 64


def keep_heap_top(mib: int = HEAP_TOP_PAD_MIB) -> bool:
    """Have the C heap keep ``mib`` of freed top instead of returning it; False where the C library has
    no mallopt (not glibc), which changes nothing but speed."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # Both: the pad alone stops glibc raising its mmap threshold, and the fit's temporaries are then
    # mappings of their own, faulted in every time (worse than the defaults).
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_MIB << 20)) and bool(mallopt(_M_TOP_PAD, int(mib) << 20))
