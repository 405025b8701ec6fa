"""The client side of the MAVLink mission protocol, on a :class:`gcs_tools.mavclient.Connection`.

Missions (``mission_type`` 0): upload = MISSION_COUNT -> MISSION_REQUEST_INT(seq) ->
MISSION_ITEM_INT(seq) ... -> MISSION_ACK; download = MISSION_REQUEST_LIST -> MISSION_COUNT
-> MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT(seq) ... -> MISSION_ACK; clear =
MISSION_CLEAR_ALL -> MISSION_ACK; set current = DO_SET_MISSION_CURRENT (224), falling back
to MISSION_SET_CURRENT. Timeouts as QGC and MAVSDK use them: 1500 ms for the count and the
final ACK, 250 ms per item, 5 retries of the last message before giving up; on a lossy
link ``patience_s`` (upload, download) gives up only when the transfer has also made no
progress for that long (e.g. 5 s, PX4's mission protocol timeout: at 30 % loss each way
one exchange fails with probability 0.51, so 6 tries per item are not enough for 200
items). Messages that cannot belong to the running transfer (a request beyond the next
item, an ACCEPTED ACK before the vehicle asked for anything, an ACCEPTED ACK during a
download: late copies from an earlier transfer) are ignored. A rejection names the
MAV_MISSION_RESULT. Sequence numbers are ``Mission.items`` indices (home is not
an item, the PX4 convention; see :mod:`gcs_tools.missionfile`).

Every item is checked against the wire types before an upload starts (:func:`check_items`), so
a bad file never fails half-way through. Errors: :class:`MissionRejected` (with the
MAV_MISSION_RESULT), :class:`gcs_tools.mavclient.LinkTimeout`.
"""
from __future__ import annotations

import math
import time
from typing import Callable, Sequence

from gcs_tools.errors import GcsError, InputError
from gcs_tools.mavclient import (CommandRejected, Connection, LinkTimeout, command_long,
                                 result_name)
from gcs_tools.missionfile import MissionItem
from qball_common.wording import counted
from qball_common.mavwire import mavlink

__all__ = [
    "MissionRejected", "mission_result_name", "upload_mission", "download_mission",
    "clear_mission", "set_current", "item_to_message", "item_from_message", "check_item",
    "check_items", "MAX_SEQ", "MISSION_COUNT_TIMEOUT_S", "MISSION_ITEM_TIMEOUT_S",
    "MISSION_RETRIES", "MISSION_PATIENCE_S", "as_sent", "same_on_wire",
]

#: Mission protocol timeouts and retries (QGC / MAVSDK values).
MISSION_COUNT_TIMEOUT_S = 1.5
MISSION_ITEM_TIMEOUT_S = 0.25
MISSION_RETRIES = 5
#: qball-gcs gives up a mission transfer only after this long without progress, too (the
#: vehicle re-requests for 5.25 s): a 200-item transfer survives 30 % loss each way
MISSION_PATIENCE_S = 5.0

MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION
_GLOBAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})


def mission_result_name(result: int) -> str:
    """MAV_MISSION_RESULT number -> 'MAV_MISSION_UNSUPPORTED_FRAME', ..."""
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry else f"MAV_MISSION_RESULT {result}"


class MissionRejected(GcsError):
    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result
        self.result_name = mission_result_name(result)


# ---------------------------------------------------------------------------------- missions
MAX_SEQ = 0xFFFF  # mission sequence numbers and counts are uint16 on the wire
_INT32 = (-2 ** 31, 2 ** 31 - 1)
_FLOAT32_MAX = 3.4028234663852886e38


def check_item(item: MissionItem, seq: int) -> None:
    """InputError naming the item and the field when ``item`` cannot be packed into a
    MISSION_ITEM_INT (a value outside int32 / float32 / uint16 / uint8): checked for every
    item before an upload starts, so that a bad file never fails half-way through."""
    where = f"item {seq}"

    def bad(name: str, value, rule: str):
        return InputError(f"{where}: {name} {value!r} cannot be sent: {rule}")
    for name, value, lo, hi in (("command", item.command, 0, 0xFFFF),
                                ("frame", item.frame, 0, 0xFF)):
        if isinstance(value, bool) or not (value == int(value) and lo <= value <= hi):
            raise bad(name, value, f"must be an integer in {lo}..{hi}")
    for k, v in enumerate((item.param1, item.param2, item.param3, item.param4), start=1):
        if math.isfinite(v) and abs(v) > _FLOAT32_MAX:
            raise bad(f"param{k}", v, "beyond the float32 range")
    scale = 1e7 if item.frame in _GLOBAL_FRAMES else 1.0
    for name, v, rule in (("lat_deg", item.lat_deg, "latitude in [-90, 90] deg"),
                          ("lon_deg", item.lon_deg, "longitude in [-180, 180] deg")):
        if not math.isfinite(v):
            raise bad(name, v, "must be finite")
        x = round(v * scale)
        if not _INT32[0] <= x <= _INT32[1]:
            raise bad(name, v, rule if scale != 1.0 else "x/y must fit an int32")
    if not math.isfinite(item.alt_m) or abs(item.alt_m) > _FLOAT32_MAX:
        raise bad("alt_m", item.alt_m, "must be a finite float32")


def check_items(items: Sequence[MissionItem]) -> None:
    """:func:`check_item` for every item, and at most MAX_SEQ items (uint16 count)."""
    if len(items) > MAX_SEQ:
        raise InputError(f"mission of {counted(len(items), 'item')} cannot be sent: MISSION_COUNT "
                         f"holds at most {MAX_SEQ}")
    for seq, item in enumerate(items):
        check_item(item, seq)


def item_to_message(mav, item: MissionItem, seq: int, target_system: int,
                    target_component: int, *, legacy: bool = False):
    """MISSION_ITEM_INT (or legacy MISSION_ITEM) for ``Mission.items[seq]``. Global frames
    carry lat/lon as degE7 integers; other frames param5/6 as plain integers. The values must
    fit the wire types (:func:`check_item`)."""
    if item.frame in _GLOBAL_FRAMES:
        x, y = int(round(item.lat_deg * 1e7)), int(round(item.lon_deg * 1e7))
    else:
        x, y = int(round(item.lat_deg)), int(round(item.lon_deg))
    args = (target_system, target_component, seq, int(item.frame), int(item.command), 0,
            1 if item.autocontinue else 0, item.param1, item.param2, item.param3, item.param4)
    if legacy:
        return mav.mission_item_encode(*args, float(item.lat_deg), float(item.lon_deg),
                                       float(item.alt_m), MISSION_TYPE)
    return mav.mission_item_int_encode(*args, x, y, float(item.alt_m), MISSION_TYPE)


def item_from_message(m) -> MissionItem:
    """MissionItem from MISSION_ITEM_INT / MISSION_ITEM."""
    if m.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT and m.frame in _GLOBAL_FRAMES:
        lat, lon = m.x / 1e7, m.y / 1e7
    else:
        lat, lon = float(m.x), float(m.y)
    return MissionItem(int(m.command), int(m.frame), float(m.param1), float(m.param2),
                       float(m.param3), float(m.param4), lat, lon, float(m.z),
                       bool(m.autocontinue))


def as_sent(item: MissionItem) -> MissionItem:
    """``item`` as a vehicle stores it after an upload: through MISSION_ITEM_INT's wire types
    (params and altitude float32, a global frame's lat/lon in degE7), so that a downloaded
    mission can be compared with the one uploaded (:func:`same_on_wire`)."""
    check_item(item, 0)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    m = mav.decode(bytearray(item_to_message(mav, item, 0, 1, 1).pack(mav)))
    return item_from_message(m)


def same_on_wire(a: Sequence[MissionItem], b: Sequence[MissionItem]) -> bool:
    """Whether two missions are the same mission on the wire (:func:`as_sent`): e.g. a
    download and the upload it came from. ``==`` compares the float64 values exactly, and a
    position off home never survives the float32 / degE7 round trip bit for bit."""
    return len(a) == len(b) and all(as_sent(x) == as_sent(y) for x, y in zip(a, b))


_ID = mavlink
_MISSION_REQUESTS = (_ID.MAVLINK_MSG_ID_MISSION_REQUEST_INT, _ID.MAVLINK_MSG_ID_MISSION_REQUEST)


def _mission_msg(conn: Connection, ids: tuple[int, ...]) -> Callable[[object], bool]:
    def pred(m) -> bool:
        return (m.get_msgId() in ids and conn.for_us(m)
                and getattr(m, "mission_type", MISSION_TYPE) == MISSION_TYPE)
    return pred


Progress = Callable[[int, int], None]


def upload_mission(conn: Connection, items: Sequence[MissionItem], *,
                   progress: Progress | None = None,
                   count_timeout_s: float = MISSION_COUNT_TIMEOUT_S,
                   item_timeout_s: float = MISSION_ITEM_TIMEOUT_S,
                   retries: int = MISSION_RETRIES,
                   patience_s: float | None = None) -> int:
    """Upload ``items`` (sequence numbers = indices). Returns the number of re-sends needed.
    MissionRejected with the MAV_MISSION_RESULT name; LinkTimeout after ``retries`` re-sends
    of the last message without an answer (and, with ``patience_s``, no progress -- no new
    item requested, no final ACK -- for ``patience_s`` wall seconds)."""
    check_items(items)  # before anything is sent: no struct.error half-way through
    n = len(items)
    st0 = conn.state.statustext_count
    resends = 0
    sent: set[int] = set()
    highest = -1  # the highest item the vehicle has requested in this transfer
    progress_wall = time.monotonic()
    last = None  # the message to re-send on a timeout
    last_what = "MISSION_COUNT"
    count_msg = conn.mav.mission_count_encode(conn.target_system, conn.target_component, n,
                                              MISSION_TYPE)
    conn.send(count_msg)
    last = count_msg
    timeout = count_timeout_s
    tries = 0
    pred = _mission_msg(conn, _MISSION_REQUESTS + (_ID.MAVLINK_MSG_ID_MISSION_ACK,))
    while True:
        m = conn.wait(pred, timeout)
        if m is None:
            tries += 1
            if tries > retries and (patience_s is None
                                    or time.monotonic() - progress_wall >= patience_s):
                waiting = ("final MISSION_ACK" if len(sent) == n and n
                           else "MISSION_ACK" if n == 0 else
                           f"MISSION_REQUEST_INT {min(set(range(n)) - sent, default=0)}")
                raise LinkTimeout(f"mission upload to system {conn.target_system}: no "
                                  f"{waiting} after {tries} tries ({last_what} re-sent "
                                  f"every {timeout * 1000:g} ms){conn.signing_hint()}")
            conn.send(last)
            resends += 1
            continue
        if m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_ACK:
            if m.type != _ID.MAV_MISSION_ACCEPTED:
                raise MissionRejected(
                    f"the vehicle rejected the mission: {mission_result_name(m.type)}"
                    + _reason(conn, st0), m.type)
            if n and highest < 0:
                continue  # before any request: the late ACK of an earlier upload
            if len(sent) < n:
                raise MissionRejected(f"the vehicle acknowledged the mission after only "
                                      f"{len(sent)} of {counted(n, 'item')}", _ID.MAV_MISSION_ERROR)
            return resends
        seq = m.seq
        if seq > highest + 1:
            continue  # the vehicle requests in order: a late request of an earlier transfer
        if not 0 <= seq < n:
            raise MissionRejected(f"the vehicle requested item {seq} of a {n}-item mission",
                                  _ID.MAV_MISSION_INVALID_SEQUENCE)
        legacy = m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_REQUEST
        last = item_to_message(conn.mav, items[seq], seq, conn.target_system,
                               conn.target_component, legacy=legacy)
        last_what = f"item {seq}"
        conn.send(last)
        if seq in sent:
            resends += 1
        sent.add(seq)
        tries = 0
        if seq > highest:
            highest = seq
            progress_wall = time.monotonic()
        timeout = count_timeout_s if seq == n - 1 else item_timeout_s
        if progress is not None:
            progress(len(sent), n)


def _reason(conn: Connection, since_count: int) -> str:
    """' (text)' of the vehicle's latest STATUSTEXT received after the ``since_count``-th one
    (waiting a moment for it: autopilots explain a refusal right after the answer)."""
    conn.drain(0.05)
    texts = conn.statustexts_since(since_count)
    return f" ({texts[-1]})" if texts else ""


def download_mission(conn: Connection, *, progress: Progress | None = None,
                     count_timeout_s: float = MISSION_COUNT_TIMEOUT_S,
                     item_timeout_s: float = MISSION_ITEM_TIMEOUT_S,
                     retries: int = MISSION_RETRIES,
                     patience_s: float | None = None) -> list[MissionItem]:
    """Download the mission (items in sequence order). LinkTimeout after ``retries`` re-sends
    of a request without an answer (and, with ``patience_s``, that many wall seconds without
    it); a MISSION_ACK ACCEPTED meanwhile is a late copy from an upload and is ignored."""
    ts, tc = conn.target_system, conn.target_component
    ack_or = (_ID.MAVLINK_MSG_ID_MISSION_ACK,)

    def refusal(base):
        def pred(m) -> bool:
            return base(m) and not (m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_ACK
                                    and m.type == _ID.MAV_MISSION_ACCEPTED)
        return pred
    req = conn.mav.mission_request_list_encode(ts, tc, MISSION_TYPE)
    m = _ask(conn, req,
             refusal(_mission_msg(conn, (_ID.MAVLINK_MSG_ID_MISSION_COUNT,) + ack_or)),
             count_timeout_s, retries, "MISSION_COUNT", patience_s)
    if m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_ACK:
        raise MissionRejected(f"the vehicle refused the download: "
                              f"{mission_result_name(m.type)}", m.type)
    n = m.count
    items: list[MissionItem] = []
    item_ids = (_ID.MAVLINK_MSG_ID_MISSION_ITEM_INT, _ID.MAVLINK_MSG_ID_MISSION_ITEM)
    for seq in range(n):
        base = refusal(_mission_msg(conn, item_ids + ack_or))

        def pred(m, seq=seq, base=base) -> bool:
            return base(m) and (m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_ACK
                                or m.seq == seq)
        m = _ask(conn, conn.mav.mission_request_int_encode(ts, tc, seq, MISSION_TYPE), pred,
                 item_timeout_s, retries, f"item {seq}", patience_s)
        if m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_ACK:
            raise MissionRejected(f"the vehicle aborted the download at item {seq}: "
                                  f"{mission_result_name(m.type)}", m.type)
        items.append(item_from_message(m))
        if progress is not None:
            progress(seq + 1, n)
    conn.send(conn.mav.mission_ack_encode(ts, tc, _ID.MAV_MISSION_ACCEPTED, MISSION_TYPE))
    return items


def _ask(conn: Connection, msg, pred, timeout_s: float, retries: int, what: str,
         patience_s: float | None = None):
    """Send ``msg`` until an answer with ``pred`` comes: ``retries`` + 1 tries, and with
    ``patience_s`` for at least that many wall seconds."""
    t0 = time.monotonic()
    tries = 0
    while tries <= retries or (patience_s is not None
                               and time.monotonic() - t0 < patience_s):
        tries += 1
        conn.send(msg)
        m = conn.wait(pred, timeout_s)
        if m is not None:
            return m
    raise LinkTimeout(f"no {what} from system {conn.target_system} after {tries} tries "
                      f"of {timeout_s * 1000:g} ms{conn.signing_hint()}")


def clear_mission(conn: Connection, *, timeout_s: float = MISSION_COUNT_TIMEOUT_S,
                  retries: int = MISSION_RETRIES) -> None:
    msg = conn.mav.mission_clear_all_encode(conn.target_system, conn.target_component,
                                            MISSION_TYPE)
    m = _ask(conn, msg, _mission_msg(conn, (_ID.MAVLINK_MSG_ID_MISSION_ACK,)), timeout_s,
             retries, "MISSION_ACK")
    if m.type != _ID.MAV_MISSION_ACCEPTED:
        raise MissionRejected(f"the vehicle refused to clear its mission: "
                              f"{mission_result_name(m.type)}", m.type)


def set_current(conn: Connection, seq: int, *, timeout_s: float = MISSION_COUNT_TIMEOUT_S,
                retries: int = MISSION_RETRIES) -> str:
    """Make ``seq`` the current item: DO_SET_MISSION_CURRENT (224), or the legacy
    MISSION_SET_CURRENT message when the command is unsupported; confirmed by
    MISSION_CURRENT. Returns the vehicle's answer ('COMMAND_ACK ACCEPTED', ...)."""
    if not 0 <= seq <= MAX_SEQ:
        raise InputError(f"mission item {seq} is not a sequence number (0..{MAX_SEQ})")
    st0 = conn.state.statustext_count
    result = command_long(conn, _ID.MAV_CMD_DO_SET_MISSION_CURRENT, (seq,))
    if result == _ID.MAV_RESULT_ACCEPTED:
        return f"COMMAND_ACK {result_name(result)}"
    if result != _ID.MAV_RESULT_UNSUPPORTED:
        raise CommandRejected(f"the vehicle refused to make item {seq} current: "
                              f"{result_name(result)}" + _reason(conn, st0), result)
    msg = conn.mav.mission_set_current_encode(conn.target_system, conn.target_component, seq)
    _ask(conn, msg, lambda m: (m.get_msgId() == _ID.MAVLINK_MSG_ID_MISSION_CURRENT
                               and conn.from_target(m) and m.seq == seq),
         timeout_s, retries, f"MISSION_CURRENT {seq}")
    return f"MISSION_CURRENT {seq} (DO_SET_MISSION_CURRENT unsupported)"
