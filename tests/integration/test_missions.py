"""The mission protocol over real UDP on 127.0.0.1: upload, download, rejections, lossy links,
clear, set current, and an upload arriving while a mission is flown.

A :class:`GcsLink` runs in the test process with a real Commander, ParamStore and FlightCore;
its mission server and executor are the ones the autopilot application uses. A raw pymavlink
client on its own UDP socket plays the ground station, item by item, so every message of the
protocol is visible to the test. Sim time advances by the control period per step and the
wall clock handed to the link is synthetic (one control period per step), so the vehicle's
re-request timeouts are exact and no test sleeps. For flights the estimate follows the
reference exactly (perfect tracking, the ground at z = 0). Every loop is bounded in steps and
in real wall time. Frames: README "Conventions".
"""
from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.commander import RESULT_ACCEPTED, Commander, Mode
from autopilot.control import layout as cl
from autopilot.core import FlightCore
from autopilot.gcs.link import GcsLink
from autopilot.gcs.missions import ITEM_TIMEOUT_S, MAX_ITEMS, MAX_RETRIES
from autopilot.mission.items import is_home_item
from autopilot.params import ParamStore
from gcs_tools.missionfile import MissionItem, load_mission
from test_gcs_link import Client

DT_S = 0.004
REAL_WALL_LIMIT_S = 20.0  # no single wait in this file may take longer in real time
ORIGIN = (47.397742, 8.545594, 488.0)
MISSIONS = Path(__file__).resolve().parents[2] / "missions"
MISSION_FILES = sorted(p.name for p in MISSIONS.iterdir() if p.suffix in (".plan", ".waypoints"))
M = mavlink
NAN = math.nan
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


class Bench:
    """Vehicle side (commander with its mission executor, params, flight core, GCS link) and
    one client, stepped together; ``track``: the estimate follows the reference."""

    def __init__(self, track: bool = False):
        self.commander = Commander()
        self.core = FlightCore()
        self.params = ParamStore(self.core, self.commander)
        self.E = np.zeros(cl.N_EST)
        self.track = track
        self.t_s = 0.0
        self.wall_s = 100.0
        self.commander.update(self.t_s, DT_S, self.E, True)
        self.client = Client()
        self.others: list[Client] = []
        self.link = GcsLink(self.commander, self.params, self.core, outputs=[self.client.addr],
                            origin=ORIGIN)
        self.executor = self.commander.mission_executor
        self.received: list = []
        self.refs: list[np.ndarray] = []

    def step(self, n: int = 1) -> list:
        new = []
        for _ in range(n):
            self.t_s += DT_S
            R = self.commander.update(self.t_s, DT_S, self.E, True)
            self.refs.append(np.r_[self.t_s, R])
            if self.track:
                self.E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
                self.E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
                if self.E[cl.E_POS + 2] <= 0.0 or not self.commander.armed:  # the ground
                    self.E[cl.E_POS + 2] = max(self.E[cl.E_POS + 2], 0.0)
                    self.E[cl.E_VEL:cl.E_VEL + 3] = 0.0
            self.wall_s += DT_S
            self.link.poll(self.wall_s)
            self.link.update(self.t_s, self.wall_s)
            new += self.client.drain()
        self.received += new
        return new

    def send(self, msg, client: Client | None = None) -> None:
        (client or self.client).send(msg, self.link.local_address)

    def wait_for(self, pred, max_steps: int = 300, client: Client | None = None) -> list:
        got = []
        deadline = time.monotonic() + REAL_WALL_LIMIT_S
        for _ in range(max_steps):
            got += self.step()
            if client is not None:
                got += client.drain()
            if any(pred(m) for m in got):
                return got
            if time.monotonic() > deadline:
                break
        raise AssertionError(f"no matching message in {max_steps} steps; got "
                             f"{sorted({m.get_type() for m in got})}")

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.client.mav.command_long_encode(1, 1, command, 0, *p))
        got = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command)
        return [m for m in got if m.get_type() == "COMMAND_ACK"][-1].result

    def close(self) -> None:
        self.link.close()
        self.client.close()
        for c in self.others:
            c.close()


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


@pytest.fixture
def flying_bench():
    b = Bench(track=True)
    yield b
    b.close()


def of_type(msgs, name: str) -> list:
    return [m for m in msgs if m.get_type() == name]


# ----------------------------------------------------------------------- the client
def item_msg(mav, item: MissionItem, seq: int, legacy: bool = False, target=(1, 1)):
    """What a ground station sends for ``Mission.items[seq]``: MISSION_ITEM_INT with lat/lon
    as degE7 (or legacy MISSION_ITEM with float32 degrees)."""
    args = (*target, seq, int(item.frame), int(item.command), 0, int(item.autocontinue),
            item.param1, item.param2, item.param3, item.param4)
    if legacy:
        return mav.mission_item_encode(*args, item.lat_deg, item.lon_deg, item.alt_m, 0)
    global_frame = item.frame in (0, 3, 5, 6)
    x = int(round(item.lat_deg * 1e7)) if global_frame else int(item.lat_deg)
    y = int(round(item.lon_deg * 1e7)) if global_frame else int(item.lon_deg)
    return mav.mission_item_int_encode(*args, x, y, item.alt_m, 0)


def raw_item(mav, seq: int, command: int, frame: int, params=(0, 0, 0, NAN),
             lat=ORIGIN[0], lon=ORIGIN[1], alt=1.0, legacy: bool = False):
    return item_msg(mav, MissionItem(command, frame, *[float(p) for p in params], lat, lon,
                                     alt), seq, legacy)


class Upload:
    """Result of :func:`upload`."""

    def __init__(self):
        self.ack = None
        self.requests: list[tuple[str, int]] = []  # (message type, seq) in arrival order
        self.texts: list[str] = []


def upload(bench: Bench, items, *, legacy: bool = False, count: int | None = None,
           drop=None, client: Client | None = None, max_steps: int = 6000) -> Upload:
    """Upload ``items`` (MissionItem or a function seq -> message) as a ground station does:
    MISSION_COUNT, then every requested item, until a MISSION_ACK. ``drop(seq, n)`` -> True
    leaves the n-th request (1, 2, ...) of ``seq`` unanswered (a lost reply)."""
    client = client or bench.client
    out = Upload()
    n = len(items) if count is None else count
    bench.send(client.mav.mission_count_encode(1, 1, n, 0), client)
    asked: dict[int, int] = {}
    deadline = time.monotonic() + REAL_WALL_LIMIT_S
    for _ in range(max_steps):
        got = bench.step() + (client.drain() if client is not bench.client else [])
        for m in got:
            kind = m.get_type()
            if kind == "STATUSTEXT":
                out.texts.append(m.text)
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                out.requests.append((kind, m.seq))
                asked[m.seq] = asked.get(m.seq, 0) + 1
                if drop is not None and drop(m.seq, asked[m.seq]):
                    continue
                it = items[m.seq]
                msg = it(client.mav) if callable(it) else item_msg(client.mav, it, m.seq, legacy)
                bench.send(msg, client)
            elif kind == "MISSION_ACK":
                out.ack = m
        if out.ack is not None:
            out.texts += [m.text for m in of_type(bench.step(3), "STATUSTEXT")]
            return out
        if time.monotonic() > deadline:
            break
    raise AssertionError(f"upload: no MISSION_ACK in {max_steps} steps; requests "
                         f"{out.requests[-5:]}")


def download(bench: Bench, legacy: bool = False, client: Client | None = None) -> list:
    """MISSION_REQUEST_LIST, then MISSION_REQUEST_INT (or MISSION_REQUEST) for every item."""
    client = client or bench.client
    bench.send(client.mav.mission_request_list_encode(1, 1, 0), client)
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_COUNT", client=client)
    count = of_type(got, "MISSION_COUNT")[-1].count
    want = "MISSION_ITEM" if legacy else "MISSION_ITEM_INT"
    items = []
    for seq in range(count):
        req = (client.mav.mission_request_encode if legacy else
               client.mav.mission_request_int_encode)(1, 1, seq, 0)
        bench.send(req, client)
        got = bench.wait_for(lambda m: m.get_type() == want and m.seq == seq, client=client)
        items.append([m for m in got if m.get_type() == want and m.seq == seq][-1])
    bench.send(client.mav.mission_ack_encode(1, 1, M.MAV_MISSION_ACCEPTED, 0), client)
    return items


def content(m, current: bool = True) -> tuple:
    """An item message's content as bytes: every field but the target ids (and ``current``
    unless asked for), floats as their float32 bit patterns (NaN included)."""
    def f32(v):
        return struct.pack("<f", v)
    xy = (f32(m.x), f32(m.y)) if m.get_type() == "MISSION_ITEM" else (m.x, m.y)
    return (m.get_type(), m.seq, m.frame, m.command, *((m.current,) if current else ()),
            m.autocontinue,
            *(f32(v) for v in (m.param1, m.param2, m.param3, m.param4)), *xy, f32(m.z),
            m.mission_type)


def sent_messages(items, legacy: bool) -> list:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = []
    for seq, it in enumerate(items):  # pack and parse: the values as they travel
        buf = item_msg(mav, it, seq, legacy).pack(mav)
        out.append(mavlink.MAVLink(None).parse_buffer(buf)[0])
    return out


# ------------------------------------------------------------------- round trips
@pytest.mark.parametrize("legacy", [False, True], ids=["MISSION_ITEM_INT", "MISSION_ITEM"])
@pytest.mark.parametrize("name", MISSION_FILES)
def test_every_shipped_mission_round_trips_item_by_item(bench, name, legacy):
    # Given a shipped mission file, uploaded item by item
    mission = load_mission(MISSIONS / name)
    up = upload(bench, mission.items, legacy=legacy)
    # Then every item was asked for with MISSION_REQUEST_INT (also for legacy items), in order
    assert up.ack.type == M.MAV_MISSION_ACCEPTED, up.texts
    assert up.requests == [("MISSION_REQUEST_INT", k) for k in range(len(mission.items))]
    # and a download with the same message kind returns exactly what was sent, but for
    # ``current``: set on the item flown toward (MISSION_CURRENT, item 0 before the start)
    down = download(bench, legacy=legacy)
    assert [content(m, current=False) for m in down] == \
        [content(m, current=False) for m in sent_messages(mission.items, legacy)]
    assert [m.current for m in down] == [1] + [0] * (len(mission.items) - 1)
    # and the vehicle has it, ready to fly
    assert len(bench.executor.store) == len(mission.items)
    assert bench.executor.mission_state == M.MISSION_STATE_NOT_STARTED
    mc = of_type(bench.wait_for(lambda m: m.get_type() == "MISSION_CURRENT", 400),
                 "MISSION_CURRENT")[-1]
    assert (mc.seq, mc.total) == (0, len(mission.items))


def test_a_legacy_upload_downloads_as_mission_item_int_with_the_nearest_deg_e7(bench):
    mission = load_mission(MISSIONS / "square.plan")
    assert upload(bench, mission.items, legacy=True).ack.type == M.MAV_MISSION_ACCEPTED
    for m, it in zip(download(bench), mission.items):
        if it.is_positional:
            lat32 = struct.unpack("<f", struct.pack("<f", it.lat_deg))[0]
            assert m.x == round(lat32 * 1e7)
        assert m.command == it.command


def test_a_waypoints_file_sent_with_its_home_row_round_trips_and_skips_home(bench):
    # Given a QGC WPL file uploaded the ArduPilot way (MAVProxy 'wp load'): its home row as
    # item 0 (current = 1), the file's sequence numbers as seqs
    mission = load_mission(MISSIONS / "paper_spiral.waypoints")
    home = MissionItem(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, 0.0, 0.0, 0.0, 0.0,
                       mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m)
    rows = [home] + list(mission.items)

    def row(seq):
        def make(mav):
            msg = item_msg(mav, rows[seq], seq)
            msg.current = 1 if seq == 0 else 0
            return msg
        return make
    up = upload(bench, [row(k) for k in range(len(rows))])
    # Then it is accepted (the home row is not checked as a flight altitude) and comes back as
    # sent, home row included
    assert up.ack.type == M.MAV_MISSION_ACCEPTED, up.texts
    down = download(bench)
    assert down[0].current == 1 and down[0].frame == M.MAV_FRAME_GLOBAL
    assert [(m.command, m.x, m.y) for m in down[1:]] == [
        (it.command, int(round(it.lat_deg * 1e7)) if it.is_positional else 0,
         int(round(it.lon_deg * 1e7)) if it.is_positional else 0) for it in mission.items]
    # and when another item is current (the mission goes on there), a download marks that one
    # but keeps the home row's current 1: uploaded again as downloaded (MAVProxy 'wp list',
    # 'wp save', 'wp load'), item 0 is still home, not a waypoint at the ground
    bench.send(bench.client.mav.mission_set_current_encode(1, 1, 3))
    bench.wait_for(lambda m: m.get_type() == "MISSION_CURRENT" and m.seq == 3)
    down = download(bench)
    assert [m.current for m in down] == [1, 0, 0, 1] + [0] * (len(down) - 4)
    def as_sent(m):  # the downloaded item, addressed to the vehicle again
        return lambda mav: mav.mission_item_int_encode(
            1, 1, m.seq, m.frame, m.command, m.current, m.autocontinue, m.param1, m.param2,
            m.param3, m.param4, m.x, m.y, m.z, m.mission_type)
    again = upload(bench, [as_sent(m) for m in down])
    assert again.ack.type == M.MAV_MISSION_ACCEPTED, again.texts
    assert is_home_item(bench.executor.store.items[0], 0, ORIGIN[2])


# ------------------------------------------------------------------- rejections
_BAD = [  # (what, item factory (mav) for seq 1 of 3, expected MAV_MISSION_RESULT)
    ("unsupported command", lambda mav: raw_item(mav, 1, 31000, REL),
     M.MAV_MISSION_UNSUPPORTED),
    ("local frame", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_LOCAL_NED),
     M.MAV_MISSION_UNSUPPORTED_FRAME),
    ("negative hold", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, (-1, 0, 0, NAN)),
     M.MAV_MISSION_INVALID_PARAM1),
    ("negative acceptance radius",
     lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, (0, -0.5, 0, NAN)),
     M.MAV_MISSION_INVALID_PARAM2),
    ("infinite pass radius",
     lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, (0, 0, math.inf, NAN)),
     M.MAV_MISSION_INVALID_PARAM3),
    ("infinite yaw", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL,
                                          (0, 0, 0, -math.inf)), M.MAV_MISSION_INVALID_PARAM4),
    ("NaN latitude", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, lat=NAN,
                                          legacy=True), M.MAV_MISSION_INVALID_PARAM5_X),
    ("latitude 91 deg", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, lat=91.0),
     M.MAV_MISSION_INVALID_PARAM5_X),
    ("infinite longitude", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL,
                                                lon=math.inf, legacy=True),
     M.MAV_MISSION_INVALID_PARAM6_Y),
    ("altitude 100 m", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, alt=100.0),
     M.MAV_MISSION_INVALID_PARAM7),
    ("altitude below home (AMSL)",
     lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT,
                          alt=ORIGIN[2] - 2.0), M.MAV_MISSION_INVALID_PARAM7),
    ("NaN altitude", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, alt=NAN),
     M.MAV_MISSION_INVALID_PARAM7),
    ("NaN loiter time", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_LOITER_TIME, REL,
                                             (NAN, 0, 0, 0)), M.MAV_MISSION_INVALID_PARAM1),
    # a time beyond an hour is a unit slip that would park the vehicle (found by review)
    ("hold 1e30 s", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_WAYPOINT, REL, (1e30, 0, 0, NAN)),
     M.MAV_MISSION_INVALID_PARAM1),
    ("loiter 3601 s", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_LOITER_TIME, REL,
                                           (3601, 0, 0, 0)), M.MAV_MISSION_INVALID_PARAM1),
    ("delay 1e9 s", lambda mav: raw_item(mav, 1, M.MAV_CMD_NAV_DELAY, M.MAV_FRAME_MISSION,
                                         (1e9, -1, -1, -1), 0, 0, 0),
     M.MAV_MISSION_INVALID_PARAM1),
    ("speed type 7", lambda mav: raw_item(mav, 1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION,
                                          (7, 1, -1, 0), 0, 0, 0), M.MAV_MISSION_INVALID_PARAM1),
    ("speed 0 m/s", lambda mav: raw_item(mav, 1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION,
                                         (1, 0, -1, 0), 0, 0, 0), M.MAV_MISSION_INVALID_PARAM2),
    ("DO_JUMP to a missing item",
     lambda mav: raw_item(mav, 1, M.MAV_CMD_DO_JUMP, M.MAV_FRAME_MISSION, (7, 1, 0, 0), 0, 0, 0),
     M.MAV_MISSION_INVALID_PARAM1),
    ("DO_JUMP repeat -3",
     lambda mav: raw_item(mav, 1, M.MAV_CMD_DO_JUMP, M.MAV_FRAME_MISSION, (0, -3, 0, 0), 0, 0, 0),
     M.MAV_MISSION_INVALID_PARAM2),
]


@pytest.mark.parametrize("what, bad, result", _BAD, ids=[b[0] for b in _BAD])
def test_an_invalid_item_is_rejected_with_its_exact_result_and_the_old_mission_stays(
        bench, what, bad, result):
    # Given a stored mission
    old = load_mission(MISSIONS / "hover_test.plan")
    assert upload(bench, old.items).ack.type == M.MAV_MISSION_ACCEPTED
    before = [content(m) for m in download(bench)]
    # When a 3-item upload has a bad item 1
    good = lambda mav, seq: raw_item(mav, seq, M.MAV_CMD_NAV_WAYPOINT, REL)  # noqa: E731
    items = [lambda mav: good(mav, 0), bad, lambda mav: good(mav, 2)]
    up = upload(bench, items)
    # Then the transfer ends at that item with the exact MAV_MISSION_RESULT, said in words
    assert up.ack.type == result, (what, up.ack.type, up.texts)
    assert up.requests == [("MISSION_REQUEST_INT", 0), ("MISSION_REQUEST_INT", 1)]
    assert any("item 1" in t for t in up.texts), up.texts
    # and the stored mission is the old one
    assert [content(m) for m in download(bench)] == before


def test_a_jump_loop_without_navigation_is_rejected_after_the_last_item(bench):
    items = [lambda mav: raw_item(mav, 0, M.MAV_CMD_NAV_WAYPOINT, REL),
             lambda mav: raw_item(mav, 1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION,
                                  (1, 1, -1, 0), 0, 0, 0),
             lambda mav: raw_item(mav, 2, M.MAV_CMD_DO_JUMP, M.MAV_FRAME_MISSION, (1, -1, 0, 0),
                                  0, 0, 0)]
    up = upload(bench, items)
    assert up.ack.type == M.MAV_MISSION_INVALID_PARAM1
    assert len(up.requests) == 3 and len(bench.executor.store) == 0


def test_too_many_items_get_no_space_and_the_limit_itself_is_accepted(bench):
    up = upload(bench, [], count=MAX_ITEMS + 1)
    assert up.ack.type == M.MAV_MISSION_NO_SPACE and not up.requests
    # MAX_ITEMS items are taken (the client gives up after the first request here)
    bench.send(bench.client.mav.mission_count_encode(1, 1, MAX_ITEMS, 0))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT")
    assert of_type(got, "MISSION_REQUEST_INT")[0].seq == 0
    bench.send(bench.client.mav.mission_ack_encode(1, 1, M.MAV_MISSION_OPERATION_CANCELLED, 0))
    bench.step(100)
    assert not bench.link.missions.uploading


def test_an_item_ahead_of_the_request_is_dropped_and_the_request_repeated(bench):
    """Given an upload whose client sends item 2 when item 0 is requested (reordered
    datagrams, or items sent unasked), Then the vehicle drops it and asks for item 0 again
    (out-of-sequence items are recoverable in the mission protocol, not errors), and the
    upload completes with the items in order; a client that only ever sends an item ahead
    makes no progress and is cancelled by the upload's timeout."""
    good = [lambda mav, k=k: raw_item(mav, k, M.MAV_CMD_NAV_WAYPOINT, REL) for k in range(3)]
    pushed = []

    def item(k):
        def make(mav):
            if k == 0 and not pushed:  # the first request of item 0: item 2 comes instead
                pushed.append(2)
                return good[2](mav)
            return good[k](mav)
        return make

    up = upload(bench, [item(k) for k in range(3)])
    assert up.ack.type == M.MAV_MISSION_ACCEPTED, up.texts
    assert up.requests == [("MISSION_REQUEST_INT", k) for k in (0, 0, 1, 2)]
    assert bench.link.missions.stats["out_of_sequence"] == 1
    assert len(bench.executor.store) == 3

    always_ahead = [lambda mav: raw_item(mav, 2, M.MAV_CMD_NAV_WAYPOINT, REL)] * 3
    up = upload(bench, always_ahead)
    assert up.ack.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert {s for _, s in up.requests} == {0}
    assert len(bench.executor.store) == 3  # the mission before is kept
    # a download request beyond the mission is an error
    bench.send(bench.client.mav.mission_request_int_encode(1, 1, 5, 0))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK")
    assert of_type(got, "MISSION_ACK")[0].type == M.MAV_MISSION_INVALID_SEQUENCE


def test_an_item_of_another_mission_type_ends_the_upload(bench):
    """Given an upload of a MISSION, When the client sends an item with mission_type FENCE,
    Then the vehicle answers MISSION_ACK UNSUPPORTED with mission_type MISSION (the upload's:
    the client matches the ACK to its transfer) and the upload is over: no more requests for
    it, and the stored mission is unchanged (an error resets both ends)."""
    mav = bench.client.mav
    bench.send(mav.mission_count_encode(1, 1, 2, 0))
    bench.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT")
    fence_item = mav.mission_item_int_encode(1, 1, 0, REL, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0,
                                             0, NAN, int(ORIGIN[0] * 1e7),
                                             int(ORIGIN[1] * 1e7), 1.0,
                                             M.MAV_MISSION_TYPE_FENCE)
    bench.send(fence_item)
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK")
    ack = of_type(got, "MISSION_ACK")[0]
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED,
                                            M.MAV_MISSION_TYPE_MISSION)
    assert not bench.link.missions.uploading
    later = bench.step(int(3 * ITEM_TIMEOUT_S / DT_S))
    assert not of_type(later, "MISSION_REQUEST_INT") and not of_type(later, "MISSION_ACK")
    assert len(bench.executor.store) == 0


@pytest.mark.parametrize("mission_type", [M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY])
def test_fences_and_rally_points_are_unsupported(bench, mission_type):
    """Uploads are refused; a download gets an empty list at once and a clear is accepted (PX4
    with none stored), so MAVSDK's download_geofence does not time out and its
    clear_geofence succeeds (it raised, found by review)."""
    mav = bench.client.mav
    bench.send(mav.mission_request_list_encode(1, 1, mission_type))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_COUNT")
    count = of_type(got, "MISSION_COUNT")[-1]
    assert (count.count, count.mission_type) == (0, mission_type)
    assert not of_type(got, "MISSION_ACK")
    for msg, result in ((mav.mission_count_encode(1, 1, 3, mission_type),
                         M.MAV_MISSION_UNSUPPORTED),
                        (mav.mission_request_int_encode(1, 1, 0, mission_type),
                         M.MAV_MISSION_UNSUPPORTED),
                        (mav.mission_clear_all_encode(1, 1, mission_type),
                         M.MAV_MISSION_ACCEPTED)):
        bench.send(msg)
        got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK")
        ack = of_type(got, "MISSION_ACK")[-1]
        assert (ack.type, ack.mission_type) == (result, mission_type)
        assert not of_type(got, "MISSION_REQUEST_INT")


def test_a_second_client_is_denied_while_an_upload_runs(bench):
    other = Client(sysid=254)
    bench.others.append(other)
    bench.link.outputs.append(other.addr)
    bench.link.transport.update_dests()
    bench.send(bench.client.mav.mission_count_encode(1, 1, 2, 0))
    bench.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT")
    bench.send(other.mav.mission_count_encode(1, 1, 2, 0), other)
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.target_system == 254,
                         client=other)
    # (the link sends to every peer: both clients see the one answer)
    assert {m.type for m in got if m.get_type() == "MISSION_ACK"} == {M.MAV_MISSION_DENIED}
    assert bench.link.missions.uploading  # the first upload goes on
    # nor may it clear the mission meanwhile (as PX4); the uploading client itself may
    stored = list(bench.link.missions.store.items)
    bench.send(other.mav.mission_clear_all_encode(1, 1, 0), other)
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.target_system == 254,
                         client=other)
    assert [m.type for m in got if m.get_type() == "MISSION_ACK"][-1] == M.MAV_MISSION_DENIED
    assert bench.link.missions.uploading and list(bench.link.missions.store.items) == stored
    bench.send(bench.client.mav.mission_clear_all_encode(1, 1, 0))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.target_system == 255)
    assert [m.type for m in got if m.get_type() == "MISSION_ACK"][-1] == M.MAV_MISSION_ACCEPTED
    assert not bench.link.missions.uploading


# ------------------------------------------------------------------- lossy links
def test_a_lossy_client_completes_thanks_to_re_requests(bench):
    # Given a client that loses its first reply to every third request (items 0, 3, 6, ...)
    mission = load_mission(MISSIONS / "paper_spiral.plan")
    wall0 = bench.wall_s
    up = upload(bench, mission.items, drop=lambda seq, n: seq % 3 == 0 and n == 1)
    # Then the vehicle re-requested each lost item once, after its item timeout, and accepted
    assert up.ack.type == M.MAV_MISSION_ACCEPTED
    lost = [k for k in range(len(mission.items)) if k % 3 == 0]
    assert [s for _, s in up.requests] == sorted(list(range(len(mission.items))) + lost)
    assert bench.link.missions.stats["rerequests"] == len(lost)
    assert bench.wall_s - wall0 >= len(lost) * ITEM_TIMEOUT_S
    assert [content(m, current=False) for m in download(bench)] == [
        content(m, current=False) for m in sent_messages(mission.items, False)]


def test_a_repeated_item_is_answered_with_the_next_request_again(bench):
    # Given a client that answers every request twice (its own timeout fired): the vehicle
    # asks for the next item again instead of failing
    mission = load_mission(MISSIONS / "square.plan")

    def twice(seq):
        def make(mav):
            msg = item_msg(mav, mission.items[seq], seq)
            bench.send(msg)
            return msg
        return make
    up = upload(bench, [twice(k) for k in range(len(mission.items))])
    assert up.ack.type == M.MAV_MISSION_ACCEPTED
    assert bench.link.missions.stats["duplicates"] >= len(mission.items) - 1
    assert [content(m, current=False) for m in download(bench)] == [
        content(m, current=False) for m in sent_messages(mission.items, False)]


def test_a_lost_final_ack_is_sent_again_when_the_last_item_comes_again(bench):
    mission = load_mission(MISSIONS / "hover_test.plan")
    assert upload(bench, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    version = bench.executor.store.version
    # the client did not get the ACK and re-sends its last item
    last = len(mission.items) - 1
    bench.send(item_msg(bench.client.mav, mission.items[last], last))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK")
    assert of_type(got, "MISSION_ACK")[-1].type == M.MAV_MISSION_ACCEPTED
    assert bench.executor.store.version == version  # nothing stored twice


def test_a_silent_client_is_cancelled_after_the_retries_and_nothing_changes(bench):
    old = load_mission(MISSIONS / "square.plan")
    assert upload(bench, old.items).ack.type == M.MAV_MISSION_ACCEPTED
    new = load_mission(MISSIONS / "hover_test.plan")
    up = upload(bench, new.items, drop=lambda seq, n: seq == 1)  # item 1 never answered
    assert up.ack.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert up.requests == [("MISSION_REQUEST_INT", 0)] + [("MISSION_REQUEST_INT", 1)] * (
        1 + MAX_RETRIES)
    assert any("cancelled" in t for t in up.texts)
    assert len(download(bench)) == len(old.items)


# ------------------------------------------------------------------ partial lists
def write_partial(bench: Bench, start: int, end: int, items: dict, max_steps: int = 3000):
    """MISSION_WRITE_PARTIAL_LIST(start, end), then every requested item from ``items`` (seq
    -> MissionItem), until a MISSION_ACK (what MAVProxy's ``wp changealt`` sends)."""
    out = Upload()
    bench.send(bench.client.mav.mission_write_partial_list_encode(1, 1, start, end, 0))
    for _ in range(max_steps):
        for m in bench.step():
            kind = m.get_type()
            if kind == "STATUSTEXT":
                out.texts.append(m.text)
            elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                out.requests.append((kind, m.seq))
                bench.send(item_msg(bench.client.mav, items[m.seq], m.seq))
            elif kind == "MISSION_ACK":
                out.ack = m
        if out.ack is not None:
            return out
    raise AssertionError(f"write_partial: no MISSION_ACK; requests {out.requests[-5:]}")


def test_a_partial_write_replaces_only_its_items(bench):
    # Given the square mission stored
    square = load_mission(MISSIONS / "square.plan")
    assert upload(bench, square.items).ack.type == M.MAV_MISSION_ACCEPTED
    before = download(bench)
    version = bench.executor.store.version
    # When item 2 is written again at another altitude (MAVProxy's "wp changealt 2 1.5")
    old = square.items[2]
    changed = MissionItem(old.command, old.frame, old.param1, old.param2, old.param3,
                          old.param4, old.lat_deg, old.lon_deg, 1.5)
    w = write_partial(bench, 2, 2, {2: changed})
    # Then only item 2 is requested, the write is ACCEPTED, the stored mission is one new
    # version in which item 2 has the new altitude and every other item is byte for byte
    # what it was
    assert w.ack.type == M.MAV_MISSION_ACCEPTED, w.texts
    assert w.requests == [("MISSION_REQUEST_INT", 2)]
    assert bench.executor.store.version == version + 1
    after = download(bench)
    assert len(after) == len(before)
    assert after[2].z == pytest.approx(1.5)
    for k, (a, b) in enumerate(zip(before, after)):
        if k != 2:
            assert content(a, current=False) == content(b, current=False), k
    # When items are appended at the end (start = the mission's length)
    n = len(after)
    extra = {n: square.items[1], n + 1: square.items[2]}
    w = write_partial(bench, n, n + 1, extra)
    assert w.ack.type == M.MAV_MISSION_ACCEPTED, w.texts
    assert [seq for _, seq in w.requests] == [n, n + 1]
    assert len(download(bench)) == n + 2


@pytest.mark.parametrize("start, end, result", [
    (5, 4, M.MAV_MISSION_ERROR),            # reversed
    (99, 99, M.MAV_MISSION_ERROR),          # starts beyond the mission's end
    (-1, 2, M.MAV_MISSION_ERROR),           # negative
    (0, MAX_ITEMS, M.MAV_MISSION_NO_SPACE),  # beyond the limit
])
def test_a_partial_write_of_a_bad_range_is_refused_and_nothing_changes(bench, start, end,
                                                                        result):
    square = load_mission(MISSIONS / "square.plan")
    assert upload(bench, square.items).ack.type == M.MAV_MISSION_ACCEPTED
    version = bench.executor.store.version
    w = write_partial(bench, start, end, {})
    assert w.ack.type == result and w.requests == []
    assert any("mission write" in t for t in w.texts), w.texts
    assert bench.executor.store.version == version


def test_a_partial_write_with_an_invalid_item_is_rejected_and_the_mission_stays(bench):
    square = load_mission(MISSIONS / "square.plan")
    assert upload(bench, square.items).ack.type == M.MAV_MISSION_ACCEPTED
    before = download(bench)
    old = square.items[2]
    too_high = MissionItem(old.command, old.frame, old.param1, old.param2, old.param3,
                           old.param4, old.lat_deg, old.lon_deg, 5000.0)
    w = write_partial(bench, 2, 2, {2: too_high})
    assert w.ack.type == M.MAV_MISSION_INVALID_PARAM7, w.texts
    assert [content(m) for m in download(bench)] == [content(m) for m in before]


def test_a_partial_request_sends_the_items_of_its_range(bench):
    square = load_mission(MISSIONS / "square.plan")
    assert upload(bench, square.items).ack.type == M.MAV_MISSION_ACCEPTED
    full = download(bench)
    n = len(full)
    for start, end, want in ((1, 3, [1, 2, 3]), (2, 2, [2]), (n - 2, -1, [n - 2, n - 1])):
        bench.send(bench.client.mav.mission_request_partial_list_encode(1, 1, start, end, 0))
        got = of_type(bench.step(3), "MISSION_ITEM_INT")
        assert [m.seq for m in got] == want
        assert [content(m) for m in got] == [content(full[k]) for k in want]
    bench.send(bench.client.mav.mission_request_partial_list_encode(1, 1, 2, n, 0))
    got = bench.step(3)
    assert not of_type(got, "MISSION_ITEM_INT")
    assert of_type(got, "MISSION_ACK")[-1].type == M.MAV_MISSION_INVALID_SEQUENCE


# ------------------------------------------------------------------ clear / current
def test_clear_all_empties_the_mission(bench):
    mission = load_mission(MISSIONS / "square.plan")
    assert upload(bench, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    bench.send(bench.client.mav.mission_clear_all_encode(1, 1, 0))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_ACK")
    assert of_type(got, "MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED
    assert download(bench) == []
    mc = of_type(bench.wait_for(lambda m: m.get_type() == "MISSION_CURRENT", 400),
                 "MISSION_CURRENT")[-1]
    assert (mc.total, mc.mission_state) == (0xFFFF, M.MISSION_STATE_NO_MISSION)
    assert bench.command(M.MAV_CMD_MISSION_START) != RESULT_ACCEPTED  # nothing to fly
    # an empty upload clears as well
    assert upload(bench, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    assert upload(bench, []).ack.type == M.MAV_MISSION_ACCEPTED
    assert len(bench.executor.store) == 0


def test_set_current_answers_with_mission_current_at_once(bench):
    mission = load_mission(MISSIONS / "square.plan")
    assert upload(bench, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    bench.send(bench.client.mav.mission_set_current_encode(1, 1, 3))
    got = bench.step(2)
    mc = of_type(got, "MISSION_CURRENT")
    assert mc and mc[-1].seq == 3 and mc[-1].total == len(mission.items)
    # out of range: nothing changes, the operator is told
    bench.send(bench.client.mav.mission_set_current_encode(1, 1, 99))
    got = bench.step(3)
    assert of_type(got, "MISSION_CURRENT")[-1].seq == 3
    assert any("99" in m.text for m in of_type(got, "STATUSTEXT"))
    assert bench.executor.current_seq == 3


def test_the_refusals_count_the_mission_items_in_words(bench):
    """Given an empty mission, then a mission of one item, When a ground station asks for an
    item beyond it (set current, a download request) or stops answering an upload, Then the
    operator's STATUSTEXT counts the items in words: "of 0 items", "has 1 item", "(1
    re-request)", never a bare number or "1 items"."""
    mav = bench.client.mav

    def said_after(msg, steps: int = 3) -> str:
        bench.send(msg)
        return _said(bench.step(steps))

    assert said_after(mav.mission_set_current_encode(1, 1, 99)) == \
        "set current: item 99 is not in the mission of 0 items"
    assert said_after(mav.mission_request_int_encode(1, 1, 0, 0)) == \
        "mission download: item 0 requested, the mission has 0 items"
    one = [MissionItem(M.MAV_CMD_NAV_WAYPOINT, REL, 0.0, 0.0, 0.0, NAN, *ORIGIN[:2], 1.0)]
    assert upload(bench, one).ack.type == M.MAV_MISSION_ACCEPTED
    assert said_after(mav.mission_set_current_encode(1, 1, 99)) == \
        "set current: item 99 is not in the mission of 1 item"
    assert said_after(mav.mission_request_int_encode(1, 1, 3, 0)) == \
        "mission download: item 3 requested, the mission has 1 item"
    bench.link.missions.retries = 1  # one re-request, then the upload is given up
    up = upload(bench, one * 2, drop=lambda seq, n: seq == 1)
    assert up.ack.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert "".join(up.texts).endswith("(1 re-request)"), up.texts


def test_do_set_mission_current_command(bench):
    """MAV_CMD_DO_SET_MISSION_CURRENT (224), the command that replaces MISSION_SET_CURRENT:
    ACCEPTED and MISSION_CURRENT for an item of the mission; FAILED for one that is not (as
    the command's definition asks), with the reason in a STATUSTEXT; -1 keeps the current
    item; a mission reset (param2 = 1), a fraction or NaN is DENIED; nothing changes on a
    refusal."""
    mission = load_mission(MISSIONS / "square.plan")
    assert upload(bench, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    cmd = M.MAV_CMD_DO_SET_MISSION_CURRENT
    assert bench.command(cmd, 2) == RESULT_ACCEPTED
    assert bench.executor.current_seq == 2
    bench.send(bench.client.mav.command_long_encode(1, 1, cmd, 0, 99, 0, 0, 0, 0, 0, 0))
    got = bench.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
    got += bench.step(3)
    assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_FAILED
    assert any("item 99 is not in the mission" in m.text for m in of_type(got, "STATUSTEXT"))
    assert bench.command(cmd, -1) == RESULT_ACCEPTED
    for params in ((1, 1), (1.5,), (math.nan,), (-3,)):
        assert bench.command(cmd, *params) == M.MAV_RESULT_DENIED, params
    assert bench.executor.current_seq == 2


def test_mission_start_first_item_and_last_item(flying_bench):
    """MAV_CMD_MISSION_START: first_item > 0 starts there; 0 / -1 / NaN start from the start
    (or resume); last_item must be 0, -1, NaN or the last item (a mission runs to its end):
    anything else, a fraction or an item beyond the mission is DENIED with the reason, and the
    vehicle stays as it was."""
    b = flying_bench
    mission = load_mission(MISSIONS / "square.plan")
    n = len(mission.items)
    assert upload(b, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    assert b.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == RESULT_ACCEPTED
    cmd = M.MAV_CMD_MISSION_START
    for params, why in (((n, 0), f"first_item {n} is not an item"),
                        ((1.5, 0), "first_item 1.5 is not an item"),
                        ((-3, 0), "first_item -3 is not an item"),
                        ((0, n - 3), f"last_item {n - 3}: a mission runs to its last item"),
                        ((0, n + 4), f"last_item {n + 4} is not an item"),
                        ((0, math.inf), "last_item inf is not an item"),
                        ((math.inf, 0), "first_item inf is not an item")):
        b.send(b.client.mav.command_long_encode(1, 1, cmd, 0, *params, 0, 0, 0, 0, 0))
        got = b.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        got += b.step(3)
        assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_DENIED, params
        said = "".join(m.text for m in of_type(got, "STATUSTEXT"))  # MAVLink 2 chunks
        assert why in said, (params, why, said)
        assert b.commander.mode != Mode.MISSION
    # When it is started at item 3 (the square's corner (2, 2)) to the last item
    n0 = len(b.received)
    assert b.command(cmd, 3, n - 1) == RESULT_ACCEPTED
    assert b.commander.mode == Mode.MISSION
    _fly_until(b, lambda x: x.commander.landing, 90.0)
    # Then the items before 3 were not flown: the first reached is 3, then the rest in order
    reached = [m.seq for m in of_type(b.received[n0:], "MISSION_ITEM_REACHED")]
    assert reached == list(range(3, n - 1))
    last_ref_xy = np.array(b.refs)[-1, 1 + cl.R_POS:3 + cl.R_POS]
    assert np.linalg.norm(last_ref_xy) < 0.01  # landing at the last item's point (home)


def _enu_mission(*points_enu_m) -> list[MissionItem]:
    """NAV_TAKEOFF to 1 m, NAV_WAYPOINTs at the ENU points about the origin, NAV_LAND home."""
    import pymap3d

    def glob(command, e, n, u, params=(0.0, 0.0, 0.0, NAN)):
        lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, *ORIGIN, deg=True)
        return MissionItem(command, REL, *params, float(lat), float(lon), float(u))
    return ([glob(M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 1.0)]
            + [glob(M.MAV_CMD_NAV_WAYPOINT, *p) for p in points_enu_m]
            + [glob(M.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0)])


def _said(got) -> str:
    return "".join(m.text for m in of_type(got, "STATUSTEXT"))


def test_a_mission_outside_the_geofence_is_refused_at_its_start_and_at_the_arm(bench):
    """The geofence (GF_MAX_HOR_DIST, GF_MAX_VER_DIST about home) bounds missions as PX4's
    feasibility check does: MISSION is refused, with the item and the limit, while an item
    of the stored mission is outside; a larger fence lets it fly; and a vehicle waiting in
    MISSION refuses to arm (the arm would start the mission) once the fence excludes it."""
    b = bench
    far = _enu_mission((2.0, 0.0, 1.0), (8.0, 0.0, 1.0))  # item 2: 8 m from home
    assert upload(b, far).ack.type == M.MAV_MISSION_ACCEPTED  # stored: the fence can change
    b.send(b.client.mav.command_long_encode(1, 1, M.MAV_CMD_MISSION_START, 0, *[0.0] * 7))
    got = b.wait_for(lambda m: m.get_type() == "COMMAND_ACK") + b.step(3)
    assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_DENIED
    assert "mission item 2: 8 m > GF_MAX_HOR_DIST 6 m" in _said(got)
    assert b.commander.mode != Mode.MISSION
    # too high: item 1 at 7 m above home
    assert upload(b, _enu_mission((1.0, 0.0, 7.0))).ack.type == M.MAV_MISSION_ACCEPTED
    b.send(b.client.mav.command_long_encode(1, 1, M.MAV_CMD_MISSION_START, 0, *[0.0] * 7))
    got = b.wait_for(lambda m: m.get_type() == "COMMAND_ACK") + b.step(3)
    assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_DENIED
    assert "mission item 1: 7 m up > GF_MAX_VER_DIST 6 m" in _said(got)
    # a fence of 10 m lets the far mission be selected (disarmed on the ground: it waits in
    # MISSION; MISSION_START would arm it, as PX4's)
    assert upload(b, far).ack.type == M.MAV_MISSION_ACCEPTED
    b.params.set("GF_MAX_HOR_DIST", 10.0)
    assert b.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4) \
        == RESULT_ACCEPTED
    assert b.commander.mode == Mode.MISSION
    # and when the fence shrinks again before the arm, the arm is refused with the reason
    b.params.set("GF_MAX_HOR_DIST", 5.0)
    b.send(b.client.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0,
                                            *[0.0] * 6))
    got = b.wait_for(lambda m: m.get_type() == "COMMAND_ACK") + b.step(3)
    # (refused for now: TEMPORARILY_REJECTED, as PX4 answers a refused arm)
    assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "mission item 2: 8 m > GF_MAX_HOR_DIST 5 m" in _said(got)
    assert not b.commander.armed
    # a takeoff above the fence is refused too
    b.params.set("GF_MAX_VER_DIST", 2.0)
    assert b.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == RESULT_ACCEPTED  # (disarmed)
    b.send(b.client.mav.command_long_encode(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, NAN,
                                            NAN, NAN, 3.0))
    got = b.wait_for(lambda m: m.get_type() == "COMMAND_ACK") + b.step(3)
    assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_DENIED
    assert "takeoff 3 m > GF_MAX_VER_DIST 2 m" in _said(got)


def test_a_mission_uploaded_in_flight_outside_the_geofence_is_refused_and_the_old_flown(
        flying_bench):
    # Given the vehicle flying a mission inside the fence
    b = flying_bench
    near = _enu_mission((1.0, 0.0, 1.0), (1.0, 1.0, 1.0))
    assert upload(b, near).ack.type == M.MAV_MISSION_ACCEPTED
    _arm_and_start(b)
    b.step(500)
    version = b.executor.store.version
    # When a mission with an item 8 m away arrives
    up = upload(b, _enu_mission((2.0, 0.0, 1.0), (8.0, 0.0, 1.0)))
    # Then it is refused with the item and the limit, and the flown mission is kept
    assert up.ack.type == M.MAV_MISSION_INVALID_PARAM5_X
    assert "mission item 2: 8 m > GF_MAX_HOR_DIST 6 m" in "".join(up.texts), up.texts
    assert b.executor.store.version == version and b.commander.mode == Mode.MISSION
    # and one too high likewise (INVALID_PARAM7)
    up = upload(b, _enu_mission((1.0, 0.0, 7.5)))
    assert up.ack.type == M.MAV_MISSION_INVALID_PARAM7
    assert b.executor.store.version == version
    # while one inside the fence replaces it in flight, as before
    assert upload(b, _enu_mission((0.5, 0.5, 1.0))).ack.type == M.MAV_MISSION_ACCEPTED
    assert b.executor.store.version == version + 1
    _fly_until(b, lambda x: not x.commander.armed, 60.0)
    assert np.abs(np.array(b.refs)[:, 1 + cl.R_POS:3 + cl.R_POS]).max() < 1.2


# ----------------------------------------------------------------------- flights
def _arm_and_start(b: Bench) -> None:
    assert b.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == RESULT_ACCEPTED
    assert b.command(M.MAV_CMD_MISSION_START) == RESULT_ACCEPTED
    assert b.commander.mode == Mode.MISSION


def _fly_until(b: Bench, pred, max_sim_s: float) -> None:
    deadline = time.monotonic() + REAL_WALL_LIMIT_S * 3
    for _ in range(int(max_sim_s / DT_S)):
        b.step()
        if pred(b):
            return
        if time.monotonic() > deadline:
            break
    raise AssertionError(f"not reached within {max_sim_s} s of sim time (t = {b.t_s:.2f} s, "
                         f"mode {b.commander.mode.name})")


def test_a_flight_reports_reached_items_and_the_current_item(flying_bench):
    b = flying_bench
    mission = load_mission(MISSIONS / "hover_test.plan")
    assert upload(b, mission.items).ack.type == M.MAV_MISSION_ACCEPTED
    t0 = b.t_s
    n0 = len(b.received)
    _arm_and_start(b)
    _fly_until(b, lambda x: not x.commander.armed, 60.0)  # takeoff, 10 s loiter, land, disarm
    got = b.received[n0:]
    assert [m.seq for m in of_type(got, "MISSION_ITEM_REACHED")] == [0, 1, 2]
    mcs = of_type(got, "MISSION_CURRENT")
    flight_s = b.t_s - t0
    assert flight_s * 0.9 <= len(mcs) <= flight_s * 1.1 + 6  # 1 Hz + one per change
    seqs = [m.seq for m in mcs]
    assert seqs == sorted(seqs) and seqs[-1] == 2
    assert M.MISSION_STATE_ACTIVE in [m.mission_state for m in mcs]
    assert mcs[-1].mission_state == M.MISSION_STATE_COMPLETE
    assert b.commander.mode != Mode.MISSION


def test_an_upload_during_a_flight_is_atomic(flying_bench):
    b = flying_bench
    square = load_mission(MISSIONS / "square.plan")
    hover = load_mission(MISSIONS / "hover_test.plan")
    assert upload(b, square.items).ack.type == M.MAV_MISSION_ACCEPTED
    _arm_and_start(b)
    corner = np.array([2.0, 2.0, 1.0])  # item 3
    _fly_until(b, lambda x: x.executor.current_seq == 3 and np.linalg.norm(
        x.commander.R[cl.R_POS:cl.R_POS + 3] - corner) < 1.0, 60.0)
    old_version = b.executor.store.version
    # When a new mission arrives slowly: the client answers each request 1 s late (the vehicle
    # re-requests every 0.25 s meanwhile)
    n0 = len(b.received)
    b.send(b.client.mav.mission_count_encode(1, 1, len(hover.items), 0))
    first_request: dict[int, int] = {}
    answered: set[int] = set()
    ack, ack_at = None, None
    reached_before_ack: list[int] = []
    versions = set()
    for k in range(int(10.0 / DT_S)):
        got = b.step()
        for m in got:
            if m.get_type() == "MISSION_REQUEST_INT":
                first_request.setdefault(m.seq, k)
            elif m.get_type() == "MISSION_ITEM_REACHED":
                reached_before_ack.append(m.seq)
            elif m.get_type() == "MISSION_ACK":
                ack, ack_at = m, len(b.received)
        if ack is not None:
            break
        versions.add(b.executor.store.version)
        assert b.commander.mode == Mode.MISSION
        for seq, k0 in first_request.items():
            if seq not in answered and k - k0 >= int(1.0 / DT_S):
                b.send(item_msg(b.client.mav, hover.items[seq], seq))
                answered.add(seq)
    # Then the old mission kept flying until the new one was accepted: the corner was
    # reached, the stored mission stayed the old one
    assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED
    assert b.link.missions.stats["rerequests"] >= 3 * len(hover.items)
    assert 3 in reached_before_ack
    assert versions == {old_version}
    assert b.executor.store.version == old_version + 1
    # and then the vehicle brakes smoothly and flies the new mission from item 0 (its takeoff
    # is already done in the air, the loiter holds 10 s at its point, LAND is handed over):
    # the land item is reached at the touchdown, before the disarm
    _fly_until(b, lambda x: x.commander.landing, 60.0)
    assert [m.seq for m in of_type(b.received[ack_at:], "MISSION_ITEM_REACHED")] == [0, 1]
    refs = np.array(b.refs)  # the mission's references, to the hand-over
    hover_point = b.E[cl.E_POS:cl.E_POS + 2].copy()
    _fly_until(b, lambda x: not x.commander.armed, 30.0)
    after = b.received[ack_at:]
    assert [m.seq for m in of_type(after, "MISSION_ITEM_REACHED")] == [0, 1, 2]
    V, A = refs[:, 1 + cl.R_VEL:4 + cl.R_VEL], refs[:, 1 + cl.R_ACC:4 + cl.R_ACC]
    assert np.max(np.abs(np.diff(V, axis=0))) < 1.6 * DT_S  # no jump in velocity
    assert np.max(np.abs(np.diff(A, axis=0))) < 0.05  # nor in acceleration
    assert hover_point == pytest.approx([0.0, 0.0], abs=0.01)  # hover point
    assert n0 < ack_at


def test_a_partial_write_in_flight_goes_on_at_the_current_item(flying_bench):
    """Given the square flown, heading for item 3, When item 4 is written again (its corner
    moved), Then the write is ACCEPTED, the vehicle goes on at item 3 (not from item 0, as
    after a whole new mission), and it flies to the moved corner."""
    b = flying_bench
    square = load_mission(MISSIONS / "square.plan")
    assert upload(b, square.items).ack.type == M.MAV_MISSION_ACCEPTED
    _arm_and_start(b)
    _fly_until(b, lambda x: x.executor.current_seq == 3, 60.0)
    n0 = len(b.received)
    old = square.items[4]
    assert old.is_positional
    moved = MissionItem(old.command, old.frame, old.param1, old.param2, old.param3,
                        old.param4, old.lat_deg, old.lon_deg, old.alt_m + 0.5)
    assert write_partial(b, 4, 4, {4: moved}).ack.type == M.MAV_MISSION_ACCEPTED
    b.step(5)
    assert b.executor.current_seq == 3
    _fly_until(b, lambda x: x.executor.current_seq >= 5 or not x.commander.armed, 90.0)
    reached = [m.seq for m in of_type(b.received[n0:], "MISSION_ITEM_REACHED")]
    assert reached[:2] == [3, 4], reached
    z = np.array(b.refs)[:, 1 + cl.R_POS + 2]
    assert z.max() == pytest.approx(old.alt_m + 0.5, abs=0.05)


def test_mission_start_on_the_ground_arms_under_the_px4_identity(bench):
    """PX4's commander answers MISSION_START with "switch to AUTO_MISSION and ARM" (it only
    selected the mode here, and a client following PX4's order sat on the ground: found by
    review); an arm it cannot do is TEMPORARILY_REJECTED with the reason, the mode MISSION."""
    b = bench
    assert upload(b, _enu_mission((1.0, 0.0, 1.0))).ack.type == M.MAV_MISSION_ACCEPTED
    b.E[cl.E_EUL] = 0.6  # tipped over (34 deg of roll): the preflight's tilt check fails
    b.step(3)
    b.send(b.client.mav.command_long_encode(1, 1, M.MAV_CMD_MISSION_START, 0, *[0.0] * 7))
    got = b.wait_for(lambda m: m.get_type() == "COMMAND_ACK") + b.step(3)
    assert of_type(got, "COMMAND_ACK")[-1].result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert not b.commander.armed and "mission start denied" in _said(got), _said(got)
    assert b.commander.mode == Mode.MISSION  # (the mode is taken, as PX4's)
    b.E[cl.E_EUL] = 0.0  # level again
    b.step(3)
    assert b.command(M.MAV_CMD_MISSION_START) == RESULT_ACCEPTED
    assert b.commander.armed and b.commander.mode == Mode.MISSION
