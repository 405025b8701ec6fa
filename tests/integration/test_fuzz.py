"""Fuzzing every UDP endpoint of the stack during the paper flight (issue "Reliability and
security": at least 100 000 random and mutated datagrams into each endpoint during a flight,
zero crashes, zero hangs, flight error unchanged within 10 %; every endpoint counts and drops
malformed, truncated, wrong-CRC, wrong-target and oversized datagrams and keeps flying).

Given ``qball-sitl`` and ``qball-autopilot --experiment paper`` (strong wind, rbf, seed 0,
``--stop-at 35``) on free loopback ports, in lockstep at ``--speed 2``, the autopilot's HIL
link running through an in-path tap (:class:`qball_faults.fuzz.senders.HilTap`: the
autopilot's ``--sitl`` points at it; it forwards every datagram unchanged),
When :func:`qball_faults.fuzz.campaign.run_campaign` sends seeded hostile datagrams
(:mod:`qball_faults.fuzz`: random and oversized bytes, CRC-valid frames of random message
types with random fields, mutated real frames: bit flips, truncation, extension, wrong CRC,
wrong target, wrong start byte, lying length, unknown flags, garbage signatures,
concatenations), spread over sim time 0.5..30 s of the flight, 101 000 into each of the four
endpoints and 20 000 more in each of two extra streams (marked +):

* ``sitl-hil``: the SITL's HIL port from addresses that are not its autopilot's,
* ``sitl-hil-peer`` (+): the SITL's HIL port from its autopilot's address (through the tap),
* ``sitl-sim``: the SITL's sim-control port,
* ``autopilot-gcs``: the autopilot's GCS link,
* ``autopilot-hil``: the autopilot's HIL client from its SITL's address (through the tap),
* ``autopilot-hil-foreign`` (+): the autopilot's HIL client port from other addresses,
  CRC-valid sensor frames included (the client must receive nothing but its SITL's datagrams),

Then both processes live through the flight and exit with 0 (the SITL at ``--stop-at``, the
autopilot on SIGTERM after it), neither log holds a traceback or an ERROR line, the SITL
stepped all 8750 HIL steps, no frame waited 5 s for its answer and every "HIL link lost" (a
wall-clock warning: 0.25 s without a packet at --speed 2, which a loaded machine can cause)
was followed by "restored" (no hang), at least 100 000 datagrams of each stream reached its
socket (kernel drops subtracted; the sender keeps within each receiver's free kernel queue),
every endpoint's
counters (the exit log lines of both processes) account for what it dropped, and the flight is
the flight flown in-process by ``qball_flights.inprocess.fly_paper`` (the acceptance: every mean
tracking error within 10 %; in fact, lockstep being deterministic and every fuzz datagram
dropped, the same flight to 1e-5 m, as test_stack's clean comparison).

Obeyed frames are kept out (:func:`qball_faults.fuzz.corpora.endpoint_profile`): a CRC-valid disarm
addressed to the autopilot, a SIM_WIND_SPD set, a sensor frame sent by the SITL's own address
or a HEARTBEAT that takes over the SITL's silent HIL link would legitimately be obeyed; such
frames are re-addressed or broken. With MAVLink 2 signing (the ``signed`` case,
``--signing-key`` on both processes, the fuzzer without the key) the GCS and sim-control
streams keep their CRC-valid commands: unsigned commands must be rejected and counted; that
case fuzzes only those two endpoints (the HIL link is not signed: its streams would be the
unsigned case's again).

Why ``--speed 2``: the flight lasts 17.5 s of wall time paced (longer when the machine is
busy: the fuzz follows the sim clock, read from the HIL frames the tap forwards), ~5 600
datagrams/s per stream, which the processes absorb on 2 cores without kernel drops (measured
with ``benchmarks/faults_fuzz.py``); lockstep makes the flight independent of the pace.
Every wait is bounded in wall time; both processes are killed in the campaign's ``finally``.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from qball_faults.fuzz.campaign import (STREAMS, CampaignOptions, format_result,  # noqa: E402
                                        run_campaign)
from qball_faults.fuzz.generator import KINDS  # noqa: E402

COUNT = 101_000  # per endpoint: 1 % above the acceptance's 100 000 for kernel drops
AT_LEAST = 100_000
EXTRA = {"sitl-hil-peer": 20_000, "autopilot-hil-foreign": 20_000}  # the (+) streams
SPEED = 2.0
SEED = 0
STEPS = 35 * 250
SYSID, COMPID = 1, 1
#: the sim-control endpoint's message types whose target it checks (and counts when wrong)
SIM_TARGETED = frozenset({"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
                          "COMMAND_LONG", "COMMAND_INT", "FILE_TRANSFER_PROTOCOL"})


@pytest.fixture(scope="module")
def set_cache():
    """Generated sets shared by both cases (signing changes only the GCS and sim streams)."""
    cache: dict = {}
    yield cache
    cache.clear()


def _one_frame_messages(fs, kinds=("valid", "wrong_target")) -> list:
    """The messages of the datagrams of ``kinds`` that are one whole CRC-valid frame each (those
    the generator broke to keep an obeyed frame out fail to decode and are left out)."""
    dec = mavlink.MAVLink(None)
    want = {KINDS.index(k) for k in kinds}
    out = []
    for d, k in zip(fs.datagrams, fs.kinds.tolist()):
        if k not in want:
            continue
        try:
            out.append(dec.decode(bytearray(d)))
        except Exception:  # noqa: BLE001 - a broken CRC, as intended
            continue
    return out


def _misaddressed(m, sysid: int, compid: int | None) -> bool:
    ts = getattr(m, "target_system", None)
    tc = getattr(m, "target_component", None)
    return (ts is not None and ts not in (0, sysid)) or \
        (compid is not None and tc is not None and tc not in (0, compid))


@pytest.mark.slow
@pytest.mark.parametrize("signed,streams", [(False, STREAMS),
                                            (True, ("sitl-sim", "autopilot-gcs"))],
                         ids=["unsigned", "signed"])
def test_fuzz_every_endpoint_during_the_paper_flight(tmp_path, set_cache, signed, streams):
    res = run_campaign(CampaignOptions(workdir=tmp_path, count=COUNT, counts=EXTRA, seed=SEED,
                                       speed=SPEED, signed=signed, streams=streams),
                       progress=lambda text: print(f".. {text}", flush=True), cache=set_cache)
    report = format_result(res)
    print(report)
    logs = {who: Path(path).read_text(encoding="utf-8", errors="replace")
            for who, path in res.logs.items()}

    def tail(who: str) -> str:
        return logs.get(who, "")[-3000:]

    # --- no crash, no hang ---------------------------------------------------------------------
    assert not res.aborted, f"{res.aborted}\n--- autopilot:\n{tail('autopilot')}"
    assert not res.timed_out, f"{res.timed_out}\n{report}\n{tail('autopilot')}\n{tail('sitl')}"
    assert res.tracebacks == {"sitl": 0, "autopilot": 0}, \
        f"tracebacks {res.tracebacks}\n--- autopilot:\n{tail('autopilot')}\n--- sitl:\n" \
        f"{tail('sitl')}"
    assert res.error_lines == {"sitl": [], "autopilot": []}, res.error_lines
    assert res.sitl_exit == 0, tail("sitl")
    assert res.autopilot_alive_after_flight, tail("autopilot")
    assert res.autopilot_exit == 0, tail("autopilot")
    assert res.flight_finished
    assert res.sitl_steps == res.autopilot_steps == res.truth_rows == STEPS
    assert res.hil_latency_max_s < 5.0, f"a frame waited {res.hil_latency_max_s} s: a hang"
    assert res.hil_link_restored >= res.hil_link_lost, "the HIL link was lost for good"

    # --- at least 100 000 datagrams of each stream reached their socket -------------------------
    assert set(res.sent) == set(streams)
    for stream in streams:
        n = EXTRA.get(stream, COUNT)
        assert res.sent[stream] == n and res.send_errors[stream] == 0, stream
        if stream == "autopilot-hil-foreign":  # that one must not reach the client at all
            continue
        assert res.received[stream] >= (AT_LEAST if n == COUNT else 0.99 * n), \
            (stream, res.kernel.get(stream))
    sets = res.fuzz_sets
    drops = {s: res.kernel.get(s, {}).get("drops", 0) for s in streams}
    for s in streams:  # what the acceptance names: oversized, truncated, wrong CRC / target
        summary, n = res.sets[s], EXTRA.get(s, COUNT)
        assert summary["oversized"] > 0.1 * n and summary["jumbo"] > 0.0002 * n, (s, summary)
        for kind in ("truncate", "bad_crc", "wrong_target", "random", "valid", "concat"):
            assert summary[kind] > 0.03 * n, (s, kind, summary)

    # --- every endpoint counted what it dropped ----------------------------------------------
    hil, sim = res.sitl_counters["hil"], res.sitl_counters["sim"]
    gcs, hilc = res.autopilot_counters["gcs"], res.autopilot_counters["hil"]
    if "sitl-hil" in streams:
        # SITL HIL port: garbage starts are malformed, wrong CRCs are bad_crc, valid frames from
        # a stranger are foreign; all its datagrams were seen
        d_hil = drops["sitl-hil"]  # both HIL streams share the SITL's socket and its drops
        fh, fp = sets["sitl-hil"], sets["sitl-hil-peer"]
        assert hil["datagrams"] >= res.received["sitl-hil"] + res.received["sitl-hil-peer"] + \
            STEPS
        assert hil["malformed"] >= fh.n_bad_start + fp.n_bad_start - d_hil
        assert hil["bad_crc"] >= fh.count("bad_crc") + fp.count("bad_crc") - d_hil
        assert hil["foreign"] >= len(_one_frame_messages(fh)) - d_hil
    # sim-control: the same, and wrong-target requests counted (unsigned) or every unsigned
    # message but HEARTBEAT rejected as unauthenticated (signed)
    fs = sets["sitl-sim"]
    one = _one_frame_messages(fs)
    assert sim["datagrams"] >= res.received["sitl-sim"]
    assert sim["malformed"] >= fs.n_bad_start - drops["sitl-sim"]
    assert sim["bad_crc"] >= fs.count("bad_crc") - drops["sitl-sim"]
    if signed:
        unsigned = sum(1 for m in one if m.get_type() != "HEARTBEAT")
        assert sim["unauthenticated"] >= unsigned - drops["sitl-sim"], (sim, unsigned)
        assert res.sitl_signing["accepted_signed"] == 0, res.sitl_signing
        assert res.sitl_signing["rejected_bad_signature"] > 0, res.sitl_signing
    else:
        wrong = sum(1 for m in one
                    if m.get_type() in SIM_TARGETED and _misaddressed(m, SYSID, None))
        assert wrong > 1000
        assert sim["wrong_target"] >= wrong - drops["sitl-sim"], (sim, wrong)
    # GCS link: every garbage start and wrong CRC is a bad datagram; wrong targets ignored
    # (unsigned) or unsigned messages unauthenticated (signed); SYS_STATUS reports rx_bad
    fg = sets["autopilot-gcs"]
    one = _one_frame_messages(fg)
    assert gcs["rx_datagrams"] >= res.received["autopilot-gcs"]
    assert gcs["rx_bad"] >= fg.n_bad_start + fg.count("bad_crc") - drops["autopilot-gcs"]
    assert res.sys_status_errors_comm_max == min(0xFFFF, gcs["rx_bad"])
    if signed:
        unsigned = sum(1 for m in one if m.get_type() != "HEARTBEAT")
        assert gcs["rx_unauthenticated"] >= unsigned - drops["autopilot-gcs"], (gcs, unsigned)
        assert res.autopilot_signing["accepted_signed"] == 0, res.autopilot_signing
        assert res.autopilot_signing["rejected_bad_signature"] > 0, res.autopilot_signing
    else:
        wrong = sum(1 for m in one if _misaddressed(m, SYSID, COMPID))
        assert wrong > 1000
        assert gcs["rx_ignored"] >= wrong - drops["autopilot-gcs"], (gcs, wrong)
    # HIL client: no fuzz datagram (through the tap or from strangers, CRC-valid sensor frames
    # among them) was taken for a sensor frame: it saw the SITL's frames and their re-sends
    # only. Its parser keeps an incomplete frame across datagrams, so a garbage start may be
    # swallowed by the previous datagram's tail: bad + other is bounded, not each exactly.
    assert STEPS <= hilc["frames"] <= STEPS + hil["resends"] + 1, (hilc, hil["resends"])
    if "autopilot-hil" in streams:
        assert hilc["bad"] + hilc["other"] >= sets["autopilot-hil"].n_bad_start - \
            drops["autopilot-hil"]

    # --- the flight: the acceptance (10 %) and, in fact, the same flight ----------------------
    errs = [k for k in res.ref_metrics if k.startswith("mean_abs_err_")]
    assert len(errs) == 6
    for k in errs:
        a, b = res.ref_metrics[k], res.metrics[k]
        assert abs(b - a) <= 0.10 * a, f"{k}: fuzzed {b}, reference {a}"
    assert res.metrics["diverged"] is False
    assert res.max_pos_diff_m < 1e-6, f"the fuzz changed the flight: {res.max_pos_diff_m} m"
    assert res.worst_metric_rel <= 1e-6
    assert not math.isnan(res.max_pos_diff_m)
