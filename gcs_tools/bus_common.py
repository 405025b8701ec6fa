"""Ground-side zenoh helpers: sessions, decoding, commands and the fleet monitor.

The payload schemas are defined once, in :mod:`qball_common.bus_schema` (truth, wind, commands
and acks of the simulator; the controller internals of the autopilot), which the producers use
too; this module only reads them and imports neither the simulator nor the autopilot. Keys,
schemas and settings: ``docs/ZENOH.md``.

* :func:`open_session`: explicit endpoints, multicast scouting off, any mode (router too);
  endpoints are validated first (:func:`parse_endpoint`).
* :class:`BusClient`: wind and gust commands over the bus, published reliably (RELIABLE,
  CongestionControl.BLOCK) after the simulator's subscriber is matched, waiting (bounded) for
  the simulator's ack.
* :class:`Monitor`: every vehicle and campaign seen on the bus (``qball-gcs monitor``).

Command line (also what ``qball-gcs monitor`` runs)::

    python -m gcs_tools.bus_common monitor [--connect tcp/127.0.0.1:7447] [--duration S] [--once]
    python -m gcs_tools.bus_common wind --sysid 1 --speed 6.7 --dir 240
    python -m gcs_tools.bus_common gust --sysid 1 --peak 3 --dir 180 [--rise 0.5] [--hold 1]

Directions on the command line are those of ``qball-gcs wind`` and the TOML configs
(:mod:`qball_common.wind`): ``--dir`` is the compass direction the wind comes FROM (0 = from
north, 90 = from east; the TOML's ``direction_from_deg``); ``--direction-to`` (the TOML's
``direction_to_deg``) is the direction the air moves TOWARD, deg from +x (east) toward +y. The
command's payload carries ``direction_to_deg`` (:mod:`qball_common.bus_schema`), converted by
:mod:`qball_common.frames`; :meth:`BusClient.wind` and :meth:`BusClient.gust` take either
``direction_from_deg`` or ``direction_to_deg`` the same way.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

from qball_common import cliargs as ca
from qball_common.bus import DEFAULT_ENDPOINT, parse_endpoint
from qball_common.bus import open_session as _open_session
from qball_common.bus import zenoh_error_text
from qball_common.bus_schema import (SCHEMA_ACK, SCHEMA_CMD_GUST, SCHEMA_CMD_WIND, SCHEMA_STATUS,
                                     SCHEMA_WIND, decode_ctrl, decode_truth)
from qball_common.frames import direction_to_deg_from_compass_from
from qball_common.wind import setting_help

from qball_common.wording import counted

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_ENDPOINT", "BusClient", "Monitor", "add_monitor_arguments", "decode_sample",
           "main", "monitor_bus", "open_session", "parse_endpoint", "run_monitor"]


def open_session(mode: str = "client", connect=(), listen=()):
    """A zenoh session in ``mode`` ("client", "peer" or "router") with explicit endpoints and
    multicast scouting off. Raises ``zenoh.ZError`` when it cannot open (e.g. a client and no
    router answering, or a router whose listen port is taken)."""
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"mode must be client, peer or router, got {mode!r}")
    connect = [parse_endpoint(e) for e in connect]
    listen = [parse_endpoint(e) for e in listen]
    if mode == "client" and not connect:
        raise ValueError("a client session needs a --connect endpoint, e.g. tcp/127.0.0.1:7447")
    return _open_session(mode, connect, listen)


def decode_sample(key: str, payload: bytes):
    """(kind, value) of a sample on a ``qball/...`` key: ("truth", [records]), ("ctrl",
    [records]), ("wind" | "ack" | "status" | "campaign", dict) or ("unknown", bytes).
    ValueError for a payload that does not match its key's schema."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[0] == "qball":
        leaf = "/".join(parts[2:])
        if leaf == "sim/truth":
            return "truth", decode_truth(payload)
        if leaf == "autopilot/ctrl":
            return "ctrl", decode_ctrl(payload)
        kinds = {"sim/wind": ("wind", SCHEMA_WIND), "sim/ack": ("ack", SCHEMA_ACK),
                 "autopilot/status": ("status", SCHEMA_STATUS)}
        if leaf in kinds or (parts[1] == "campaign" and parts[-1] == "status"):
            kind, schema = kinds.get(leaf, ("campaign", None))
            try:
                msg = json.loads(bytes(payload))
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
                raise ValueError(f"{key}: not JSON ({exc})") from None
            if not isinstance(msg, dict) or (schema and msg.get("schema") != schema):
                raise ValueError(f"{key}: expected schema {schema}, got "
                                 f"{msg.get('schema') if isinstance(msg, dict) else msg!r}")
            return kind, msg
    return "unknown", bytes(payload)


# --- commands ---------------------------------------------------------------------------------

class BusClient:
    """A ground-side session that sends wind/gust commands and waits for their acks."""

    def __init__(self, connect=(DEFAULT_ENDPOINT,), mode: str = "client", session=None):
        self._own = session is None
        self.session = session if session is not None else open_session(mode, connect)
        self._acks: dict[str, dict] = {}
        self._cv = threading.Condition()
        self._subs: dict[int, object] = {}
        self._pubs: dict[tuple[int, str], object] = {}

    def close(self) -> None:
        for s in self._subs.values():
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        self._subs.clear()
        self._pubs.clear()
        if self._own:
            self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _on_ack(self, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            return
        if isinstance(msg, dict) and isinstance(msg.get("id"), str):
            with self._cv:
                self._acks[msg["id"]] = msg
                self._cv.notify_all()

    def _publisher(self, sysid: int, kind: str):
        import zenoh

        if sysid not in self._subs:
            self._subs[sysid] = self.session.declare_subscriber(f"qball/{sysid}/sim/ack",
                                                                self._on_ack)
        key = (sysid, kind)
        if key not in self._pubs:
            self._pubs[key] = self.session.declare_publisher(
                f"qball/{sysid}/sim/cmd/{kind}", congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE, encoding=zenoh.Encoding.APPLICATION_JSON)
        return self._pubs[key]

    def send(self, sysid: int, kind: str, args: dict, *, timeout_s: float = 5.0) -> dict | None:
        """Send a "wind" or "gust" command to vehicle ``sysid``; returns its ack (``ok`` and
        ``error`` say whether the simulator applied it) or None when no simulator answered in
        ``timeout_s`` (wall clock: nobody subscribed, or the simulator is not stepping)."""
        schema = {"wind": SCHEMA_CMD_WIND, "gust": SCHEMA_CMD_GUST}[kind]
        pub = self._publisher(sysid, kind)
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)  # the simulator's subscriber is not known here yet
        if not pub.matching_status.matching:
            return None
        cid = uuid.uuid4().hex[:12]
        msg = {"schema": schema, "id": cid}
        msg.update({k: float(v) for k, v in args.items() if v is not None})
        pub.put(json.dumps(msg).encode())
        with self._cv:
            while cid not in self._acks:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)
            return self._acks.pop(cid)

    def wind(self, sysid: int, *, timeout_s: float = 5.0, **args) -> dict | None:
        """``mean_speed_m_s``, ``direction_from_deg`` (compass, FROM) or ``direction_to_deg``
        (ENU, TOWARD), ``turbulence_scale``, ``onset_s``."""
        return self.send(sysid, "wind", _direction_to(args), timeout_s=timeout_s)

    def gust(self, sysid: int, *, timeout_s: float = 5.0, **args) -> dict | None:
        """``peak_m_s``, ``direction_from_deg`` or ``direction_to_deg``, ``rise_s``,
        ``hold_s``, ``delay_s``/``start_s``."""
        return self.send(sysid, "gust", _direction_to(args), timeout_s=timeout_s)


def _direction_to(args: dict) -> dict:
    """``args`` with a compass ``direction_from_deg`` given as the payload's
    ``direction_to_deg`` (ValueError when both are given)."""
    if "direction_from_deg" not in args:
        return args
    out = dict(args)
    v = out.pop("direction_from_deg")
    if "direction_to_deg" in out:
        raise ValueError("give direction_from_deg (compass, where the wind comes from) or "
                         "direction_to_deg, not both")
    out["direction_to_deg"] = direction_to_deg_from_compass_from(float(v))
    return out


# --- monitor ----------------------------------------------------------------------------------

@dataclass
class VehicleView:
    sysid: int
    truth: dict | None = None
    wind: dict | None = None
    ctrl: dict | None = None
    status: dict | None = None
    sim_alive: bool = False
    autopilot_alive: bool = False
    truth_count: int = 0
    ctrl_count: int = 0
    last_wall: float = 0.0


@dataclass
class MonitorState:
    vehicles: dict[int, VehicleView] = field(default_factory=dict)
    campaigns: dict[str, dict] = field(default_factory=dict)
    bad_samples: int = 0


class Monitor:
    """Subscribes to every vehicle and campaign on the bus and keeps the latest of each."""

    def __init__(self, session):
        self.session = session
        self.state = MonitorState()
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        lv = session.liveliness()
        self._subs = [
            session.declare_subscriber("qball/*/sim/*", self._on_sample),
            session.declare_subscriber("qball/*/autopilot/*", self._on_sample),
            session.declare_subscriber("qball/campaign/*/status", self._on_sample),
            lv.declare_subscriber("qball/*/sim/alive", self._on_alive, history=True),
            lv.declare_subscriber("qball/*/autopilot/alive", self._on_alive, history=True),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []

    def _vehicle(self, key: str) -> VehicleView | None:
        try:
            sysid = int(key.split("/")[1])
        except (IndexError, ValueError):
            return None
        v = self.state.vehicles.get(sysid)
        if v is None:
            v = self.state.vehicles[sysid] = VehicleView(sysid)
        return v

    def _on_alive(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self._lock:
            v = self._vehicle(key)
            if v is None:
                return
            alive = sample.kind == zenoh.SampleKind.PUT
            if "/sim/" in key:
                v.sim_alive = alive
            else:
                v.autopilot_alive = alive

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            kind, value = decode_sample(key, sample.payload.to_bytes())
        except ValueError:
            with self._lock:
                self.state.bad_samples += 1
            return
        with self._lock:
            if kind == "campaign":
                self.state.campaigns[key.split("/")[2]] = value
                return
            if kind in ("unknown", "ack"):
                return
            v = self._vehicle(key)
            if v is None:
                return
            v.last_wall = time.monotonic()
            if kind == "truth":
                v.truth = value[-1]
                v.truth_count += len(value)
            elif kind == "ctrl":
                v.ctrl = value[-1]
                v.ctrl_count += len(value)
            elif kind == "wind":
                v.wind = value
            elif kind == "status":
                v.status = value

    def render(self) -> str:
        """A text snapshot: one line per vehicle, one per campaign."""
        with self._lock:
            vs = sorted(self.state.vehicles.values(), key=lambda v: v.sysid)
            camps = dict(self.state.campaigns)
            elapsed = max(1e-6, time.monotonic() - self._t0)
            lines = [f"{'sys':>3} {'alive':<6} {'t_s':>8} {'x_m':>7} {'y_m':>7} {'z_m':>6} "
                     f"{'swing':>6} {'wind':>5} {'|err|':>6} {'sat':>3} {'mode':<10} "
                     f"{'truth/s':>7} {'ctrl/s':>6}"]
            for v in vs:
                t = v.truth or {}
                pos = t.get("pos_enu_m")
                wind = (v.wind or {}).get("wind_enu_m_s")
                c = v.ctrl or {}
                err = c.get("pos_err_enu_m")
                st = v.status or {}
                alive = ("S" if v.sim_alive else "-") + ("A" if v.autopilot_alive else "-")
                lines.append(
                    f"{v.sysid:>3} {alive:<6} {_num(t.get('t_s'), 8, 2)} "
                    f"{_num(pos[0] if pos is not None else None, 7, 2)} "
                    f"{_num(pos[1] if pos is not None else None, 7, 2)} "
                    f"{_num(pos[2] if pos is not None else None, 6, 2)} "
                    f"{_num(math.degrees(t['swing_rad']) if 'swing_rad' in t else None, 6, 1)} "
                    f"{_num(math.hypot(wind[0], wind[1]) if wind else None, 5, 1)} "
                    f"{_num(None if err is None else math.sqrt(sum(e * e for e in err)), 6, 3)} "
                    f"{('yes' if c.get('saturated', 0) > 0.5 else 'no') if c else '-':>3} "
                    f"{str(st.get('mode', '-'))[:10]:<10} "
                    f"{v.truth_count / elapsed:7.0f} {v.ctrl_count / elapsed:6.0f}")
            if not vs:
                lines.append("(no vehicle on the bus yet)")
            for name, c in sorted(camps.items()):
                workers = c.get("workers")
                n_workers = counted(workers, "worker") if isinstance(workers, int) else "? workers"
                lines.append(f"campaign {name}: {c.get('done', '?')}/{c.get('total', '?')} done, "
                             f"{c.get('failed', 0)} did not finish, {n_workers}, "
                             f"{_num(c.get('flights_per_min'), 1, 0).strip()} flights/min, "
                             f"{c.get('state', '?')}")
            return "\n".join(lines)


def _num(v, width: int, digits: int) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return f"{'-':>{width}}"
    return f"{v:{width}.{digits}f}"


# --- command line -----------------------------------------------------------------------------

def add_monitor_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``monitor`` (shared with ``qball-gcs monitor``)."""
    p.add_argument("--connect", type=ca.zenoh_endpoint, action="append", default=None,
                   metavar="ENDPOINT",
                   help=f"zenoh router to join (default {DEFAULT_ENDPOINT}; repeatable)")
    p.add_argument("--interval", type=ca.positive_float, default=1.0, metavar="S",
                   help="refresh period in wall seconds (default 1)")
    p.add_argument("--duration", type=ca.positive_float, default=None, metavar="S",
                   help="stop after S wall seconds (default: until Ctrl-C)")
    p.add_argument("--once", action="store_true",
                   help="print one snapshot after --duration (default 1 s) and exit")


def run_monitor(args: argparse.Namespace, out=None) -> int:
    """:func:`monitor_bus` with the options of :func:`add_monitor_arguments`."""
    return monitor_bus(args.connect or [DEFAULT_ENDPOINT], once=args.once,
                       duration_s=args.duration, interval_s=args.interval, out=out)


def monitor_bus(connect=(DEFAULT_ENDPOINT,), *, once: bool = False,
                duration_s: float | None = None, interval_s: float = 1.0, out=None) -> int:
    """Show every vehicle and campaign on the bus, refreshed every ``interval_s`` wall
    seconds, until Ctrl-C / ``duration_s``; ``once``: one snapshot after ``duration_s``
    (default 1 s) of listening. Exit code 0, or 1 when no router answers at ``connect``."""
    out = out or sys.stdout
    connect = list(connect)
    try:
        session = open_session("client", connect)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError: nobody at the endpoint
        print(f"monitor: cannot join the zenoh router at {', '.join(connect)}: "
              f"{zenoh_error_text(exc)}\n"
              f"  start one with: qball-router --listen {connect[0]}", file=sys.stderr)
        return 1
    mon = Monitor(session)
    duration = duration_s if duration_s is not None else (1.0 if once else None)
    t_end = None if duration is None else time.monotonic() + duration
    tty = hasattr(out, "isatty") and out.isatty() and not once
    interval_s = max(0.05, interval_s)
    try:
        while True:
            now = time.monotonic()
            wait = interval_s if t_end is None else min(interval_s, max(0.0, t_end - now))
            time.sleep(max(0.0, wait))
            done = t_end is not None and time.monotonic() >= t_end
            if not once or done:
                out.write(("\x1b[H\x1b[J" if tty else "") + mon.render() + "\n")
                out.flush()
            if done:
                break
    except KeyboardInterrupt:
        pass
    finally:
        mon.close()
        session.close()
    return 0


#: a vehicle's MAVLink system id, 1 + instance
_SYSID = ca.int_in(1, ca.MAX_INSTANCE + 1, f"a system id in 1..{ca.MAX_INSTANCE + 1}")


def _build_parser() -> argparse.ArgumentParser:
    p = ca.OneLineParser(
        prog="python -m gcs_tools.bus_common",
        description="zenoh bus tools: monitor the fleet, send wind and gust commands.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    add_monitor_arguments(sub.add_parser("monitor", help="show every vehicle and campaign"))
    for name, helptext in (("wind", "change the mean wind / turbulence of a simulator"),
                           ("gust", "start a 1-cos gust on a simulator")):
        q = sub.add_parser(name, help=helptext)
        q.add_argument("--connect", type=ca.zenoh_endpoint, action="append", default=None,
                       metavar="ENDPOINT", help=f"zenoh router (default {DEFAULT_ENDPOINT})")
        q.add_argument("--sysid", type=_SYSID, default=1, help="vehicle system id 1+i (default 1)")
        q.add_argument("--timeout", type=ca.positive_float, default=5.0, metavar="S",
                       help="wait this long for the simulator's ack (default 5)")
        d = q.add_mutually_exclusive_group()
        d.add_argument("--dir", type=ca.finite_float, default=None, metavar="DEG",
                       help=setting_help(name, "direction_from_deg", "as qball-gcs wind"))
        d.add_argument("--direction-to", type=ca.finite_float, default=None, metavar="DEG",
                       help=setting_help(name, "direction_to_deg"))
        if name == "wind":
            q.add_argument("--speed", type=ca.finite_float, default=None, metavar="M_S",
                           help=setting_help("wind", "mean_speed_m_s"))
            q.add_argument("--turbulence", type=ca.finite_float, default=None, metavar="SCALE",
                           help=setting_help("wind", "turbulence_scale"))
            q.add_argument("--onset", type=ca.finite_float, default=None, metavar="S",
                           help=setting_help("wind", "onset_s"))
        else:
            q.add_argument("--peak", type=ca.finite_float, required=True, metavar="M_S",
                           help=setting_help("gust", "peak_m_s"))
            q.add_argument("--rise", type=ca.finite_float, default=None, metavar="S",
                           help=setting_help("gust", "rise_s"))
            q.add_argument("--hold", type=ca.finite_float, default=None, metavar="S",
                           help=setting_help("gust", "hold_s"))
            q.add_argument("--delay", type=ca.finite_float, default=None, metavar="S",
                           help="start after this much sim time (default now)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = ca.parse_or_code(parser, argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    if args.command is None:
        parser.print_usage(sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "monitor":
        return run_monitor(args)
    direction_to = (args.direction_to if args.dir is None
                    else direction_to_deg_from_compass_from(args.dir))
    if args.command == "wind":
        cmd = {"mean_speed_m_s": args.speed, "direction_to_deg": direction_to,
               "turbulence_scale": args.turbulence, "onset_s": args.onset}
    else:
        if direction_to is None:
            print("gust: --dir (or --direction-to) is required", file=sys.stderr)
            return 2
        cmd = {"peak_m_s": args.peak, "direction_to_deg": direction_to,
               "rise_s": args.rise, "hold_s": args.hold, "delay_s": args.delay}
    cmd = {k: v for k, v in cmd.items() if v is not None}
    if not cmd:
        print(f"{args.command}: nothing to set (see --help)", file=sys.stderr)
        return 2
    connect = args.connect or [DEFAULT_ENDPOINT]
    try:
        client = BusClient(connect)
    except Exception as exc:  # noqa: BLE001
        print(f"{args.command}: cannot join the zenoh router at {', '.join(connect)}: "
              f"{zenoh_error_text(exc)}",
              file=sys.stderr)
        return 1
    with client:
        ack = client.send(args.sysid, args.command, cmd, timeout_s=args.timeout)
    if ack is None:
        print(f"{args.command}: no ack from vehicle {args.sysid} within {args.timeout:g} s "
              f"(is its simulator on the bus and stepping?)", file=sys.stderr)
        return 1
    print(json.dumps(ack))
    return 0 if ack.get("ok") else 1


if __name__ == "__main__":
    sys.exit(main())
