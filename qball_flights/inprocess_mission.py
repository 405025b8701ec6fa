"""The in-process twin of ``qball-paper-flight``: the same mission, scenario and clock as the
flight through the processes, with function calls where the processes exchange datagrams.

What the processes do, and what the twin does instead:

* qball-sitl: the same :class:`~sitl.simulation.Simulator` (configuration, seed) and the same
  :class:`~sitl.simcontrol.SimControl` (flight clock, wind onset and gust in flight time, SIM_*
  values rounded to float32 as PARAM_SET and COMMAND_LONG carry them); one HIL step = the
  physics steps of one control period with the motor command of the answer (zero thrust while
  disarmed), one truth row per step.
* qball-autopilot: the same flight core, commander and mission executor, one control step per
  sensor frame; the sensor frame is the simulator's sensor array itself (the HIL link carries it
  as float32: the only difference between the two flights, ~1e-7 m).
* the ground station: the mission goes through MISSION_ITEM_INT (packed and parsed with
  pymavlink, exactly the items the vehicle stores); while the simulator's clock is held at
  ``hold_at_s`` it is stored, the vehicle armed and the mission started; the run ends at the
  disarm (the simulator's hold on disarm).

So the twin of a paper-flight equals it to the float32 rounding of the HIL link, and a test can
check that the flight through the processes adds nothing of its own (no wall-clock time, no
lost or doubled step).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from autopilot.commander import Commander, CommanderParams, Mode
from autopilot.control import layout as cl
from autopilot.external_core import controller_gains, make_flight_core
from autopilot.mission.executor import attach_executor
from autopilot.mission.items import StoredItem, result_name, validate_mission
from gcs_tools.mission_client import item_to_message
from gcs_tools.missionfile import Mission
from sitl import layout as sl
from sitl.simcontrol import GUST_FLIGHT_TIME, SimControl
from sitl.params import SimConfig
from qball_common.flightlog import FlightLog
from qball_common.geodesy import DEFAULT_ORIGIN
from qball_common.mavwire import f32 as _f32
from sitl.simulation import Simulator

__all__ = ["MissionFlight", "fly_mission_inprocess", "stored_items"]

ORIGIN = DEFAULT_ORIGIN.as_tuple()  # qball-autopilot's default origin (lat, lon, alt AMSL)


@dataclass
class MissionFlight:
    """The twin's result: truth rows as qball-sitl writes them (one per HIL step, from t = 0 to
    the disarm) and what the autopilot computed at each step."""
    log: FlightLog
    t_arm_s: float
    t_disarm_s: float | None
    ref_enu_m: np.ndarray  # (n, 3) the controller's reference at each step (after it)
    est_enu_m: np.ndarray  # (n, 3) its position estimate
    err_m: np.ndarray  # (n, 3) the controller's error r_d - r (ERR_X/Y/Z of the telemetry)
    ctrl_t_s: np.ndarray  # (n,) sim time of each control step


def stored_items(mission: Mission, sysid: int = 1) -> list[StoredItem]:
    """The items the vehicle stores for ``mission``: each packed as the ground station sends it
    (MISSION_ITEM_INT) and parsed back as the vehicle receives it."""
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)
    out = []
    for seq, item in enumerate(mission.items):
        buf = item_to_message(tx, item, seq, sysid, 1).pack(tx)
        out.append(StoredItem.from_msg(rx.decode(bytearray(buf))))
    return out


def fly_mission_inprocess(mission: Mission, cfg: SimConfig, *, controller: str = "rbf",
                          hold_at_s: float = 2.0, wind: bool = True,
                          wind_onset_s: float = 15.0, gust_at_s: float | None = 20.0,
                          gust_peak_m_s: float = 3.0, gust_dir_from_deg: float | None = None,
                          gust_rise_s: float = 0.5, gust_hold_s: float = 1.0,
                          control_rate_hz: float = 250.0,
                          max_sim_s: float = 600.0) -> MissionFlight:
    """Fly ``mission`` as ``qball-paper-flight`` does (see the module doc). ``wind``:
    False sets SIM_WIND_SPD 0 (``--wind none``). Raises RuntimeError when the vehicle refuses the
    mission, the arming or the start, or has not disarmed after ``max_sim_s``."""
    sim = Simulator(cfg)
    ctl = SimControl(sim)
    # the ground station's settings, as PARAM_SET / COMMAND_LONG carry them (float32)
    dir_from = ctl.get("SIM_WIND_DIR") if gust_dir_from_deg is None else gust_dir_from_deg
    dir_from = _f32(_f32(dir_from) % 360.0)
    ok, why = (ctl.set("SIM_WIND_T0", _f32(wind_onset_s)) if wind
               else ctl.set("SIM_WIND_SPD", 0.0))
    if not ok:
        raise RuntimeError(why)
    if gust_at_s is not None:
        ctl.gust(_f32(gust_peak_m_s), dir_from, _f32(gust_rise_s), _f32(gust_hold_s),
                 _f32(gust_at_s), GUST_FLIGHT_TIME)

    core = make_flight_core(controller, controller_gains(controller), control_rate_hz)
    commander = Commander(CommanderParams())
    executor = attach_executor(commander, ORIGIN)
    items = stored_items(mission)

    n_sub = int(round(cfg.sim.physics_rate_hz / control_rate_hz))
    n_max = int(math.ceil(max_sim_s * control_rate_hz))
    rows = np.empty((n_max, sim.X.shape[0]))
    aux = np.empty((n_max, sim.aux.shape[0]))
    u_log = np.empty((n_max, 4))
    ref = np.empty((n_max, 3))
    est = np.empty((n_max, 3))
    err = np.empty((n_max, 3))
    t_ctrl = np.empty(n_max)
    u_off = np.zeros(4)
    S = sim.read_sensor_array().copy()
    est_ok = False
    started = False
    t_arm = None
    t_disarm = None
    k = 0
    while k < n_max:
        t = sim.t_s
        if not started and t >= hold_at_s - 1e-9:
            # the clock stands at hold_at_s: upload, arm, start (what paper-flight sends)
            result, reason = validate_mission(items)
            if result != mavlink.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"mission rejected: {result_name(result)} {reason}")
            executor.store.replace(items)
            for what, (r, why) in (("arming", commander.request_arm(True)),
                                   ("mission start", commander.request_mode(Mode.MISSION))):
                if r != mavlink.MAV_RESULT_ACCEPTED:
                    raise RuntimeError(f"the vehicle refused the {what}: {why}")
            started = True
        R = commander.update(t, core.dt_s, core.E, est_ok)
        est_ok = core.step(S, R, commander.armed)
        armed = commander.armed
        ctl.clock.set_armed(armed, t)  # what the answer's armed flag tells the simulator
        if armed and t_arm is None:
            t_arm = t
        t_ctrl[k] = t
        ref[k] = R[0:3]
        est[k] = core.E[0:3]
        err[k] = core.D[cl.D_ERR:cl.D_ERR + 3]
        u = core.u if armed else u_off
        S = sim.step_and_read(u, n_sub)
        rows[k] = sim.X
        aux[k] = sim.aux
        u_log[k] = u
        k += 1
        if t_arm is not None and not armed:
            t_disarm = t
            break  # the simulator holds on the disarm: the run ends here
    else:
        raise RuntimeError(f"the vehicle had not disarmed after {max_sim_s:g} s of sim time")
    log = FlightLog(t_s=rows[:k, sl.X_STEP] * cfg.dt_s, state=rows[:k].copy(), aux=aux[:k].copy(), u=u_log[:k].copy())
    return MissionFlight(log=log, t_arm_s=t_arm, t_disarm_s=t_disarm, ref_enu_m=ref[:k].copy(),
                         est_enu_m=est[:k].copy(), err_m=err[:k].copy(),
                         ctrl_t_s=t_ctrl[:k].copy())


def twin_truth_metrics(flight: MissionFlight, windows, telemetry_hz: float = 50.0) -> dict:
    """The "truth vs reference" metrics of ``qball-gcs report`` for the twin, computed as the
    report computes them from a paper-flight's logs: the reference is the telemetry's
    LOCAL_POSITION_NED + ERR_* (float32, sampled on the sim-time grid of ``telemetry_hz``, what
    paper-flight asks for) interpolated at the truth rows; flight time from the arming."""
    from gcs_tools.report import _total_swing_deg, window_metrics
    from gcs_tools.verdict import rope_loaded

    t = flight.ctrl_t_s
    period = 1.0 / telemetry_hz
    on_grid = np.abs(t / period - np.round(t / period)) < 1e-6
    armed = (t >= flight.t_arm_s) & (t < (flight.t_disarm_s if flight.t_disarm_s is not None
                                          else math.inf))
    k = on_grid & armed
    t_ref = np.round(t[k] * 1000.0) / 1000.0  # time_boot_ms
    ref = flight.est_enu_m[k].astype(np.float32).astype(np.float64) + \
        flight.err_m[k].astype(np.float32).astype(np.float64)
    lg = flight.log
    inside = (lg.t_s >= t_ref[0]) & (lg.t_s <= t_ref[-1])
    ts = lg.t_s[inside]
    ref_i = np.stack([np.interp(ts, t_ref, ref[:, i]) for i in range(3)], axis=1)
    swing = lg.swing_angles_rad[inside]
    loaded = rope_loaded(lg.aux[inside])
    swing[~loaded] = np.nan
    return window_metrics(ts - flight.t_arm_s, ref_i - lg.pos_enu_m[inside], ts - flight.t_arm_s,
                          _total_swing_deg(swing), windows, loaded)
