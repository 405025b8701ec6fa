"""``qball-sitl``: the QBall2 + payload simulator behind a MAVLink HIL link.

    qball-sitl [--config FILE.toml] [--instance I] [--speed X|max] [--hil-rate HZ]
               [--bind 127.0.0.1] [--seed N] [--log-level LEVEL]

Instance ``I`` listens for its autopilot on UDP 4560+I (HIL) and for wind/gust control on
UDP 14560+I (MAVLink system id 1+I); see :mod:`sitl.bridge` and :mod:`sitl.simcontrol_link` for the protocol. Exit codes:
0 after SIGINT/SIGTERM, 1 when the simulation or the network failed, 2 for a bad command line
or configuration (the message names the field).
"""
from __future__ import annotations

import argparse
import logging
import math
import signal
import sys

from qball_common import cliargs as ca
from qball_common import ports as P
from qball_common import shipped
from qball_common.spinwait import DEFAULT_SPIN_US

from .params import ConfigError, load_config

PROG = "qball-sitl"
log = logging.getLogger("sitl.cli")


_speed = ca.speed_factor  # the shared argument types: qball_common.cliargs
_positive = ca.positive_float
_nonneg = ca.nonneg_float
_origin = ca.float_list(2, 3, "LAT,LON or LAT,LON,ALT in deg/deg/m")


def build_parser() -> argparse.ArgumentParser:
    p = ca.OneLineParser(
        prog=PROG,
        description="Simulate a Quanser QBall2 with a rope-suspended payload in wind and serve "
                    "it to an autopilot over MAVLink HIL (lockstep: one HIL step per "
                    "HIL_ACTUATOR_CONTROLS). Wind and gusts are set live through SIM_* "
                    "parameters on the sim-control endpoint, e.g. "
                    "'mavproxy.py --master=udpout:127.0.0.1:14560' then "
                    "'param set SIM_WIND_SPD 6.7'.",
        epilog=f"Ports: HIL {P.HIL_BASE_PORT}+I, sim-control {P.SIM_BASE_PORT}+I, system id 1+I. "
               "The SITL waits for the "
               "autopilot's HEARTBEAT on the HIL port before sending sensor data.")
    p.add_argument("--config", metavar="FILE.toml",
                   help="simulator configuration (TOML; sections as in sitl.params), or "
                        "the name of a shipped one: paper_strong, paper_weak. Default: the "
                        "QBall2 of the paper at rest on the ground, payload under it")
    p.add_argument("--instance", type=ca.instance, default=0, metavar="I",
                   help="vehicle instance: offsets both ports by I, system id 1+I (default 0)")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="X|max",
                   help="sim time = wall time * X (default 1 = real time); 'max' runs unpaced, "
                        "as fast as the autopilot answers")
    p.add_argument("--hil-rate", type=ca.rate_hz, default=250.0, metavar="HZ",
                   help="HIL frames per second of sim time; must divide the physics rate "
                        "(default 250 with 1000 Hz physics)")
    p.add_argument("--state-rate", type=ca.rate_hz, default=None, metavar="HZ",
                   help="HIL_STATE_QUATERNION (truth) rate, dividing the HIL rate (default: "
                        "every HIL frame)")
    p.add_argument("--bind", type=ca.local_address, default="127.0.0.1", metavar="ADDR",
                   help="address to listen on (default 127.0.0.1; another interface only "
                        "when you mean it)")
    p.add_argument("--hil-port", type=ca.listen_port, default=None, metavar="PORT",
                   help=f"HIL port (default {P.HIL_BASE_PORT}+I; 0: any free port, logged at start)")
    p.add_argument("--sim-port", type=ca.listen_port, default=None, metavar="PORT",
                   help=f"sim-control port (default {P.SIM_BASE_PORT}+I; 0: any free port, logged at "
                        "start)")
    p.add_argument("--seed", type=ca.seed, default=None, metavar="N",
                   help="random seed of turbulence and sensor noise (default: sim.seed of the "
                        "config, 0)")
    p.add_argument("--origin", type=_origin, default=None, metavar="LAT,LON[,ALT]",
                   help="geodetic position of the world origin for HIL_STATE_QUATERNION "
                        "(default 47.397742,8.545594 and environment.ground_altitude_amsl_m)")
    p.add_argument("--spin-us", type=_nonneg, default=None, metavar="US",
                   help="busy-poll the HIL socket for up to US microseconds of wall time before "
                        "blocking for the autopilot's answer (faster lockstep, costs a core while "
                        "it spins; backs off by itself on a busy machine). Default: "
                        f"{DEFAULT_SPIN_US:g} with --speed max, 0 (off) otherwise")
    p.add_argument("--resend-ms", type=_positive, default=None, metavar="MS",
                   help="re-send the current frame after this much wall time without an "
                        "answer (default 20, at least 5 HIL periods; a value given is used as "
                        "is, e.g. 5 on a lossy loopback link)")
    p.add_argument("--link-timeout", type=_positive, default=None, metavar="S",
                   help="report the HIL link lost after this much wall time without any "
                        "packet from the autopilot (default 0.5 / speed, at least 0.2: within "
                        "1 s of sim time up to --speed 5)")
    p.add_argument("--truth-log", default=None, metavar="FILE",
                   help="write the true state at every HIL step to FILE (read with "
                        "qball_common.truthlog.read_truth_log)")
    p.add_argument("--truth-log-max-mb", type=_positive, default=512.0, metavar="MB",
                   help="stop writing the truth log when it would pass MB megabytes (10^6 "
                        "bytes), with a warning; the flight goes on (default 512: 1.7 h of "
                        "sim time at 250 Hz)")
    p.add_argument("--stop-at", type=_positive, default=None, metavar="S",
                   help="stop (exit code 0) when sim time reaches S seconds")
    p.add_argument("--hold-at", type=_nonneg, default=None, metavar="S",
                   help="hold the clock (sim time frozen, no frame sent) when sim time reaches "
                        "S seconds, until SIM_HOLD is set to 0 on the sim-control endpoint: a "
                        "ground station uploads, arms and starts a flight at a defined sim time")
    p.add_argument("--hold-on-disarm", action="store_true",
                   help="hold the clock when the vehicle disarms after a flight (SIM_HOLD_DISARM): "
                        "the run, and its truth log, end at the disarm however late it is stopped")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key of the sim-control endpoint (64 hex characters, "
                        "32 bytes, or a passphrase as MAVProxy's 'signing setup'); with it, "
                        "only signed commands are obeyed (qball-gcs signing keygen makes one)")
    p.add_argument("--realtime", action="store_true",
                   help="ask for real-time scheduling (SCHED_FIFO, else nice -10; needs the "
                        "privilege, says so otherwise): steadier lockstep on a busy machine")
    p.add_argument("--zenoh", type=ca.zenoh_endpoint, default=None, metavar="ENDPOINT",
                   help="publish truth/wind on the zenoh bus and take wind/gust commands from "
                        "it (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--log-level", type=ca.log_level, default="INFO", metavar="LEVEL",
                   help=f"logging level: {', '.join(ca.LOG_LEVELS)} (default INFO)")
    return p


class _SimTimeFilter(logging.Filter):
    """Stamps every record with ``sim_t``: the simulator's time in s (0 before it exists)."""

    def __init__(self, holder: dict):
        super().__init__()
        self._holder = holder

    def filter(self, record: logging.LogRecord) -> bool:
        sim = self._holder.get("sim")
        record.sim_t = float(sim.t_s) if sim is not None else 0.0
        return True


def link_timeout_for(speed: float) -> float:
    """Default wall time after which a silent peer is reported lost: 0.5 s at real time,
    shorter when faster (at most 1 s of sim time up to 5x), never below 0.2 s."""
    return max(0.2, 0.5 / speed)


def _error(msg: str) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    holder: dict = {"sim": None}
    # Ctrl-C / SIGTERM while starting: stop without a traceback; then: stop the bridge
    with ca.StartupSignals() as early, ca.stderr_logging(
            args.log_level, "%(asctime)s t=%(sim_t).3fs %(levelname)s %(name)s: %(message)s",
            _SimTimeFilter(holder)):
        return early.call(PROG, _run, args, holder, early)


def origin_of(option: list[float] | None, cfg):
    """The world origin ``--origin LAT,LON[,ALT]`` gives (None: the default one), its altitude
    the configuration's ground by default; ValueError naming the option as the user gave it."""
    if option is None:
        return None
    from qball_common.geodesy import GeoOrigin
    alt = option[2] if len(option) == 3 else cfg.environment.ground_altitude_amsl_m
    try:
        return GeoOrigin(option[0], option[1], alt).check_simulated()
    except ValueError as exc:
        raise ValueError(f"--origin {','.join(f'{v:g}' for v in option)}: {exc}") from None


def _run(args, holder: dict, early: ca.StartupSignals) -> int:
    try:
        cfg = load_config(args.config)
        if args.seed is not None:
            cfg = cfg.replace(sim={"seed": args.seed})
    except ConfigError as exc:
        return _error(str(exc))
    if args.config is not None:
        log.info("simulator configuration %s",
                 shipped.resolve(args.config, "configs").resolve())
    signing = None
    if args.signing_key is not None:
        from qball_common.signing import SigningConfig, SigningKeyError, key_file_is_private
        try:
            signing = SigningConfig.from_file(args.signing_key)
        except SigningKeyError as exc:
            return _error(str(exc))
        if not key_file_is_private(args.signing_key):
            log.warning("signing key file %s is readable by group/others (chmod 600 it)",
                        args.signing_key)
        log.info("sim-control endpoint: MAVLink 2 signing on (key %s)", signing.fingerprint)

    # the simulator's kernels are compiled (or loaded from the cache) on this import; a first
    # run says so while it compiles them, and marks them compiled for the next start
    from qball_common import jit_cache
    first_run = bool(jit_cache.announce(("sitl",), PROG))
    from qball_common.geodesy import GeoOrigin
    from .bridge import BridgeConfig, SitlBridge
    from .simulation import Simulator
    if first_run:
        from . import warmup
        warmup.compile_all()
        jit_cache.mark_ready("sitl")

    try:
        origin = origin_of(args.origin, cfg)
        bcfg = BridgeConfig(instance=args.instance, bind=args.bind, hil_port=args.hil_port,
                            sim_port=args.sim_port, hil_rate_hz=args.hil_rate,
                            state_rate_hz=args.state_rate, speed=args.speed,
                            resend_timeout_s=(None if args.resend_ms is None
                                              else args.resend_ms / 1000.0),
                            link_lost_timeout_s=(args.link_timeout if args.link_timeout
                                                 else link_timeout_for(args.speed)),
                            origin=origin,
                            truth_log_path=args.truth_log, stop_at_s=args.stop_at,
                            hold_at_s=args.hold_at, hold_on_disarm=args.hold_on_disarm,
                            truth_log_max_bytes=math.ceil(args.truth_log_max_mb * 1e6),
                            signing=signing,
                            spin_wait_s=None if args.spin_us is None else args.spin_us * 1e-6)
        bcfg.validate(cfg.sim.physics_rate_hz)
        sim = Simulator(cfg)
    except (ConfigError, ValueError) as exc:
        return _error(str(exc))
    holder["sim"] = sim

    def _on_signal(signum: int) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        bridge.stop()
    if args.realtime:
        from qball_common.realtime import raise_priority
        log.info("scheduling: %s", raise_priority())
    try:
        bus = None
        if args.zenoh:
            from .bus import SimBus, SimBusSettings
            bus = SimBus(bcfg.sysid, SimBusSettings(connect=(args.zenoh,)))
        bridge = SitlBridge(sim, bcfg, bus=bus)
    except OSError as exc:
        if exc.filename is not None and args.truth_log is not None:  # the truth log's file
            return _error(f"--truth-log {exc.filename}: {exc.strerror or exc}")
        log.error("%s", exc.strerror or exc)
        return 1

    try:
        early.on_stop(_on_signal)  # (at once for a signal the JIT's C code swallowed)
        return bridge.run()
    finally:
        bridge.close()
        if bridge.bus is not None:
            bridge.bus.close()


if __name__ == "__main__":
    sys.exit(main())
