"""Fast decoding of the one high-rate message the recorder must look into: geometry_msgs/PointStamped.

The recorder takes every spot as raw CDR bytes (they go into the bag
untouched) and needs only the stamp and x, y for its centring monitor;
rclpy's deserializer costs ~17 us per message, this ~1 us. The layout is
plain CDR (XCDR1, as rmw_fastrtps writes it): a 4-byte encapsulation
header, then Header {int32 sec, uint32 nanosec, string frame_id} and
Point {float64 x, y, z}, each float64 aligned to 8 bytes from the end of
the encapsulation header. Tests cross-check it against rclpy's
serializer.
"""

from __future__ import annotations

import struct

__all__ = ["CdrError", "point_stamped"]

_HEAD = struct.Struct("<iiI")       # sec, nanosec (read signed, checked), frame_id length (with NUL)
_LE_DDD = struct.Struct("<ddd")
_BE_DDD = struct.Struct(">ddd")
_BE_HEAD = struct.Struct(">iiI")


class CdrError(ValueError):
    """Bytes that are not a CDR PointStamped."""


def point_stamped(data: bytes) -> tuple[int, float, float]:
    """``(stamp [ns], x, y)`` of a CDR-serialized geometry_msgs/msg/PointStamped."""
    if len(data) < 4 + 12 or data[0] != 0 or data[1] not in (0, 1):
        raise CdrError("not a CDR message (bad encapsulation header)")
    little = data[1] == 1
    sec, nanosec, n = (_HEAD if little else _BE_HEAD).unpack_from(data, 4)
    body = 12 + n                                       # bytes after the encapsulation header
    body = (body + 7) & ~7                              # align to 8 for the float64s
    if n < 1 or 4 + body + 24 > len(data) or nanosec < 0 or nanosec >= 1_000_000_000:
        raise CdrError("not a CDR PointStamped (bad length)")
    x, y, _ = (_LE_DDD if little else _BE_DDD).unpack_from(data, 4 + body)
    return sec * 1_000_000_000 + nanosec, x, y
