"""What every zenoh participant shares: the default endpoint, the binary batch layout of the
high-rate streams, and how a session is opened (explicit endpoints, multicast scouting off).

Binary batch: one byte with the length of the schema name, the schema name (ASCII), ``<HH``
(record count, values per record), then the records as little-endian float64, row-major.
"""
from __future__ import annotations

import json
import struct

import numpy as np

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_BATCH_RECORDS = 256  # records per put (a larger backlog goes out in several puts)

_COUNTS = struct.Struct("<HH")


def encode_batch(schema: str, records: np.ndarray) -> bytes:
    """The binary batch of ``records`` (n, width) under ``schema`` (module doc)."""
    name = schema.encode("ascii")
    rec = np.ascontiguousarray(records, dtype="<f8")
    n, width = rec.shape
    return bytes((len(name),)) + name + _COUNTS.pack(n, width) + rec.tobytes()


def decode_batch(payload: bytes, schema: str) -> np.ndarray:
    """(n, width) float64 records of a binary batch; ValueError when it is not ``schema``."""
    data = bytes(payload)
    if not data:
        raise ValueError("empty payload")
    k = data[0]
    got = data[1:1 + k].decode("ascii", "replace")
    if got != schema:
        raise ValueError(f"payload schema is {got!r}, expected {schema!r}")
    off = 1 + k
    if len(data) < off + _COUNTS.size:
        raise ValueError("truncated batch header")
    n, width = _COUNTS.unpack_from(data, off)
    off += _COUNTS.size
    if len(data) != off + 8 * n * width:
        raise ValueError(f"batch of {n} x {width} values has {len(data) - off} bytes")
    return np.frombuffer(data, dtype="<f8", offset=off).reshape(n, width)


def open_session(mode: str, connect, listen=()):
    """A zenoh session in ``mode`` ("client", "peer" or "router") with explicit ``connect``
    endpoints and multicast scouting off; peers and routers listen on ``listen``, or on an
    ephemeral loopback port (never on every interface by default)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or mode != "client":
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen) or ["tcp/127.0.0.1:0"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)
