"""The GCS link's mission protocol server (the vehicle side): the accepted mission goes into
the :class:`~autopilot.mission.items.MissionStore` of the commander's mission executor
(:mod:`autopilot.mission.executor`). The item model and its validation are
:mod:`autopilot.mission.items`. No sockets: messages go out through ``send``.

Protocol (MAVLink mission protocol, ``mission_type`` MISSION only; a FENCE or RALLY download
gets MISSION_COUNT 0 and a clear of them MISSION_ACK ACCEPTED, as from PX4 without a geofence
or rally points stored; FENCE, RALLY and ALL uploads, and other requests of those types, are
answered with MISSION_ACK ``MAV_MISSION_UNSUPPORTED``):

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT for every item in order (also when the client
  sends legacy MISSION_ITEM: MAVSDK times out on legacy MISSION_REQUEST) -> MISSION_ACK
  ACCEPTED after the last one. Both MISSION_ITEM_INT and MISSION_ITEM are accepted. The vehicle
  re-requests an item when it has not arrived ``item_timeout_s`` (0.25 s wall) after the
  request, and cancels the transfer with MISSION_ACK ``MAV_MISSION_OPERATION_CANCELLED`` when
  the upload has made no progress (no new item) through ``retries`` (20) re-requests, i.e. for
  (``retries`` + 1) x ``item_timeout_s`` (5.25 s: PX4's 5 s mission protocol timeout at its
  250 ms retry) -- also when the client keeps repeating an old item meanwhile. Robust on lossy
  links: at 30 % loss each way one exchange fails with probability 0.51, 21 failures in a row
  with 7e-7. A repeated item (the client re-sent it because our request got
  lost) is answered with the current request again, a repeat of the last item after the end
  with the final MISSION_ACK again (ours was lost). A MISSION_COUNT from the same client
  restarts the transfer; one from another client while a transfer runs gets
  ``MAV_MISSION_DENIED``. ``count`` 0 clears the mission (ACCEPTED), ``count`` above
  ``max_items`` (1000) gets ``MAV_MISSION_NO_SPACE``. The limits (items, altitude, horizontal
  distance from home, speeds) are the table :mod:`qball_common.mission_limits`, which the
  ground station's ``mission validate`` checks too.
* Every item is validated when it arrives (:func:`~autopilot.mission.items.validate_item`);
  the first invalid one ends the transfer with the exact MAV_MISSION_RESULT (and a STATUSTEXT
  saying why); a few checks that need the whole mission (a DO_JUMP loop without any
  navigation item) run after the last item (:func:`~autopilot.mission.items.validate_mission`).
  An item whose ``seq`` is ahead of the one requested is dropped and the requested one asked
  for again (out-of-sequence items are recoverable, not errors); an item of another
  ``mission_type`` is refused with ``MAV_MISSION_UNSUPPORTED``. Every error MISSION_ACK the
  vehicle sends to the uploading client ends its upload (both ends are then idle), but the
  refusal of a request of another type (a FENCE MISSION_COUNT), which is another transfer:
  its ACK carries that type and the MISSION upload goes on (so does it after a FENCE or RALLY
  clear). Every
  MISSION_ACK of a transfer carries the transfer's ``mission_type`` (the client matches it to
  its upload by it), also the one refusing an item of another type in the client's MISSION
  upload; an ACK outside a transfer carries the type of the message it answers.
* Atomic replacement: the items of a transfer are kept aside; the stored mission (and so a
  mission being flown) changes only when the whole upload is accepted. Then the executor
  brakes smoothly and flies the new mission from item 0.
* Partial lists (ArduPilot's; MAVProxy's ``wp changealt``, ``wp move``, ``wp update``):
  MISSION_WRITE_PARTIAL_LIST(start, end) is an upload of items start..end (inclusive) of the
  stored mission, requested, re-requested, validated and refused as above, the whole mission
  checked when the last one has arrived, and then the range replaced at once; ``start`` may
  be the mission's length (items appended); an empty or reversed range, or one that starts
  beyond the end, gets MAV_MISSION_ERROR (the message's own rule), one beyond ``max_items``
  NO_SPACE. A mission being flown (or paused) goes on at the item it was at, as after
  MISSION_SET_CURRENT; one not started stays so. MISSION_REQUEST_PARTIAL_LIST(start, end)
  sends items start..end (-1: to the end) as MISSION_ITEM_INT at once (INVALID_SEQUENCE when
  the range is not in the mission).
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT -> MISSION_ITEM_INT,
  legacy MISSION_REQUEST -> MISSION_ITEM (``current`` 1 on the item flown toward now, the
  executor's MISSION_CURRENT ``seq``), for any ``seq`` < count in any order (the client
  drives; its final MISSION_ACK needs no answer, and an ACCEPTED one never cancels an upload
  -- only a MISSION_ACK with an error result from the uploading client does); ``seq`` >=
  count -> MISSION_ACK ``MAV_MISSION_INVALID_SEQUENCE``.
* ArduPilot's home row (item 0 a NAV_WAYPOINT in MAV_FRAME_GLOBAL, ``current`` 1, at ground
  level at home: what MAVProxy's ``wp load`` sends first) is stored but not flown
  (:func:`~autopilot.mission.items.is_home_item`).
* Items are stored as received (:class:`~autopilot.mission.items.StoredItem`, ``encoding``
  "int" or "float32"), so a download with the message kind of the upload returns the same
  bytes but ``current`` (int32 degE7 stay int32, float32 params stay float32, NaN stays NaN).
  Across kinds
  the values are converted (degE7 <-> float32 degrees).
* The geofence: a mission uploaded while the vehicle is armed in MISSION (it would fly it at
  once) is checked against GF_MAX_HOR_DIST / GF_MAX_VER_DIST on arrival and refused
  (INVALID_PARAM5_X / INVALID_PARAM7, the item and the limit in the STATUSTEXT; the mission
  flown is kept); any other upload is stored and checked when MISSION starts
  (:meth:`~autopilot.commander.Commander.mission_fence_violation`).
* MISSION_CLEAR_ALL (MISSION or ALL) -> MISSION_ACK ACCEPTED (DENIED while another
  client's upload is in progress; the client's own upload is given up). MISSION_SET_CURRENT -> the
  executor continues at that item (braking first when flying) and MISSION_CURRENT is sent at
  once; an out-of-range ``seq`` changes nothing and is reported by STATUSTEXT (and the unchanged
  MISSION_CURRENT).
* MISSION_CURRENT (streamed by the link, 1 Hz, and at once whenever the current item changes):
  ``seq``, ``total`` (UINT16_MAX without a mission), ``mission_state`` and ``mission_mode``
  (1 while the commander is in MISSION mode, 2 otherwise). MISSION_ITEM_REACHED for every
  navigation item the executor reports reached.

Sequence numbers: item ``k`` is ``seq`` k (no home item, the PX4 / MAVSDK convention); a
DO_JUMP's ``param1`` is a ``seq``.

Clocks: protocol timeouts use the wall clock handed to :meth:`MissionServer.update` (the
client is a program on the wall clock, as for the GCS link).
"""
from __future__ import annotations

import logging
from typing import Callable

from qball_common.mavwire import mavlink
from qball_common.wording import counted

from ..mission.executor import attach_executor
from ..mission.items import (MAX_ITEMS, MissionStore, StoredItem, is_home_item, result_name,
                             validate_item, validate_mission)

__all__ = ["MissionServer", "MAX_ITEMS", "ITEM_TIMEOUT_S", "MAX_RETRIES"]

log = logging.getLogger(__name__)

ITEM_TIMEOUT_S = 0.25  # wall s: re-request an item that has not arrived
MAX_RETRIES = 20  # re-requests without progress before the upload is cancelled (PX4: 5 s)
_UINT16_MAX = 0xFFFF


class _Upload:
    """One upload in progress: items ``first`` .. ``end`` - 1 (a whole mission: 0 .. count - 1;
    a partial write: its range, ``base`` the mission it changes), the mission it makes
    ``count`` items long."""
    __slots__ = ("partner", "count", "first", "end", "base", "items", "next_seq", "sent_wall",
                 "retries", "progress_wall")

    def __init__(self, partner: tuple[int, int], count: int, wall_s: float, first: int = 0,
                 end: int | None = None, base: tuple = ()):
        self.partner = partner
        self.count = count
        self.first = first
        self.end = count if end is None else end
        self.base = base
        self.items: list[StoredItem] = []
        self.next_seq = first
        self.sent_wall = wall_s
        self.retries = 0  # re-requests since the last progress
        self.progress_wall = wall_s  # wall time of the count or of the newest item

    @property
    def partial(self) -> bool:
        return self.base != () or self.first != 0 or self.end != self.count

    def mission(self) -> list[StoredItem]:
        """The mission once every item of the range has arrived."""
        return list(self.base[:self.first]) + self.items + list(self.base[self.end:])


class MissionServer:
    """The vehicle side of the mission protocol (see the module doc).

    ``mav``: the link's ``MAVLink`` encoder; ``send``: sends one message to the link's
    destinations; ``commander``: its ``mission_executor`` flies the store (one is created and
    attached when it has none); ``origin``: (lat_deg, lon_deg, alt_m AMSL) of the world frame;
    ``wall_clock``: the link's current wall time in s (read when a message is handled);
    ``statustext(severity, text)``: tells the operator why something was refused.
    """

    def __init__(self, mav: mavlink.MAVLink, send: Callable, commander,
                 origin: tuple[float, float, float], *, wall_clock: Callable[[], float],
                 statustext: Callable[[int, str], None] | None = None,
                 max_items: int = MAX_ITEMS, item_timeout_s: float = ITEM_TIMEOUT_S,
                 retries: int = MAX_RETRIES):
        self._mav = mav
        self._send = send
        self.commander = commander
        self.origin = tuple(float(v) for v in origin)
        self._wall = wall_clock
        self._say = statustext or (lambda severity, text: None)
        self.max_items = max_items
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.executor = attach_executor(commander, self.origin)
        self._upload: _Upload | None = None
        self._done: tuple[tuple[int, int], int, int] | None = None  # last upload: (client,
        # count, result), to answer a repeat of its last item with the same MISSION_ACK
        self._last_current: tuple[int, int] | None = None
        self.stats = dict.fromkeys(("uploads_accepted", "uploads_rejected", "uploads_cancelled",
                                    "rerequests", "items_sent", "duplicates",
                                    "out_of_sequence"), 0)
        self.handlers: dict[str, Callable] = {
            "MISSION_COUNT": self._on_count,
            "MISSION_WRITE_PARTIAL_LIST": self._on_write_partial,
            "MISSION_REQUEST_PARTIAL_LIST": self._on_request_partial,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current,
        }

    @property
    def store(self) -> MissionStore:
        return self.executor.store

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # ------------------------------------------------------------------------ helpers
    def _ack(self, partner: tuple[int, int], result: int,
             mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> None:
        self._send(self._mav.mission_ack_encode(partner[0], partner[1], result, mission_type))

    def _refuse(self, partner, result: int, reason: str, mission_type: int,
                ends_upload: bool = True) -> None:
        """An error MISSION_ACK to ``partner`` (and a STATUSTEXT): it ends the partner's upload,
        if one runs (an error resets both ends of a transfer to idle), unless
        ``ends_upload`` is False: the refusal of another transfer (a FENCE or RALLY request
        while the partner uploads a MISSION), whose ACK the client matches to that transfer
        by its type, so that its MISSION upload goes on."""
        up = self._upload
        if ends_upload and up is not None and up.partner == partner:
            self._upload = None
            self.stats["uploads_rejected"] += 1
        log.warning("mission: %s (%s)", reason, result_name(result))
        self._ack(partner, result, mission_type)
        self._say(mavlink.MAV_SEVERITY_WARNING, reason)

    @staticmethod
    def _partner(m) -> tuple[int, int]:
        return m.get_srcSystem(), m.get_srcComponent()

    def _unsupported_type(self, m) -> bool:
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if mt == mavlink.MAV_MISSION_TYPE_MISSION:
            return False
        self._refuse(self._partner(m), mavlink.MAV_MISSION_UNSUPPORTED,
                     f"mission type {mt} not supported (missions only)", mt,
                     ends_upload=False)
        return True

    def _request(self, up: _Upload) -> None:
        up.sent_wall = self._wall()
        self._send(self._mav.mission_request_int_encode(up.partner[0], up.partner[1],
                                                        up.next_seq,
                                                        mavlink.MAV_MISSION_TYPE_MISSION))

    # ------------------------------------------------------------------------- upload
    def _begin_upload(self, m, what: str) -> tuple[int, int] | None:
        """The sender of a MISSION_COUNT or MISSION_WRITE_PARTIAL_LIST, its own upload (if one
        runs) given up to start again; None when refused (another type, or another client's
        upload in progress: MAV_MISSION_DENIED)."""
        if self._unsupported_type(m):
            return None
        partner = self._partner(m)
        up = self._upload
        if up is not None and up.partner != partner:
            self._refuse(partner, mavlink.MAV_MISSION_DENIED,
                         f"mission {what} refused: another upload is in progress",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return None
        self._upload = None  # the same client starting again: restart
        self._done = None
        return partner

    def _on_count(self, m) -> None:
        partner = self._begin_upload(m, "upload")
        if partner is None:
            return
        if m.count > self.max_items:
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, mavlink.MAV_MISSION_NO_SPACE,
                         f"mission of {counted(m.count, 'item')} refused: at most "
                         f"{self.max_items}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        if m.count == 0:
            self.store.clear()
            self.stats["uploads_accepted"] += 1
            self._ack(partner, mavlink.MAV_MISSION_ACCEPTED)
            log.info("mission cleared by an empty upload")
            return
        self._upload = _Upload(partner, int(m.count), self._wall())
        self._request(self._upload)

    def _on_item(self, m) -> None:
        up = self._upload
        partner = self._partner(m)
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if up is None or up.partner != partner or mt != mavlink.MAV_MISSION_TYPE_MISSION:
            done = self._done
            if mt != mavlink.MAV_MISSION_TYPE_MISSION:
                # the ACK of the sender's upload, if it has one, carries that upload's type
                # (MISSION), not the item's: the client matches it to its transfer by it
                own = up is not None and up.partner == partner
                self._refuse(partner, mavlink.MAV_MISSION_UNSUPPORTED,
                             f"mission type {mt} not supported (missions only)",
                             mavlink.MAV_MISSION_TYPE_MISSION if own else mt)
            elif up is None and done is not None and done[0] == partner and \
                    m.seq == done[1] - 1:  # (done[1]: the end of the range written)
                self.stats["duplicates"] += 1
                self._ack(partner, done[2])  # our final ACK was lost: the same answer again
            else:
                log.debug("mission item %d from %s outside an upload: ignored", m.seq, partner)
            return
        if m.seq < up.next_seq:  # a repeat: our request for next_seq was lost
            self.stats["duplicates"] += 1
            self._request(up)
            return
        if m.seq > up.next_seq:
            # ahead of the request (reordered datagrams, or a client that sends unasked):
            # dropped and the expected item asked for again, not an error (the protocol's
            # "out-of-sequence messages are recoverable"); no progress, so a client that only
            # sends such items is cancelled by the upload's timeout
            self.stats["out_of_sequence"] += 1
            log.debug("mission upload: item %d received, %d expected: dropped", m.seq,
                      up.next_seq)
            self._request(up)
            return
        item = StoredItem.from_msg(m)
        result, reason = validate_item(item, m.seq, up.count, self.origin[2],
                                       self.origin[:2])
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, result, f"mission rejected: {reason}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        up.items.append(item)
        up.next_seq += 1
        up.retries = 0
        up.progress_wall = self._wall()
        if up.next_seq < up.end:
            self._request(up)
            return
        self._upload = None
        mission = up.mission()
        result, reason = validate_mission(mission)
        self._done = (partner, up.end, result)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, result, f"mission rejected: {reason}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        why = self._fence_of_flown_upload(mission)
        if why:  # the vehicle would fly it at once: the geofence is checked now
            # the item's x (horizontal) or z is out of range, as for the mission limits
            result = (mavlink.MAV_MISSION_INVALID_PARAM5_X if "HOR_DIST" in why
                      else mavlink.MAV_MISSION_INVALID_PARAM7)
            self._done = (partner, up.end, result)
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, result,
                         f"mission rejected: flying MISSION, {why} (mission kept)",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        if up.partial:
            self._store_partial(up, mission)
        else:
            self.store.replace(mission)  # atomic: the executor sees the whole new mission
        self.stats["uploads_accepted"] += 1
        self._ack(partner, mavlink.MAV_MISSION_ACCEPTED)
        if up.partial:
            log.info("mission items %d-%d replaced (mission of %s)", up.first, up.end - 1,
                     counted(len(mission), "item"))
        else:
            log.info("mission of %s accepted", counted(len(mission), "item"))

    def _store_partial(self, up: _Upload, mission: list[StoredItem]) -> None:
        """Store the mission a partial write made: a mission being flown (or paused) goes on
        at the item it was at, as after MISSION_SET_CURRENT (braking and flying on from
        there, the changed items as they are now); a mission not started yet stays so."""
        ex = self.executor
        started = len(self.store) > 0 and not ex.new_mission_pending
        seq = ex.current_seq
        self.store.replace(mission)
        if started:
            ex.set_current(min(seq, len(mission) - 1))

    def _on_write_partial(self, m) -> None:
        """MISSION_WRITE_PARTIAL_LIST: items ``start_index`` .. ``end_index`` of the stored
        mission are uploaded again (MAVProxy's ``wp changealt``, ``wp move``, ``wp update``
        ...): requested one by one as in an upload, validated, and replaced together when
        the last one has arrived. ``start_index`` may be the mission's length (items
        appended). Refused with MAV_MISSION_ERROR for an empty or reversed range or one that
        starts beyond the mission's end (the message's own rule), NO_SPACE beyond
        ``max_items``."""
        partner = self._begin_upload(m, "write")
        if partner is None:
            return
        base = self.store.items
        start, end = int(m.start_index), int(m.end_index)
        if not 0 <= start <= end or start > len(base):
            self._refuse(partner, mavlink.MAV_MISSION_ERROR,
                         f"mission write of items {start} to {end} refused: the range must "
                         f"start at 0..{len(base)} and not end before it",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        if end >= self.max_items:
            self._refuse(partner, mavlink.MAV_MISSION_NO_SPACE,
                         f"mission write of items {start} to {end} refused: at most "
                         f"{counted(self.max_items, 'item')}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        count = max(len(base), end + 1)
        self._upload = _Upload(partner, count, self._wall(), first=start, end=end + 1,
                               base=base)
        self._request(self._upload)

    def _on_ack(self, m) -> None:
        up = self._upload
        # ACCEPTED is how a client ends a download; only an error result gives an upload up
        # (a late download ACK arriving after the next MISSION_COUNT must not cancel it)
        if up is not None and up.partner == self._partner(m) and \
                m.type != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None  # the client gave up the upload
            self.stats["uploads_cancelled"] += 1
            log.info("mission upload cancelled by the client (%s)", result_name(m.type))
        # otherwise: the end of a download, nothing to do

    def update(self, wall_now_s: float) -> None:
        """Re-request a missing item / cancel a stalled upload; report reached items and a
        change of the current item."""
        up = self._upload
        # no progress for this long: cancel, even if the client keeps repeating an old item
        # (each repeat is answered with the request again, which postpones the re-request)
        stalled = up is not None and \
            wall_now_s - up.progress_wall >= (self.retries + 1) * self.item_timeout_s
        if up is not None and (stalled or wall_now_s - up.sent_wall >= self.item_timeout_s):
            if up.retries >= self.retries or stalled:
                self._upload = None
                self.stats["uploads_cancelled"] += 1
                self._refuse(up.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED,
                             f"mission upload cancelled: item {up.next_seq} not received "
                             f"in {wall_now_s - up.progress_wall:.1f} s "
                             f"({counted(up.retries, 're-request')})",
                             mavlink.MAV_MISSION_TYPE_MISSION)
            else:
                up.retries += 1
                self.stats["rerequests"] += 1
                self._request(up)
        for seq in self.executor.pop_reached():
            self._send(self._mav.mission_item_reached_encode(seq))
        key = (self.executor.current_seq, self.store.version)
        if key != self._last_current:
            if self._last_current is not None:
                self._send(self.mission_current_msg())
            self._last_current = key

    # ------------------------------------------------------------------------ download
    def _on_request_list(self, m) -> None:
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if mt in (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY):
            # as PX4 with no geofence or rally points stored: an empty list, so that a
            # download (MAVSDK's download_geofence / download_rallypoints) ends at once
            p = self._partner(m)
            self._send(self._mav.mission_count_encode(p[0], p[1], 0, mt))
            return
        if self._unsupported_type(m):
            return
        p = self._partner(m)
        self._send(self._mav.mission_count_encode(p[0], p[1], len(self.store),
                                                  mavlink.MAV_MISSION_TYPE_MISSION))

    def _on_request_partial(self, m) -> None:
        """MISSION_REQUEST_PARTIAL_LIST: items ``start_index`` .. ``end_index`` (-1: to the
        end) sent at once as MISSION_ITEM_INT; a range outside the mission gets MISSION_ACK
        INVALID_SEQUENCE."""
        if self._unsupported_type(m):
            return
        p = self._partner(m)
        n = len(self.store)
        start, end = int(m.start_index), int(m.end_index)
        end = n - 1 if end == -1 else end
        if not 0 <= start <= end < n:
            self._refuse(p, mavlink.MAV_MISSION_INVALID_SEQUENCE,
                         f"mission download of items {start} to {int(m.end_index)} refused: the "
                         f"mission has {counted(n, 'item')}", mavlink.MAV_MISSION_TYPE_MISSION)
            return
        for seq in range(start, end + 1):
            self._send_item(p, seq, as_int=True)

    def _on_request(self, m) -> None:
        if self._unsupported_type(m):
            return
        p = self._partner(m)
        items = self.store.items
        if m.seq >= len(items):
            self._refuse(p, mavlink.MAV_MISSION_INVALID_SEQUENCE,
                         f"mission download: item {m.seq} requested, the mission has "
                         f"{counted(len(items), 'item')}", mavlink.MAV_MISSION_TYPE_MISSION)
            return
        self._send_item(p, m.seq, as_int=m.get_type() == "MISSION_REQUEST_INT")

    def _send_item(self, p: tuple[int, int], seq: int, as_int: bool) -> None:
        self.stats["items_sent"] += 1
        # ``current``: whether it is the item flown toward now (not the uploaded flag), but
        # ArduPilot's home row keeps its own (current 1 is how an upload marks it as home)
        item = self.store.items[seq]
        current = (item.current if seq == 0 and is_home_item(item, 0, self.origin[2])
                   else int(seq == self.executor.current_seq))
        self._send(item.encode(self._mav, seq, p[0], p[1], as_int, current=current))

    # ------------------------------------------------------------------- clear / current
    def _on_clear_all(self, m) -> None:
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        p = self._partner(m)
        if mt in (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY):
            # none stored (a download lists none): cleared, as on PX4 (MAVSDK's clear_geofence
            # before an upload); another transfer than a MISSION upload, which goes on
            self._ack(p, mavlink.MAV_MISSION_ACCEPTED, mt)
            return
        if mt not in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self._refuse(p, mavlink.MAV_MISSION_UNSUPPORTED,
                         f"mission type {mt} not supported (missions only)", mt,
                         ends_upload=False)
            return
        up = self._upload
        if up is not None and up.partner != p:  # as PX4: not while another transfer runs
            self._refuse(p, mavlink.MAV_MISSION_DENIED,
                         "mission clear refused: another ground station's upload is in "
                         "progress", mt)
            return
        self._upload = None  # (its own upload, if any: given up)
        self.store.clear()
        self._ack(p, mavlink.MAV_MISSION_ACCEPTED, mt)
        log.info("mission cleared")

    def _on_set_current(self, m) -> None:
        ok, reason = self.set_current(int(m.seq))
        if not ok:
            self._say(mavlink.MAV_SEVERITY_WARNING, reason)

    def set_current(self, seq: int) -> tuple[bool, str]:
        """Continue at item ``seq`` (MISSION_SET_CURRENT, MAV_CMD_DO_SET_MISSION_CURRENT) and
        send MISSION_CURRENT; (False, the reason) when ``seq`` is not in the mission."""
        ok = self.executor.set_current(seq)
        reason = ""
        if not ok:
            reason = (f"set current: item {seq} is not in the mission of "
                      f"{counted(len(self.store), 'item')}")
            log.warning("mission: %s", reason)
        self._send(self.mission_current_msg())
        self._last_current = (self.executor.current_seq, self.store.version)
        return ok, reason

    def mission_current_msg(self):
        """MISSION_CURRENT now (the link streams it at 1 Hz)."""
        ex = self.executor
        n = len(self.store)
        state = ex.mission_state
        in_mission = self._in_mission_mode()  # (a mission's NAV_LAND is landed in MISSION)
        if state == mavlink.MISSION_STATE_ACTIVE and not in_mission:
            state = (mavlink.MISSION_STATE_NOT_STARTED if ex.new_mission_pending
                     else mavlink.MISSION_STATE_PAUSED)
        mode = 1 if in_mission else 2
        return self._mav.mission_current_encode(ex.current_seq if n else 0,
                                                n if n else _UINT16_MAX, state, mode)

    def _fence_of_flown_upload(self, items) -> str:
        """Why ``items`` leave the geofence when the vehicle, armed in MISSION, would fly them
        at once ("" otherwise: a stored mission is checked when it starts)."""
        c = self.commander
        if not (getattr(c, "armed", False) and self._in_mission_mode()
                and hasattr(c, "mission_fence_violation")):
            return ""
        return c.mission_fence_violation(items=items)

    def _in_mission_mode(self) -> bool:
        mode = getattr(self.commander, "mode", None)
        return mode is not None and mode.name == "MISSION"
