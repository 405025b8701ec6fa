"""A one-screen live text view of a vehicle from its MAVLink telemetry.

Shows the flight mode and arming state (HEARTBEAT, PX4 custom_mode), landed state, mission
progress (MISSION_CURRENT), position and velocity (LOCAL_POSITION_NED, shown in the world
frame ENU), attitude (ATTITUDE, converted from NED/FRD to the same ENU/FLU frames), the controller internals of qball-autopilot
(NAMED_VALUE_FLOAT: ERR_* tracking error = reference - estimate in m, SWG_ALPHA/SWG_BETA swing
angles, DHAT_* RBF disturbance estimates in m/s^2, WNORM_X the RBF weight norm, SAT
saturation), motor commands (SERVO_OUTPUT_RAW), the wind the simulator is set to (SIM_WIND_*
read from the sim-control endpoint, when it answers) and the latest STATUSTEXTs.

:func:`render` is a pure function of the state, so the screen is tested without a vehicle.
"""
from __future__ import annotations

import math
import select
import sys
import time
from dataclasses import dataclass, field

from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from gcs_tools.mavclient import Connection, GcsError, VehicleState, severity_name
from gcs_tools.wind import WIND_PARAMS, WindSetting

__all__ = ["WindView", "render", "missing_telemetry", "snapshot_ready", "monitor"]

_MISSION_STATES = {0: "", 1: "no mission", 2: "not started", 3: "active", 4: "paused",
                   5: "complete"}
_CLEAR = "\x1b[H\x1b[J"


@dataclass
class WindView:
    """What the sim-control endpoint last said about the wind (polled without blocking)."""
    endpoint: str = ""
    values: dict[str, float] = field(default_factory=dict)
    last_reply_wall_s: float | None = None
    asked_wall_s: float | None = None
    #: the system id of the simulator's HEARTBEAT (qball-sitl instance i is system 1+i, as
    #: its autopilot): another vehicle's simulator gives itself away by it
    sim_sysid: int | None = None

    def on_message(self, m) -> None:
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self.sim_sysid = m.get_srcSystem()
        elif m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.split("\x00", 1)[0]
            if name in WIND_PARAMS.values():
                self.values[name] = float(m.param_value)
                self.last_reply_wall_s = time.monotonic()

    @property
    def setting(self) -> WindSetting | None:
        if not all(n in self.values for n in WIND_PARAMS.values()):
            return None
        return WindSetting(**{k: self.values[n] for k, n in WIND_PARAMS.items()})

    def line(self, now: float, vehicle_sysid: int | None = None) -> str:
        s = self.setting
        if s is None or self.last_reply_wall_s is None or now - self.last_reply_wall_s > 5.0:
            if not self.endpoint:
                return "not read (--no-sim)"
            return f"no answer from the sim endpoint {self.endpoint}"
        if (vehicle_sysid is not None and self.sim_sysid is not None
                and self.sim_sysid != vehicle_sysid):
            return (f"{s.describe()} -- NOT this vehicle's: the simulator at {self.endpoint} "
                    f"is system {self.sim_sysid}'s, this vehicle is system {vehicle_sysid} "
                    f"(give --sim for its own)")
        return s.describe()


def _f(v: float, fmt: str = "7.3f") -> str:
    """``v`` formatted (no "-0.000"), or a right-aligned "-" when unknown."""
    width, _, rest = fmt.partition(".")
    if not (isinstance(v, (int, float)) and math.isfinite(v)):
        return " " * (int(width) - 1) + "-"
    return format(round(v, int(rest.rstrip("f"))) + 0.0, fmt)


def render(st: VehicleState, *, source: str = "", wind_line: str = "",
           now_wall_s: float | None = None) -> str:
    """The screen for one state, as text (no escape codes)."""
    now = time.monotonic() if now_wall_s is None else now_wall_s
    lines = []
    t = f"{st.sim_time_s:.3f} s" if st.sim_time_s is not None else "?"
    who = f"system {st.sysid}" if st.sysid is not None else "no vehicle yet"
    lines.append(f"qball monitor: {who} on {source}   sim t = {t}")
    age = "" if st.last_message_wall_s is None else (
        f"   (silent for {now - st.last_message_wall_s:.0f} s)"
        if now - st.last_message_wall_s > 2.0 else "")
    mission = "-"
    if st.mission_seq is not None:
        total = st.mission_total or 0
        state = _MISSION_STATES.get(st.mission_state, str(st.mission_state))
        if st.mission_state == mavlink.MISSION_STATE_NO_MISSION or total == 0xFFFF:
            mission = "none"
        else:
            mission = (f"item {st.mission_seq + 1}/{total}" if total
                       else f"item {st.mission_seq}")
            if state:
                mission += f" ({state})"
    estimate = "-"
    if st.sensors_health is not None:
        vision = mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        estimate = "ok" if st.sensors_health & vision else "NOT OK"
    lines.append(f"mode {st.mode:<14} {'ARMED' if st.armed else 'disarmed':<9} landed "
                 f"{st.landed:<10} estimate {estimate:<7} mission {mission}{age}")
    x, y, z = st.pos_enu_m
    vx, vy, vz = st.vel_enu_m_s
    lines.append(f"position ENU m    x {_f(x)}  y {_f(y)}  z {_f(z)}   "
                 f"velocity m/s {_f(vx, '6.2f')} {_f(vy, '6.2f')} {_f(vz, '6.2f')}")
    # the same frames as the position: the project's ENU/FLU Euler angles (README
    # "Conventions"), converted from ATTITUDE's NED/FRD (roll the same, pitch and yaw mirrored)
    r, p, yaw = (math.degrees(a) if math.isfinite(a) else math.nan for a in st.rpy_ned_rad)
    p = -p
    yaw = (90.0 - yaw + 180.0) % 360.0 - 180.0 if math.isfinite(yaw) else math.nan
    lines.append(f"attitude deg      roll {_f(r, '6.1f')}  pitch {_f(p, '6.1f')}  "
                 f"yaw {_f(yaw, '6.1f')} (ENU/FLU)")
    n = st.named
    ex, ey, ez = (n.get(k, math.nan) for k in ("ERR_X", "ERR_Y", "ERR_Z"))
    norm = math.sqrt(ex * ex + ey * ey + ez * ez)
    lines.append(f"tracking error m  x {_f(ex)}  y {_f(ey)}  z {_f(ez)}   |e| {_f(norm)}")
    a, b = n.get("SWG_ALPHA", math.nan), n.get("SWG_BETA", math.nan)
    total = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(a) * math.cos(b))))) \
        if math.isfinite(a) and math.isfinite(b) else math.nan
    rope = n.get("ROPE", math.nan)  # an autopilot that does not send it: the angles
    if rope == 0.0 or rope == 2.0:
        # the rope carries no load: the angles mean nothing (a landed payload is no 90 deg)
        lines.append(f"swing deg         {'on ground' if rope == 0.0 else 'slack'}")
    else:
        lines.append(f"swing deg         alpha {_f(math.degrees(a), '6.2f')}  beta "
                     f"{_f(math.degrees(b), '6.2f')}  total {_f(total, '6.2f')}")
    dx, dy, dz = (n.get(k, math.nan) for k in ("DHAT_X", "DHAT_Y", "DHAT_Z"))
    sat = n.get("SAT", math.nan)
    sat_text = "-" if not math.isfinite(sat) else ("yes" if sat > 0.5 else "no")
    lines.append(f"RBF estimate m/s2 x {_f(dx)}  y {_f(dy)}  z {_f(dz)}   |W| "
                 f"{_f(n.get('WNORM_X', math.nan), '6.3f')}  saturated {sat_text}")
    lines.append(f"wind (sim)        {wind_line or '-'}")
    motors = " ".join(f"{u:.3f}" for u in st.servo_norm) if st.servo_norm else "-"
    lines.append(f"motors u1..u4     {motors}")
    texts = list(st.statustext)[-3:]
    if texts:
        lines.append("messages")
        for t_s, sev, text in texts:
            when = f"{t_s:8.2f} s" if t_s is not None else "       ? s"
            lines.append(f"  {when} [{severity_name(sev)}] {text}")
    return "\n".join(lines)


#: NAMED_VALUE_FLOAT names the screen shows (qball-autopilot sends them all in one burst)
SCREEN_NAMED = ("ERR_X", "ERR_Y", "ERR_Z", "SWG_ALPHA", "SWG_BETA", "DHAT_X", "DHAT_Y", "DHAT_Z",
                "WNORM_X", "SAT")

#: What one ``--once`` snapshot waits for: (what is missing, in words; has it been heard?).
#: One entry per part of the screen, so a snapshot never shows "-" for telemetry that was
#: merely late (the telemetry arrives spread over up to a second: SYS_STATUS and
#: MISSION_CURRENT come at 1 Hz, the rest at 10-50 Hz).
_SNAPSHOT_NEEDS = (
    ("HEARTBEAT (mode, arming)", lambda st: st.heartbeats > 0),
    ("time_boot_ms (sim time)", lambda st: st.sim_time_s is not None),
    ("SYS_STATUS (estimate health)", lambda st: st.sensors_health is not None),
    ("MISSION_CURRENT (mission)", lambda st: st.mission_seq is not None),
    ("LOCAL_POSITION_NED (position, velocity)", lambda st: math.isfinite(st.pos_enu_m[0])),
    ("ATTITUDE", lambda st: math.isfinite(st.rpy_ned_rad[0])),
    ("SERVO_OUTPUT_RAW (motors)", lambda st: bool(st.servo_norm)),
)


def missing_telemetry(st: VehicleState) -> list[str]:
    """The parts of the screen not heard yet (empty: the snapshot is complete)."""
    missing = [what for what, heard in _SNAPSHOT_NEEDS if not heard(st)]
    names = [n for n in SCREEN_NAMED if n not in st.named]
    if names:
        missing.append("NAMED_VALUE_FLOAT " + "/".join(names))
    return missing


def snapshot_ready(st: VehicleState) -> bool:
    """Everything the screen shows has been heard at least once."""
    return not missing_telemetry(st)


def _ask_wind(sim: Connection, view: WindView) -> None:
    view.asked_wall_s = time.monotonic()
    for name in WIND_PARAMS.values():
        sim.send(sim.mav.param_request_read_encode(sim.target_system, 0, name.encode(), -1))


def monitor(conn: Connection, sim: Connection | None, *, once: bool = False,
            rate_hz: float = 4.0, duration_s: float | None = None, timeout_s: float = 5.0,
            out=None) -> int:
    """Show the screen (refreshed in place on a terminal) until Ctrl-C or ``duration_s``.

    With ``once``: print one snapshot as soon as everything it shows has arrived (every part
    of :func:`missing_telemetry`, and the wind when ``sim`` is given), so that what it prints
    does not depend on the order in which the telemetry happened to arrive. When something is
    still missing ``timeout_s`` wall seconds after the vehicle's first HEARTBEAT, print the
    partial screen and raise :class:`GcsError` naming what is missing (exit code 1)."""
    out = out or sys.stdout
    view = WindView(endpoint=str(sim.endpoint) if sim is not None else "")
    if sim is not None:
        sim.listeners.append(view.on_message)
        sim.heartbeat()  # the endpoint answers a new peer with its HEARTBEAT
    conn.connect(timeout_s)
    socks = [conn.sock] + ([sim.sock] if sim is not None else [])
    tty = hasattr(out, "isatty") and out.isatty()
    t_start = time.monotonic()
    next_draw = t_start
    next_wind = t_start if sim is not None else math.inf
    period = 1.0 / max(rate_hz, 0.1)
    while True:
        now = time.monotonic()
        if sim is not None and now >= next_wind:
            _ask_wind(sim, view)
            next_wind = now + 2.0
        # wake for new data, the next wind request, and the next screen (``once``: the deadline)
        wake = min(next_wind, t_start + timeout_s if once else next_draw)
        select.select(socks, [], [], max(0.0, wake - now))
        conn.poll()
        if sim is not None:
            sim.poll()
        now = time.monotonic()
        if once:
            missing = missing_telemetry(conn.state)
            if sim is not None and view.setting is None:
                missing.append(f"the wind (SIM_WIND_* from {sim.endpoint})")
            if not missing:
                print(render(conn.state, source=str(conn.endpoint),
                             wind_line=view.line(now, conn.state.sysid), now_wall_s=now), file=out, flush=True)
                return 0
            if now - t_start > timeout_s:
                # say what is there, then what never came
                print(render(conn.state, source=str(conn.endpoint), wind_line=view.line(now, conn.state.sysid),
                             now_wall_s=now), file=out, flush=True)
                raise GcsError(f"incomplete snapshot of {conn.endpoint}: still missing after "
                               f"{timeout_s:g} s: {'; '.join(missing)}")
            continue
        if now >= next_draw:
            next_draw = now + period
            screen = render(conn.state, source=str(conn.endpoint), wind_line=view.line(now, conn.state.sysid),
                            now_wall_s=now)
            if tty:
                out.write(_CLEAR + screen + "\n")
            else:
                out.write(screen + "\n\n")
            out.flush()
        if duration_s is not None and now - t_start >= duration_s:
            return 0
