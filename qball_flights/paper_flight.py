"""``qball-paper-flight``: the paper's scenario flown over MAVLink, end to end (the main job).

    qball-paper-flight [--free-ports] [--out DIR] [--controller bks|adp|rbf|MODULE:NAME] [--wind LEVEL] ...

1. Starts ``qball-sitl`` (the paper's wind configuration, a truth log) and
   ``qball-autopilot`` (the chosen controller, a tlog) as child processes, on the default
   ports of instance ``i`` (HIL 4560+i, sim-control 14560+i, GCS 14550+i / 18570+i) or, with
   ``--free-ports``, on free ports chosen here (after a first run's compile; when another
   program takes one before the process meant for it binds it, both are started again on
   newly chosen ports, :data:`qball_common.net.PORT_TAKEN_TRIES` times in all).
2. Connects like QGC (listens where the autopilot sends its telemetry), asks for 50 Hz
   NAMED_VALUE_FLOAT and LOCAL_POSITION_NED (a finer reference for the report), uploads the
   paper's spiral mission (``missions/paper_spiral.plan``), arms and flies it
   (:func:`gcs_tools.fly.fly`), lands and waits for the disarm.
3. The scenario's clock is the paper's: flight time t = 0 at arming, when the take-off starts.
   The simulator places the wind's onset (SIM_WIND_T0 = 15 s of flight time) and the 1-cos gust
   (MAV_CMD_USER_1 at flight time ``--gust-at``) on its own clock, counted from the arming it
   sees in the autopilot's answers.
   The flight is reproducible: qball-sitl runs with ``--hold-at 2 --hold-on-disarm``. Its
   clock stops at sim time :data:`HOLD_AT_S`; while it stands still this tool uploads the
   mission, arms and starts it, then releases the clock (SIM_HOLD = 0). The vehicle arms on
   the frame of t = 2 s exactly, flies the mission (take-off to landing) on its own, and the
   simulator holds again at the disarm, so the truth log ends at the same step whenever the
   processes are stopped. Same seed, same inputs: the same truth log, byte for byte, and the
   same ``table.json`` at any ``--speed``.
4. Stops both processes and writes the error table (``table.md``, ``table.json``), the
   figures and the logs (``flight.tlog``, ``truth.bin``, ``sitl.log``, ``autopilot.log``) to
   ``--out``, and prints the table. A flight that leaves its mission (a failsafe: the
   vehicle lands where it is; the vehicle's reason is quoted) is reported all the same, from
   its landing, and its verdict is FAILED with that reason.

Exit codes: 0 when the flight's verdict is ok or not judged (a mission that does not cover
[5, 35] s), 1 when it FAILED (and on a fault of the run itself), 2 for bad input.

The simulator runs unpaced (``--speed max``) by default: sim time advances as fast as the
autopilot answers. How long it took is in ``run.json`` (wall time, speed), kept out of the
table so that the table depends on nothing but the flight.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from qball_common import cliargs as ca
from qball_common import jit_cache, shipped
from qball_common.controllers import DEFAULT_CONTROLLER
from qball_common.net import PORT_TAKEN_TRIES, free_udp_ports, says_port_taken, wait_udp_bound
from qball_common.ports import ports_for_instance
from qball_common.proctree import ChildProcess as Child
from qball_common.wind import GUST_TIME_MAX_S, setting_help
from qball_common.wording import exited
from qball_flights.precompile import precompile
from sitl.params import ConfigError, load_config

from gcs_tools.errors import check_output_dir, print_error, run_command
from gcs_tools.fly import Console, FlyOptions, MissionInterrupted, fly, wait_until
from gcs_tools.mavclient import (Connection, Endpoint, GcsError, InputError, LinkTimeout,
                                 param_read, param_set, request_interval, result_name)
from gcs_tools.missionfile import MissionFileError, load_mission
from gcs_tools.report import DEFAULT_WINDOWS, build_report, load_flight, markdown_table, \
    parse_windows, write_outputs
from gcs_tools.wind import When, gust, set_wind

__all__ = ["PaperFlightOptions", "build_parser", "main", "run_paper_flight", "REPO_ROOT"]

PROG = "qball-paper-flight"

REPO_ROOT = Path(__file__).resolve().parents[1]
WIND_CONFIGS = {"weak": "paper_weak.toml", "strong": "paper_strong.toml", "none": None}
#: sim time at which the simulator holds its clock for the upload, arming and start: the
#: estimator has converged on the ground by then (motion capture at 100 Hz)
HOLD_AT_S = 2.0
#: sim seconds a vehicle that left its mission (a failsafe) is given to land and disarm
LANDED_WAIT_S = 120.0
_TELEMETRY_HZ = {mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 50.0,
                 mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0}
#: what the flight does not need decoded here (it is all in the tlog): spares a CPU core that
#: the simulator and the autopilot are using
_NOT_DECODED = frozenset({mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
                          mavlink.MAVLINK_MSG_ID_ATTITUDE,
                          mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                          mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                          mavlink.MAVLINK_MSG_ID_GPS_RAW_INT})


@dataclass
class PaperFlightOptions:
    out_dir: Path = Path("results") / "sitl"
    controller: str = DEFAULT_CONTROLLER
    wind: str = "strong"
    wind_onset_s: float = 15.0  # flight time
    gust_at_s: float | None = 20.0  # flight time; None: no gust
    gust_peak_m_s: float = 3.0
    gust_dir_from_deg: float | None = None  # None: where the mean wind comes from
    gust_rise_s: float = 0.5
    gust_hold_s: float = 1.0
    speed: str = "max"
    free_ports: bool = False
    instance: int = 0
    mission: Path | None = None  # default: missions/paper_spiral.plan (or the generator)
    sim_config: Path | None = None  # default: configs/paper_<wind>.toml
    seed: int = 0
    windows: list = field(default_factory=lambda: list(DEFAULT_WINDOWS))
    startup_timeout_s: float = 120.0  # wall: the first start compiles the numba kernels
    plots: bool = True
    quiet: bool = False


def _default_mission(path: Path | None):
    from gcs_tools.spiral import spiral_mission

    if path is None:
        try:
            path = shipped.find("missions", "paper_spiral.plan")
        except FileNotFoundError:  # a package installed without its data files
            return spiral_mission(), "the paper's spiral (generated)"
    try:
        path = shipped.resolve(path, "missions")
    except FileNotFoundError as exc:
        raise InputError(f"--mission {exc}") from None
    try:
        return load_mission(path), str(path)
    except MissionFileError as exc:
        raise InputError(str(exc)) from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _wind_level(opts: PaperFlightOptions, sim_config: Path | None) -> str | None:
    """The paper's wind level the flight flies: ``--wind``'s, or with ``--sim-config`` the
    level whose shipped configuration that is (None for another file: its wind is its own);
    ``none`` whatever the file (the flight is calm: the simulator's mean wind is set to 0)."""
    if opts.sim_config is None or opts.wind == "none":
        return opts.wind
    for level, name in WIND_CONFIGS.items():
        if name is None:
            continue
        try:
            if shipped.find("configs", name).samefile(sim_config):
                return level
        except (FileNotFoundError, OSError):
            continue
    return None


def _sim_config(opts: PaperFlightOptions) -> Path | None:
    """The simulator's config file, checked here as qball-sitl would check it: an invalid one
    stops the main job before anything starts or is written (exit code 2)."""
    if opts.sim_config is not None:
        try:
            path = shipped.resolve(opts.sim_config, "configs")
        except FileNotFoundError as exc:
            raise InputError(f"--sim-config {exc}") from None
        if not path.is_file():
            raise InputError(f"--sim-config {path}: no such file")
        try:
            load_config(path)
        except ConfigError as exc:
            raise InputError(f"--sim-config {exc}") from None
        return path
    name = WIND_CONFIGS[opts.wind]
    if name is None:
        return None
    try:
        return shipped.find("configs", name)
    except FileNotFoundError as exc:
        raise InputError(f"the {opts.wind} wind's configuration: {exc}; give --sim-config "
                         f"FILE") from None


def _wait_remote(conn: Connection, children: list[Child], timeout_s: float,
                 free_ports: bool = False) -> None:
    """Wait for the HEARTBEAT of a starting child (which may first compile its kernels); a
    child that exits because its port is in use is told to try ``--free-ports`` unless it
    runs on free ports already."""
    deadline = time.monotonic() + timeout_s
    while True:
        for c in children:
            if not c.alive():
                tail = c.tail()
                hint = (" (ports in use? try --free-ports)"
                        if not free_ports and says_port_taken(tail) else "")
                raise GcsError(f"{c.name} {exited(c.proc.returncode)} at start-up: "
                               f"{tail}{hint}")
        conn.refused = False
        try:
            conn.connect(min(1.0, max(0.05, deadline - time.monotonic())))
            return
        except LinkTimeout:
            if time.monotonic() >= deadline:
                raise GcsError(f"no HEARTBEAT from the {conn.name} on {conn.endpoint} within "
                               f"{timeout_s:g} s of starting it") from None


def _wait_held(sim: Connection, vehicle: Connection, children: list[Child],
               timeout_s: float) -> None:
    """Wait until the simulator's clock stands at :data:`HOLD_AT_S` (SIM_HOLD reads 1)."""
    deadline = time.monotonic() + timeout_s
    while True:
        for c in children:
            if not c.alive():
                raise GcsError(f"{c.name} {exited(c.proc.returncode)}: {c.tail()}")
        if param_read(sim, "SIM_HOLD") == 1.0:
            return
        if time.monotonic() >= deadline:
            raise GcsError(f"the simulator's clock did not reach t = {HOLD_AT_S:g} s within "
                           f"{timeout_s:g} s of starting the autopilot")
        vehicle.drain(0.1)


def _children(opts: PaperFlightOptions, sim_config: Path | None, hil_port: int, sim_port: int,
              link_port: int, gcs_port: int, tlog: Path, truth: Path,
              out_dir: Path) -> list[Child]:
    """The simulator and the autopilot of the flight, on these ports (not started)."""
    py = sys.executable
    i = opts.instance
    sitl_argv = [py, "-m", "sitl.cli", "--instance", str(i), "--speed", opts.speed,
                 "--hil-port", str(hil_port), "--sim-port", str(sim_port),
                 "--seed", str(opts.seed), "--truth-log", str(truth),
                 "--hold-at", f"{HOLD_AT_S:g}", "--hold-on-disarm"]
    if sim_config is not None:
        sitl_argv += ["--config", str(sim_config)]
    ap_argv = [py, "-m", "autopilot.cli", "--instance", str(i), "--controller", opts.controller,
               "--speed", opts.speed, "--sitl", f"127.0.0.1:{hil_port}",
               "--gcs-port", str(link_port), "--out", f"127.0.0.1:{gcs_port}",
               "--tlog", str(tlog)]
    return [Child("qball-sitl", sitl_argv, out_dir / "sitl.log"),
            Child("qball-autopilot", ap_argv, out_dir / "autopilot.log")]


def _start_children(opts: PaperFlightOptions, children: list[Child], vehicle: Connection,
                    hil_port: int, sim_port: int, link_port: int):
    """Start the simulator, place the world's changes on its clock, start the autopilot and
    wait for its HEARTBEAT. Returns (the sim-control connection, where the gust comes from
    (deg), the events for the report); GcsError when a child does not come up (the
    connection made here is closed then)."""
    # our autopilot's GCS link only: another vehicle sending to the same port is ignored
    vehicle.expect_from = ("127.0.0.1", link_port)
    events: list[tuple[float, str]] = []
    # the simulator first: its clock stands at 0 until an autopilot connects, so the wind
    # is set up before any sim time passes
    sitl_child, ap_child = children
    sitl_child.start()
    # no socket of ours (each takes an ephemeral port) before the simulator holds the free
    # ports planned for it; a simulator that dies is reported by the wait below
    wait_udp_bound([hil_port, sim_port], sitl_child.alive, opts.startup_timeout_s)
    sim = Connection(Endpoint("udpout", "127.0.0.1", sim_port),
                     name="simulator (qball-sitl sim-control endpoint)")
    try:
        _wait_remote(sim, [sitl_child], opts.startup_timeout_s, opts.free_ports)
        dir_from = opts.gust_dir_from_deg
        if dir_from is None:
            dir_from = param_read(sim, "SIM_WIND_DIR")
        # the world's changes, placed on the simulator's clock in flight time before anything
        # flies: calm until the arming, the mean wind from t = wind onset, the gust
        if opts.wind == "none":
            set_wind(sim, speed_m_s=0.0)
        else:
            set_wind(sim, t0_s=opts.wind_onset_s)
            events.append((opts.wind_onset_s, "wind on"))
        if opts.gust_at_s is not None:
            gust(sim, peak_m_s=opts.gust_peak_m_s, dir_from_deg=dir_from,
                 rise_s=opts.gust_rise_s, hold_s=opts.gust_hold_s, when=When(opts.gust_at_s))
            events.append((opts.gust_at_s, f"gust {opts.gust_peak_m_s:g} m/s"))
        ap_child.start()
        _wait_remote(vehicle, children, opts.startup_timeout_s, opts.free_ports)
    except BaseException:
        sim.close()
        raise
    return sim, dir_from, events


def run_paper_flight(opts: PaperFlightOptions, out=None, err=None) -> int:
    """Fly the scenario and write the results; returns the exit code (see the module doc).
    GcsError subclasses propagate to the caller after the processes are stopped."""
    out = out or sys.stdout
    err = err or sys.stderr
    wall0 = time.monotonic()
    if opts.wind not in WIND_CONFIGS:
        raise InputError(f"--wind must be one of {', '.join(WIND_CONFIGS)}, got {opts.wind!r}")
    mission, mission_name = _default_mission(opts.mission)
    sim_config = _sim_config(opts)
    wind = _wind_level(opts, sim_config)
    out_dir = opts.out_dir
    check_output_dir(out_dir)  # (bad input, exit 2: before anything is started)
    tlog, truth = out_dir / "flight.tlog", out_dir / "truth.bin"
    for stale in (tlog, truth):
        if stale.exists():
            stale.unlink()
    console = Console(out=err, quiet=opts.quiet)
    i = opts.instance

    # the ground station's port first: a clash is reported before anything starts
    if opts.free_ports:
        vehicle = Connection(Endpoint("udpin", "127.0.0.1", 0), want_sysid=1 + i,
                             ignore_ids=_NOT_DECODED, name="autopilot (qball-autopilot)")
        gcs_port = vehicle.sock.getsockname()[1]
        vehicle.endpoint = Endpoint("udpin", "127.0.0.1", gcs_port)
    else:
        gcs_port = ports_for_instance(i).gcs_out
        vehicle = Connection(Endpoint("udpin", "127.0.0.1", gcs_port), want_sysid=1 + i,
                             ignore_ids=_NOT_DECODED, name="autopilot (qball-autopilot)")
    children: list[Child] = []
    sim = None
    t_arm: list[float] = []
    wall_armed: list[float] = []  # wall clock (monotonic) at the arming
    previous = signal.signal(signal.SIGTERM, _raise_interrupt) \
        if _main_thread() else None
    try:
        # a first run (empty or stale kernel cache) compiles both processes' kernels here, in
        # parallel worker processes, and says so; the processes then load them from the cache.
        # Before the free ports are chosen: they are not left unbound for the compile's time
        if jit_cache.announce(("sitl", "autopilot"), PROG, stream=err):
            precompile()
        for attempt in range(1, PORT_TAKEN_TRIES + 1):
            if opts.free_ports:
                hil_port, sim_port, link_port = free_udp_ports(3)
            else:
                ports = ports_for_instance(i)
                hil_port, sim_port, link_port = ports.hil, ports.sim, ports.gcs_link
            children[:] = _children(opts, sim_config, hil_port, sim_port, link_port, gcs_port,
                                    tlog, truth, out_dir)
            console.line(f"paper-flight: {opts.controller} controller, "
                         + (f"{wind} wind" if wind else f"the wind of {sim_config.name}") + ", "
                         f"mission {mission_name}, speed {opts.speed}; vehicle on udpin:"
                         f"127.0.0.1:{gcs_port}, sim-control udpout:127.0.0.1:{sim_port}")
            try:
                sim, dir_from, events = _start_children(opts, children, vehicle, hil_port,
                                                        sim_port, link_port)
                break
            except GcsError as exc:
                # a port chosen free taken by another program before our process bound it
                if not (opts.free_ports and attempt < PORT_TAKEN_TRIES
                        and says_port_taken(str(exc))):
                    raise
                console.line(f"note: {exc}; starting again on other free ports")
                for c in reversed(children):
                    c.stop()
                for stale in (tlog, truth):
                    stale.unlink(missing_ok=True)
        for msg_id, hz in _TELEMETRY_HZ.items():
            r = request_interval(vehicle, msg_id, hz)
            if r != mavlink.MAV_RESULT_ACCEPTED:
                console.line(f"note: the autopilot answered {result_name(r)} to a "
                             f"{hz:g} Hz request for message {msg_id}")
        _wait_held(sim, vehicle, children, opts.startup_timeout_s)
        console.line(f"simulator clock held at t = {HOLD_AT_S:g} s: uploading, arming and "
                     f"starting the mission")

        def on_armed(t_s: float) -> None:
            wall_armed.append(time.monotonic())
            t_arm.append(HOLD_AT_S)  # the vehicle arms on the frame of the held sim time
            console.line(f"flight time t = 0 at sim t = {HOLD_AT_S:.3f} s"
                         + (f"; wind from t = {opts.wind_onset_s:g} s"
                            if opts.wind != "none" else "")
                         + (f"; gust {opts.gust_peak_m_s:g} m/s from {dir_from:.0f} deg at "
                            f"t = {opts.gust_at_s:g} s" if opts.gust_at_s is not None else ""))

        def on_started() -> None:
            param_set(sim, "SIM_HOLD", 0.0)  # release the clock: the flight starts

        interrupted = None
        try:
            result = fly(vehicle, mission, FlyOptions(retry_arm=False), console,
                         on_armed=on_armed, on_started=on_started)
        except MissionInterrupted as exc:
            # the vehicle left the mission (a failsafe: it lands where it is): the flight so
            # far is reported, judged failed with the reason
            console.line(f"paper-flight: {exc}")
            interrupted = exc.where + (f" (the vehicle said: {exc.vehicle_said})"
                                       if exc.vehicle_said else "")
            result = exc.result
            try:
                wait_until(vehicle, lambda: not vehicle.state.armed, LANDED_WAIT_S,
                           "the vehicle to land and disarm")
            except GcsError as again:
                console.line(f"note: {again}")
        wall_disarmed = time.monotonic()
        sim_end = vehicle.state.sim_time_s
    finally:
        for c in reversed(children):
            code = c.stop()
            if code not in (0, None, -signal.SIGTERM):
                console.line(f"note: {c.name} {exited(code)}: {c.tail(3)}")
        vehicle.close()
        if sim is not None:
            sim.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    # the wall time of the flight itself, arming to disarm; the start before it (a first run:
    # the kernels' compile) is start_wall_s
    flight_wall_s = wall_disarmed - wall_armed[0]
    start_wall_s = wall_armed[0] - wall0

    data = load_flight(tlog, truth, t0=t_arm[0], t0_label="arming")
    flight = {
        "description": (f"Paper scenario over MAVLink: {opts.controller} controller, "
                        + (f"{wind} wind" if wind else f"the wind of {sim_config.name}")
                        + f" from t = {opts.wind_onset_s:g} s"
                        + (f", gust {opts.gust_peak_m_s:g} m/s from {dir_from:.0f} deg "
                           f"(rise {opts.gust_rise_s:g} s, hold {opts.gust_hold_s:g} s) at "
                           f"t = {opts.gust_at_s:g} s" if opts.gust_at_s is not None else "")
                        + f"; mission {mission_name}."),
        "controller": opts.controller, "wind": wind, "mission": mission_name,
        "seed": opts.seed, "hold_at_sim_s": HOLD_AT_S,
        "sim_config": str(sim_config) if sim_config else None,
        "arm_sim_s": t_arm[0], "mission_start_sim_s": result.start_time_s,
        "mission_complete_sim_s": result.complete_time_s,
        "disarm_sim_s": result.disarm_time_s, "sim_end_s": sim_end,
        "items": result.n_items,
        "nav_items": sum(1 for it in mission.items if it.is_positional),
        "items_reached": len(set(result.reached)),
        "complete": result.how_complete,
        "interrupted": interrupted,
    }
    # the events the flight reached (an interrupted one lands before the wind or the gust)
    end_s = (result.disarm_time_s if result.disarm_time_s is not None else sim_end) - t_arm[0]
    events = [(t, what) for t, what in events if t <= end_s]
    report = build_report(data, opts.windows, controller=opts.controller,
                          wind=None if wind == "none" else wind, events=events, flight=flight)
    # the logs beside the table, by name: the table of a flight is the same wherever it is
    report["tlog"], report["truth"] = tlog.name, truth.name
    verdict = report["verdict"]
    if interrupted is not None:  # a flight that did not fly its mission failed, whatever it
        # covered
        verdict["reasons"] = [interrupted] + (
            verdict["reasons"] if verdict["failed"] else [])
        verdict["failed"] = True
    written = write_outputs(report, data, out_dir, plots=opts.plots, paper_figures=True)
    # how this run went on this machine: not part of the flight, so not in the table
    (out_dir / "run.json").write_text(json.dumps({
        "speed": opts.speed, "flight_wall_s": round(flight_wall_s, 2),
        "start_wall_s": round(start_wall_s, 2), "sim_end_s": sim_end}, indent=2) + "\n",
        encoding="utf-8")
    print(markdown_table(report), file=out, flush=True)
    total_wall_s = time.monotonic() - wall0
    console.line(f"paper-flight: flew {sim_end - t_arm[0]:.1f} s of flight time in "
                 f"{flight_wall_s:.1f} s wall (arming to disarm); {len(written)} files, "
                 f"run.json and the logs in {out_dir} ({total_wall_s:.1f} s in all, "
                 f"{start_wall_s:.1f} s of it before the arming)")
    if verdict["failed"]:  # (not judged, e.g. a short mission: 0)
        console.line(f"paper-flight: the flight FAILED its verdict: "
                     f"{'; '.join(verdict['reasons'])}")
        return 1
    return 0


class _Interrupted(KeyboardInterrupt):
    pass


def _raise_interrupt(signum, frame):
    raise _Interrupted()


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


# ------------------------------------------------------------------------------ command line
def _speed_factor(text: str) -> str:
    v = ca.speed_factor(text)
    return "max" if math.isinf(v) else f"{v:g}"


def _windows(text: str):
    try:
        return parse_windows(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _gust_at(text: str):
    if text.strip().lower() in ("off", "none", "no"):
        return None
    return ca.float_in(0.0, GUST_TIME_MAX_S,
                       what=f"a flight time in [0, {GUST_TIME_MAX_S:g}] s or 'off'")(text)


def build_parser() -> argparse.ArgumentParser:
    p = ca.OneLineParser(
        prog=PROG,
        description="Start qball-sitl (the paper's wind configuration, truth log) and "
                    "qball-autopilot (tlog), upload and fly the paper's spiral mission with "
                    "wind from t = 15 s and a gust, land, stop both, and write the error table "
                    "(Markdown + JSON), figures and logs to --out. Flight time t = 0 at arming "
                    "(the paper's clock).",
        epilog="Exit codes: 0 flown and reported (verdict ok, or not judged), 1 the flight's "
               "verdict is FAILED or the run failed (no answer, a refusal, a process that "
               "died), 2 bad usage or an input that cannot be used, 130 interrupted (SIGINT, "
               "SIGTERM).")
    p.add_argument("--out", type=Path, default=Path("results") / "sitl", metavar="DIR",
                   help="results directory (default results/sitl)")
    p.add_argument("--controller", type=ca.controller, default=DEFAULT_CONTROLLER,
                   metavar="NAME|MODULE:NAME",
                   help="flight controller: bks, adp, rbf (default: RBF-IBKS), or module:Name "
                        "or path/to/file.py:Name (a controller of your own, "
                        "autopilot.control.external)")
    p.add_argument("--wind", choices=("none", "weak", "strong"), default="strong",
                   help="the paper's wind level (default strong: 6.7 m/s + turbulence)")
    p.add_argument("--wind-onset", type=ca.wind_setting("wind", "onset_s"), default=15.0, metavar="T",
                   help=setting_help("wind", "onset_s", "default 15"))
    p.add_argument("--gust-at", type=_gust_at, default=20.0, metavar="T|off",
                   help="flight time of the gust, s, or 'off' (default 20)")
    p.add_argument("--gust-peak", type=ca.wind_setting("gust", "peak_m_s"), default=3.0, metavar="M_S",
                   help=setting_help("gust", "peak_m_s", "default 3"))
    p.add_argument("--gust-dir", type=ca.finite_float, default=None, metavar="DEG",
                   help=setting_help("gust", "direction_from_deg", "default: the mean wind's"))
    p.add_argument("--gust-rise", type=ca.positive_float, default=0.5, metavar="S",
                   help=setting_help("gust", "rise_s", "default 0.5"))
    p.add_argument("--gust-hold", type=ca.nonneg_float, default=1.0, metavar="S",
                   help=setting_help("gust", "hold_s", "default 1"))
    p.add_argument("--speed", type=_speed_factor, default="max", metavar="max|X",
                   help="simulation speed: 'max' (unpaced, default) or a factor of real time")
    p.add_argument("--free-ports", action="store_true",
                   help="run on free loopback ports instead of instance I's default ports "
                        "(chosen again, up to 3 times, when another program takes one first)")
    p.add_argument("--instance", type=ca.instance, default=0, metavar="I",
                   help="instance (ports + I, system id 1 + I; default 0)")
    p.add_argument("--mission", default=None, metavar="FILE",
                   help="mission to fly: a file, or the name of a shipped one such as "
                        "square (default: the shipped paper_spiral.plan)")
    p.add_argument("--sim-config", default=None, metavar="FILE.toml",
                   help="simulator configuration: a file, or the name of a shipped one "
                        "(default: the shipped paper_<wind>.toml)")
    p.add_argument("--seed", type=ca.seed, default=0, metavar="N",
                   help="turbulence and noise seed (default 0): the same seed, the same flight")
    p.add_argument("--windows", type=_windows, default=None, metavar="A:B,...",
                   help="table windows, flight time in s (default 5:35,15:35)")
    p.add_argument("--no-plots", dest="plots", action="store_false", help="no figures")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    return p


def _err(msg: str) -> None:
    print_error(PROG, msg)


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from autopilot.control.external import load_problem_elsewhere
    why = load_problem_elsewhere(args.controller)  # refused at once, not by the autopilot
    if why is not None:
        print_error(PROG, why)
        return 2
    opts = PaperFlightOptions(
        out_dir=args.out, controller=args.controller, wind=args.wind,
        wind_onset_s=args.wind_onset, gust_at_s=args.gust_at, gust_peak_m_s=args.gust_peak,
        gust_dir_from_deg=args.gust_dir, gust_rise_s=args.gust_rise,
        gust_hold_s=args.gust_hold, speed=args.speed, free_ports=args.free_ports,
        instance=args.instance, mission=args.mission, sim_config=args.sim_config,
        seed=args.seed, windows=args.windows or list(DEFAULT_WINDOWS), plots=args.plots,
        quiet=args.quiet)
    return run_command(PROG, lambda: run_paper_flight(opts))


def cli() -> None:
    """The console script: :func:`main`, then exit without waiting for threads a controller
    of the user's own left running (:func:`qball_common.cliargs.exit_console`)."""
    from qball_common.cliargs import exit_console
    exit_console(PROG, main())


if __name__ == "__main__":
    cli()
