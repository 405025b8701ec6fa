"""Reading ``.tlog`` files: the MAVLink telemetry logs that QGroundControl, MAVProxy and
``qball-autopilot --tlog`` write (each record a big-endian uint64 of microseconds since the
epoch, then one MAVLink 1 or 2 frame). The reports read a flight's telemetry with this; no
connection, no sockets."""
from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from qball_common.mavwire import mavlink

from gcs_tools.errors import InputError

__all__ = ["TlogRecord", "read_tlog"]


@dataclass(frozen=True)
class TlogRecord:
    wall_time_s: float  # the tlog's timestamp (wall clock, s since the epoch)
    msg: object


def read_tlog(path: str | Path) -> Iterator[TlogRecord]:
    """Messages of a ``.tlog`` (each record: big-endian uint64 µs since the epoch, then one
    MAVLink 1 or 2 frame). Frames with a bad CRC are skipped; a truncated last record ends
    the log. InputError when the file cannot be read or holds no MAVLink at all."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    i, n = 0, len(data)
    good = 0
    while i + 9 <= n:
        (t_us,) = struct.unpack_from(">Q", data, i)
        magic = data[i + 8]
        if magic == mavlink.PROTOCOL_MARKER_V2 and i + 10 <= n:
            size = 12 + data[i + 9] + (13 if data[i + 10] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == mavlink.PROTOCOL_MARKER_V1 and i + 10 <= n:
            size = 8 + data[i + 9]
        else:
            if good == 0:
                raise InputError(f"{path}: not a MAVLink telemetry log (.tlog): no MAVLink frame "
                               f"at byte {i}")
            return  # garbage after good data: stop there
        frame = data[i + 8:i + 8 + size]
        if len(frame) < size:
            return  # truncated last record (the writer was killed)
        i += 8 + size
        try:
            msg = mav.decode(bytearray(frame))
        except Exception:
            continue
        if msg is None or msg.get_msgId() < 0:
            continue
        good += 1
        yield TlogRecord(t_us * 1e-6, msg)
    if good == 0:
        raise InputError(f"{path}: not a MAVLink telemetry log (.tlog): no complete record")
