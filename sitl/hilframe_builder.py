"""The SITL's outgoing HIL frame: the messages of one HIL step (HIL_STATE_QUATERNION,
ATT_POS_MOCAP + DEBUG_VECT "PAYLOAD", HIL_SENSOR; the order and fields are in the module doc of
:mod:`sitl.bridge`) built from the simulator's state and sensor array, as one datagram.

:class:`HilFrameBuilder` owns the encoders and the frame state (sequence number,
HIL_STATE_QUATERNION countdown, time of the last mocap sample sent). :meth:`~HilFrameBuilder.build`
is one call of the compiled encoder (:func:`sitl.hilframe.encode_frame`);
:meth:`~HilFrameBuilder.build_reference` is the same frame in Python with
:class:`sitl.mavwire._Encoder`, the compiled encoder's reference and its fallback for values it
does not pack (non-finite, out of range). Both advance the same frame state, so either can
build the next frame. The bridge owns the sockets and the lockstep; this module owns the bytes.
"""
from __future__ import annotations

import math

import numpy as np

from qball_common import frames, geodesy
from . import hilframe
from . import layout as ly
from .mavwire import (FIELDS_UPDATED, G0_M_S2, PAYLOAD_DEBUG_NAME, SIM_COMPONENT_ID, _Encoder,
                      mavlink)
from .simulation import Simulator

__all__ = ["HilFrameBuilder", "RHO0_KG_M3"]

RHO0_KG_M3 = 1.225  # sea-level density for indicated airspeed

#: the messages of a frame, in the compiled encoder's table order
_FRAME_MSGS = (mavlink.MAVLink_hil_state_quaternion_message,
               mavlink.MAVLink_att_pos_mocap_message, mavlink.MAVLink_debug_vect_message,
               mavlink.MAVLink_hil_sensor_message)


class HilFrameBuilder:
    """The frames one simulator sends over the HIL link of system ``sysid``.

    ``state_every``: HIL_STATE_QUATERNION in every ``state_every``-th frame; ``geo``: the local
    geodetic frame of the origin (lat/lon/alt of the state message). After :meth:`build`,
    :attr:`frame` holds the datagram and :attr:`t_us` its HIL_SENSOR time_usec."""

    def __init__(self, sim: Simulator, *, sysid: int, state_every: int,
                 geo: geodesy.LocalGeodetic):
        self.sim = sim
        self.state_every = state_every
        self.geo = geo
        self.ias_scale = math.sqrt(sim.cfg.environment.air_density_kg_m3 / RHO0_KG_M3)
        s = sim.cfg.sensors
        cov = [0.0] * 21
        for k, var in zip((0, 6, 11, 15, 18, 20), (s.mocap_pos_noise_m ** 2,) * 3
                          + (s.mocap_att_noise_rad ** 2,) * 3, strict=True):
            cov[k] = var
        #: ATT_POS_MOCAP covariance: the configured noise variances on the diagonal
        self.mocap_cov = tuple(cov)

        self._enc_sensor = _Encoder(mavlink.MAVLink_hil_sensor_message, sysid, SIM_COMPONENT_ID)
        self._enc_state = _Encoder(mavlink.MAVLink_hil_state_quaternion_message, sysid,
                                   SIM_COMPONENT_ID)
        self._enc_mocap = _Encoder(mavlink.MAVLink_att_pos_mocap_message, sysid, SIM_COMPONENT_ID)
        self._enc_debug = _Encoder(mavlink.MAVLink_debug_vect_message, sysid, SIM_COMPONENT_ID)
        # the compiled encoder's tables hold the constants and the frame state that it and the
        # Python reference encoder both advance
        self.frame_f, self.frame_i = hilframe.frame_tables(
            sysid=sysid, compid=SIM_COMPONENT_ID, state_every=state_every, geo=geo,
            ias_scale=self.ias_scale, mg_per_m_s2=1000.0 / G0_M_S2, mocap_cov=self.mocap_cov,
            fields_updated=FIELDS_UPDATED, debug_name=PAYLOAD_DEBUG_NAME,
            msg_ids=[m.id for m in _FRAME_MSGS], crc_extras=[m.crc_extra for m in _FRAME_MSGS])
        self.buf = np.zeros(hilframe.FRAME_BYTES, dtype=np.uint8)
        #: pymavlink's payload layouts are the ones the kernel writes (else: the Python encoder)
        self.compiled = tuple(m.unpacker.format for m in _FRAME_MSGS) == hilframe.FORMATS
        self.frame = b""  # the current frame: every message of it, one datagram
        self.t_us = 0

    def build(self, s, mocap_drop: bool = False) -> None:
        """The frame of the sensor array ``s`` (``sim.sensor_array``, or a list of its values)
        and the state of the simulator into :attr:`frame`: one call of the compiled encoder, the
        bytes of :meth:`build_reference`. ``mocap_drop``: the sample is dropped (it "was sent":
        nothing new for the frame)."""
        if mocap_drop:
            self.frame_f[hilframe.FF_LAST_MOCAP_T] = s[ly.S_MOC_T]
        if self.compiled:
            if type(s) is not np.ndarray:
                s = np.asarray(s, dtype=np.float64)
            n, t_us = hilframe.encode_frame(self.sim.X, self.sim.aux, s, self.frame_f,
                                            self.frame_i, self.buf)
            if n >= 0:
                self.frame = self.buf[:n].tobytes()
                self.t_us = t_us
                return
        # a value the kernel does not pack (non-finite, out of range): Python decides
        self.build_reference(s.tolist() if type(s) is np.ndarray else list(s))

    def build_reference(self, s: list) -> None:
        """:meth:`build` in Python with :class:`~sitl.mavwire._Encoder` (the reference of the
        compiled encoder, and its fallback); ``s`` the sensor array as a list. Advances the same
        frame state (:attr:`frame_i`, :attr:`frame_f`)."""
        fi, ff = self.frame_i, self.frame_f
        t_us = int(round(s[ly.S_T] * 1e6))
        frame = []
        seq = int(fi[hilframe.FI_SEQ])
        fi[hilframe.FI_COUNTDOWN] -= 1
        if fi[hilframe.FI_COUNTDOWN] <= 0:
            fi[hilframe.FI_COUNTDOWN] = self.state_every
            frame.append(self._encode_state(seq, t_us))
            seq = (seq + 1) & 0xFF
        mt = s[ly.S_MOC_T]
        if mt >= 0.0 and mt != ff[hilframe.FF_LAST_MOCAP_T]:
            ff[hilframe.FF_LAST_MOCAP_T] = mt
            m_us = int(round(mt * 1e6))
            q = frames.quat_enu_flu_to_ned_frd(s[ly.S_MOC_QUAT:ly.S_MOC_QUAT + 4])
            p = frames.enu_to_ned(s[ly.S_MOC_POS:ly.S_MOC_POS + 3])
            frame.append(self._enc_mocap.encode(seq, m_us, q[0], q[1], q[2], q[3],
                                                p[0], p[1], p[2], *self.mocap_cov))
            seq = (seq + 1) & 0xFF
            d = frames.enu_to_ned((s[ly.S_PAY_POS] - s[ly.S_MOC_POS],
                                   s[ly.S_PAY_POS + 1] - s[ly.S_MOC_POS + 1],
                                   s[ly.S_PAY_POS + 2] - s[ly.S_MOC_POS + 2]))
            frame.append(self._enc_debug.encode(seq, m_us, d[0], d[1], d[2], PAYLOAD_DEBUG_NAME))
            seq = (seq + 1) & 0xFF
        a = frames.flu_to_frd(s[ly.S_ACC:ly.S_ACC + 3])
        g = frames.flu_to_frd(s[ly.S_GYRO:ly.S_GYRO + 3])
        m = frames.flu_to_frd(s[ly.S_MAG:ly.S_MAG + 3])
        frame.append(self._enc_sensor.encode(
            seq, t_us, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            s[ly.S_PRESS], 0.0, s[ly.S_BARO_ALT], s[ly.S_TEMP], FIELDS_UPDATED, 0))
        fi[hilframe.FI_SEQ] = (seq + 1) & 0xFF
        self.frame = b"".join(frame)
        self.t_us = t_us

    def _encode_state(self, seq: int, t_us: int) -> bytes:
        """HIL_STATE_QUATERNION of the simulator's state (truth), sequence number ``seq``."""
        X = self.sim.X.tolist()
        aux = self.sim.aux.tolist()
        q_enu = X[ly.X_QUAT:ly.X_QUAT + 4]
        q = frames.quat_enu_flu_to_ned_frd(q_enu)
        w = frames.flu_to_frd(X[ly.X_OMEGA:ly.X_OMEGA + 3])
        lat, lon, alt = self.geo.enu_to_geodetic(X[0], X[1], X[2])
        v = frames.enu_to_ned(X[ly.X_VEL:ly.X_VEL + 3])
        ax = X[3] - aux[ly.A_WIND]
        ay = X[4] - aux[ly.A_WIND + 1]
        az = X[5] - aux[ly.A_WIND + 2]
        tas = math.sqrt(ax * ax + ay * ay + az * az) * 100.0
        acc = frames.flu_to_frd(frames.rotate_world_to_body(q_enu, aux[ly.A_ACCEL:ly.A_ACCEL + 3]))
        k = 1000.0 / G0_M_S2
        # int16 fields: cm/s and mG saturate at +-327 m/s and +-33 g (only a diverging run)
        i16 = (round(v[0] * 100.0), round(v[1] * 100.0), round(v[2] * 100.0),
               round(acc[0] * k), round(acc[1] * k), round(acc[2] * k))
        if not (-32767 <= min(i16) and max(i16) <= 32767):
            i16 = tuple(-32767 if x < -32767 else (32767 if x > 32767 else x) for x in i16)
        tas_cm = round(tas) if tas < 65535.0 else 65535
        ias_cm = round(tas * self.ias_scale) if tas * self.ias_scale < 65535.0 else 65535
        return self._enc_state.encode(
            seq, t_us, q[0], q[1], q[2], q[3], w[0], w[1], w[2],
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
            i16[0], i16[1], i16[2], ias_cm, tas_cm, i16[3], i16[4], i16[5])
