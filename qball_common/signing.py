"""MAVLink 2 message signing for every endpoint that obeys commands.

One secret key (32 bytes) is shared by the vehicle (``qball-autopilot``'s GCS link, the SITL's
sim-control endpoint) and the ground station (``qball-gcs``, MAVProxy, MAVSDK). With a key:

- every message an endpoint sends is signed (MAVLink 2 signature block: link id, 48-bit
  timestamp in units of 10 us since 2015-01-01, first 6 bytes of SHA-256(key + frame));
- a received message is accepted only with a valid signature whose timestamp is newer than the
  last one of its stream (link id, system id, component id); a new stream may start at most one
  minute behind the endpoint's clock (the MAVLink signing spec);
- unsigned messages are rejected unless their message id is in the endpoint's
  ``accept_unsigned`` set (HEARTBEAT by default, so an unsigned observer can still be seen and
  sent telemetry: it can read, it cannot command). Messages with a bad or replayed signature are
  always rejected.

Rejections are counted per cause in :class:`SigningCounters`. Keys never appear in logs or
errors; :func:`key_fingerprint` gives a short, non-reversible name for one.

Why not pymavlink's own check: ``MAVLink.check_signature`` stores a stream's new timestamp
before it checks the signature, so one forged packet with a far-future timestamp locks the
real ground station out (all its later packets look like replays). :func:`enable_signing`
installs a verifier that checks the signature first and only then moves the stream clock.

Key files (``--signing-key FILE``): 64 hexadecimal characters (one line; what
:func:`write_key_file` and ``qball-gcs signing keygen`` write), or 32 raw bytes, or any other
non-empty text, taken as a passphrase whose SHA-256 is the key, the way MAVProxy's
``signing setup <passphrase>`` makes its key (so MAVProxy can share a key file's passphrase).
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

#: MAVLink signing epoch: 2015-01-01T00:00:00Z, in Unix seconds
SIGNING_EPOCH_S = 1420070400
#: a new stream's first timestamp may lag the local clock by this much (10 us units: 1 min)
NEW_STREAM_WINDOW = 6_000_000
MAVLINK_IFLAG_SIGNED = 0x01
HEARTBEAT_ID = 0
KEY_BYTES = 32

_SIG_HEAD = struct.Struct("<BIH")  # link id, timestamp low 32 bits, high 16 bits


class SigningKeyError(ValueError):
    """A key file that cannot be used (the message names the file, never the key)."""


def signing_timestamp_now(now_s: float | None = None) -> int:
    """The MAVLink signing clock for wall time ``now_s`` (default: now), 10 us units."""
    now = time.time() if now_s is None else now_s
    return int((max(now, SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 100_000)


def key_fingerprint(key: bytes) -> str:
    """8 hex characters that name a key in logs without revealing it."""
    return hashlib.sha256(b"qball-signing-fingerprint" + key).hexdigest()[:8]


def passphrase_key(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup <passphrase>`` uses: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | os.PathLike) -> bytes:
    """Read a key file (module doc for the formats); :class:`SigningKeyError` if unusable."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key file {p}: cannot read ({exc.strerror or exc})") \
            from None
    if len(raw) == KEY_BYTES and not _is_text(raw):
        return raw
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(f"signing key file {p}: neither 64 hex characters, 32 raw bytes "
                              f"nor a UTF-8 passphrase ({len(raw)} bytes)") from None
    if not text:
        raise SigningKeyError(f"signing key file {p}: empty")
    if len(text) == 2 * KEY_BYTES and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    if "\n" in text:
        raise SigningKeyError(f"signing key file {p}: a passphrase must be one line")
    return passphrase_key(text)


def write_key_file(path: str | os.PathLike, *, overwrite: bool = False) -> bytes:
    """Create a new random key file (hex, mode 0600); refuses to replace one unless told."""
    p = Path(path)
    key = secrets.token_bytes(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"signing key file {p}: exists (pass overwrite to replace it)") \
            from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(p, 0o600)
    return key


def key_file_is_private(path: str | os.PathLike) -> bool:
    """True when neither group nor others may read the key file (what ssh asks of keys)."""
    return not (Path(path).stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO))


def _is_text(raw: bytes) -> bool:
    """UTF-8 of printable characters and whitespace (a random 32-byte key almost never is)."""
    try:
        s = raw.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\n\r\t" for c in s)


@dataclass
class SigningCounters:
    """What the verifier of one endpoint accepted and rejected, by cause."""
    accepted_signed: int = 0
    accepted_unsigned: int = 0  # message id in accept_unsigned (e.g. an observer's HEARTBEAT)
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0  # timestamp not newer than its stream's / too old for a new stream

    @property
    def rejected(self) -> int:
        return self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay

    def as_dict(self) -> dict[str, int]:
        return {"accepted_signed": self.accepted_signed,
                "accepted_unsigned": self.accepted_unsigned,
                "rejected_unsigned": self.rejected_unsigned,
                "rejected_bad_signature": self.rejected_bad_signature,
                "rejected_replay": self.rejected_replay}


@dataclass
class SigningConfig:
    """The signing setup of one endpoint: the key and which unsigned message ids it accepts."""
    key: bytes
    link_id: int = 0
    accept_unsigned: frozenset[int] = field(default_factory=lambda: frozenset({HEARTBEAT_ID}))

    def __post_init__(self):
        if len(self.key) != KEY_BYTES:
            raise SigningKeyError(f"a signing key has {KEY_BYTES} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise SigningKeyError(f"link_id must be in [0, 255], got {self.link_id}")

    @classmethod
    def from_file(cls, path: str | os.PathLike, **kw) -> "SigningConfig":
        return cls(load_key(path), **kw)

    @property
    def fingerprint(self) -> str:
        return key_fingerprint(self.key)

    def __repr__(self) -> str:  # never print the key
        return (f"SigningConfig(key=<{self.fingerprint}>, link_id={self.link_id}, "
                f"accept_unsigned={sorted(self.accept_unsigned)})")


class _Verifier:
    """Installed on one pymavlink ``MAVLink`` object: checks signatures (signature first, then
    the stream clock) and records whether the message being decoded was verified."""

    __slots__ = ("mav", "config", "counters", "verdict", "_decode")

    def __init__(self, mav, config: SigningConfig, counters: SigningCounters):
        self.mav = mav
        self.config = config
        self.counters = counters
        self.verdict: str | None = None  # None: unsigned, "ok", "bad", "replay"
        self._decode = mav.decode

    def decode(self, msgbuf):
        self.verdict = None
        m = self._decode(msgbuf)
        m._qb_verified = self.verdict == "ok"
        return m

    def check_signature(self, msgbuf, src_system: int, src_component: int) -> bool:
        signing = self.mav.signing
        if len(msgbuf) < 13 + 10:
            self.verdict = "bad"
            self.counters.rejected_bad_signature += 1
            return False
        link_id, t_low, t_high = _SIG_HEAD.unpack_from(msgbuf, len(msgbuf) - 13)
        timestamp = t_low | (t_high << 32)
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self.verdict = "bad"
            self.counters.rejected_bad_signature += 1
            return False
        stream = (link_id, src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if (timestamp <= last) if last is not None else \
                (timestamp + NEW_STREAM_WINDOW < signing.timestamp):
            self.verdict = "replay"
            self.counters.rejected_replay += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        if timestamp > signing.timestamp:
            signing.timestamp = timestamp
        self.verdict = "ok"
        self.counters.accepted_signed += 1
        return True

    def allow_unsigned(self, mav, msg_id: int) -> bool:
        if self.verdict is not None:  # signed but forged or replayed: never accepted
            return False
        if msg_id in self.config.accept_unsigned:
            self.counters.accepted_unsigned += 1
            return True
        self.counters.rejected_unsigned += 1
        return False


def enable_signing(mav, config: SigningConfig, counters: SigningCounters | None = None, *,
                   share_from=None, sign_outgoing: bool = True) -> SigningCounters:
    """Turn signing on for a pymavlink ``MAVLink`` object (``mavutil`` connections: pass
    ``conn.mav``): sign what it sends, verify what it parses (module doc). ``share_from``: an
    earlier ``MAVLink`` object of the same endpoint whose signing state (clock, stream
    timestamps) this one continues, so that re-creating a parser never re-opens the replay
    window. Returns the counters (``counters`` or new ones)."""
    counters = SigningCounters() if counters is None else counters
    if share_from is not None:
        mav.signing = share_from.signing
    else:
        s = mav.signing
        s.secret_key = config.key
        s.link_id = config.link_id
        s.timestamp = max(s.timestamp, signing_timestamp_now())
        s.sign_outgoing = sign_outgoing
    v = _Verifier(mav, config, counters)
    mav.signing.allow_unsigned_callback = v.allow_unsigned
    mav.check_signature = v.check_signature
    mav.decode = v.decode
    mav._qb_verifier = v
    return counters


def is_verified(msg) -> bool:
    """True when ``msg`` was parsed by a signing endpoint and carried a valid signature."""
    return bool(getattr(msg, "_qb_verified", False))


def sign_frame(frame: bytes, crc_extra: int, signing) -> bytes:
    """Sign an unsigned MAVLink 2 frame built by a fast encoder (same bytes pymavlink's
    ``pack`` gives with ``signing.sign_outgoing``): set the signed flag, recompute the CRC,
    append link id, timestamp and signature; advances ``signing.timestamp``."""
    if not frame or frame[0] != 0xFD:
        raise ValueError("sign_frame needs a MAVLink 2 frame")
    from pymavlink.generator.mavcrc import x25crc  # pymavlink's own CRC

    body = bytearray(frame[1:-2])
    body[1] |= MAVLINK_IFLAG_SIGNED
    crc = x25crc(bytes(body) + bytes([crc_extra])).crc
    out = b"\xfd" + bytes(body) + struct.pack("<H", crc)
    out += struct.pack("<BQ", signing.link_id, signing.timestamp)[:7]
    out += hashlib.sha256(signing.secret_key + out).digest()[:6]
    signing.timestamp += 1
    return out
