"""``qball-gcs``: the ground-station command line of the QBall2 SITL flight stack.

    qball-gcs mission spiral|show|validate|upload|download|clear|set-current ...
    qball-gcs fly [MISSION]          arm, (take off,) fly the mission, land
    qball-gcs arm|disarm|takeoff ALT|land|rtl|hold|mode NAME|orbit RADIUS   one operator command
    qball-gcs wind set|gust|show     the simulator's wind, through its sim-control endpoint
    qball-gcs monitor [--once]       a live one-screen view of the vehicle
    qball-gcs report LOG.tlog        error table and figures of a recorded flight

Endpoints default to instance ``--instance I`` on loopback: the vehicle's telemetry is received
on ``udpin:127.0.0.1:14550+I`` (where qball-autopilot sends it, as QGC and MAVProxy listen),
the simulator's sim-control endpoint is ``udpout:127.0.0.1:14560+I``. Exit codes: 0 success,
1 the operation failed (no answer, a refusal; ``mission validate``: problems found), 2 bad
usage or an input that cannot be used (a file that cannot be read, a mission that ``upload`` or
``fly`` will not send, options ``mission spiral`` will not write), 130 interrupted.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import time
from pathlib import Path

from qball_common import cliargs as ca
from qball_common import mission_limits
from qball_common import ports as P
from qball_common import shipped
from qball_common.controllers import CONTROLLERS
from qball_common.wind import setting_help

from gcs_tools.errors import check_output_dir, print_error, run_command
from qball_common.wording import counted

PROG = "qball-gcs"

_EPILOG_LINK = ("Connection: --connect udpin:HOST:PORT listens where the autopilot sends "
                f"(default udpin:{P.LOOPBACK}:{P.GCS_OUT_BASE_PORT}+I); --connect "
                f"udpout:{P.LOOPBACK}:{P.GCS_LINK_BASE_PORT}+I talks "
                "to the autopilot's own GCS port instead (e.g. while another ground station "
                f"holds {P.GCS_OUT_BASE_PORT}).")


_Parser = ca.OneLineParser  # one-line errors (exit code 2) naming the command


# ------------------------------------------------------------------------------ arg types
# the shared argument types (one module for every console script): qball_common.cliargs
_finite = ca.finite_float
_nonneg = ca.nonneg_float


_setting = ca.wind_setting
_positive = ca.positive_float
_positive_int = ca.positive_int
_floats = ca.float_list


def _endpoint(text: str):
    from gcs_tools.mavclient import parse_endpoint
    try:
        return parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _mode_name(text: str) -> str:
    from gcs_tools.fly import mode_from_name
    try:
        return mode_from_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _windows(text: str):
    from gcs_tools.report import parse_windows
    try:
        return parse_windows(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _t0(text: str):
    if text in ("arm", "sim"):
        return text
    return _nonneg(text)


def _when(text: str):
    from gcs_tools.wind import parse_when
    try:
        return parse_when(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# --------------------------------------------------------------------------------- parser
def _wait_options(p, what: str, default_s: float) -> None:
    p.add_argument("--no-wait", dest="wait", action="store_false",
                   help=f"return after the vehicle's answer instead of waiting {what}")
    p.add_argument("--wait-timeout", type=_positive, default=None, metavar="S",
                   help=f"sim seconds to wait {what} (default {default_s:g})")


#: operator commands: (name, help, what the command waits for)
_OPERATOR = (
    ("arm", "arm the motors (the vehicle's preflight checks may refuse)",
     "until the vehicle reports armed"),
    ("disarm", "disarm the motors (on the ground; --force also in the air)",
     "until the vehicle reports disarmed"),
    ("takeoff", "take off to ALT m above home (disarmed: when armed)",
     "until the vehicle is at the altitude"),
    ("land", "land where it is (it disarms after touchdown)", "until touchdown and disarm"),
    ("rtl", "return to launch: climb, fly home, land",
     "until the vehicle is in AUTO.RTL (or already in AUTO.LAND)"),
    ("hold", "hold the position (PX4 Hold, AUTO.LOITER)", "until the vehicle is in AUTO.LOITER"),
    ("mode", "switch to a PX4 flight mode", "until the vehicle reports the mode"),
    ("orbit", "fly a circle of RADIUS m (MAV_CMD_DO_ORBIT; positive clockwise seen from above)",
     "until the vehicle is in POSCTL.ORBIT"),
)


def _orbit_options(p) -> None:
    """``qball-gcs orbit``'s arguments (gcs_tools.fly.OrbitRequest)."""
    from gcs_tools.fly import ORBIT_YAW
    p.add_argument("radius", type=_signed_radius, metavar="RADIUS",
                   help="m, positive clockwise, negative counter-clockwise (as MAVLink's "
                        "param1); the vehicle takes 0.5-100 m")
    p.add_argument("--speed", type=_positive, default=None, metavar="M_S",
                   help="tangential speed, m/s (default: the current orbit's, or the "
                        "vehicle's 0.5)")
    p.add_argument("--around", type=ca.float_in(-1e4, 1e4), nargs=2, default=None,
                   metavar=("EAST", "NORTH"),
                   help="the centre, m east and north of home (default: where the vehicle "
                        "is, or the current orbit's centre)")
    p.add_argument("--alt", type=ca.float_in(0.0, mission_limits.ALT_MAX_M, lo_open=True),
                   default=None, metavar="ALT", help="height above home, m (default: as now)")
    p.add_argument("--turns", type=_positive, default=None, metavar="N",
                   help="times round, then hold (default: until told otherwise)")
    p.add_argument("--yaw", choices=tuple(ORBIT_YAW), default="centre",
                   help="facing the centre (default), keeping the heading, or along the circle")


def _signed_radius(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value == 0.0:
        raise argparse.ArgumentTypeError(f"must be a finite number of metres, not 0: {text!r}")
    return value


def _operator_parsers(sub, link, quiet) -> None:
    from gcs_tools.fly import OPERATOR_WAIT_S, PX4_MODES
    for name, text, what in _OPERATOR:
        p = sub.add_parser(name, parents=[link, quiet], help=text,
                           description=f"{text[0].upper()}{text[1:]}. Prints the vehicle's "
                                       f"COMMAND_ACK result (and its STATUSTEXT reason when it "
                                       f"refuses: exit 1), then waits {what} (sim time).",
                           epilog=_EPILOG_LINK)
        if name == "disarm":
            p.add_argument("--force", action="store_true",
                           help="disarm even in the air (param2 21196): the vehicle falls")
        elif name == "takeoff":
            p.add_argument("alt", type=ca.float_in(0.0, mission_limits.ALT_MAX_M,
                                                  lo_open=True),
                           metavar="ALT", help=f"metres above home, in (0, "
                                               f"{mission_limits.ALT_MAX_M:g}]")
        elif name == "mode":
            p.add_argument("mode", type=_mode_name, metavar="NAME",
                           help=f"one of {', '.join(PX4_MODES)} (any case; HOLD, RTL, LAND, "
                                f"MISSION, POSITION, ORBIT also work)")
        elif name == "orbit":
            _orbit_options(p)
        _wait_options(p, what, OPERATOR_WAIT_S[name])


def _link_parents() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser,
                             argparse.ArgumentParser]:
    """The shared option groups: the vehicle link, the simulator link and ``--quiet``."""
    link = _Parser(add_help=False)
    g = link.add_argument_group("vehicle link")
    g.add_argument("--instance", type=ca.instance, default=0, metavar="I",
                   help="vehicle instance: default ports offset by I (default 0)")
    g.add_argument("--connect", type=_endpoint, default=None, metavar="ENDPOINT",
                   help="udpin:HOST:PORT or udpout:HOST:PORT (default "
                        f"udpin:{P.LOOPBACK}:{P.GCS_OUT_BASE_PORT}+I)")
    g.add_argument("--sysid", type=ca.int_in(1, 255), default=None, metavar="N",
                   help="only talk to this system id (default: the first vehicle heard)")
    g.add_argument("--timeout", type=_positive, default=5.0, metavar="S",
                   help="wall seconds to wait for the vehicle's HEARTBEAT (default 5)")
    g.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key shared with the vehicle (and its simulator): "
                        "sign everything, believe only signed messages")

    simlink = _Parser(add_help=False)
    g = simlink.add_argument_group("simulator link")
    g.add_argument("--instance", type=ca.instance, default=0, metavar="I",
                   help=f"simulator instance: sim-control port {P.SIM_BASE_PORT}+I (default 0)")
    g.add_argument("--sim", type=_endpoint, default=None, metavar="ENDPOINT",
                   help=f"the sim-control endpoint (default udpout:{P.LOOPBACK}:{P.SIM_BASE_PORT}+I)")
    g.add_argument("--sim-timeout", type=_positive, default=3.0, metavar="S",
                   help="wall seconds to wait for its HEARTBEAT (default 3)")
    g.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key of the sim-control endpoint")

    quiet = _Parser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    return link, simlink, quiet


def _param_parsers(sub, link, quiet) -> None:
    """``param list|get|set|save|load`` (gcs_tools.params)."""
    pp = sub.add_parser("param", help="the vehicle's parameters",
                        description="The vehicle's parameters over the MAVLink parameter "
                                    "protocol (as MAVProxy's 'param' commands). Names as the "
                                    "vehicle lists them (README 'Parameters').")
    psub = pp.add_subparsers(dest="param_command", metavar="ACTION", parser_class=_Parser)
    list_timeout = _Parser(add_help=False)
    list_timeout.add_argument("--list-timeout", type=_positive, default=5.0, metavar="S",
                              help="wall seconds for the whole parameter list (default 5)")
    p = psub.add_parser("list", parents=[link, list_timeout],
                        help="print every parameter (or those matching GLOB)",
                        description="Print NAME value lines in the vehicle's order; GLOBs "
                                    "(shell patterns, any case, e.g. 'MPC_*') select some. "
                                    "Exit 1 when a GLOB matches none.")
    p.add_argument("patterns", nargs="*", metavar="GLOB")
    p = psub.add_parser("get", parents=[link], help="print some parameters",
                        description="Print NAME value of each NAME. A name the vehicle does "
                                    "not have is bad input (exit 2); names are case-sensitive "
                                    "(the error suggests the vehicle's spelling).")
    p.add_argument("names", nargs="+", metavar="NAME")
    p = psub.add_parser("set", parents=[link, quiet], help="set parameters",
                        description="Set each NAME to VALUE, confirmed by the vehicle's "
                                    "PARAM_VALUE echo. Every NAME is read first: one the "
                                    "vehicle does not have sets nothing (exit 2). A value the "
                                    "vehicle refuses is named with its reason and the value it "
                                    "kept (exit 1).")
    p.add_argument("pairs", nargs="+", metavar="NAME VALUE")
    p = psub.add_parser("save", parents=[link, quiet, list_timeout],
                        help="write every parameter to a file",
                        description="Write every parameter to FILE: TOML for .toml, 'NAME "
                                    "value' lines otherwise (what qball-autopilot --params and "
                                    "'param load' read).")
    p.add_argument("file", type=Path, metavar="FILE")
    p = psub.add_parser("load", parents=[link, quiet, list_timeout],
                        help="set the parameters of a file",
                        description="Set the parameters of FILE (TOML, 'NAME value' lines, "
                                    "MAVProxy .parm or QGC .params). The file and its names "
                                    "are checked against the vehicle before anything is sent "
                                    "(exit 2, nothing set); values the vehicle refuses are "
                                    "listed (exit 1), the others are set.")
    p.add_argument("file", type=Path, metavar="FILE")


#: what a mission argument takes
_MISSION_FILE = ("a mission file (.plan, .waypoints), or the name of a shipped mission: "
                 "paper_spiral, square, hover_test")


def _mission_spiral_parser(msub) -> None:
    """``mission spiral``: the helix generator's options (defaults: the paper's helix)."""
    from gcs_tools.spiral import PAPER_SPEED_M_S
    p = msub.add_parser("spiral", help="write a helix mission (default: the paper's)",
                        description="Write a helix (spiral) mission: NAV_TAKEOFF to the start "
                                    "altitude, DO_CHANGE_SPEED, equally spaced waypoints along "
                                    "the helix, NAV_LAND below the last one. The defaults are "
                                    "the paper's reference (missions/paper_spiral.*). "
                                    "Positions are world ENU metres about the origin.")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="FILE",
                   help="output file: .plan (QGC JSON) or .waypoints (QGC WPL 110)")
    p.add_argument("--center", type=_floats(2, 2, "EAST,NORTH in m"), default=(0.0, 2.0),
                   metavar="E,N", help="helix centre, m east and north of the origin "
                                       "(default 0,2; --center=-1,2 when E is negative)")
    p.add_argument("--radius", type=_positive, default=2.0, metavar="M",
                   help="radius, m (default 2)")
    p.add_argument("--climb-per-turn", type=_finite, default=2.0, metavar="M",
                   help="climb per turn, m (negative descends; default 2)")
    p.add_argument("--turns", type=_positive, default=1.5, metavar="N",
                   help="number of turns (default 1.5; the mission may have at most "
                        f"{mission_limits.MAX_ITEMS} items)")
    p.add_argument("--start-alt", type=_finite, default=0.5, metavar="M",
                   help="altitude of the first point above home, m (default 0.5)")
    p.add_argument("--points-per-turn", type=_positive_int, default=24, metavar="N",
                   help="waypoints per turn (default 24)")
    p.add_argument("--speed", type=_positive, default=PAPER_SPEED_M_S, metavar="M_S",
                   help=f"flight speed along the helix, m/s (default {PAPER_SPEED_M_S:.4f}, "
                        f"the paper's)")
    p.add_argument("--start-angle", type=_finite, default=-90.0, metavar="DEG",
                   help="angle of the first point about the centre, deg from east toward "
                        "north (default -90: south of the centre)")
    p.add_argument("--counter-clockwise", action="store_true",
                   help="turn counter-clockwise seen from above (default clockwise)")
    p.add_argument("--origin", type=_floats(2, 3, "LAT,LON[,ALT] in deg, deg, m AMSL"),
                   default=None, metavar="LAT,LON[,ALT]",
                   help="home / world origin (default 47.397742,8.545594,488; write "
                        "--origin=-35.36,149.17 for a negative latitude)")
    p.add_argument("--spline", action="store_true", help="NAV_SPLINE_WAYPOINT items")
    p.add_argument("--no-takeoff", action="store_true", help="no NAV_TAKEOFF item")
    p.add_argument("--no-land", action="store_true", help="no NAV_LAND item")
    p.add_argument("--force", action="store_true",
                   help="write the file even when the vehicle would reject the mission "
                        f"({mission_limits.describe()})")


def _mission_parsers(sub, link, quiet) -> None:
    """``mission spiral|show|validate|upload|download|clear|set-current``."""
    pm = sub.add_parser("mission", help="mission files and the mission protocol",
                        description="Mission files (QGC .plan, QGC WPL 110 .waypoints) and "
                                    "the MAVLink mission protocol (client side).")
    msub = pm.add_subparsers(dest="mission_command", metavar="ACTION", parser_class=_Parser)

    _mission_spiral_parser(msub)

    p = msub.add_parser("show", help="print a mission file as a table",
                        description="Print the items of a mission file with their world "
                                    "positions (ENU m about home), the path length and an "
                                    "estimated flight time, and any validation problems.")
    p.add_argument("file", metavar="FILE", help=_MISSION_FILE)  # (str: "./x" stays a path)

    p = msub.add_parser("validate", help="check a mission file (exit 1 listing problems)",
                        description="Check a mission file against what qball-autopilot "
                                    "supports. Exit 0 when valid, 1 listing the problems, 2 "
                                    "when the file cannot be read.")
    p.add_argument("file", metavar="FILE", help=_MISSION_FILE)  # (str: "./x" stays a path)
    p.add_argument("--max-items", type=_positive_int, default=mission_limits.MAX_ITEMS,
                   metavar="N", help=f"most items allowed (default {mission_limits.MAX_ITEMS}, "
                                     f"the vehicle's limit)")
    p.add_argument("--alt-max", type=_finite, default=mission_limits.ALT_MAX_M, metavar="M",
                   help=f"highest altitude above home, m (default "
                        f"{mission_limits.ALT_MAX_M:g}, the vehicle's limit)")
    p.add_argument("--max-distance", type=_positive, default=mission_limits.MAX_DISTANCE_M,
                   metavar="M", help=f"farthest horizontal distance from home, m (default "
                                     f"{mission_limits.MAX_DISTANCE_M:g}, the vehicle's limit)")

    p = msub.add_parser("upload", parents=[link, quiet], help="upload a mission file",
                        description="Upload a mission to the vehicle (MISSION_COUNT, "
                                    "MISSION_REQUEST_INT / MISSION_ITEM_INT, MISSION_ACK; "
                                    "1500 ms for the count and ACK, 250 ms per item, 5 "
                                    "retries). A rejection names the MAV_MISSION_RESULT.",
                        epilog=_EPILOG_LINK)
    p.add_argument("file", metavar="FILE", help=_MISSION_FILE)  # (str: "./x" stays a path)
    p.add_argument("--force", action="store_true",
                   help="upload even when the local validation finds problems")

    p = msub.add_parser("download", parents=[link, quiet], help="download the mission",
                        description="Download the vehicle's mission; print it, or write it "
                                    "with -o (home = the vehicle's HOME_POSITION when it "
                                    "answers, else the default origin). An -o that cannot be "
                                    "written (a directory, a missing directory, an unknown "
                                    "extension) is refused before connecting (exit 2).",
                        epilog=_EPILOG_LINK)
    p.add_argument("-o", "--output", type=Path, default=None, metavar="FILE",
                   help="write to FILE (.plan or .waypoints) instead of printing")

    p = msub.add_parser("clear", parents=[link, quiet], help="clear the vehicle's mission",
                        description="MISSION_CLEAR_ALL, confirmed by MISSION_ACK.",
                        epilog=_EPILOG_LINK)

    p = msub.add_parser("set-current", parents=[link, quiet], help="make an item current",
                        description="DO_SET_MISSION_CURRENT (or MISSION_SET_CURRENT); SEQ is "
                                    "the item's MAVLink seq, as the seq column of 'mission "
                                    "show' lists it: 0 = the first item (home is not an item). "
                                    "'qball-gcs fly' and 'monitor' count items from 1: their "
                                    "'item K/N' is seq K-1.",
                        epilog=_EPILOG_LINK)
    p.add_argument("seq", type=ca.int_in(0, mission_limits.MAX_ITEMS - 1), metavar="SEQ",
                   help="index of the item to fly next")
    _wait_options(p, "until MISSION_CURRENT reports the item", 5.0)


def _fly_parser(sub, link, quiet) -> None:
    """``fly [MISSION]``."""
    p = sub.add_parser("fly", parents=[link, quiet], help="fly a mission",
                       description="Upload MISSION (or fly the one on the vehicle), arm (retrying "
                                   "while preflight checks refuse), take off if the mission "
                                   "has no NAV_TAKEOFF, start it (MISSION_START, else "
                                   "DO_SET_MODE AUTO.MISSION), follow it (MISSION_ITEM_REACHED"
                                   ", MISSION_CURRENT) to the end, land and wait for the "
                                   "disarm. Timeouts are in sim time (the vehicle's "
                                   "time_boot_ms).",
                       epilog=_EPILOG_LINK)
    p.add_argument("mission", nargs="?", default=None, metavar="MISSION",
                   help="mission file to upload first (.plan / .waypoints)")
    p.add_argument("--takeoff-alt", type=_positive, default=None, metavar="M",
                   help="take-off altitude when the mission has no NAV_TAKEOFF (default: "
                        "the first waypoint's)")
    p.add_argument("--mission-timeout", type=_positive, default=None, metavar="S",
                   help="sim seconds for the mission (default 2 x its estimated duration "
                        "+ 60)")
    p.add_argument("--arm-timeout", type=_positive, default=30.0, metavar="S",
                   help="sim seconds to keep trying to arm (default 30)")
    p.add_argument("--start", choices=("auto", "command", "mode"), default="auto",
                   help="start with MISSION_START (command), DO_SET_MODE AUTO.MISSION "
                        "(mode), or the first that works (auto, default)")
    p.add_argument("--no-land", action="store_true",
                   help="stay in the air (hold) after the mission instead of landing")
    p.add_argument("--force", action="store_true",
                   help="fly even when the local validation finds problems")
    p.add_argument("--on-interrupt", choices=("land", "hold"), default="land",
                   help="what Ctrl-C does to a vehicle in the air: land it (default) or hold "
                        "its position; on the ground an armed vehicle is disarmed")


def _wind_parsers(sub, simlink, quiet) -> None:
    """``wind set|gust|show``."""
    from gcs_tools.wind import GUST_TIME_MAX_S
    pw = sub.add_parser("wind", help="wind and gusts in the simulator",
                        description="The simulator's wind through its sim-control endpoint "
                                    "(SIM_WIND_* parameters, MAV_CMD_USER_1 gusts), as "
                                    "'param set SIM_WIND_SPD ...' from MAVProxy would.")
    wsub = pw.add_subparsers(dest="wind_command", metavar="ACTION", parser_class=_Parser)
    p = wsub.add_parser("set", parents=[simlink, quiet], help="set the mean wind",
                        description="Set the mean wind; each value is confirmed by the "
                                    "simulator's PARAM_VALUE echo (exit 1 when it refuses).")
    p.add_argument("--speed", type=_setting("wind", "mean_speed_m_s"), default=None,
                   metavar="M_S", help=setting_help("wind", "mean_speed_m_s", "SIM_WIND_SPD"))
    p.add_argument("--dir", type=_finite, default=None, metavar="DEG",
                   help=setting_help("wind", "direction_from_deg", "SIM_WIND_DIR"))
    p.add_argument("--turbulence", type=_setting("wind", "turbulence_scale"), default=None,
                   metavar="X",
                   help=setting_help("wind", "turbulence_scale", "SIM_WIND_TURB; 0 = none"))
    p.add_argument("--onset", "--t0", dest="t0", type=_setting("wind", "onset_s"), default=None,
                   metavar="T",
                   help=setting_help("wind", "onset_s", "SIM_WIND_T0; set while the vehicle "
                                     "flies, it counts from that flight's arming"))

    p = wsub.add_parser("gust", parents=[simlink, quiet], help="a 1-cos gust",
                        description="A discrete 1-cos gust (MAV_CMD_USER_1), now, at a flight "
                                    "time (--at T: T s after arming; given before the arming "
                                    "it waits for it) or some sim seconds from now (--at +S). "
                                    "The simulator places it on its own clock.")
    p.add_argument("--peak", type=_setting("gust", "peak_m_s"), required=True, metavar="M_S",
                   help=setting_help("gust", "peak_m_s"))
    p.add_argument("--dir", type=_finite, required=True, metavar="DEG",
                   help=setting_help("gust", "direction_from_deg"))
    p.add_argument("--rise", type=_setting("gust", "rise_s"), default=0.5, metavar="S",
                   help=setting_help("gust", "rise_s", "default 0.5"))
    p.add_argument("--hold", type=_setting("gust", "hold_s"), default=1.0, metavar="S",
                   help=setting_help("gust", "hold_s", "default 1"))
    when = p.add_mutually_exclusive_group()
    when.add_argument("--at", type=_when, default=None, metavar="T|+S",
                      help="T: flight time of the gust (s since arming); +S: S sim seconds "
                           f"from now; at most {GUST_TIME_MAX_S:g} s, as the simulator "
                           "takes (default: now)")
    when.add_argument("--delay", type=ca.float_in(0.0, GUST_TIME_MAX_S), default=None,
                      metavar="S", help="the same as --at +S")

    p = wsub.add_parser("show", parents=[simlink], help="print the SIM_* parameters",
                        description="Print every SIM_* parameter of the sim-control endpoint.")


def _monitor_parser(sub, link) -> None:
    """``monitor``: MAVLink (one vehicle) or the zenoh bus (every vehicle)."""
    p = sub.add_parser("monitor", parents=[link], help="live one-screen view of the vehicle",
                       description="A one-screen text view from the vehicle's MAVLink "
                                   "telemetry: mode, arming, position, tracking error, swing, "
                                   "RBF estimates (NAMED_VALUE_FLOAT), motors, and the wind set "
                                   "in the simulator; refreshed in place until Ctrl-C.",
                       epilog=_EPILOG_LINK)
    p.add_argument("--once", action="store_true",
                   help="print one complete snapshot and exit")
    p.add_argument("--rate", type=_positive, default=4.0, metavar="HZ",
                   help="screen refreshes per wall second (default 4)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="stop after S wall seconds")
    p.add_argument("--sim", type=_endpoint, default=None, metavar="ENDPOINT",
                   help="sim-control endpoint for the wind (default "
                        f"udpout:{P.LOOPBACK}:{P.SIM_BASE_PORT}+I)")
    p.add_argument("--no-sim", action="store_true", help="do not ask the simulator")
    p.add_argument("--bus", nargs="?", const="tcp/127.0.0.1:7447", default=None,
                   type=ca.zenoh_endpoint, metavar="ZENOH_ENDPOINT",
                   help="show every vehicle (and campaign) on the zenoh bus instead of MAVLink")


def _report_parser(sub) -> None:
    """``report LOG.tlog``."""
    p = sub.add_parser("report", help="error table and figures of a recorded flight",
                       description="The tracking-error table (mean |error| per axis over the "
                                   "windows, RMS, max, swing statistics) and figures of a "
                                   "recorded flight: from the tlog's NAMED_VALUE_FLOAT ERR_* "
                                   "and, with --truth, from the simulator's truth log against "
                                   "the reference the autopilot flew (reconstructed from the "
                                   "tlog). Times are flight time: sim time minus --t0.")
    p.add_argument("tlog", type=Path, metavar="LOG.tlog", help="qball-autopilot --tlog file")
    p.add_argument("--truth", type=Path, default=None, metavar="TRUTH.bin",
                   help="qball-sitl --truth-log file of the same flight")
    p.add_argument("--windows", type=_windows, default=None, metavar="A:B,...",
                   help="flight-time windows in s (default 5:35,15:35, the paper's)")
    p.add_argument("--t0", type=_t0, default="arm", metavar="arm|sim|S",
                   help="time zero: 'arm' (the arming in the log, default), 'sim' (sim "
                        "time as is) or a sim time in s")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write table.md, table.json and the figures here (default: print "
                        "the table only)")
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="label: compare with the paper's values for this controller")
    p.add_argument("--wind", choices=("weak", "strong"), default=None,
                   help="label: the paper's wind level of the flight")
    p.add_argument("--paper-figures", action="store_true",
                   help="also draw the paper's Figs. 4-12 (needs --truth, --controller, "
                        "--wind)")
    p.add_argument("--no-plots", dest="plots", action="store_false", help="no figures")


def _signing_parsers(sub) -> None:
    """``signing keygen|show``."""
    ps = sub.add_parser("signing", help="MAVLink 2 signing keys",
                        description="Make and inspect the key files of --signing-key "
                                    "(qball-autopilot, qball-sitl, qball-stack and qball-gcs "
                                    "take the same file).")
    ssub = ps.add_subparsers(dest="signing_command", metavar="ACTION", parser_class=_Parser)
    p = ssub.add_parser("keygen", help="write a new random key file (hex, mode 0600)")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p = ssub.add_parser("show", help="check a key file and print its fingerprint (never the key)")
    p.add_argument("file", metavar="FILE")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description=(
        "Ground station of the QBall2 + payload SITL flight stack: mission files and the "
        "MAVLink mission protocol, flying missions, wind and gusts in the simulator, a live "
        "monitor and flight reports (the paper's scenario end to end: qball-paper-flight)."),
        epilog="Run 'qball-gcs COMMAND --help' for the options of a command. Exit codes: 0 "
               "ok, 1 failed (timeout, refusal; 'mission validate': problems found), 2 bad "
               "usage or an input that cannot be used (an unreadable file, a mission that "
               "upload or fly will not send), 130 interrupted.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    link, simlink, quiet = _link_parents()
    _mission_parsers(sub, link, quiet)
    _fly_parser(sub, link, quiet)
    _operator_parsers(sub, link, quiet)
    _param_parsers(sub, link, quiet)
    _wind_parsers(sub, simlink, quiet)
    _monitor_parser(sub, link)
    _report_parser(sub)
    _signing_parsers(sub)
    return parser


# ------------------------------------------------------------------------------- commands
def _err(msg: str) -> None:
    print_error(PROG, msg)


def _say(args, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text, flush=True)


def _load(path: Path):
    """The mission of file ``path``, or of the shipped mission of that name
    (:mod:`qball_common.shipped`: ``paper_spiral``, ``square``, ...) when no file has it."""
    from gcs_tools.mavclient import InputError
    from gcs_tools.missionfile import MissionFileError, load_mission
    try:
        path = shipped.resolve(path, "missions")
    except FileNotFoundError as exc:
        raise InputError(str(exc)) from None
    try:
        return load_mission(path)
    except MissionFileError as exc:
        raise InputError(str(exc)) from None
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") \
            from None


def _check_output(path: Path, mission: bool = False) -> None:
    """InputError (bad input, exit 2) unless ``path`` can be written as a file: not a
    directory, in a directory that exists; ``mission``: and with a mission file's extension.
    Checked before connecting or computing anything, as 'param save' does."""
    from gcs_tools.mavclient import InputError
    if path.is_dir():
        raise InputError(f"{path}: is a directory")
    if not path.parent.is_dir():
        raise InputError(f"{path.parent}: no such directory")
    if mission:
        from gcs_tools.missionfile import MissionFileError, mission_file_suffix
        try:
            mission_file_suffix(path)
        except MissionFileError as exc:
            raise InputError(str(exc)) from None


def _signing(args):
    """The SigningConfig of ``--signing-key`` (None without it); InputError when unusable."""
    path = getattr(args, "signing_key", None)
    if path is None:
        return None
    from gcs_tools.mavclient import InputError
    from qball_common.signing import SigningConfig, SigningKeyError
    try:
        return SigningConfig.from_file(path)
    except SigningKeyError as exc:
        raise InputError(str(exc)) from None


def _vehicle(args):
    from gcs_tools.mavclient import Connection, vehicle_endpoint
    ep = args.connect or vehicle_endpoint(args.instance)
    conn = Connection(ep, want_sysid=args.sysid, signing=_signing(args))
    try:
        conn.connect(args.timeout)
    except BaseException:
        conn.close()
        raise
    return conn


def _sim(args):
    from gcs_tools.mavclient import sim_endpoint
    from gcs_tools.wind import open_sim
    return open_sim(args.sim or sim_endpoint(args.instance), timeout_s=args.sim_timeout,
                    signing=_signing(args))


class _TransferProgress:
    """A tqdm bar on a terminal, nothing otherwise."""

    def __init__(self, desc: str, quiet: bool):
        self.desc = desc
        self.enabled = not quiet and sys.stderr.isatty()
        self.bar = None

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=self.desc, unit="item", file=sys.stderr,
                            leave=False, dynamic_ncols=True)
        self.bar.n = done
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _mission_summary(mission) -> str:
    from gcs_tools.fly import estimate_duration_s
    length = _path_length_m(mission)
    return (f"{counted(len(mission.items), 'item')}, path {length:.2f} m, about "
            f"{estimate_duration_s(mission):.0f} s of flight")


def _path_length_m(mission) -> float:
    from gcs_tools.missionfile import item_position_enu_m
    total, prev = 0.0, None
    for item in mission.items:
        if not item.is_positional:
            continue
        try:
            pos = item_position_enu_m(item, mission.home)
        except ValueError:
            continue
        if prev is not None:
            total += math.dist(pos, prev)
        prev = pos
    return total


def _format_items(mission) -> str:
    from gcs_tools.missionfile import command_name, item_position_enu_m
    rows = [f"{'seq':>4}  {'command':<22}{'frame':>5}  {'east_m':>8} {'north_m':>8} "
            f"{'up_m':>7}  params 1-4"]
    for i, it in enumerate(mission.items):
        if it.is_positional:
            try:
                e, n, u = (round(v, 6) + 0.0 for v in item_position_enu_m(it, mission.home))
                pos = f"{e:8.3f} {n:8.3f} {u:7.3f}"
            except ValueError:
                pos = f"{'?':>8} {'?':>8} {'?':>7}"
        else:
            pos = f"{'':>8} {'':>8} {'':>7}"
        params = " ".join(f"{v:g}" for v in (it.param1, it.param2, it.param3, it.param4))
        flag = "" if it.autocontinue else "  (no autocontinue)"
        rows.append(f"{i:>4}  {command_name(it.command):<22}{it.frame:>5}  {pos}  "
                    f"{params}{flag}")
    return "\n".join(rows)


def cmd_mission(args) -> int:
    from gcs_tools import mavclient as mc
    from gcs_tools import mission_client
    from gcs_tools.missionfile import validate_mission

    action = args.mission_command
    if action == "spiral":
        return _mission_spiral(args)
    if action in ("show", "validate"):
        mission = _load(args.file)
        if action == "show":
            h = mission.home
            print(f"{args.file}: {_mission_summary(mission)}; home {h.lat_deg:.7f}, "
                  f"{h.lon_deg:.7f}, {h.alt_m:g} m AMSL")
            print(_format_items(mission))
            problems = validate_mission(mission)
            print("valid" if not problems else "problems:\n  " + "\n  ".join(problems))
            return 0 if not problems else 1
        problems = validate_mission(mission, max_items=args.max_items, alt_max_m=args.alt_max,
                                    max_distance_m=args.max_distance)
        if problems:
            print(f"{args.file}: {counted(len(problems), 'problem')}:", file=sys.stderr)
            for p in problems:
                print(f"  {p}", file=sys.stderr)
            return 1
        print(f"{args.file}: valid ({_mission_summary(mission)})")
        return 0
    if action == "upload":
        mission = _load(args.file)
        problems = validate_mission(mission)
        if problems and not args.force:
            raise mc.InputError(f"{args.file} is not valid ({'; '.join(problems[:3])}"
                                f"{'; ...' if len(problems) > 3 else ''}); fix it or use "
                                f"--force")
        mission_client.check_items(mission.items)  # what cannot be packed fails here, before connecting
        conn = _vehicle(args)
        with conn:
            bar = _TransferProgress("upload", args.quiet)
            t0 = time.monotonic()
            try:
                resends = mission_client.upload_mission(conn, mission.items, progress=bar,
                                            patience_s=mission_client.MISSION_PATIENCE_S)
            finally:
                bar.close()
            _say(args, f"uploaded {counted(len(mission.items), 'item')} to system "
                       f"{conn.target_system} in {time.monotonic() - t0:.2f} s"
                       + (f" ({resends} re-sent)" if resends else ""))
        return 0
    if action == "download":
        if args.output is not None:
            _check_output(args.output, mission=True)  # before anything is downloaded
        conn = _vehicle(args)
        with conn:
            bar = _TransferProgress("download", args.quiet)
            try:
                items = mission_client.download_mission(conn, progress=bar,
                                            patience_s=mission_client.MISSION_PATIENCE_S)
            finally:
                bar.close()
            home = _vehicle_home(conn)
        from qball_common.geodesy import DEFAULT_ORIGIN
        from gcs_tools.missionfile import Mission, MissionFileError, save_mission
        from gcs_tools.mavclient import GcsError
        mission = Mission(items=items, home=home or DEFAULT_ORIGIN)
        if args.output is not None:
            try:
                save_mission(mission, args.output)
            except MissionFileError as exc:  # a vehicle's item no file format can hold
                raise GcsError(f"downloaded {counted(len(items), 'item')} but cannot write "
                               f"{args.output}: {exc}") from None
            _say(args, f"downloaded {counted(len(items), 'item')} from system {conn.target_system} to "
                       f"{args.output}")
        else:
            print(f"system {conn.target_system}: {counted(len(items), 'item')}")
            print(_format_items(mission))
        return 0
    if action == "clear":
        with _vehicle(args) as conn:
            mission_client.clear_mission(conn)
            _say(args, f"cleared the mission of system {conn.target_system}")
        return 0
    if action == "set-current":
        from gcs_tools.fly import wait_until
        with _vehicle(args) as conn:
            how = mission_client.set_current(conn, args.seq)
            _say(args, f"set-current {args.seq}: {how}")
            if args.wait:
                st = conn.state
                wait_until(conn, lambda: st.mission_seq == args.seq,
                           args.wait_timeout or 5.0, f"MISSION_CURRENT {args.seq}")
                _say(args, f"item {args.seq} is current on system {conn.target_system} "
                           f"(MISSION_CURRENT {st.mission_seq}"
                           + (f" of {st.mission_total}" if st.mission_total is not None
                              and st.mission_total != 0xFFFF else "") + ")")
        return 0
    raise AssertionError(action)


def _vehicle_home(conn):
    """The vehicle's home from HOME_POSITION (REQUEST_MESSAGE 242), or None."""
    from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

    from qball_common.geodesy import GeoOrigin
    from gcs_tools.mavclient import GcsError, command_long
    try:
        if command_long(conn, mavlink.MAV_CMD_REQUEST_MESSAGE,
                        (mavlink.MAVLINK_MSG_ID_HOME_POSITION,), timeout_s=0.5,
                        retries=1) != mavlink.MAV_RESULT_ACCEPTED:
            return None
    except GcsError:
        return None
    m = conn.wait(lambda m: m.get_msgId() == mavlink.MAVLINK_MSG_ID_HOME_POSITION
                  and conn.from_target(m), 1.0)
    if m is None:
        return None
    try:
        return GeoOrigin(m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)
    except ValueError:
        return None


def _mission_spiral(args) -> int:
    from qball_common.geodesy import DEFAULT_ORIGIN, GeoOrigin
    from gcs_tools.mavclient import InputError
    from gcs_tools.missionfile import MissionFileError, save_mission, validate_mission
    from gcs_tools.spiral import spiral_mission

    _check_output(args.output, mission=True)
    origin = DEFAULT_ORIGIN
    if args.origin is not None:
        alt = args.origin[2] if len(args.origin) == 3 else DEFAULT_ORIGIN.alt_m
        try:
            origin = GeoOrigin(args.origin[0], args.origin[1], alt)
        except ValueError as exc:
            raise InputError(f"--origin: {exc}") from None
    try:
        mission = spiral_mission(
            center_enu_m=tuple(args.center), radius_m=args.radius,
            climb_per_turn_m=args.climb_per_turn, turns=args.turns, start_alt_m=args.start_alt,
            points_per_turn=args.points_per_turn, speed_m_s=args.speed,
            start_angle_rad=math.radians(args.start_angle),
            clockwise=not args.counter_clockwise, origin=origin,
            takeoff=not args.no_takeoff, land=not args.no_land, spline=args.spline)
    except ValueError as exc:
        raise InputError(str(exc).removeprefix("spiral_points: ")) from None
    problems = validate_mission(mission)
    if problems and not args.force:
        raise InputError(f"the vehicle would reject this mission ({'; '.join(problems[:2])}"
                         f"{'; ...' if len(problems) > 2 else ''}): change the options, or "
                         f"--force to write it anyway")
    try:
        save_mission(mission, args.output)
    except (ValueError, MissionFileError) as exc:
        raise InputError(str(exc)) from None
    for p in problems:
        print(f"{PROG}: warning: {p}", file=sys.stderr)
    print(f"wrote {args.output}: {_mission_summary(mission)} at {args.speed:.4f} m/s"
          + (f" ({counted(len(problems), 'problem')}: the vehicle will reject it)"
             if problems else ""))
    return 0


def cmd_fly(args) -> int:
    from gcs_tools.fly import Console, FlyOptions, fly
    from gcs_tools.mavclient import InputError
    from gcs_tools.missionfile import validate_mission

    mission = None
    if args.mission is not None:
        mission = _load(args.mission)
        problems = validate_mission(mission)
        if problems and not args.force:
            raise InputError(f"{args.mission} is not valid ({'; '.join(problems[:3])}); "
                             f"fix it or use --force")
        from gcs_tools.mission_client import check_items
        check_items(mission.items)
    opts = FlyOptions(takeoff_alt_m=args.takeoff_alt, mission_timeout_s=args.mission_timeout,
                      arm_timeout_s=args.arm_timeout, land=not args.no_land, start=args.start)
    with _vehicle(args) as conn:
        st = conn.state
        console = Console(quiet=args.quiet)
        console.line(f"connected to system {st.sysid} on {conn.endpoint}: mode {st.mode}, "
                     f"{'armed' if st.armed else 'disarmed'}")
        # SIGTERM (a CI job's timeout, a service manager) is an interrupt too (run_command):
        # the vehicle is made safe, not left flying the mission without its ground station
        try:
            fly(conn, mission, opts, console)
        except KeyboardInterrupt:
            return _fly_interrupted(conn, console, hold=args.on_interrupt == "hold")
    return 0


def _fly_interrupted(conn, console, *, hold: bool) -> int:
    """Ctrl-C during ``fly``: leave the vehicle in a safe, stated state (landing, holding, or
    disarmed), say so and what to do next; exit code 130. A second Ctrl-C gives up at once."""
    from gcs_tools.fly import make_safe
    from gcs_tools.mavclient import GcsError
    console.close_bar()
    print(f"{PROG}: interrupted; making the vehicle safe ({'hold' if hold else 'land'} if "
          f"airborne)", file=sys.stderr, flush=True)
    try:
        outcome = make_safe(conn, console, hold=hold)
    except KeyboardInterrupt:
        st = conn.state
        outcome = (f"interrupted again: the vehicle was left as it was (mode {st.mode}, "
                   f"{'armed' if st.armed else 'disarmed'}); 'qball-gcs land' or "
                   f"'qball-gcs hold' to command it")
    except GcsError as exc:
        st = conn.state
        outcome = (f"could not make the vehicle safe ({exc}); it was left in mode {st.mode}, "
                   f"{'armed' if st.armed else 'disarmed'}: 'qball-gcs land' to land it")
    print(f"{PROG}: {outcome}", file=sys.stderr, flush=True)
    return 130


def cmd_wind(args) -> int:
    from gcs_tools import wind as w
    from gcs_tools.mavclient import GcsError

    action = args.wind_command
    if action == "set":
        if all(v is None for v in (args.speed, args.dir, args.turbulence, args.t0)):
            raise _Usage("wind set: give at least one of --speed, --dir, --turbulence, --onset")
        with _sim(args) as sim:
            echoed = w.set_wind(sim, speed_m_s=args.speed, dir_from_deg=args.dir,
                                turbulence=args.turbulence, t0_s=args.t0)
            for name, value in echoed.items():
                note = w.direction_note(args.dir) if name == "SIM_WIND_DIR" else ""
                _say(args, f"{name} = {value:g} ({note + '; ' if note else ''}confirmed by the "
                           f"simulator)")
        return 0
    if action == "gust":
        when = args.at
        if when is None:
            when = w.When(args.delay or 0.0, from_now=True)
        with _sim(args) as sim:
            w.gust(sim, peak_m_s=args.peak, dir_from_deg=args.dir, rise_s=args.rise,
                   hold_s=args.hold, when=when)
        said = "now" if when.from_now and when.t_s == 0 else when.describe()
        note = w.direction_note(args.dir)
        _say(args, f"gust {args.peak:g} m/s from {args.dir % 360.0:g} deg {said} ("
                   f"{note + '; ' if note else ''}rise {args.rise:g} s, hold {args.hold:g} s) "
                   f"accepted by the simulator")
        return 0
    if action == "show":
        with _sim(args) as sim:
            values = w.sim_params(sim)
        if not values:
            raise GcsError("the sim endpoint reported no parameters")
        width = max(len(n) for n in values)
        for name, value in values.items():
            print(f"{name:<{width}}  {value:g}")
        return 0
    raise AssertionError(action)


def cmd_monitor(args) -> int:
    if args.bus:
        from gcs_tools.bus_common import monitor_bus
        return monitor_bus([args.bus], once=args.once, duration_s=args.duration,
                           interval_s=1.0 / args.rate)
    from gcs_tools.mavclient import Connection, sim_endpoint, vehicle_endpoint
    from gcs_tools.monitor import monitor

    ep = args.connect or vehicle_endpoint(args.instance)
    signing = _signing(args)
    with Connection(ep, want_sysid=args.sysid, signing=signing) as conn:
        sim = None
        if not args.no_sim:
            if args.connect is not None and args.sim is None:
                # a vehicle on ports of its own: the default simulator endpoint is a guess
                print(f"{PROG} monitor: note: the wind comes from the simulator at "
                      f"{sim_endpoint(args.instance)} (the default of instance "
                      f"{args.instance}); give --sim for this vehicle's (qball-stack prints "
                      f"it) or --no-sim", file=sys.stderr, flush=True)
            sim = Connection(args.sim or sim_endpoint(args.instance),
                             name="simulator (qball-sitl sim-control endpoint)",
                             signing=signing)
        try:
            return monitor(conn, sim, once=args.once, rate_hz=args.rate,
                           duration_s=args.duration, timeout_s=args.timeout)
        finally:
            if sim is not None:
                sim.close()


def cmd_report(args) -> int:
    from gcs_tools.mavclient import InputError
    from gcs_tools.report import (DEFAULT_WINDOWS, build_report, load_flight, markdown_table,
                                  write_outputs)

    if not args.tlog.is_file():
        raise InputError(f"{args.tlog}: no such file")
    if args.truth is not None and not args.truth.is_file():
        raise InputError(f"--truth {args.truth}: no such file")
    if args.paper_figures and (args.truth is None or args.controller is None
                               or args.wind is None):
        raise _Usage("report: --paper-figures needs --truth, --controller and --wind")
    if args.out is not None:  # before any work, as the other outputs are checked
        check_output_dir(args.out)
    windows = args.windows or list(DEFAULT_WINDOWS)
    data = load_flight(args.tlog, args.truth, t0=args.t0)
    report = build_report(data, windows, controller=args.controller, wind=args.wind)
    for w in report["warnings"]:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    print(markdown_table(report))
    if args.out is not None:
        written = write_outputs(report, data, args.out, plots=args.plots,
                                paper_figures=args.paper_figures)
        print(f"wrote {counted(len(written), 'file')} to {args.out}", file=sys.stderr)
    return 0


class _Usage(Exception):
    """Bad usage found after parsing (exit code 2)."""


def cmd_signing(args) -> int:
    from gcs_tools.mavclient import InputError
    from qball_common.signing import (SigningKeyError, key_file_is_private, key_fingerprint,
                                      load_key, write_key_file)
    try:
        if args.signing_command == "keygen":
            if not args.force and os.path.lexists(args.file):
                raise InputError(f"signing key file {args.file}: exists; --force replaces it "
                                 f"(every vehicle with the old key then needs the new one)")
            key = write_key_file(args.file, overwrite=args.force)
            print(f"wrote {args.file} (key {key_fingerprint(key)}, mode 0600)")
            return 0
        key = load_key(args.file)
    except SigningKeyError as exc:
        raise InputError(str(exc)) from None
    private = key_file_is_private(args.file)
    print(f"{args.file}: key {key_fingerprint(key)}"
          + ("" if private else " (WARNING: readable by group/others; chmod 600 it)"))
    return 0


def cmd_operator(args) -> int:
    from gcs_tools.fly import Console, operator_command
    with _vehicle(args) as conn:
        console = Console(quiet=args.quiet, bar=False)
        try:
            orbit = None
            if args.command == "orbit":
                from gcs_tools.fly import OrbitRequest
                orbit = OrbitRequest(args.radius, args.speed,
                                     tuple(args.around) if args.around else None, args.alt,
                                     args.turns, args.yaw)
            operator_command(conn, args.command, console,
                             alt_m=getattr(args, "alt", None) if orbit is None else None,
                             mode=getattr(args, "mode", None),
                             force=getattr(args, "force", False), wait=args.wait,
                             timeout_s=args.wait_timeout, orbit=orbit)
        except KeyboardInterrupt:  # only the wait is cut short: say where the vehicle is
            st = conn.state
            print(f"{PROG}: interrupted while waiting; the vehicle goes on as commanded "
                  f"(mode {st.mode}, {'armed' if st.armed else 'disarmed'}, "
                  f"{st.landed_words})", file=sys.stderr)
            return 130
    return 0


def cmd_param(args) -> int:
    from gcs_tools.params import cmd_param as run
    return run(args, lambda: _vehicle(args), lambda text: _say(args, text))


_COMMANDS = {"mission": cmd_mission, "fly": cmd_fly, "wind": cmd_wind, "signing": cmd_signing,
             "monitor": cmd_monitor, "report": cmd_report, "param": cmd_param}
_COMMANDS.update({name: cmd_operator for name, *_ in _OPERATOR})


#: commands that have their own console script now: name -> that script
_MOVED = {"paper-flight": "qball-paper-flight"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in _MOVED:
        command = " ".join([_MOVED[argv[0]], *argv[1:]])
        _err(f"{argv[0]} is a command of its own now: run '{command}' instead")
        return 2
    parser = build_parser()
    args = ca.parse_or_code(parser, argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    if args.command is None:
        _err(f"a command is required ({', '.join(_COMMANDS)}; see --help)")
        return 2
    for attr, group in (("mission_command", "mission"), ("wind_command", "wind"),
                        ("signing_command", "signing"), ("param_command", "param")):
        if args.command == group and getattr(args, attr, None) is None:
            choices = {"mission": "spiral, show, validate, upload, download, clear, set-current",
                       "wind": "set, gust, show", "signing": "keygen, show",
                       "param": "list, get, set, save, load"}[group]
            _err(f"{group}: an action is required ({choices})")
            return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run_command(PROG, lambda: _COMMANDS[args.command](args), (_Usage,))


if __name__ == "__main__":
    sys.exit(main())
