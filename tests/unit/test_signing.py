"""MAVLink 2 signing helpers (qball_common.signing): key files, the verifier, fast-path signing.

Parsers are real pymavlink ``MAVLink`` objects; frames are made by pymavlink's own ``pack``.
"""
from __future__ import annotations

import hashlib
import stat
import struct

import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot.hil import Mav2Encoder  # noqa: E402
from qball_common.signing import (HEARTBEAT_ID, SigningConfig, SigningKeyError,  # noqa: E402
                                  enable_signing, is_verified, key_file_is_private,
                                  key_fingerprint, load_key, passphrase_key, sign_frame,
                                  signing_timestamp_now, write_key_file)

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def _pair(key_tx=KEY, key_rx=KEY, accept_unsigned=frozenset({HEARTBEAT_ID})):
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key_tx is not None:
        enable_signing(tx, SigningConfig(key_tx))
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx.robust_parsing = True
    counters = enable_signing(rx, SigningConfig(key_rx, accept_unsigned=accept_unsigned))
    return tx, rx, counters


def _arm(tx) -> bytes:
    return tx.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx)


def _parsed(rx, buf) -> list:
    return [m for m in rx.parse_buffer(buf) or [] if not isinstance(m, mavlink.MAVLink_bad_data)]


# --------------------------------------------------------------------------------- key files
def test_key_file_formats(tmp_path):
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(KEY.hex().upper() + "\n")
    assert load_key(hexfile) == KEY
    raw = tmp_path / "raw.key"
    raw.write_bytes(b"\x00\xff" * 16)
    assert load_key(raw) == b"\x00\xff" * 16
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple\n")
    assert load_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    assert passphrase_key("abc") == hashlib.sha256(b"abc").digest()


def test_bad_key_files_name_the_file_never_the_key(tmp_path):
    empty = tmp_path / "empty.key"
    empty.write_text("  \n")
    with pytest.raises(SigningKeyError, match="empty.key: empty"):
        load_key(empty)
    with pytest.raises(SigningKeyError, match="missing.key: cannot read"):
        load_key(tmp_path / "missing.key")
    two = tmp_path / "two.key"
    two.write_text("secret line one\nsecret line two\n")
    with pytest.raises(SigningKeyError, match="one line") as exc:
        load_key(two)
    assert "secret" not in str(exc.value)
    binary = tmp_path / "bin.key"
    binary.write_bytes(b"\xff\xfe\x00" * 5)
    with pytest.raises(SigningKeyError, match="bin.key"):
        load_key(binary)
    with pytest.raises(SigningKeyError, match="32 bytes"):
        SigningConfig(b"short")


def test_write_key_file_is_private_and_refuses_to_overwrite(tmp_path):
    path = tmp_path / "new.key"
    key = write_key_file(path)
    assert load_key(path) == key and len(key) == 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and key_file_is_private(path)
    with pytest.raises(SigningKeyError, match="exists"):
        write_key_file(path)
    key2 = write_key_file(path, overwrite=True)
    assert key2 != key and load_key(path) == key2
    path.chmod(0o644)
    assert not key_file_is_private(path)


def test_fingerprint_and_repr_do_not_reveal_the_key():
    cfg = SigningConfig(KEY)
    assert KEY.hex() not in repr(cfg) and KEY.hex()[:8] not in repr(cfg)
    assert key_fingerprint(KEY) in repr(cfg) and key_fingerprint(KEY) != key_fingerprint(OTHER)


# ------------------------------------------------------------------------------- verifier
def test_signed_accepted_unsigned_forged_replayed_rejected():
    tx, rx, c = _pair()
    buf = _arm(tx)
    assert buf[2] & 1 and len(buf) == 12 + buf[1] + 13  # signed frame
    got = _parsed(rx, buf)
    assert len(got) == 1 and is_verified(got[0]) and c.accepted_signed == 1
    assert _parsed(rx, buf) == [] and c.rejected_replay == 1  # the same bytes again
    plain = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    assert _parsed(rx, _arm(plain)) == [] and c.rejected_unsigned == 1
    forger, _, _ = _pair(key_tx=OTHER)
    assert _parsed(rx, _arm(forger)) == [] and c.rejected_bad_signature == 1
    assert _parsed(rx, _arm(tx))[0].command == 400  # the real sender still gets through
    assert c.accepted_signed == 2 and c.rejected == 3


def test_unsigned_heartbeat_accepted_but_not_verified():
    tx, rx, c = _pair()
    plain = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    hb = plain.heartbeat_encode(6, 8, 0, 0, 4).pack(plain)
    got = _parsed(rx, hb)
    assert len(got) == 1 and not is_verified(got[0]) and c.accepted_unsigned == 1
    # a HEARTBEAT with a forged signature is not let in as an "unsigned" one
    forger, _, _ = _pair(key_tx=OTHER)
    assert _parsed(rx, forger.heartbeat_encode(6, 8, 0, 0, 4).pack(forger)) == []
    assert c.rejected_bad_signature == 1
    # strict endpoints accept nothing unsigned
    _, strict, cs = _pair(accept_unsigned=frozenset())
    assert _parsed(strict, hb) == [] and cs.rejected_unsigned == 1


def test_forged_future_timestamp_does_not_lock_out_the_real_sender():
    """pymavlink's own check stores a stream's timestamp before checking the signature, so a
    forged frame far in the future makes every later genuine frame look like a replay. Ours
    checks the signature first."""
    tx, rx, c = _pair()
    assert _parsed(rx, _arm(tx))  # the stream (link 0, 255, 190) exists
    forged = bytearray(_arm(tx))
    forged[-12:-6] = struct.pack("<Q", tx.signing.timestamp + 10**12)[:6]  # far future
    assert _parsed(rx, bytes(forged)) == [] and c.rejected_bad_signature == 1
    assert len(_parsed(rx, _arm(tx))) == 1 and c.accepted_signed == 2

    # the same sequence against pymavlink's own verifier: locked out
    ptx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ptx.signing.secret_key, ptx.signing.sign_outgoing = KEY, True
    ptx.signing.timestamp = signing_timestamp_now()
    prx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    prx.robust_parsing = True
    prx.signing.secret_key, prx.signing.timestamp = KEY, signing_timestamp_now()
    assert _parsed(prx, _arm(ptx))
    pforged = bytearray(_arm(ptx))
    pforged[-12:-6] = struct.pack("<Q", ptx.signing.timestamp + 10**12)[:6]
    assert _parsed(prx, bytes(pforged)) == []
    assert _parsed(prx, _arm(ptx)) == []  # the genuine sender is now rejected


def test_new_stream_older_than_a_minute_rejected():
    tx, rx, c = _pair()
    tx.signing.timestamp -= 6_100_000  # 61 s behind the receiver's clock
    assert _parsed(rx, _arm(tx)) == [] and c.rejected_replay == 1
    tx.signing.timestamp += 200_000  # 59 s behind: a new stream may start there
    assert len(_parsed(rx, _arm(tx))) == 1


def test_shared_state_survives_a_new_parser():
    """Re-creating a parser (after garbage) must not re-open the replay window."""
    tx, rx, c = _pair()
    buf = _arm(tx)
    assert _parsed(rx, buf)
    rx2 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx2.robust_parsing = True
    enable_signing(rx2, SigningConfig(KEY), c, share_from=rx)
    assert _parsed(rx2, buf) == [] and c.rejected_replay == 1


def test_sign_frame_matches_pymavlink():
    """The fast encoders' frames, signed, are byte for byte what pymavlink signs."""
    enc = Mav2Encoder(mavlink.MAVLink_attitude_message, 1, 1)
    values = (1234, 0.1, -0.2, 0.3, 0.01, 0.02, -0.03)
    a = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    b = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stamp = signing_timestamp_now()
    for m in (a, b):
        enable_signing(m, SigningConfig(KEY, link_id=7))
        m.signing.timestamp = stamp
    a.seq = b.seq = 42
    ours = sign_frame(enc.encode(42, *values), enc.crc_extra, a.signing)
    ref = mavlink.MAVLink_attitude_message(*values).pack(b)
    assert ours == ref and a.signing.timestamp == b.signing.timestamp == stamp + 1
    _, rx, c = _pair()
    assert len(_parsed(rx, ours)) == 1 and c.accepted_signed == 1
    with pytest.raises(ValueError):
        sign_frame(b"\xfe\x00", 0, a.signing)
