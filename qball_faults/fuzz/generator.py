"""The seeded generator of hostile datagrams (:func:`generate`): the kinds of :data:`KINDS` in the
mix of :data:`DEFAULT_WEIGHTS`, drawn from one seed (the same seed gives the same bytes), with
every obeyed frame repaired out (:class:`FuzzSet`).
"""
from __future__ import annotations

import random
import struct
import time
from dataclasses import dataclass

import numpy as np

from qball_common.mavwire import mavlink
from qball_faults.fuzz.corpora import (EndpointProfile, _frame_at, _magic_positions,
                                       _repair, endpoint_profile)
from qball_faults.fuzz.frames import (_SIGNED, MsgType, TYPES, _ALL_IDS, _F32_SPECIAL, _F64_SPECIAL,
                                      _INT_SPECIAL, _Rec, _STR_SPECIAL, _V1, _V1_IDS, _V2, x25crc)

__all__ = ["DEFAULT_WEIGHTS", "KINDS", "MAVLINK_MAX_FRAME", "UDP_MAX_PAYLOAD", "FuzzSet",
           "generate"]

KINDS = ("random", "jumbo", "valid", "bitflip", "truncate", "extend", "bad_crc", "wrong_target",
         "bad_magic", "length_lie", "bad_flags", "signed_garbage", "concat")
DEFAULT_WEIGHTS = {"random": 0.20, "jumbo": 0.0005, "valid": 0.16, "bitflip": 0.08,
                   "truncate": 0.07, "extend": 0.06, "bad_crc": 0.06, "wrong_target": 0.08,
                   "bad_magic": 0.04, "length_lie": 0.06, "bad_flags": 0.03,
                   "signed_garbage": 0.05, "concat": 0.09}
MAVLINK_MAX_FRAME = 280  # MAVLink 2: 10 header + 255 payload + 2 CRC + 13 signature
UDP_MAX_PAYLOAD = 65507


# --- the generator -------------------------------------------------------------------------------

@dataclass
class FuzzSet:
    """Generated datagrams with the kind of each (an index into :data:`KINDS`)."""
    endpoint: str
    seed: int
    datagrams: list
    kinds: np.ndarray
    repaired: int = 0
    gen_s: float = 0.0

    def __len__(self) -> int:
        return len(self.datagrams)

    def count(self, kind: str) -> int:
        return int(np.count_nonzero(self.kinds == KINDS.index(kind)))

    @property
    def n_nonempty(self) -> int:
        return sum(1 for d in self.datagrams if d)

    @property
    def n_oversized(self) -> int:
        """Datagrams longer than the largest MAVLink frame (280 bytes)."""
        return sum(1 for d in self.datagrams if len(d) > MAVLINK_MAX_FRAME)

    @property
    def n_bad_start(self) -> int:
        """Non-empty datagrams whose first byte is not a MAVLink start byte: every parser must
        count each of them as bad."""
        return sum(1 for d in self.datagrams if d and d[0] not in (_V1, _V2))

    @property
    def n_bytes(self) -> int:
        return sum(len(d) for d in self.datagrams)

    def summary(self) -> dict:
        out = {k: self.count(k) for k in KINDS}
        out.update(datagrams=len(self), bytes=self.n_bytes, oversized=self.n_oversized,
                   empty=len(self) - self.n_nonempty, bad_start=self.n_bad_start,
                   repaired=self.repaired, gen_s=round(self.gen_s, 3))
        return out


class _Gen:
    def __init__(self, profile: EndpointProfile, seed: int, max_len: int, jumbo_len: int,
                 n: int):
        self.p = profile
        self.rnd = random.Random(seed)
        rng = np.random.default_rng(seed)
        # one pool of random bytes, sliced at random offsets (numpy makes it in milliseconds)
        self.pool = rng.bytes(max(1 << 20, min(32 << 20, 300 * n)) + jumbo_len)
        self.max_len = max_len
        self.jumbo_len = jumbo_len
        self.own = (profile.sysid, profile.compid if profile.compid is not None else 1)

    # fast draws (random.Random's randrange/choice cost ~1 us each; these ~0.1 us)
    def _below(self, n: int) -> int:
        return int(self.rnd.random() * n)

    def _between(self, lo: int, hi: int) -> int:
        return lo + int(self.rnd.random() * (hi - lo + 1))

    def _pick(self, seq):
        return seq[int(self.rnd.random() * len(seq))]

    def junk(self, n: int) -> bytes:
        if n <= 0:
            return b""
        o = self._below(len(self.pool) - n)
        return self.pool[o:o + n]

    # -- field values
    def _target_value(self, own: int) -> int:
        r = self.rnd.random()
        if r < 0.4:
            return own
        if r < 0.6:
            return 0
        return self._below(256)

    def _wrong(self, own: int) -> int:
        v = self._between(1, 255 - 1)
        return v if v != own else 255 - own

    def _special(self, payload: bytearray, t: MsgType) -> None:
        rnd = self.rnd
        for _ in range(self._between(1, 3)):
            name, off, code, cnt, size = t.fields[self._below(len(t.fields))]
            if code == "s":
                v = self._pick(_STR_SPECIAL)[:size]
                payload[off:off + size] = v + bytes(size - len(v))
                continue
            if code == "f":
                choices, w = _F32_SPECIAL, 4
            elif code == "d":
                choices, w = _F64_SPECIAL, 8
            elif code in _INT_SPECIAL:
                choices, w = _INT_SPECIAL[code], struct.calcsize("<" + code)
            else:
                continue
            if rnd.random() < 0.3:  # the whole array
                v = self._pick(choices)
                payload[off:off + size] = v * cnt
            else:
                k = self._below(cnt)
                payload[off + k * w:off + (k + 1) * w] = self._pick(choices)

    def valid_rec(self, t: MsgType | None = None, ver: int | None = None) -> _Rec:
        rnd = self.rnd
        if ver is None:
            ver = 1 if rnd.random() < 0.3 else 2
        if t is None:
            t = TYPES[self._pick(_V1_IDS if ver == 1 else _ALL_IDS)]
        elif ver == 1 and t.id > 255:
            ver = 2
        payload = bytearray(self.junk(t.size))
        if rnd.random() < 0.3:
            self._special(payload, t)
        if t.ts is not None:
            payload[t.ts] = self._target_value(self.own[0])
        if t.tc is not None:
            payload[t.tc] = self._target_value(self.own[1])
        if ver == 2:
            r = rnd.random()
            if r < 0.5:  # trailing zeros trimmed, as senders must
                payload = payload.rstrip(b"\x00") or bytearray(1)
            elif r < 0.7:  # cut short: the receiver zero-extends
                payload = payload[:self._between(1, t.size)]
        r = rnd.random()
        sysid, compid = (self.p.peer_ids if r < 0.5 else
                         (self._below(256), self._below(256)))
        return _Rec(ver, t, bytes(payload), self._below(256), sysid, compid)

    def safe(self, rec: _Rec) -> _Rec:
        """``rec``, re-addressed to another system when the endpoint would obey it."""
        if rec.t.id not in self.p.obeyable or not self.p.obeys_payload(rec.t, rec.payload):
            return rec
        if rec.t.ts is not None and self.p.name not in ("autopilot-hil", "sitl-hil"):
            b = bytearray(rec.payload.ljust(rec.t.ts + 1, b"\x00"))
            b[rec.t.ts] = self._wrong(self.p.sysid)
            return rec.with_payload(bytes(b))
        return self.valid_rec(TYPES[mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT])

    def base(self) -> _Rec:
        """A real frame of the endpoint's protocol (60 %) or a random valid one."""
        if self.p.corpus and self.rnd.random() < 0.6:
            rec = self._pick(self.p.corpus)
            if rec.t.id < 256 and self.rnd.random() < 0.15:
                rec = _Rec(1, rec.t, rec.payload.ljust(rec.t.size, b"\x00"), rec.seq, rec.sysid,
                           rec.compid)
            return rec
        return self.valid_rec()

    # -- the kinds
    def random(self) -> bytes:
        rnd = self.rnd
        if rnd.random() < 0.7:
            return self.junk(self._between(0, min(MAVLINK_MAX_FRAME, self.max_len)))
        return self.junk(self._between(MAVLINK_MAX_FRAME + 1, max(self.max_len, 281)))

    def jumbo(self) -> bytes:
        return self.junk(self._between(self.max_len, self.jumbo_len))

    def valid(self) -> bytes:
        return self.safe(self.valid_rec()).encode()

    def bitflip(self) -> bytes:
        b = bytearray(self.base().encode())
        for _ in range(self._between(1, 8)):
            k = self._below(len(b) * 8)
            b[k >> 3] ^= 1 << (k & 7)
        return bytes(b)

    def truncate(self) -> bytes:
        f = self.base().encode()
        return f[:self._below(len(f))]

    def extend(self) -> bytes:
        return self.safe(self.base()).encode() + self.junk(self._between(1, 300))

    def bad_crc(self) -> bytes:
        b = bytearray(self.base().encode())
        x = self._between(1, (1 << 16) - 1)
        b[-2] ^= x & 0xFF
        b[-1] ^= x >> 8
        return bytes(b)

    def wrong_target(self) -> bytes:
        rec = self.base()
        t = rec.t
        rnd = self.rnd
        if t.ts is not None:
            b = bytearray(rec.payload.ljust(max(t.ts, t.tc or 0) + 1, b"\x00"))
            r = rnd.random()
            if r < 0.6 or t.tc is None:
                b[t.ts] = self._wrong(self.p.sysid)
            if t.tc is not None and r >= 0.3:
                b[t.tc] = self._wrong(self.own[1])
            rec = rec.with_payload(bytes(b))
        else:  # no target fields: another sender
            rec = _Rec(rec.ver, t, rec.payload, rec.seq, self._wrong(rec.sysid),
                       self._below(256))
        return self.safe(rec).encode()

    def bad_magic(self) -> bytes:
        b = bytearray(self.base().encode())
        if self.rnd.random() < 0.5:
            b[0] = _V1 if b[0] == _V2 else _V2
        else:
            b[0] = self._below(0xFD)
        return bytes(b)

    def length_lie(self) -> bytes:
        rec = self.base()
        b = bytearray(rec.encode())
        true_len = b[1]
        lie = self._below(256)
        if lie == true_len:
            lie = (lie + 1) & 0xFF
        b[1] = lie
        if self.rnd.random() < 0.5:  # CRC over what the lie covers, where the lie puts it
            hl = 6 if b[0] == _V1 else 10
            body = bytes(b[1:hl]) + bytes(b[hl:hl + min(lie, true_len)]).ljust(lie, b"\x00")
            crc = x25crc(body + bytes((rec.t.extra,)))
            b = bytearray(b"\xfd" if b[0] == _V2 else b"\xfe") + bytearray(body) + \
                bytearray(crc.to_bytes(2, "little"))
            if lie < true_len:
                b += self.junk(true_len - lie)  # the rest dangles after the "frame"
        return bytes(b)

    def bad_flags(self) -> bytes:
        rec = self.base()
        if rec.ver == 1:
            rec = _Rec(2, rec.t, rec.payload, rec.seq, rec.sysid, rec.compid)
        flags = self._between(2, 255)
        sig = self.junk(13) if flags & _SIGNED else b""
        return rec.encode(incompat=flags, signature=sig)

    def signed_garbage(self) -> bytes:
        rec = self.base()
        if rec.ver == 1:
            rec = _Rec(2, rec.t, rec.payload, rec.seq, rec.sysid, rec.compid)
        if not self.p.signed:
            rec = self.safe(rec)
        return rec.encode(incompat=_SIGNED, signature=self.junk(13))

    _PARTS = ("valid", "bitflip", "truncate", "extend", "bad_crc", "wrong_target", "bad_magic",
              "length_lie", "bad_flags", "signed_garbage", "corpus", "junk")

    def concat(self) -> bytes:
        rnd = self.rnd
        parts = []
        for _ in range(self._between(2, 10)):
            what = self._pick(self._PARTS)
            if what == "corpus":
                parts.append(self.safe(self.base()).encode())
            elif what == "junk":
                parts.append(self.junk(self._between(1, 40)))
            else:
                parts.append(getattr(self, what)())
        return b"".join(parts)


def generate(n: int, seed: int, profile: EndpointProfile | str = "autopilot-gcs", *,
             weights: dict | None = None, max_len: int = 2000,
             jumbo_len: int = UDP_MAX_PAYLOAD) -> FuzzSet:
    """``n`` hostile datagrams for ``profile``'s endpoint (module doc), all from ``seed``."""
    t0 = time.perf_counter()
    if isinstance(profile, str):
        profile = endpoint_profile(profile)
    w = dict(DEFAULT_WEIGHTS if weights is None else weights)
    unknown = set(w) - set(KINDS)
    if unknown:
        raise ValueError(f"unknown kinds {sorted(unknown)}; known: {', '.join(KINDS)}")
    if not 0 < max_len <= jumbo_len <= UDP_MAX_PAYLOAD:
        raise ValueError(f"need 0 < max_len <= jumbo_len <= {UDP_MAX_PAYLOAD}")
    p = np.array([w.get(k, 0.0) for k in KINDS], dtype=float)
    if not (np.all(p >= 0) and p.sum() > 0):
        raise ValueError("weights must be >= 0 and not all 0")
    rng = np.random.default_rng([seed, 1])
    kinds = rng.choice(len(KINDS), size=n, p=p / p.sum()).astype(np.uint8)
    g = _Gen(profile, seed, max_len, jumbo_len, n)
    makers = [getattr(g, k) for k in KINDS]
    out = [makers[k]() for k in kinds.tolist()]
    repaired = 0
    if profile.obeyable:
        for i, d in enumerate(out):
            fixed, changed = _repair(d, profile)
            if changed:
                out[i] = fixed
                repaired += 1
        if profile.persistent_parser:
            repaired += _repair_across(out, profile)
    return FuzzSet(profile.name, seed, out, kinds, repaired, time.perf_counter() - t0)


def _repair_across(out: list, profile: EndpointProfile, max_span: int = 8) -> int:
    """For a parser that continues an incomplete frame with the next datagram: break every
    obeyed frame that starts in one datagram and ends in a later one (by removing its start
    byte). Returns the number of datagrams changed."""
    repaired = 0
    lim = 12 + 255 + 13
    for i, d in enumerate(out):
        start = max(0, len(d) - lim)
        for p in _magic_positions(d[start:]):
            p += start
            joined = d[p:]
            for j in range(i + 1, min(len(out), i + 1 + max_span)):
                if len(joined) >= lim:
                    break
                joined += out[j]
            hit = _frame_at(joined, 0, profile.obeyable)
            if hit is None or hit[0] <= len(d) - p:
                continue  # no frame, or one inside this datagram (handled per datagram)
            if profile.obeys_payload(hit[1], hit[2]):
                b = bytearray(d)
                b[p] = 0x00
                out[i] = d = bytes(b)
                repaired += 1
    return repaired
