"""The fuzz generator and sender of :mod:`qball_faults.fuzz` (the campaign itself:
tests/integration/test_fuzz.py).

* Seeded: the same seed gives the same datagrams, another seed other ones.
* Every kind is made, oversized and jumbo datagrams among them; CRC-valid frames decode with
  pymavlink (an independent parser) as the message types the generator meant.
* No datagram holds a frame its endpoint would obey, checked independently of the generator's
  own raw-byte check: pymavlink decodes a frame at every start byte of every datagram, and the
  profile's message-level rule (``obeys``) judges it. With signing, CRC-valid commands
  addressed to the vehicle stay in the GCS stream.
* The sender keeps to its rate bound over real loopback UDP, in order; the tap forwards both
  ways unchanged and injects from the addresses each side trusts.

Every receive loop is bounded in count and wall time.
"""
from __future__ import annotations

import socket
import time

import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from qball_faults.fuzz import corpora, generator, senders  # noqa: E402

N = 6000


def _every_frame(data: bytes):
    """pymavlink's decoding of a frame starting at each MAVLink start byte of ``data`` (those
    that decode, CRC checked). MAVLink 2 frames with incompatibility flags other than "signed"
    are left out, as every endpoint's parser rejects them (pymavlink's ``decode`` alone does
    not look at the flags; its parser does)."""
    dec = mavlink.MAVLink(None)
    for p in range(len(data)):
        b = data[p]
        if b == 0xFD and len(data) - p >= 12:
            if data[p + 2] & ~1:
                continue
            n = 12 + data[p + 1] + (13 if data[p + 2] & 1 else 0)
        elif b == 0xFE and len(data) - p >= 8:
            n = 8 + data[p + 1]
        else:
            continue
        if p + n > len(data):
            continue
        try:
            m = dec.decode(bytearray(data[p:p + n]))
        except Exception:  # noqa: BLE001 - CRC, length, flags: not a frame
            continue
        if m.get_msgId() >= 0:
            yield m


def test_same_seed_same_datagrams_other_seed_others():
    prof = corpora.endpoint_profile("autopilot-gcs")
    a = generator.generate(2000, 7, prof)
    b = generator.generate(2000, 7, prof)
    c = generator.generate(2000, 8, prof)
    assert a.datagrams == b.datagrams and (a.kinds == b.kinds).all()
    assert sum(x != y for x, y in zip(a.datagrams, c.datagrams)) > 1900


def test_every_kind_sizes_and_valid_frames():
    fs = generator.generate(20_000, 1, corpora.endpoint_profile("sitl-sim"))
    s = fs.summary()
    for kind in generator.KINDS:
        assert s[kind] > (0 if kind == "jumbo" else 300), (kind, s)
    lengths = [len(d) for d in fs.datagrams]
    assert min(lengths) == 0 and max(lengths) > 20_000
    assert fs.n_oversized > 2000  # longer than the largest MAVLink frame (280 bytes)
    assert s["bad_start"] > 3000
    # the "valid" kind: one CRC-correct frame of a random type, MAVLink 1 and 2
    valid = [d for d, k in zip(fs.datagrams, fs.kinds.tolist()) if generator.KINDS[k] == "valid"]
    decoded = [m for d in valid for m in _every_frame(d) if len(m.get_msgbuf()) == len(d)]
    assert len(decoded) >= 0.95 * len(valid)
    assert len({m.get_type() for m in decoded}) > 150  # random types of the common dialect
    assert sum(d[0] == 0xFE for d in valid) > 0.2 * len(valid)
    # a bad CRC never decodes
    bad = [d for d, k in zip(fs.datagrams, fs.kinds.tolist()) if generator.KINDS[k] == "bad_crc"]
    assert not any(len(m.get_msgbuf()) == len(d) for d in bad[:500] for m in _every_frame(d))


@pytest.mark.parametrize("endpoint,signed", [("sitl-hil", False), ("sitl-sim", False),
                                             ("autopilot-gcs", False), ("autopilot-hil", False),
                                             ("sitl-sim", True), ("autopilot-gcs", True)])
def test_no_datagram_holds_a_frame_the_endpoint_would_obey(endpoint, signed):
    prof = corpora.endpoint_profile(endpoint, 1, signed=signed)
    fs = generator.generate(N, 3, prof)
    obeyed = [(i, m.get_type()) for i, d in enumerate(fs.datagrams) for m in _every_frame(d)
              if prof.obeys(m)]
    assert obeyed == []
    if prof.persistent_parser:  # also not across datagram boundaries
        stream = b"".join(fs.datagrams)
        assert not any(prof.obeys(m) for m in _every_frame(stream))
    # the stream does carry the endpoint's own message types (mis-addressed, or broken)
    for rec in prof.corpus:
        head = bytes((rec.t.id & 0xFF, (rec.t.id >> 8) & 0xFF, rec.t.id >> 16))
        assert sum(head in d for d in fs.datagrams) > 50, rec.t.name
    assert fs.repaired < 0.1 * N


def test_with_signing_crc_valid_commands_to_the_vehicle_stay_in():
    prof = corpora.endpoint_profile("autopilot-gcs", 1, signed=True)
    plain = corpora.endpoint_profile("autopilot-gcs", 1)
    fs = generator.generate(N, 4, prof)
    commands = [m for d in fs.datagrams for m in _every_frame(d) if plain.obeys(m)
                and m.get_type() in ("COMMAND_LONG", "PARAM_SET", "SET_MODE", "MISSION_COUNT")]
    assert len(commands) > 100
    assert prof.obeyable == frozenset() and plain.obeyable


def test_avoid_and_keep_all():
    prof = corpora.endpoint_profile("autopilot-hil", avoid=("DEBUG_VECT",))
    fs = generator.generate(N, 5, prof)
    assert not any(m.get_type() == "DEBUG_VECT" for d in fs.datagrams for m in _every_frame(d))
    everything = corpora.endpoint_profile("autopilot-hil", keep_all=True)
    fs = generator.generate(N, 5, everything)
    strict = corpora.endpoint_profile("autopilot-hil")
    assert sum(strict.obeys(m) for d in fs.datagrams for m in _every_frame(d)) > 100


def test_blaster_keeps_its_rate_bound_and_order():
    data = [i.to_bytes(4, "little") * 3 for i in range(1500)]
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    try:
        t0 = time.monotonic()
        r = senders.blast(data, rx.getsockname(), rate_hz=3000.0, max_wall_s=10.0, sources=1)
        wall = time.monotonic() - t0
        got = []
        for _ in range(len(data)):
            try:
                got.append(rx.recv(100))
            except socket.timeout:
                break
    finally:
        rx.close()
    assert r["sent"] == len(data) and r["errors"] == 0
    assert wall >= 0.9 * (len(data) - 150) / 3000.0  # the first 50 ms burst, then the rate
    assert r["rate_hz"] <= 3000.0 * 1.15
    assert got == data


def test_tap_forwards_both_ways_and_injects_from_the_trusted_addresses():
    sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sitl.bind(("127.0.0.1", 0))
    sitl.settimeout(1.0)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(1.0)
    with senders.HilTap(sitl.getsockname()) as tap:
        client.connect(tap.listen_address)  # as the autopilot's HIL client does
        try:
            client.send(b"up")
            for _ in range(200):
                tap.service(0.005)
                if tap.client:
                    break
            data, from_tap = sitl.recvfrom(100)
            assert data == b"up" and from_tap == tap.sitl_side_address
            mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
            frame = mavlink.MAVLink_hil_sensor_message(
                1_234_000, 0, 0, -9.8, 0, 0, 0, 0.2, 0, 0.4, 1000, 0, 0, 15, 0x1BFF).pack(mav)
            sitl.sendto(frame, from_tap)
            for _ in range(200):
                tap.service(0.005)
                if tap.counters["down"]:
                    break
            assert client.recv(300) == frame and tap.sim_time_s == pytest.approx(1.234)
            tap.autopilot_side.sendto(b"injected", tap.client)  # passes the connected filter
            assert client.recv(100) == b"injected"
            stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stranger.bind(("127.0.0.1", 0))
            stranger.sendto(b"stranger", client.getsockname())  # the kernel drops it
            stranger.close()
            client.settimeout(0.2)
            with pytest.raises(socket.timeout):
                client.recv(100)
        finally:
            client.close()
            sitl.close()
