"""The GCS link's parameter protocol (PARAM_REQUEST_LIST / _READ, PARAM_SET, PARAM_VALUE,
PARAM_ERROR) over the :class:`~autopilot.params.ParamStore`. No sockets: replies go out through
the link.

``param_count`` = ``len(params)``, ``param_index`` = table position. Encoding
(:mod:`qball_common.mavparam`), by the link's identity:

* **px4** (the default): as PX4, integer parameters are MAV_PARAM_TYPE_INT32, bytewise
  (AUTOPILOT_VERSION says PARAM_ENCODE_BYTEWISE), the others REAL32. QGC, MAVSDK
  (``get_param_int`` / ``set_param_int``) and MAVProxy all read a PX4 autopilot's integers
  bytewise.
* **generic**: every parameter, integer ones included, is MAV_PARAM_TYPE_REAL32 holding the
  value (PARAM_ENCODE_C_CAST): QGC and MAVSDK read integer types of a non-ArduPilot autopilot
  bytewise but MAVProxy reads them C-cast, so an INT32 would be wrong in one of them, while a
  REAL32 means the same number to all three. The store still types and checks integer
  parameters.

A PARAM_SET is read either way: an integer ``param_type`` whose float is a whole number is
C-cast, one whose float is not (a bytewise integer, e.g. from MAVSDK ``set_param_int``) is read
bytewise. Received floats are taken as the shortest decimal of their float32 (0.85f -> 0.85).
A PARAM_SET whose ``param_type`` does not match the parameter's is not taken: under the px4
identity, as PX4, an integer parameter takes INT32 only and a real one REAL32 only (a client
that sends an integer as REAL32, e.g. MAVSDK ``set_param_float``, fails here as it would on
PX4); under the generic identity a real parameter takes REAL32 only (an INT32 or REAL64 there
would be read as another number) and an integer one any integer type or REAL32. Every PARAM_SET of a known name is answered by PARAM_VALUE (the old value
when refused, then with a STATUSTEXT giving the reason, and PARAM_ERROR before it:
VALUE_OUT_OF_RANGE for a value out of range, TYPE_MISMATCH (7) for a ``param_type`` the
parameter does not take, TYPE_UNSUPPORTED (6) for one no parameter here is stored in, e.g.
REAL64); an unknown
name by PARAM_ERROR (DOES_NOT_EXIST). PARAM_REQUEST_LIST streams ``PARAM_RATE_HZ`` parameters
per wall second (the list is paced in wall time: a person or a client program waits for it);
changes made elsewhere (a parameter file, the application) are announced with PARAM_VALUE.
"""
from __future__ import annotations

import logging
from collections import deque

from qball_common.mavparam import decode_int, encode_int_bytewise, type_error_code
from qball_common.mavwire import f32_decimal

from .wire import SEV_WARNING, mavlink

__all__ = ["ParameterProtocol", "decode_param_value", "PARAM_RATE_HZ", "PARAM_BURST"]

log = logging.getLogger(__name__)

PARAM_RATE_HZ = 1000.0  # parameter list pacing, wall clock
PARAM_BURST = 20

def decode_param_value(value: float, param_type: int) -> float:
    """PARAM_SET value -> number: an integer type C-cast or bytewise
    (:func:`qball_common.mavparam.decode_int`); floats are taken as the shortest decimal of
    their float32."""
    as_int = decode_int(value, param_type)
    if as_int is not None:
        return as_int
    return f32_decimal(value)


def _type_name(param_type: int) -> str:
    """MAV_PARAM_TYPE_INT8 -> "INT8"; a number that is no MAV_PARAM_TYPE as the number."""
    entry = mavlink.enums["MAV_PARAM_TYPE"].get(param_type)
    if entry is None or not entry.name.startswith("MAV_PARAM_TYPE_"):
        return str(param_type)
    return entry.name.removeprefix("MAV_PARAM_TYPE_")


class ParameterProtocol:
    """The parameter protocol of one link (see the module doc). Subscribes to the store's
    changes until :meth:`close`."""

    def __init__(self, link):
        self.link = link
        self.params = link.params
        self._tx = link.transport.tx
        self._send = link.transport.send
        self._bytewise = bool(link.px4)  # integer parameters as INT32, bytewise (module doc)
        self._queue: deque[int] = deque()
        self._tokens = float(PARAM_BURST)
        self._wall = None
        self._in_param_set = False
        self.handlers = {"PARAM_REQUEST_LIST": self._on_param_request_list,
                         "PARAM_REQUEST_READ": self._on_param_request_read,
                         "PARAM_SET": self._on_param_set}
        self.params.subscribe(self._on_param_changed)

    def close(self) -> None:
        self.params.unsubscribe(self._on_param_changed)

    def stream(self, wall_now_s: float) -> None:
        """Send the next parameters of a requested list, paced at PARAM_RATE_HZ wall time."""
        if not self._queue:
            # nothing to send: the tokens are brought up to date when a list is queued (the
            # bucket fills linearly up to its cap, so one late step gives what many would)
            return
        if self._wall is not None:
            dt = max(0.0, wall_now_s - self._wall)
            self._tokens = min(float(PARAM_BURST), self._tokens + dt * PARAM_RATE_HZ)
        self._wall = wall_now_s
        while self._queue and self._tokens >= 1.0:
            self._tokens -= 1.0
            self._send(self._param_value(self._queue.popleft()))

    def _param_value(self, index: int):
        name = self.params.name_at(index)
        value = float(self.params.get(name))
        if self._bytewise and self.params.spec(name).integer:
            return self._tx.param_value_encode(name.encode("ascii"), encode_int_bytewise(value),
                                               mavlink.MAV_PARAM_TYPE_INT32, len(self.params),
                                               index)
        return self._tx.param_value_encode(name.encode("ascii"), value,
                                           mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), index)

    def _on_param_request_list(self, m) -> None:
        self._queue = deque(range(len(self.params)))

    def _on_param_request_read(self, m) -> None:
        if m.param_index >= 0:
            if m.param_index >= len(self.params):
                self._send(self._tx.param_error_encode(
                    m.get_srcSystem(), m.get_srcComponent(), b"", m.param_index,
                    mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
                return
            self._send(self._param_value(m.param_index))
            return
        name = m.param_id
        if m.param_index != -1 or name not in self.params:  # (-1: by name; below -1: none)
            self._send(self._tx.param_error_encode(
                m.get_srcSystem(), m.get_srcComponent(), name.encode("ascii", "replace")[:16],
                m.param_index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
            return
        self._send(self._param_value(self.params.index(name)))

    def _on_param_set(self, m) -> None:
        name = m.param_id
        if name not in self.params:
            self._send(self._tx.param_error_encode(
                m.get_srcSystem(), m.get_srcComponent(), name.encode("ascii", "replace")[:16],
                -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
            self.link.statustext(SEV_WARNING, f"unknown parameter {name}")
            return
        why = self._wrong_type(name, m.param_type)
        if why:  # as PX4: not set (its value would be read wrongly); the old value again,
            # after the parameter protocol's answer (PX4 sends none; common.xml has both codes)
            self._send(self._tx.param_error_encode(
                m.get_srcSystem(), m.get_srcComponent(), name.encode("ascii", "replace")[:16],
                self.params.index(name), type_error_code(m.param_type)))
            self._send(self._param_value(self.params.index(name)))
            log.warning("t=%.3f param refused: %s", self.link.t_s, why)
            self.link.statustext(SEV_WARNING, why)
            return
        value = decode_param_value(float(m.param_value), m.param_type)
        self._in_param_set = True
        try:
            ok, msg = self.params.set(name, value)
        finally:
            self._in_param_set = False
        if not ok:  # the parameter protocol's answer to a refused set, before the legacy one
            self._send(self._tx.param_error_encode(
                m.get_srcSystem(), m.get_srcComponent(), name.encode("ascii", "replace")[:16],
                self.params.index(name), mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE))
        self._send(self._param_value(self.params.index(name)))  # new value, or the old one
        if ok:
            log.info("t=%.3f param %s", self.link.t_s, msg)
        else:
            log.warning("t=%.3f param refused: %s", self.link.t_s, msg)
            self.link.statustext(SEV_WARNING, msg)

    def _wrong_type(self, name: str, param_type: int) -> str:
        """Why a PARAM_SET of ``name`` with ``param_type`` is not taken ("" if it is): a real
        parameter takes REAL32 only; an integer one INT32 only under the px4 identity (as PX4:
        the type it announces), any integer type or REAL32 under the generic one (a whole
        number, C-cast or bytewise, module doc)."""
        integer = self.params.spec(name).integer
        if self._bytewise:
            want = mavlink.MAV_PARAM_TYPE_INT32 if integer else mavlink.MAV_PARAM_TYPE_REAL32
            if param_type == want:
                return ""
            kind = "INT32" if integer else "REAL32"
        else:
            if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
                return ""
            if integer and (mavlink.MAV_PARAM_TYPE_UINT8 <= param_type
                            <= mavlink.MAV_PARAM_TYPE_INT64):
                return ""
            kind = "INT32 (or REAL32)" if integer else "REAL32"
        return (f"param {name}: param_type {_type_name(param_type)} does not match its type "
                f"{kind}: not set")

    def _on_param_changed(self, name: str, value: float) -> None:
        if not self._in_param_set:  # changed by a command, a file, the application
            self._send(self._param_value(self.params.index(name)))
