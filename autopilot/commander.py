"""Commander: arming, flight modes, setpoints and failsafes. Pure logic in sim time, no I/O.

The GCS link turns MAVLink commands into calls of the ``request_*`` methods (each returns a
MAV_RESULT and a reason for the COMMAND_ACK / STATUSTEXT); the application calls
:meth:`Commander.update` once per control step with the estimate and gets the reference
(layout R_* of :mod:`autopilot.control.layout`) and whether the motors are armed.

Modes and their PX4 ``custom_mode`` encoding (main << 16 | sub << 24), which MAVSDK and QGC
decode for any autopilot type:

============  ===================  ==========================================================
mode          PX4 (main, sub)      behaviour
============  ===================  ==========================================================
POSITION      POSCTL (3, 0)        hold the position where the mode was entered; with
                                   MANUAL_CONTROL sticks, fly at their velocity
                                   (:meth:`Commander.manual_input`)
HOLD          AUTO.LOITER (4, 3)   same (PX4's "Hold")
TAKEOFF       AUTO.TAKEOFF (4, 2)  climb to the takeoff altitude above home, then HOLD
MISSION       AUTO.MISSION (4, 4)  fly the uploaded mission (mission executor); its NAV_LAND
                                   is landed in MISSION, as in PX4
RTL           AUTO.RTL (4, 5)      climb to the return altitude, fly home, land there (in RTL)
LAND          AUTO.LAND (4, 6)     brake, descend at the stop point, detect touchdown, disarm
OFFBOARD      OFFBOARD (6, 0)      follow SET_POSITION_TARGET_LOCAL_NED / an experiment
ORBIT         POSCTL.ORBIT (3, 1)  fly a circle (MAV_CMD_DO_ORBIT; :mod:`autopilot.orbit`);
                                   selected as a mode: about a centre one default radius
                                   ahead (ArduCopter's CIRCLE)
============  ===================  ==========================================================

A landing is the same descent in all three (:attr:`Commander.landing`): at ``land_speed_m_s``
straight down from where it began (LAND: the stop point of the motion when the mode was
entered, as PX4's, 2 v / ``shaper_bandwidth_rad_s`` ahead, never back to an earlier target; a
mission's NAV_LAND: above its point; RTL: above home), touchdown, then the disarm after
``landed_disarm_s`` (COM_DISARM_LAND). As in PX4, a mission's landing and an RTL's stay in
their mode to the disarm: a client that waits for the mode to change sees it change at the end.

The landed state (:attr:`Commander.landed`, EXTENDED_SYS_STATE's MAV_LANDED_STATE) is decided
as PX4 reports it, by what the vehicle is doing once off the ground: LANDING during a landing
(:attr:`Commander.landing`), TAKEOFF during a climb to a takeoff setpoint
(:attr:`Commander.taking_off`: TAKEOFF until the takeoff altitude is reached, and in MISSION
the mission executor's takeoff climbs: its NAV_TAKEOFF until the item is reached, or the climb
to MIS_TAKEOFF_ALT that a mission started on the ground flies before its first item),
IN_AIR otherwise; ON_GROUND on the ground after a touchdown or while disarmed there, until the
next lift-off.

Offboard setpoints (:meth:`Commander.offboard_setpoint`) follow PX4's rule: a stream of valid
setpoints is what makes OFFBOARD selectable (the mode is refused unless one arrived in the last
second of sim time), but only OFFBOARD obeys them. In any other mode a setpoint is checked and
remembered (it keeps the stream "alive" for a later switch to OFFBOARD, whose first target it
becomes) and changes nothing: a stray stream cannot move a holding vehicle or a landing's
touchdown. Every setpoint must be finite, within sane magnitudes (``OFFBOARD_MAX_*``) and inside
the geofence: a cylinder about home of radius ``fence_radius_m`` (``GF_MAX_HOR_DIST``) from
home's altitude up to ``fence_alt_m`` (``GF_MAX_VER_DIST``) above it. A refused setpoint is
not remembered either, so a stream of refused setpoints does not keep OFFBOARD selectable, and a
vehicle already in OFFBOARD falls back to HOLD after one second without a valid one.

The same geofence bounds what the vehicle is told to fly otherwise: a reposition, a takeoff
altitude, and the stored mission, checked when MISSION is selected and when the vehicle arms
in MISSION (:meth:`Commander.mission_fence_violation`: every item the mission flies, a
NAV_TAKEOFF by its height, a NAV_LAND by its horizontal position), as PX4's mission
feasibility check does. A mission outside it is refused with the item and the limit.

Home is where the vehicle arms (on the ground: at the ground's height), as PX4 sets it, unless
a ground station set it (:meth:`Commander.request_set_home`, MAV_CMD_DO_SET_HOME: here, or a
position given): that home stays across armings until the next one is set or a reboot, as
PX4's manual home. A home set so is on the ground below the point (home altitude = origin
altitude, the convention every mission altitude counts from), whatever altitude came with
it. RTL returns to home, the geofence is about it. A new home must keep the vehicle inside the
geofence about it (where a position estimate places it), and in flight its target and the
mission it flies too; an arm is refused while the vehicle is outside the geofence about a
home a ground station set (PX4's "vehicle outside geofence" pre-arm check).

Setpoints for HOLD/TAKEOFF/RTL/LAND/OFFBOARD targets go through a third-order shaper (triple
pole, velocity limits) so the backstepping feed-forward (velocity, acceleration) is smooth; an
experiment trajectory (e.g. the paper's helix) or a mission trajectory is passed through as is.

Attitude failure (PX4's failure detector, ``FD_FAIL_R`` / ``FD_FAIL_P``): armed, a roll beyond
``fail_roll_deg`` or a pitch beyond ``fail_pitch_deg`` (60 deg, twice the controllers' tilt
limit) for ``fail_roll_trigger_s`` / ``fail_pitch_trigger_s`` (0.3 s) of sim time, summed until
the attitude has been back within the limits that long (a fast tumble passes them again and
again), means the vehicle is out of control (tipped over on the ground, tumbling in the air:
a broken controller of one's own, a motor that is too slow): the motors are cut at once, in
the air too, rather than drive a tumbling vehicle on (PX4 cuts them in its take-off lockdown, or terminates the
flight when that is enabled). The limits are 60 to 180 deg, as PX4's (never within twice the
controllers' tilt limit); 180 turns a check off. Arming is refused again by the tilt check
of the preflight (``COM_ARM_TILT``) until the vehicle is level.
"""
from __future__ import annotations

import enum
import math
from dataclasses import MISSING, dataclass, field, fields
from typing import Callable

import numpy as np

from . import orbit as orb
from .control import layout as cl

# MAV_RESULT values (kept here so that this module has no MAVLink dependency)
RESULT_ACCEPTED = 0
RESULT_TEMPORARILY_REJECTED = 1
RESULT_DENIED = 2
RESULT_UNSUPPORTED = 3
RESULT_FAILED = 4


def _above(value: float, limit: float) -> str:
    """``value`` (> ``limit``) in 3 significant digits, or as many more as it takes to read as
    above the limit (6.004 m against 6 m is "6.004", not "6")."""
    for digits in (3, 4, 5):
        text = f"{value:.{digits}g}"
        if float(text) > limit:
            return text
    return f"{value:.6g}"


def _not_below(pos_enu_m, home_enu_m) -> np.ndarray:
    """``pos_enu_m`` with its height at least home's: an estimate a little below the ground
    (its noise, on the ground) is on it, not "below home" for the geofence."""
    pos = np.array(pos_enu_m, dtype=float)
    pos[2] = max(pos[2], float(home_enu_m[2]))
    return pos


class Mode(enum.Enum):
    POSITION = (3, 0)
    HOLD = (4, 3)
    TAKEOFF = (4, 2)
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)
    ORBIT = (3, 1)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> "Mode | None":
        for m in cls:
            if m.value == (main, sub):
                return m
        if main == 4 and sub == 0:  # AUTO without a sub mode: PX4's commander flies the mission
            return cls.MISSION
        if main in (1, 2, 7):  # MANUAL / ALTCTL / STABILIZED: no stick here, treat as position
            return cls.POSITION
        return None

    @classmethod
    def from_ardupilot(cls, number: int) -> "Mode | None":
        """ArduCopter mode numbers (what MAVProxy sends)."""
        return {3: cls.MISSION, 4: cls.OFFBOARD, 5: cls.HOLD, 6: cls.RTL, 7: cls.ORBIT,
                9: cls.LAND, 16: cls.POSITION, 2: cls.POSITION, 0: cls.POSITION}.get(number)


class LandedState(enum.IntEnum):  # values of MAV_LANDED_STATE
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass
class CommanderParams:
    takeoff_alt_m: float = 1.0
    rtl_alt_m: float = 1.5
    climb_speed_m_s: float = 0.5
    land_speed_m_s: float = 0.3
    xy_speed_m_s: float = 1.0
    shaper_bandwidth_rad_s: float = 2.0
    max_tilt_arm_rad: float = math.radians(10.0)
    # 3 = land, as PX4 and ArduPilot do by default; it fires only after a ground station was
    # heard and then went silent (a vehicle that never had one cannot lose it)
    gcs_loss_action: int = 3  # 0 none, 1 hold, 2 RTL, 3 land
    fence_radius_m: float = 6.0  # geofence: horizontal distance from home
    fence_alt_m: float = 6.0  # geofence: height above home
    sensor_loss_timeout_s: float = 0.5
    sensor_loss_cut_s: float = 5.0
    landed_disarm_s: float = 1.0
    # PX4's COM_DISARM_PRFLT (10 s there): armed on the ground without taking off for this
    # long disarms; 0 = never. Off by default: a --speed max lockstep runs 10 s of sim time
    # in a fraction of the wall second one ground-station command takes
    preflight_disarm_s: float = 0.0
    # PX4's failure detector (FD_FAIL_R / FD_FAIL_P, FD_FAIL_R_TTRI / FD_FAIL_P_TTRI): a roll
    # / pitch beyond these for that long cuts the motors (module doc); 60 to 180 deg as PX4's
    # (twice the controllers' tilt limit at least); 180 deg = no check (never passed)
    fail_roll_deg: float = 60.0
    fail_pitch_deg: float = 60.0
    fail_roll_trigger_s: float = 0.3
    fail_pitch_trigger_s: float = 0.3


class Shaper:
    """Third-order setpoint shaper per axis: x''' = w^3 (target - x) - 3 w^2 x' - 3 w x'',
    with velocity limits (xy, z). Gives position, velocity and acceleration references."""

    def __init__(self):
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)

    def reset(self, pos, vel=(0.0, 0.0, 0.0)) -> None:
        self.pos[:] = pos
        self.vel[:] = vel
        self.acc[:] = 0.0

    def step(self, target, dt: float, w: float, vmax_xy: float, vmax_z: float) -> None:
        jerk = w ** 3 * (np.asarray(target) - self.pos) - 3 * w * w * self.vel - 3 * w * self.acc
        self.acc += jerk * dt
        vel_new = self.vel + self.acc * dt
        h = math.hypot(vel_new[0], vel_new[1])
        if h > vmax_xy:
            vel_new[0:2] *= vmax_xy / h
        vel_new[2] = max(-vmax_z, min(vmax_z, vel_new[2]))
        self.acc = (vel_new - self.vel) / dt
        self.pos += 0.5 * (self.vel + vel_new) * dt
        self.vel = vel_new


_NAV_TAKEOFF, _NAV_LAND = 22, 21  # MAV_CMD values (fixed by MAVLink)

#: Offboard setpoints beyond these magnitudes are refused whatever the fence says (a finite
#: 1e30 is not a setpoint but a bug or an attack).
OFFBOARD_MAX_VEL_M_S = 20.0
OFFBOARD_MAX_ACC_M_S2 = 50.0
OFFBOARD_MAX_YAW_RAD = 4.0 * math.pi
OFFBOARD_MAX_YAW_RATE = 4.0 * math.pi  # rad/s

#: :meth:`Commander.offboard_setpoint` outcomes
SP_APPLIED = "applied"  # in OFFBOARD: the new target
SP_HELD = "held"  # valid, another mode: remembered for OFFBOARD, nothing moves
SP_REFUSED = "refused"  # out of range or outside the fence: ignored

TrajectoryFn = Callable[[float, np.ndarray], None]  # (t_s, out R) -> fills the reference

#: MANUAL_CONTROL sticks in POSITION (PX4's POSCTL): each axis in [-1, 1] beyond the
#: deadzone is a fraction of the speed limits (MPC_XY_VEL_MAX forward/right, MPC_Z_VEL_MAX_UP
#: up, MPC_LAND_SPEED down) or of MANUAL_YAW_RATE; sticks older than MANUAL_TIMEOUT_S of sim
#: time count as centred (the vehicle brakes and holds where it stops)
MANUAL_DEADZONE = 0.05
MANUAL_TIMEOUT_S = 0.5
MANUAL_YAW_RATE = math.radians(90.0)  # rad/s at full yaw stick


@dataclass
class Commander:
    params: CommanderParams = field(default_factory=CommanderParams)
    armed: bool = False
    mode: Mode = Mode.POSITION
    landed: LandedState = LandedState.ON_GROUND
    home_enu_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_sp_rad: float = 0.0
    failsafe: str = ""  # "" or a short reason while a failsafe is active
    estimate_ok: bool = False

    def __post_init__(self):
        self.shaper = Shaper()
        self.target = np.zeros(3)
        self.R = np.zeros(cl.N_REF)
        self.trajectory: TrajectoryFn | None = None  # OFFBOARD experiment / MISSION trajectory
        self.trajectory_t0_s = 0.0
        self.orbit: orb.Orbit | None = None  # the circle flown in ORBIT
        self.mission_executor = None  # set by the application (missions issue)
        self.messages: list[tuple[int, str]] = []  # (MAV_SEVERITY, text) for STATUSTEXT
        self._t_s = 0.0
        self._landed_since = None
        self._est_lost_since = None
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._eul = np.zeros(3)
        self._offboard_last_s = -1e9
        #: the last checked setpoint (position, velocity: ENU with NaN for an axis it leaves,
        #: or None; yaw), applied when OFFBOARD is selected
        self._offboard_sp: tuple | None = None
        self._offboard_vel: np.ndarray | None = None  # OFFBOARD's velocity axes (NaN: others)
        self._offboard_yaw_rate: float | None = None  # OFFBOARD's yaw rate, rad/s ENU
        #: the last MANUAL_CONTROL sticks (forward, right, up, yaw right, each in [-1, 1])
        #: and their sim time; None: none yet (POSITION then holds as without sticks)
        self._sticks: tuple[float, float, float, float] | None = None
        self._sticks_t_s = -math.inf
        self._stick_flying = False  # a stick was out of its deadzone at the last step
        self._takeoff_alt_m: float | None = None  # TAKEOFF selected while disarmed
        #: DO_CHANGE_SPEED's speeds (m/s) until the disarm, by kind ("xy", "up", "land"):
        #: the flight's, not the parameters' (:meth:`change_speed`, :meth:`speed_limits`)
        self.speed_cmd: dict[str, float] = {}
        self._final_descent = False  # MISSION / RTL landing (module doc)
        self.gcs_lost = False
        self._gcs_loss_acted = False  # the GCS-loss failsafe's action was taken (in the air)
        self._was_armed = False  # armed at the last update (an arming is seen there)
        self._armed_at_s = 0.0
        #: armings since the autopilot started (a take-over in flight counts):
        #: FLIGHT_INFORMATION's flight_uuid
        self.flights = 0
        self._airborne_since_arm = False  # off the ground since the arming
        #: the home a ground station set (MAV_CMD_DO_SET_HOME), ENU m; None: home is where
        #: the vehicle arms
        self._home_from_user: np.ndarray | None = None
        #: the attitude-failure check's episode (:meth:`_update_attitude_failure`): the time
        #: beyond a limit in it, s; the sim time of its last step beyond; which limits were
        #: passed in it ("R", "P"); None: no episode open
        self._att_beyond_s = 0.0
        self._att_last_beyond_s: float | None = None
        self._att_axes: set[str] = set()
        self._att_last_t_s: float | None = None

    @property
    def position_enu_m(self) -> np.ndarray:
        """The estimated position at the last update (a copy)."""
        return self._pos.copy()

    @property
    def heading_enu_rad(self) -> float:
        """The estimated yaw at the last update (ENU: from east, counter-clockwise)."""
        return float(self._eul[2])

    @property
    def landing(self) -> bool:
        """Descending to land: LAND, or the final descent of a mission's NAV_LAND or an RTL."""
        return self.mode == Mode.LAND or self._final_descent

    @property
    def taking_off(self) -> bool:
        """Climbing to a takeoff setpoint (the landed state TAKEOFF once off the ground):
        TAKEOFF, or in MISSION a takeoff climb of the mission executor
        (:attr:`autopilot.mission.executor.MissionExecutor.taking_off`; module doc)."""
        if self.mode == Mode.TAKEOFF:
            return True
        if self.mode != Mode.MISSION or self._final_descent:
            return False
        ex = self.mission_executor
        return ex is not None and ex.taking_off

    # ----------------------------------------------------------------- requests (GCS link)
    def say(self, severity: int, text: str) -> None:
        self.messages.append((severity, text))

    def preflight_ok(self) -> tuple[bool, str]:
        """Would an unforced arm be accepted now? (Also SYS_STATUS' pre-arm health bit.)"""
        if not self.estimate_ok:
            return False, "preflight: no position estimate (motion capture)"
        if self.failsafe:
            return False, f"preflight: failsafe active ({self.failsafe})"
        if self.gcs_lost and self.params.gcs_loss_action:  # as PX4 with NAV_DLL_ACT set
            return False, ("preflight: no ground station (its HEARTBEAT stopped for "
                           "COM_GCS_TIMEOUT; NAV_GCS_ACT would act in flight): a ground "
                           "station's HEARTBEAT ends it")
        if max(abs(self._eul[0]), abs(self._eul[1])) > self.params.max_tilt_arm_rad:
            return False, "preflight: vehicle not level"
        if self.landed != LandedState.ON_GROUND:
            return False, "preflight: not on the ground"
        if self._home_from_user is not None:  # as PX4: "vehicle outside geofence"
            why = self.fence_violation(_not_below(self._pos, self._home_from_user),
                                       self._home_from_user)
            if why:
                return False, f"preflight: vehicle outside its geofence about home ({why})"
        return True, "ready to arm"

    def reboot(self) -> tuple[int, str]:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param1 1, disarmed only (as PX4): the flight
        logic starts again as at the autopilot's start -- the flight-termination latch and
        every failsafe cleared, mode POSCTL, home, offboard stream, takeoff and speed commands
        forgotten -- but the parameters and the mission executor with its stored mission stay
        (PX4 keeps both in storage across a reboot), and so do the flight count and the
        messages not yet sent. The caller resets the flight core (estimator, controller)."""
        if self.armed:
            return RESULT_DENIED, "reboot refused: disarm first"
        params, executor, messages, flights = (self.params, self.mission_executor,
                                               self.messages, self.flights)
        t_s = self._t_s
        for f in fields(self):  # every field as a new Commander has it, the parameters kept
            if f.name != "params":
                setattr(self, f.name, f.default if f.default is not MISSING
                        else f.default_factory())
        self.__post_init__()
        self.params, self.mission_executor, self.messages, self.flights = (params, executor,
                                                                           messages, flights)
        self._t_s = t_s
        self.say(5, "autopilot restarted (reboot command): flight logic reset, parameters "
                    "and mission kept")
        return RESULT_ACCEPTED, "rebooted"

    def terminate(self) -> tuple[int, str]:
        """MAV_CMD_DO_FLIGHTTERMINATION: motors off at once, in the air too (the vehicle
        falls), latched as in PX4: no arming, forced or not, until the autopilot restarts (or
        reboots: :meth:`reboot`)."""
        self.failsafe = "flight terminated"
        if self.armed:
            self._disarm("flight termination: motors cut")
        else:
            self.say(2, "flight termination: arming locked until a restart or reboot")
        return RESULT_ACCEPTED, "flight terminated"

    def request_arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        """Arm or disarm (``force``: 21196, no checks). A refusal that may pass later (the
        preflight checks, the mode, the mission's fence, a disarm in flight) is
        TEMPORARILY_REJECTED, as PX4 answers it; after a flight termination, DENIED (only a
        restart lifts it)."""
        if arm and self.failsafe == "flight terminated":
            return RESULT_DENIED, "flight terminated: restart or reboot the autopilot to arm"
        if arm:
            if self.armed:
                return RESULT_ACCEPTED, "already armed"
            if not force:
                ok, why = self.preflight_ok()
                if not ok:
                    return RESULT_TEMPORARILY_REJECTED, why
            if self.mode in (Mode.RTL, Mode.LAND):  # as PX4: these modes cannot be armed in
                return RESULT_TEMPORARILY_REJECTED, (
                    f"arming denied: mode {self.mode.name} is not armable (select HOLD, "
                    f"POSCTL, TAKEOFF or MISSION)")
            if self.mode == Mode.MISSION:  # arming starts the mission: it must be inside
                why = self.mission_fence_violation(self._home_if_armed_now())
                if why:
                    return RESULT_TEMPORARILY_REJECTED, why
            self.armed = True
            self.flights += 1
            self.home_enu_m = self._home_if_armed_now()
            self._hold_here()
            if self.mode == Mode.TAKEOFF and self._takeoff_alt_m is not None:
                # NAV_TAKEOFF came before the arm (PX4 and QGC do it in this order): climb now
                self.target = np.array([self._pos[0], self._pos[1],
                                        self.home_enu_m[2] + self._takeoff_alt_m])
            self._takeoff_alt_m = None
            self.say(6, "armed")
            return RESULT_ACCEPTED, "armed"
        if not self.armed:
            return RESULT_ACCEPTED, "already disarmed"
        if not force and self.landed not in (LandedState.ON_GROUND,):
            return RESULT_TEMPORARILY_REJECTED, "disarm refused in flight (force with 21196)"
        self._disarm("disarmed")
        return RESULT_ACCEPTED, "disarmed"

    def request_mode(self, mode: Mode) -> tuple[int, str]:
        if self.failsafe == "flight terminated" and mode != Mode.POSITION:
            return RESULT_DENIED, "flight terminated: restart or reboot the autopilot"
        if mode == self.mode and self._final_descent:  # selected again while it lands: as is
            return RESULT_ACCEPTED, f"mode {mode.name} (landing)"
        if mode in (Mode.MISSION, Mode.OFFBOARD, Mode.TAKEOFF, Mode.ORBIT) \
                and not self.estimate_ok:
            # as PX4: no flight that needs a position without one (the loss failsafe lands)
            return RESULT_TEMPORARILY_REJECTED, f"mode {mode.name}: no position estimate"
        if mode == Mode.MISSION:
            if self.mission_executor is None or not self.mission_executor.has_mission():
                return RESULT_DENIED, "no mission uploaded"
            home = self.home_enu_m if self.armed else self._home_if_armed_now()
            why = self.mission_fence_violation(home)
            if why:
                return RESULT_DENIED, why
            on_ground = self.landed == LandedState.ON_GROUND
            self.mission_executor.start(
                self._t_s, self._pos,
                climb_first_z_m=home[2] + self.params.takeoff_alt_m if on_ground else None)
        if mode == Mode.OFFBOARD and self.trajectory is None:
            if self._t_s - self._offboard_last_s > 1.0 or self._offboard_sp is None:
                return RESULT_DENIED, "offboard: no SET_POSITION_TARGET setpoint stream"
            self._enter(Mode.OFFBOARD)
            self._apply_offboard(*self._offboard_sp)
            return RESULT_ACCEPTED, "mode OFFBOARD"
        if mode == Mode.TAKEOFF:
            return self.request_takeoff(self.params.takeoff_alt_m, allow_disarmed=True)
        if mode == Mode.ORBIT:
            if self.mode == Mode.ORBIT:
                return RESULT_ACCEPTED, "mode ORBIT"
            # as ArduCopter's CIRCLE: about a centre one default radius ahead, clockwise
            yaw = float(self._eul[2])
            centre = self.R[cl.R_POS:cl.R_POS + 3].copy() if self.armed else self._pos.copy()
            centre[0:2] += orb.RADIUS_DEFAULT_M * np.array([math.cos(yaw), math.sin(yaw)])
            return self.request_orbit(centre[0:2], None, orb.RADIUS_DEFAULT_M)
        self._enter(mode)
        return RESULT_ACCEPTED, f"mode {mode.name}"

    def request_takeoff(self, alt_m: float | None = None, *,
                        allow_disarmed: bool = False) -> tuple[int, str]:
        """Climb to ``alt_m`` above home (None: ``takeoff_alt_m``). ``allow_disarmed``: on the
        ground and disarmed, select TAKEOFF and climb at the arm (PX4's order, which QGC uses:
        NAV_TAKEOFF, then arm); otherwise a disarmed vehicle refuses."""
        if self.failsafe == "flight terminated":
            return RESULT_DENIED, "flight terminated: restart or reboot the autopilot"
        if alt_m is None or not math.isfinite(alt_m) or alt_m <= 0.0:
            alt_m = self.params.takeoff_alt_m
        if alt_m > 50.0:
            return RESULT_DENIED, "takeoff altitude above 50 m"
        if alt_m > self.params.fence_alt_m:
            limit = self.params.fence_alt_m
            return RESULT_DENIED, (f"takeoff {_above(alt_m, limit)} m > GF_MAX_VER_DIST "
                                   f"{limit:g} m")
        if not self.estimate_ok:  # it would climb on dead reckoning
            return RESULT_TEMPORARILY_REJECTED, "takeoff: no position estimate"
        if not self.armed:
            if not allow_disarmed:
                return RESULT_DENIED, "takeoff: not armed"
            if self.landed != LandedState.ON_GROUND:
                return RESULT_DENIED, "takeoff: not on the ground"
            self._enter(Mode.TAKEOFF)
            self._takeoff_alt_m = alt_m
            return RESULT_ACCEPTED, f"takeoff to {alt_m:.2f} m at the arm"
        z = self.home_enu_m[2] + alt_m
        if self._pos[2] > z:
            # as PX4's takeoff: never down to it; the climb is done where the vehicle is (the
            # mode then ends in HOLD)
            self.say(4, f"takeoff: already higher than {alt_m:.2f} m, holding "
                        f"{self._pos[2] - self.home_enu_m[2]:.2f} m")
            z = self._pos[2]
        self.target = np.array([self._pos[0], self._pos[1], z])
        self._enter(Mode.TAKEOFF, keep_target=True)
        return RESULT_ACCEPTED, f"takeoff to {z - self.home_enu_m[2]:.2f} m"

    def request_land(self) -> tuple[int, str]:
        if not self.armed:
            return RESULT_DENIED, "land: not armed"
        self._enter(Mode.LAND)
        return RESULT_ACCEPTED, "landing"

    def request_rtl(self) -> tuple[int, str]:
        if not self.armed:
            return RESULT_DENIED, "RTL: not armed"
        self._enter(Mode.RTL)
        return RESULT_ACCEPTED, "returning to launch"

    def _home_if_armed_now(self) -> np.ndarray:
        """The home an arm now would set (:meth:`request_arm`): the one a ground station set,
        else here."""
        if self._home_from_user is not None:
            return self._home_from_user.copy()
        return self._here_as_home()

    def _here_as_home(self) -> np.ndarray:
        home = self._pos.copy()
        if self.landed == LandedState.ON_GROUND:
            home[2] = 0.0
        return home

    def request_set_home(self, pos_enu_m=None) -> tuple[int, str]:
        """MAV_CMD_DO_SET_HOME: home below here (``pos_enu_m`` None; needs a position
        estimate) or below ``pos_enu_m`` (ENU about the origin, m; its height is not used; the
        GCS link has checked it against the mission limits), on the ground (module doc).
        Refused when the vehicle (with a position estimate), or in flight its target or the
        mission it flies, would be outside the geofence about the new home; an arm is refused
        while the vehicle is outside it (:meth:`preflight_ok`). Kept across armings."""
        if pos_enu_m is None:
            if not self.estimate_ok:
                return RESULT_TEMPORARILY_REJECTED, "set home: no position estimate"
            home = self._pos.copy()
        else:
            home = np.array(pos_enu_m, dtype=float).reshape(3)
            if not np.all(np.isfinite(home[0:2])):
                return RESULT_DENIED, "set home: the position must be finite"
        home[2] = 0.0  # on the ground: home altitude = origin altitude
        why = self._fence_about_new_home(home)
        if why:
            return RESULT_DENIED, f"set home refused: {why}"
        self._home_from_user = home.copy()
        self.home_enu_m = home
        text = f"home set: {home[0]:.2f} m east, {home[1]:.2f} m north of the origin, on the ground"
        self.say(6, text)
        return RESULT_ACCEPTED, text

    def _fence_about_new_home(self, home: np.ndarray) -> str:
        """Why home cannot move to ``home``: the vehicle (where an estimate says it is), in
        flight also the target it flies to and, flying a mission, the mission (every item, as
        when MISSION is selected) would be outside the geofence about it ("" when nothing
        would)."""
        if self.estimate_ok or self.armed:
            why = self.fence_violation(_not_below(self._pos, home), home)
            if why:
                return f"vehicle outside its geofence ({why})"
        if not self.armed:
            return ""
        if self.mode in (Mode.POSITION, Mode.HOLD, Mode.TAKEOFF, Mode.OFFBOARD) \
                and not self.landing and self.trajectory is None:
            # (RTL flies to home, LAND down, MISSION its items, an experiment its trajectory)
            why = self.fence_violation(_not_below(self.target, home), home)
            if why:
                return f"target outside its geofence ({why})"
        if self.mode == Mode.MISSION:
            why = self.mission_fence_violation(home)
            if why:
                return f"mission outside its geofence ({why})"
        if self.mode == Mode.ORBIT and self.orbit is not None:
            why = self.orbit_fence_violation(self.orbit.center_enu_m, self.orbit.radius_m, home)
            if why:
                return f"orbit outside its geofence ({why})"
        return ""

    def orbit_fence_violation(self, centre_enu_m, radius_m: float, home_enu_m=None) -> str:
        """Why a circle of ``radius_m`` about ``centre_enu_m`` (at its height) is not inside
        the geofence about home (or ``home_enu_m``) all round: its point farthest from home
        ("" when inside)."""
        home = self.home_enu_m if home_enu_m is None else home_enu_m
        far = np.array(centre_enu_m, dtype=float)
        away = far[0:2] - home[0:2]
        n = math.hypot(away[0], away[1])
        far[0:2] += radius_m * (away / n if n > 1e-9 else np.array([1.0, 0.0]))
        return self.fence_violation(far, home)

    def mission_fence_violation(self, home_enu_m=None, items=None) -> str:
        """Why the stored mission (or ``items``, a mission about to replace it) leaves the
        geofence about ``home_enu_m`` (default: home): its first item outside, "" when every
        item is inside (module doc). A NAV_TAKEOFF climbs where the vehicle is (its height is
        checked), a NAV_LAND descends to the ground (its horizontal position); ArduPilot's home
        row is not flown."""
        ex = self.mission_executor
        if ex is None:
            return ""
        home = self.home_enu_m if home_enu_m is None else np.asarray(home_enu_m, dtype=float)
        for seq, command, pos in ex.flown_positions(items):
            pos = np.array(pos, dtype=float)
            if command == _NAV_TAKEOFF:
                pos[0:2] = home[0:2]
            # MISSION_ITEM_INT rounds a ground-level item to about 1 cm below home
            if command == _NAV_LAND or pos[2] < home[2]:
                pos[2] = home[2]
            why = self.fence_violation(pos, home)
            if why:
                return f"mission item {seq}: {why}"
        return ""

    def outside_fence(self) -> str:
        """Why the vehicle, where its estimate places it, is outside the geofence about home
        ("" when inside, or without an estimate); on the ground a little below home is on
        it."""
        if not self.estimate_ok:
            return ""
        return self.fence_violation(_not_below(self._pos, self.home_enu_m))

    def fence_violation(self, pos_enu_m, home_enu_m=None) -> str:
        """Why ``pos_enu_m`` is outside the geofence about home (or ``home_enu_m``; "" when
        inside or on it); short, so that a STATUSTEXT with a prefix stays one message (50
        characters)."""
        p = self.params
        pos = np.asarray(pos_enu_m, dtype=float)
        home = self.home_enu_m if home_enu_m is None else home_enu_m
        if not np.all(np.isfinite(pos)):
            return "position not finite"
        dist = math.hypot(pos[0] - home[0], pos[1] - home[1])
        height = float(pos[2] - home[2])
        if dist > p.fence_radius_m:
            return f"{_above(dist, p.fence_radius_m)} m > GF_MAX_HOR_DIST {p.fence_radius_m:g} m"
        if height > p.fence_alt_m:
            return f"{_above(height, p.fence_alt_m)} m up > GF_MAX_VER_DIST {p.fence_alt_m:g} m"
        if height < -1e-3:
            return f"{-height:.3g} m below home"
        return ""

    def offboard_setpoint(self, pos_enu_m=None, vel_enu_m_s=None, acc_enu_m_s2=None,
                          yaw_rad: float | None = None,
                          yaw_rate_rad_s: float | None = None) -> tuple[str, str]:
        """A SET_POSITION_TARGET_* setpoint, already in ENU, per axis as PX4 takes it: an axis
        with a position (finite) flies to it; an axis without one (NaN) and with a velocity
        flies at that velocity; an axis with neither holds its target. None: the sender uses
        no such field at all. Acceleration is checked but not used as feed-forward (the
        setpoint shaper makes its own); an acceleration-only setpoint, or one that uses no
        field, is refused. Returns ``(SP_*, reason)``: applied in OFFBOARD, held (remembered,
        nothing moves) in every other mode, refused with the reason when a value is beyond
        ``OFFBOARD_MAX_*`` or a position outside the fence. (Whether a used field is finite
        is the sender's check: :mod:`autopilot.gcs.offboard`.)"""
        pos = None if pos_enu_m is None else np.asarray(pos_enu_m, dtype=float).copy()
        vel = None if vel_enu_m_s is None else np.asarray(vel_enu_m_s, dtype=float).copy()
        acc = None if acc_enu_m_s2 is None else np.asarray(acc_enu_m_s2, dtype=float)
        for vec, what, limit in ((vel, "velocity", OFFBOARD_MAX_VEL_M_S),
                                 (acc, "acceleration", OFFBOARD_MAX_ACC_M_S2)):
            if vec is None:
                continue
            used = vec[np.isfinite(vec)]
            if len(used) < np.count_nonzero(~np.isnan(vec)):
                return SP_REFUSED, f"offboard refused: {what} not finite"
            if len(used) and float(np.max(np.abs(used))) > limit:
                return SP_REFUSED, f"offboard refused: {what} beyond {limit:g}"
        if pos is not None and np.any(np.isinf(pos)):
            return SP_REFUSED, "offboard refused: position not finite"
        if yaw_rad is not None and not (math.isfinite(yaw_rad)
                                        and abs(yaw_rad) <= OFFBOARD_MAX_YAW_RAD):
            return SP_REFUSED, "offboard refused: yaw not finite or beyond 4 pi"
        if yaw_rate_rad_s is not None and not (math.isfinite(yaw_rate_rad_s)
                                               and abs(yaw_rate_rad_s) <= OFFBOARD_MAX_YAW_RATE):
            return SP_REFUSED, "offboard refused: yaw rate not finite or beyond 4 pi/s"
        if yaw_rad is not None:
            yaw_rate_rad_s = None  # an angle wins over a rate (PX4)
        pos_axes = np.zeros(3, bool) if pos is None else np.isfinite(pos)
        vel_axes = (np.zeros(3, bool) if vel is None else np.isfinite(vel)) & ~pos_axes
        if (not pos_axes.any() and not vel_axes.any() and yaw_rad is None
                and yaw_rate_rad_s is None):
            return SP_REFUSED, ("offboard refused: acceleration only" if acc is not None and
                                np.isfinite(acc).any() else "offboard refused: no field used")
        if pos_axes.any():
            full = np.where(pos_axes, pos, self.target)  # the fence sees the whole target
            why = self.fence_violation(full)
            if why:
                return SP_REFUSED, f"offboard refused: {why}"
            pos = np.where(pos_axes, pos, np.nan)
        else:
            pos = None
        vel = np.where(vel_axes, vel, np.nan) if vel_axes.any() else None
        self._offboard_last_s = self._t_s
        self._offboard_sp = (pos, vel, yaw_rad, yaw_rate_rad_s)
        if self.mode != Mode.OFFBOARD or self.trajectory is not None:
            return SP_HELD, ""
        self._apply_offboard(pos, vel, yaw_rad, yaw_rate_rad_s)
        return SP_APPLIED, ""

    def _apply_offboard(self, pos, vel, yaw_rad, yaw_rate_rad_s=None) -> None:
        """Make a checked offboard setpoint (NaN: an axis it leaves) the target."""
        if pos is not None:
            self.target = np.where(np.isfinite(pos), pos, self.target)
        self._offboard_vel = vel
        self._offboard_yaw_rate = yaw_rate_rad_s
        if yaw_rad is not None:
            self.yaw_sp_rad = yaw_rad

    def manual_input(self, forward: float, right: float, up: float, yaw_right: float) -> None:
        """MANUAL_CONTROL sticks (each clipped to [-1, 1]; ``up`` 0 is hover throttle), flown
        in POSITION as PX4's POSCTL flies them: velocities in the heading's frame, a yaw rate
        (module constants ``MANUAL_*``); in other modes they change nothing."""
        self._sticks = tuple(min(1.0, max(-1.0, float(v)))
                             for v in (forward, right, up, yaw_right))
        self._sticks_t_s = self._t_s

    def _manual_update(self, t_s: float, dt_s: float) -> None:
        """POSITION with sticks: while a stick is out of its deadzone the target leads at the
        stick velocity (the offboard velocity loop, inside the fence and above home); when
        they centre or go stale the vehicle brakes to the stop point and holds there (as
        when the mode is selected). On the ground only the throttle acts (a climb is a
        take-off): as PX4, the vehicle neither slides nor turns there."""
        fresh = t_s - self._sticks_t_s <= MANUAL_TIMEOUT_S
        fwd, right, up, yaw = (self._sticks if fresh else (0.0, 0.0, 0.0, 0.0))

        def shaped(v: float) -> float:  # the deadzone, the rest rescaled to [0, 1]
            return 0.0 if abs(v) <= MANUAL_DEADZONE else \
                math.copysign((abs(v) - MANUAL_DEADZONE) / (1.0 - MANUAL_DEADZONE), v)

        fwd, right, up, yaw = shaped(fwd), shaped(right), shaped(up), shaped(yaw)
        if self.landed == LandedState.ON_GROUND:
            fwd = right = yaw = 0.0
            up = max(up, 0.0)
        if fwd == right == up == yaw == 0.0:
            if self._stick_flying:  # released: brake to the stop point, hold there
                self._stick_flying = False
                pos, vel = self.R[cl.R_POS:cl.R_POS + 3], self.R[cl.R_VEL:cl.R_VEL + 3]
                self.target = self._stop_point(pos, vel)
                self.target[2] = max(self.target[2], float(self.home_enu_m[2]))
                self.shaper.reset(pos, vel)
            return
        self._stick_flying = True
        xy_max, up_max, down_max = (self.speed_limits() if self.speed_cmd else
                                    (self.params.xy_speed_m_s, self.params.climb_speed_m_s,
                                     self.params.land_speed_m_s))
        psi = float(self._eul[2])
        c, s = math.cos(psi), math.sin(psi)
        v = np.array([fwd * c + right * s, fwd * s - right * c, 0.0]) * xy_max
        h = math.hypot(v[0], v[1])
        if h > xy_max:
            v[0:2] *= xy_max / h
        v[2] = up * (up_max if up > 0.0 else down_max)
        self._velocity_target(v)
        if yaw != 0.0:  # (yaw right: clockwise seen from above, ENU yaw decreasing)
            y = self.yaw_sp_rad - yaw * MANUAL_YAW_RATE * dt_s
            self.yaw_sp_rad = math.atan2(math.sin(y), math.cos(y))

    def _offboard_velocity_target(self) -> None:
        self._velocity_target(self._offboard_vel)

    def _velocity_target(self, v: np.ndarray) -> None:
        """Axes under velocity control (finite ``v``, ENU m/s): the target leads the shaper
        by what makes it move at that velocity (3 v / w: its jerk is then 3 w^2 (v_sp - v) -
        3 w a, a well-damped velocity loop; at v_sp = 0 it brakes to a stop), kept inside the
        geofence and above home (a velocity cannot fly the vehicle out of the fence or into
        the ground: it stops at the boundary)."""
        w = self.params.shaper_bandwidth_rad_s
        lead = np.where(np.isfinite(v), self.shaper.pos + 3.0 * np.nan_to_num(v) / w,
                        self.target)
        p, home = self.params, self.home_enu_m
        R = p.fence_radius_m
        d = lead[0:2] - home[0:2]
        if math.hypot(d[0], d[1]) > R:
            # stop where the line from the reference toward the lead meets the fence (a
            # radial clamp would slide the target round the circle)
            a = self.shaper.pos[0:2] - home[0:2]
            step = d - a
            aa, ab, bb = a @ a, a @ step, step @ step
            if aa >= R * R or bb <= 0.0:  # (at or beyond the fence already: radially)
                lead[0:2] = home[0:2] + d * (R / math.hypot(d[0], d[1]))
            else:
                k = (-ab + math.sqrt(ab * ab - bb * (aa - R * R))) / bb  # in (0, 1)
                lead[0:2] = home[0:2] + a + k * step
        lead[2] = min(max(lead[2], home[2]), home[2] + p.fence_alt_m)
        self.target = lead

    def request_reposition(self, pos_enu_m, yaw_enu_rad: float | None = None,
                           speed_m_s: float | None = None) -> tuple[int, str]:
        """Fly to ``pos_enu_m`` and hold there (HOLD; MAVLink DO_REPOSITION), turning to
        ``yaw_enu_rad`` (None: keep the heading) at ground speed ``speed_m_s`` (None: as now;
        :meth:`change_speed`). The caller checks the fence."""
        if not self.armed or self.landed == LandedState.ON_GROUND:
            return RESULT_DENIED, "reposition: not flying"
        self.target = np.asarray(pos_enu_m, dtype=float).copy()
        self._enter(Mode.HOLD, keep_target=True)
        if yaw_enu_rad is not None:
            self.yaw_sp_rad = math.atan2(math.sin(yaw_enu_rad), math.cos(yaw_enu_rad))
        if speed_m_s is not None:
            self.change_speed("xy", speed_m_s)
        return RESULT_ACCEPTED, "holding at the new position"

    def request_orbit(self, center_xy_enu_m=None, alt_enu_m: float | None = None,
                      radius_m: float | None = None, speed_m_s: float | None = None,
                      yaw_behaviour: int | None = None,
                      sweep_rad: float | None = None) -> tuple[int, str]:
        """Fly a circle (ORBIT; MAVLink DO_ORBIT). ``radius_m`` signed as MAVLink's (positive
        clockwise seen from above); each None is the current orbit's value when orbiting, else
        the default: the centre (x, y ENU) where the reference is, the height the reference's,
        radius :data:`autopilot.orbit.RADIUS_DEFAULT_M` clockwise, speed
        :data:`autopilot.orbit.SPEED_DEFAULT_M_S`, yaw front to the centre, forever
        (``sweep_rad`` 0). The whole circle must lie inside the geofence. A speed above
        :func:`autopilot.orbit.max_speed_m_s` is flown at that speed (and said so)."""
        if self.failsafe == "flight terminated":
            return RESULT_DENIED, "flight terminated: restart or reboot the autopilot"
        if not self.armed or self.landed == LandedState.ON_GROUND:
            return RESULT_DENIED, "orbit: not flying"
        if not self.estimate_ok:
            return RESULT_TEMPORARILY_REJECTED, "orbit: no position estimate"
        cur = self.orbit if self.mode == Mode.ORBIT else None
        ref = self.R[cl.R_POS:cl.R_POS + 3]
        if radius_m is None:
            r, clockwise = ((cur.radius_m, cur.clockwise) if cur is not None
                            else (orb.RADIUS_DEFAULT_M, True))
        elif not math.isfinite(radius_m) or not (orb.RADIUS_MIN_M <= abs(radius_m)
                                                 <= orb.RADIUS_MAX_M):
            return RESULT_DENIED, (f"orbit: radius {radius_m:g} m, not within "
                                   f"{orb.RADIUS_MIN_M:g}-{orb.RADIUS_MAX_M:g} m")
        else:
            r, clockwise = abs(float(radius_m)), radius_m > 0.0
        if speed_m_s is None:
            v = cur.requested_speed_m_s if cur is not None else orb.SPEED_DEFAULT_M_S
        elif not math.isfinite(speed_m_s) or speed_m_s == 0.0:
            return RESULT_DENIED, f"orbit: velocity {speed_m_s:g} m/s, not finite and not 0"
        else:
            v = abs(float(speed_m_s))
            if speed_m_s < 0.0:  # as PX4: a negative speed turns the other way
                clockwise = not clockwise
        if yaw_behaviour is None or yaw_behaviour == orb.YAW_UNCHANGED:
            yb = cur.yaw_behaviour if cur is not None else orb.YAW_FRONT_TO_CENTER
        elif yaw_behaviour not in orb.YAW_NAMES:
            return RESULT_DENIED, f"orbit: yaw behaviour {yaw_behaviour} unknown (0-5)"
        else:
            yb = int(yaw_behaviour)
        if sweep_rad is None:
            sweep = cur.sweep_rad if cur is not None else 0.0
        elif not math.isfinite(sweep_rad) or sweep_rad < 0.0:
            return RESULT_DENIED, f"orbit: orbits (param4) {sweep_rad:g} rad, not 0 or above"
        else:
            sweep = float(sweep_rad)
        centre = np.array([0.0, 0.0, 0.0])
        centre[0:2] = (center_xy_enu_m if center_xy_enu_m is not None
                       else cur.center_enu_m[0:2] if cur is not None else ref[0:2])
        centre[2] = (alt_enu_m if alt_enu_m is not None
                     else cur.center_enu_m[2] if cur is not None else ref[2])
        if not np.all(np.isfinite(centre)):
            return RESULT_DENIED, "orbit: centre not finite"
        why = self.orbit_fence_violation(centre, r)
        if why:
            return RESULT_DENIED, f"orbit refused: {why}"
        height = float(centre[2] - self.home_enu_m[2])
        if height < orb.MIN_HEIGHT_M:
            return RESULT_DENIED, (f"orbit: {height:.2f} m above home, below "
                                   f"{orb.MIN_HEIGHT_M:g} m")
        xy_limit = self.speed_limits()[0] if self.speed_cmd else self.params.xy_speed_m_s
        flown = orb.max_speed_m_s(r, xy_limit)
        new = orb.Orbit(centre, r, clockwise, min(v, flown), yb, sweep, requested_speed_m_s=v)
        if cur is not None and new.same_circle(cur):
            new.continue_from(cur)
            new.swept_rad = cur.swept_rad if sweep == cur.sweep_rad else 0.0
            # a heading to hold is the one the command finds (MAVLink: "when message
            # received"), unless the behaviour stays as it was
            new.initial_yaw_rad = (cur.initial_yaw_rad if yb == cur.yaw_behaviour
                                   else self.yaw_sp_rad)
        else:
            new.initial_yaw_rad = self.yaw_sp_rad
            self._enter(Mode.ORBIT, keep_target=True)
        self.orbit = new
        said = (f"orbit: r {r:.3g} m {'clockwise' if clockwise else 'counter-clockwise'}, "
                f"{min(v, flown):.2g} m/s")
        if v > flown:
            said += f" (asked {v:.2g}: the limit)"
        self.say(6, said)
        return RESULT_ACCEPTED, said

    def _orbit_update(self, dt_s: float, xy_speed: float, up_speed: float) -> None:
        """One step of ORBIT (:mod:`autopilot.orbit`): the approach through the shaper, then
        the circle, whose horizontal state the shaper follows (a switch out continues from
        it), the height always through the shaper."""
        o, w = self.orbit, self.params.shaper_bandwidth_rad_s
        # (a DO_CHANGE_SPEED in the orbit changes the speed flown, as everywhere else)
        o.speed_m_s = min(o.requested_speed_m_s, orb.max_speed_m_s(o.radius_m, xy_speed))
        if not o.on_circle:
            self.target = o.entry_point(self.shaper.pos, float(self._eul[2]))
            self.shaper.step(self.target, dt_s, w, xy_speed, up_speed)
            if o.arrived(self.shaper.pos, self.shaper.vel, self.target):
                o.start_on_circle(self.shaper.pos, self.shaper.vel)
        else:
            pos, vel, acc = o.step(dt_s)
            self.target = np.array([pos[0], pos[1], o.center_enu_m[2]])
            self.shaper.step(self.target, dt_s, w, math.inf, up_speed)
            self.shaper.pos[0:2], self.shaper.vel[0:2], self.shaper.acc[0:2] = pos, vel, acc
        self.yaw_sp_rad = o.yaw_step_rad(self.shaper.pos, self.yaw_sp_rad, dt_s)
        if o.done:
            self.say(6, "orbit: done, holding")
            self.R[cl.R_POS:cl.R_POS + 3] = self.shaper.pos
            self.R[cl.R_VEL:cl.R_VEL + 3] = self.shaper.vel
            # hold at the stop point of the motion (as LAND: no overshoot, no coming back)
            self.target = self.shaper.pos.copy()
            self.target[0:2] = self._stop_point(self.shaper.pos, self.shaper.vel)[0:2]
            self._enter(Mode.HOLD, keep_target=True)

    def take_over_in_flight(self, E: np.ndarray) -> None:
        """A (re)started autopilot that finds the vehicle flying: arm and hold where it is
        (the commander's view of the state is refreshed from ``E`` first: a valid estimate,
        the caller's condition for the take-over)."""
        self.estimate_ok = True
        self._pos[:] = E[cl.E_POS:cl.E_POS + 3]
        self._vel[:] = E[cl.E_VEL:cl.E_VEL + 3]
        self.armed = True
        self.flights += 1
        self.home_enu_m = np.array([self._pos[0], self._pos[1], 0.0])
        self.landed = LandedState.IN_AIR
        self.R[:] = 0.0
        self.R[cl.R_POS:cl.R_POS + 3] = self._pos
        self.R[cl.R_VEL:cl.R_VEL + 3] = self._vel
        self.yaw_sp_rad = float(E[cl.E_EUL + 2])  # holding the heading it has, too
        self.R[cl.R_YAW] = self.yaw_sp_rad
        self._enter(Mode.HOLD)
        self.target = self._pos.copy()
        self.say(4, "autopilot (re)started in flight: holding position")

    def start_trajectory(self, fn: TrajectoryFn, t0_s: float | None = None) -> None:
        """Follow ``fn(t - t0, R)`` in OFFBOARD (experiments, e.g. the paper's helix)."""
        self.trajectory = fn
        self.trajectory_t0_s = self._t_s if t0_s is None else t0_s
        self._enter(Mode.OFFBOARD, keep_target=True)

    # --------------------------------------------------------------------- state machine
    def _hold_here(self) -> None:
        self.target = self._pos.copy()
        if self.landed == LandedState.ON_GROUND:
            self.target[2] = self._pos[2]
        self.shaper.reset(self._pos, self._vel if self.armed else (0, 0, 0))

    def _stop_point(self, pos_enu_m, vel_enu_m_s) -> np.ndarray:
        """Where the shaper, restarted at ``pos_enu_m`` moving at ``vel_enu_m_s`` with no
        acceleration, comes to rest without overshoot when aimed there: pos + 2 v / w."""
        return (np.asarray(pos_enu_m, dtype=float)
                + 2.0 * np.asarray(vel_enu_m_s, dtype=float) / self.params.shaper_bandwidth_rad_s)

    def _enter(self, mode: Mode, keep_target: bool = False) -> None:
        self._stick_flying = False  # (sticks fly from the target set here, when deflected)
        if mode != Mode.ORBIT:
            self.orbit = None
        if mode != Mode.OFFBOARD:
            self.trajectory = None
            self._offboard_vel = None
            self._offboard_yaw_rate = None
        if mode != Mode.TAKEOFF:
            self._takeoff_alt_m = None
        if not keep_target and mode in (Mode.POSITION, Mode.HOLD, Mode.LAND):
            self.target = self._pos.copy()
            if self.armed and (mode == Mode.LAND or self.landed != LandedState.ON_GROUND):
                # as PX4, land (and in the air hold) at the stop point: where braking from the
                # reference's velocity ends. The shaper, restarted below from (R pos, R vel)
                # with no acceleration, reaches R pos + 2 v / w without overshoot or coming
                # back (PX4's Loiter brakes to its stop point too)
                self.target[0:2] = self._stop_point(self.R[cl.R_POS:cl.R_POS + 3],
                                                    self.R[cl.R_VEL:cl.R_VEL + 3])[0:2]
        if self._final_descent:
            self._final_descent = False
            self._end_mission_landing()
        if self.mode != mode:
            self.say(6, f"mode {mode.name}")
        self.mode = mode
        # continue the shaper from the current reference so modes switch smoothly
        self.shaper.reset(self.R[cl.R_POS:cl.R_POS + 3] if self.armed else self._pos,
                          self.R[cl.R_VEL:cl.R_VEL + 3] if self.armed else (0, 0, 0))

    def _mission_handover(self, done) -> None:
        """The mission executor ended (``True``: HOLD) or hands over (``Mode.LAND``: its
        NAV_LAND, landed in MISSION; ``Mode.RTL``): continue from its last reference, where it
        came to rest."""
        self.target = self.R[cl.R_POS:cl.R_POS + 3].copy()
        self.yaw_sp_rad = float(self.R[cl.R_YAW])
        if done == Mode.LAND:
            self._begin_final_descent()
            return
        self._enter(done if isinstance(done, Mode) else Mode.HOLD, keep_target=True)

    def _begin_final_descent(self) -> None:
        """Land the mission's NAV_LAND in MISSION from ``target`` (the shaper, idle while the
        mission wrote the reference, restarts from it; RTL's own landing continues its shaper)."""
        self._final_descent = True
        self.say(6, "landing")
        self.shaper.reset(self.R[cl.R_POS:cl.R_POS + 3], self.R[cl.R_VEL:cl.R_VEL + 3])

    def _end_mission_landing(self) -> None:
        """The landing of a mission's NAV_LAND ended without a touchdown: that item is not
        reached (MISSION resumes at it)."""
        ex = self.mission_executor
        if ex is not None and ex.landing:
            ex.landing_ended()

    def _disarm(self, why: str) -> None:
        self._end_mission_landing()  # a no-op after the touchdown, which reached the item
        self._final_descent = False
        self.armed = False
        self.orbit = None  # (ORBIT_EXECUTION_STATUS stops with it)
        self._sticks, self._stick_flying = None, False
        # the next arming is a new flight even when it comes before the next update (a
        # ground station that re-arms at once): its auto-disarm starts from "never off the
        # ground" (update sees armings as edges of this flag)
        self._was_armed = False
        self.trajectory = None
        self.mode = Mode.POSITION
        self.speed_cmd.clear()  # DO_CHANGE_SPEED lasts one flight
        self._gcs_loss_acted = False  # a next flight without a ground station meets it again
        if self.failsafe in ("numerical fault", "controller fault"):  # nothing left to
            self.failsafe = ""                                             # protect: may arm
        self.say(6, why)

    def numerical_fault(self) -> None:
        """The flight core produced a non-finite command or estimate and was reset: failsafe
        "numerical fault", landing (disarm when already on the ground). It ends with the
        disarm."""
        if self.failsafe != "numerical fault":
            self.failsafe = "numerical fault"
            self.say(2, "failsafe: non-finite estimate or motor command, controller reset, "
                        "landing")
        self._land_now()

    def controller_fault(self, why: str) -> None:
        """The user's controller failed (``why``: it raised, or returned no valid command) and
        the built-in cascade flies in its place: failsafe "controller fault", landing (disarm
        when already on the ground). It ends with the disarm; the next arming gives the
        user's controller a fresh start (its ``reset``)."""
        if self.failsafe != "controller fault":
            self.failsafe = "controller fault"
            self.say(2, f"failsafe: {why}; the built-in controller flies, landing")
        self._land_now()

    def _land_now(self) -> None:
        if not self.armed:
            return
        if self.landed == LandedState.ON_GROUND:
            self._disarm("failsafe: disarmed on the ground")
        elif self.mode != Mode.LAND:
            self._enter(Mode.LAND)

    #: DO_CHANGE_SPEED's kinds -> the parameter that is their limit (and default)
    SPEED_LIMIT_PARAMS = {"xy": "xy_speed_m_s", "up": "climb_speed_m_s",
                          "land": "land_speed_m_s"}

    def change_speed(self, kind: str, speed_m_s: float | None) -> float:
        """DO_CHANGE_SPEED: fly at ``speed_m_s`` (``kind``: "xy" ground, "up" climb, "land"
        descent) until the disarm, as PX4 changes its cruise speed, not the parameter; None
        goes back to the parameter. A speed above the parameter (the limit) is the limit.
        Returns the speed now in force."""
        limit = float(getattr(self.params, self.SPEED_LIMIT_PARAMS[kind]))
        if speed_m_s is None:
            self.speed_cmd.pop(kind, None)
            return limit
        self.speed_cmd[kind] = float(speed_m_s)
        return min(float(speed_m_s), limit)

    def speed_limits(self) -> tuple[float, float, float]:
        """(ground, climb, descent) speed now (m/s): DO_CHANGE_SPEED's, at most the
        parameter's (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, MPC_LAND_SPEED)."""
        p, cmd = self.params, self.speed_cmd
        out = []
        for kind, attr in self.SPEED_LIMIT_PARAMS.items():
            limit = float(getattr(p, attr))
            out.append(min(cmd[kind], limit) if kind in cmd else limit)
        return out[0], out[1], out[2]

    def last_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity (ENU, m, m/s) and Euler angles (rad) of the estimate the last
        :meth:`update` read (copies)."""
        return self._pos.copy(), self._vel.copy(), self._eul.copy()

    def update(self, t_s: float, dt_s: float, E: np.ndarray, estimate_ok: bool) -> np.ndarray:
        """Advance the mode logic; returns the reference R (valid while armed)."""
        self._t_s = t_s
        self.estimate_ok = estimate_ok
        self._pos[:] = E[cl.E_POS:cl.E_POS + 3]
        self._vel[:] = E[cl.E_VEL:cl.E_VEL + 3]
        self._eul[:] = E[cl.E_EUL:cl.E_EUL + 3]
        p = self.params
        self._update_landed(t_s, dt_s)
        self._update_failsafes(t_s)
        self._update_auto_disarm(t_s)
        if not self.armed:
            self.R[:] = 0.0
            self.R[cl.R_POS:cl.R_POS + 3] = self._pos
            self.shaper.reset(self._pos)
            return self.R

        mode = self.mode
        if mode == Mode.OFFBOARD and self.trajectory is not None:
            self.trajectory(t_s - self.trajectory_t0_s, self.R)
            return self.R
        if mode == Mode.MISSION and self.mission_executor is not None \
                and not self._final_descent:
            done = self.mission_executor.reference(t_s, self.R)
            if done:  # True: the mission ended; Mode.LAND / Mode.RTL: hand-over
                self._mission_handover(done)
            return self.R
        if mode == Mode.OFFBOARD and t_s - self._offboard_last_s > 1.0:
            self.say(4, "offboard setpoints lost: HOLD")
            self._enter(Mode.HOLD)
        if mode == Mode.TAKEOFF and abs(self._pos[2] - self.target[2]) < 0.05 \
                and abs(self.shaper.pos[2] - self.target[2]) < 0.01:
            self._enter(Mode.HOLD, keep_target=True)
        if mode == Mode.RTL and not self._final_descent:
            rtl_z = max(self.home_enu_m[2] + p.rtl_alt_m, self.shaper.pos[2])
            at_home = math.hypot(*(self.shaper.pos[0:2] - self.home_enu_m[0:2])) < 0.05
            if at_home:
                self.target = np.array([self.home_enu_m[0], self.home_enu_m[1], rtl_z])
                if math.hypot(*(self._pos[0:2] - self.home_enu_m[0:2])) < 0.1:
                    self._final_descent = True  # land over home, still in RTL (PX4)
                    self.say(6, "landing")
            elif abs(self.shaper.pos[2] - rtl_z) > 0.05:
                self.target = np.array([self.shaper.pos[0], self.shaper.pos[1], rtl_z])
            else:
                self.target = np.array([self.home_enu_m[0], self.home_enu_m[1], rtl_z])
        if self.landing:
            # descend at the landing speed below the current reference, until touchdown
            self.target = np.array([self.target[0], self.target[1], self.shaper.pos[2] - 1.0])
            ex = self.mission_executor
            if self.landed == LandedState.ON_GROUND and ex is not None and ex.landing:
                ex.touched_down()  # the mission's NAV_LAND is reached at touchdown (PX4)
            if self.landed == LandedState.ON_GROUND and self._landed_since is not None \
                    and t_s - self._landed_since > p.landed_disarm_s:
                self._disarm("landed: disarmed")
                return self.R
        if mode == Mode.POSITION and self._sticks is not None:
            self._manual_update(t_s, dt_s)
        if mode == Mode.OFFBOARD:
            if self._offboard_vel is not None:
                self._offboard_velocity_target()
            if self._offboard_yaw_rate is not None:
                y = self.yaw_sp_rad + self._offboard_yaw_rate * dt_s
                self.yaw_sp_rad = math.atan2(math.sin(y), math.cos(y))
        xy_speed, up_speed, land_speed = (self.speed_limits() if self.speed_cmd else
                                          (p.xy_speed_m_s, p.climb_speed_m_s, p.land_speed_m_s))
        vz = land_speed if self.landing else up_speed
        if mode == Mode.ORBIT and self.orbit is not None:
            self._orbit_update(dt_s, xy_speed, vz)
        else:
            self.shaper.step(self.target, dt_s, p.shaper_bandwidth_rad_s, xy_speed, vz)
        self.R[cl.R_POS:cl.R_POS + 3] = self.shaper.pos
        self.R[cl.R_VEL:cl.R_VEL + 3] = self.shaper.vel
        self.R[cl.R_ACC:cl.R_ACC + 3] = self.shaper.acc
        self.R[cl.R_YAW] = self.yaw_sp_rad
        return self.R

    def _update_landed(self, t_s: float, dt_s: float) -> None:
        on_ground = self._pos[2] < 0.03 and abs(self._vel[2]) < 0.15
        if on_ground:
            if self._landed_since is None:
                self._landed_since = t_s
            if self.landing or not self.armed or self.landed == LandedState.ON_GROUND:
                self.landed = LandedState.ON_GROUND
        else:
            self._landed_since = None
            if self.armed:
                self.landed = (LandedState.LANDING if self.landing else
                               LandedState.TAKEOFF if self.taking_off else LandedState.IN_AIR)
        if self.armed and self.landing and on_ground:
            self.landed = LandedState.ON_GROUND

    #: off the ground: this high above home since the arming (m)
    AIRBORNE_HEIGHT_M = 0.1
    #: a reference this close to home's height means the vehicle is sent to the ground (m)
    GROUNDED_REFERENCE_M = 0.05
    #: ... and it is at rest there when it and its reference move slower than this (m/s)
    GROUNDED_SPEED_M_S = 0.1

    def _update_auto_disarm(self, t_s: float) -> None:
        """PX4's auto-disarm outside a landing: on the ground after a flight with the
        reference at the ground (an offboard setpoint, a reposition or a waypoint at 0 m)
        for ``landed_disarm_s``; or never off the ground since the arming for
        ``preflight_disarm_s`` (COM_DISARM_PRFLT; 0 = never)."""
        if self.armed and not self._was_armed:
            self._armed_at_s = t_s
            self._airborne_since_arm = False
        self._was_armed = self.armed
        if not self.armed or self.landing:  # a landing disarms itself (update)
            return
        p = self.params
        height = float(self._pos[2] - self.home_enu_m[2])
        if height > self.AIRBORNE_HEIGHT_M:
            self._airborne_since_arm = True
        on_ground = self._landed_since is not None  # (_update_landed: low and still)
        if self._airborne_since_arm:
            if not on_ground:  # (the common case in flight: nothing more to look at)
                return
            ref_h = float(self.R[cl.R_POS + 2] - self.home_enu_m[2])
            # at rest: not moving over the ground, nor sent anywhere (a mission leg skimming a
            # 0 m waypoint is not a landing)
            still = (math.hypot(self._vel[0], self._vel[1]) < self.GROUNDED_SPEED_M_S
                     and math.hypot(self.R[cl.R_VEL], self.R[cl.R_VEL + 1])
                     < self.GROUNDED_SPEED_M_S)
            if not still:
                self._landed_since = None  # the time on the ground counts from rest
            elif (ref_h < self.GROUNDED_REFERENCE_M
                    and t_s - self._landed_since > p.landed_disarm_s):
                self.landed = LandedState.ON_GROUND
                self._disarm("landed: disarmed (on the ground, sent to the ground)")
        elif (p.preflight_disarm_s > 0.0 and on_ground
              and t_s - self._armed_at_s > p.preflight_disarm_s):
            self._disarm(f"disarmed: no takeoff within {p.preflight_disarm_s:g} s of arming "
                         f"(COM_DISARM_PRFLT)")

    def _update_attitude_failure(self, t_s: float) -> None:
        """Cut the motors of an armed vehicle that has been beyond an attitude limit
        (``fail_roll_deg``, ``fail_pitch_deg``) for the trigger time (module doc).

        The time beyond either limit is summed over an episode that ends only once the
        attitude has stayed within both for the trigger time: a tumbling vehicle, whose
        angles pass the limits again and again (Euler angles share one flip between roll and
        pitch), is caught as a held tilt is. The trigger time is that of the limits passed
        in the episode (``fail_roll_trigger_s`` / ``fail_pitch_trigger_s``; the shorter when
        both)."""
        last_t, self._att_last_t_s = self._att_last_t_s, t_s
        if not self.armed:
            self._end_attitude_episode()
            return
        p = self.params
        roll_deg = math.degrees(abs(float(self._eul[0])))
        pitch_deg = math.degrees(abs(float(self._eul[1])))
        axes = set()
        if 0.0 < p.fail_roll_deg < roll_deg:
            axes.add("R")
        if 0.0 < p.fail_pitch_deg < pitch_deg:
            axes.add("P")
        open_ = self._att_last_beyond_s is not None
        if axes:
            if open_ and last_t is not None:
                self._att_beyond_s += t_s - last_t
            self._att_axes |= axes
            self._att_last_beyond_s = t_s
        if not self._att_axes:
            return
        trigger_s = min(p.fail_roll_trigger_s if a == "R" else p.fail_pitch_trigger_s
                        for a in self._att_axes)
        if not axes:
            if t_s - self._att_last_beyond_s >= trigger_s:
                self._end_attitude_episode()  # within the limits long enough: recovered
            return
        if self._att_beyond_s + 1e-9 >= trigger_s:
            limits = " / ".join(f"FD_FAIL_{a} {p.fail_roll_deg if a == 'R' else p.fail_pitch_deg:g}"
                                for a in ("R", "P") if a in self._att_axes)
            self.say(2, f"failsafe: attitude failure (roll {roll_deg:.0f} deg, pitch "
                        f"{pitch_deg:.0f} deg: beyond {limits} deg for "
                        f"{self._att_beyond_s:.2f} s): motors cut")
            self._disarm("attitude failure: disarmed")
            self._end_attitude_episode()

    def _end_attitude_episode(self) -> None:
        self._att_beyond_s = 0.0
        self._att_last_beyond_s = None
        self._att_axes = set()

    def _update_failsafes(self, t_s: float) -> None:
        p = self.params
        self._update_attitude_failure(t_s)
        if not self.estimate_ok:
            if self._est_lost_since is None:
                self._est_lost_since = t_s
            lost_for = t_s - self._est_lost_since
            if self.armed and lost_for > p.sensor_loss_timeout_s and self.failsafe != "sensor loss":
                self.failsafe = "sensor loss"
                self.say(2, "failsafe: motion capture lost, landing on dead reckoning")
                if self.landed == LandedState.ON_GROUND:
                    self._disarm("failsafe: disarmed on the ground")
                else:
                    self._enter(Mode.LAND)
            if self.armed and lost_for > p.sensor_loss_cut_s:
                self._disarm("failsafe: no estimate for too long, motors cut")
        else:
            if self.failsafe == "sensor loss":
                self.say(5, "motion capture restored")
                self.failsafe = ""
            self._est_lost_since = None
        if self.gcs_lost and self.armed and p.gcs_loss_action:
            action = {1: Mode.HOLD, 2: Mode.RTL, 3: Mode.LAND}.get(p.gcs_loss_action)
            on_ground = self.landed == LandedState.ON_GROUND
            if self.failsafe != "gcs loss":
                self.failsafe = "gcs loss"
                self._gcs_loss_acted = False
                self.say(2, f"failsafe: GCS lost, {action.name if action else 'no action'}"
                            + (" (on the ground: when it lifts off)" if on_ground else ""))
            # the action is for a vehicle off the ground: one armed on the ground while the
            # ground station is lost meets it as it lifts (before, it was never taken then)
            if action is not None and not on_ground and not self._gcs_loss_acted:
                self._gcs_loss_acted = True
                self._enter(action)
        if not self.gcs_lost and self.failsafe == "gcs loss":
            self.failsafe = ""
