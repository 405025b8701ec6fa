"""Several vehicles for a user's own test, in shared processes: :func:`start_fleet`.

::

    from qball_flights.fleet_harness import start_fleet

    with start_fleet(3, seed=0, speed="max") as fleet:
        v2 = fleet.vehicles[1]
        v2.gcs.arm()
        v2.gcs.takeoff(1.0)
        v2.wait_altitude(1.0, tol_m=0.1, timeout_s=30)

:func:`start_fleet` starts, per group of vehicles (``groups``, see
:mod:`qball_flights.fleet_groups`; one group up to 16 vehicles), one ``qball-sitl-fleet``
(:mod:`sitl.fleet`) serving the group's simulators and one ``qball-autopilot-fleet``
(:mod:`autopilot.fleet`) running its flight stacks, on free loopback ports, connects a ground station to every vehicle
and to every simulator's sim-control endpoint, and returns once every vehicle's HEARTBEAT has
come and its sim time advances. Each of :attr:`SitlFleet.vehicles` is a
:class:`qball_flights.harness.SitlStack` with everything a lone stack offers (its own ``gcs``,
wind and gusts, clock hold, waits, truth log and tlog under ``log_dir/vehicle<sysid>/``, the
MAVSDK and MAVProxy addresses), with one difference: the processes are shared, so stopping one
vehicle (``stop``, ``close``, ``flight_report``) stops the whole fleet. The logs of the shared
processes are ``log_dir/sitl-fleet.log`` and ``log_dir/autopilot-fleet.log`` (with several
groups: ``sitl-fleet-<j>.log``, ``autopilot-fleet-<j>.log`` for group j). Vehicle k has the
instance I + k of a block of free instances (system id 1 + I + k) and the seed ``seed + k``,
exactly the vehicle ``start_stack(seed=seed + k)`` would fly alone.
"""
from __future__ import annotations

import sys
import tempfile
import threading
import weakref
from dataclasses import dataclass
from pathlib import Path

from gcs_tools import mavclient as mc
from qball_common.net import free_udp_ports
from qball_common.signing import SigningConfig

from . import fleet_groups
from . import harness as h
from .gcs_client import GcsClient
from .processes import Child

__all__ = ["SitlFleet", "start_fleet"]


class _FleetResources(h._Resources):
    """A fleet's resources: one pump thread per vehicle, a block of instances."""

    kind = "fleet"

    def __init__(self):
        super().__init__()
        self.pumps: list[threading.Thread] = []
        self.instances: list[int] = []

    def stop(self, by: str = "stop()") -> None:
        self.pump_stop.set()
        for t in self.pumps:
            if t is not threading.current_thread():
                t.join(5.0)
        super().stop(by)
        for i in self.instances:
            h._give_instance(i)
        self.instances = []


def _take_instances(n: int) -> list[int]:
    """The lowest block of ``n`` consecutive instances no live stack or fleet uses."""
    with h._instances_lock:
        for first in range(254 - n + 1):
            block = range(first, first + n)
            if not any(i in h._live_instances for i in block):
                h._live_instances.update(block)
                return list(block)
    raise h.StackError(f"no {n} consecutive free instances (system ids) left")


@dataclass
class SitlFleet(h._Running):
    """The running fleet: :attr:`vehicles` in vehicle order (made by :func:`start_fleet`)."""
    vehicles: list[h.SitlStack]
    log_dir: Path
    _res: _FleetResources
    # running, stop(), close() and ``with`` come from harness._Running


def start_fleet(count: int, groups: int | str = "auto", **options) -> SitlFleet:
    """Start ``count`` vehicles in shared processes (``groups`` groups of consecutive vehicles,
    two processes each; ``auto``: :func:`qball_flights.fleet_groups.auto_groups`) with the
    :class:`qball_flights.harness.StackOptions` given as keywords (``controller``, ``config``,
    ``seed`` of the first vehicle, ``speed``, ``signing_key``, ``hold_at_s``, ``log_dir``,
    ...; not ``zenoh``) and return the fleet once every vehicle is up. StackError when one does
    not come up (nothing is left running then). A process that exits at start-up because a
    chosen free port was taken in the meantime is started again on other ports, as
    :func:`qball_flights.harness.start_stack` does."""
    return h._retrying_taken_ports(_start_fleet_once, count, groups, **options)


def _start_fleet_once(count: int, groups: int | str, **options) -> SitlFleet:
    """One start-up of :func:`start_fleet` on newly chosen free ports."""
    if not (isinstance(count, int) and 1 <= count <= 254):
        raise ValueError(f"count must be an integer in 1..254, got {count!r}")
    split = fleet_groups.split(count, groups)  # ValueError for a bad ``groups``
    opts = h.StackOptions.of(**options)
    if opts.zenoh:
        raise ValueError("start_fleet does not start a zenoh router; use start_stack for the "
                         "bus, or qball-stack --processes shared --zenoh")
    if opts.spin_us is not None:
        raise ValueError("spin_us applies to start_stack (a pair of processes); a fleet's "
                         "shared processes never spin")
    h._check_controller_loads(opts.controller)  # before anything starts
    config = h._config_path(opts.config)
    speed_text, _ = h._speed(opts.speed)
    signing = SigningConfig.from_file(opts.signing_key) if opts.signing_key else None
    res = _FleetResources()
    try:
        if opts.log_dir is None:
            res.temp_dir = Path(tempfile.mkdtemp(prefix="qball-fleet-"))
            log_dir = res.temp_dir
        else:
            log_dir = Path(opts.log_dir)
            log_dir.mkdir(parents=True, exist_ok=True)
        res.instances = instances = _take_instances(count)
        first = instances[0]
        conns, ports = [], []
        for i in instances:
            (log_dir / f"vehicle{1 + i}").mkdir(exist_ok=True)
            vehicle = mc.Connection(mc.Endpoint("udpin", "127.0.0.1", 0), want_sysid=1 + i,
                                    name=f"autopilot of system {1 + i} (qball-autopilot-fleet)",
                                    signing=signing)
            res.connections.append(vehicle)
            gcs_port = vehicle.sock.getsockname()[1]
            vehicle.endpoint = mc.Endpoint("udpin", "127.0.0.1", gcs_port)
            hil, sim_port, link, mavsdk_port, mavproxy_port = free_udp_ports(5)
            vehicle.expect_from = ("127.0.0.1", link)
            conns.append(vehicle)
            ports.append(h.Ports(hil, sim_port, link, gcs_port, mavsdk_port, mavproxy_port))

        def plist(attr: str) -> str:
            return ",".join(str(getattr(p, attr)) for p in ports)

        def olist(attr: str) -> str:
            return ",".join(f"127.0.0.1:{getattr(p, attr)}" for p in ports)

        py = sys.executable
        env = h._child_env(opts.controller)
        group_of = []  # vehicle k -> the two processes of its group
        sims = []
        aps = []
        # every group's simulators first, serving, before any autopilot: an autopilot's own
        # sockets take ephemeral ports, which may be free ports planned for a simulator
        for j, (k0, n) in enumerate(split):
            tag = "" if len(split) == 1 else f"-{j}"
            sitl, ap = _group_argv(py, opts, config, speed_text, signing, log_dir,
                                   instances[k0:k0 + n], ports[k0:k0 + n], opts.seed + k0)
            sitl_child = Child(f"qball-sitl-fleet{tag}", sitl, log_dir / f"sitl-fleet{tag}.log")
            ap_child = Child(f"qball-autopilot-fleet{tag}", ap,
                             log_dir / f"autopilot-fleet{tag}.log")
            res.children += [sitl_child, ap_child]
            aps.append(ap_child)
            sitl_child.start(env)  # its clocks stand until an autopilot talks
            group_of += [[sitl_child, ap_child]] * n
        h._wait_bound(list({id(k[0]): k[0] for k in group_of}.values()),
                      [q for p in ports for q in (p.hil, p.sim_control)], opts.startup_timeout_s)
        for i, p, kids in zip(instances, ports, group_of):
            sim = mc.Connection(mc.Endpoint("udpout", "127.0.0.1", p.sim_control),
                                signing=signing,
                                name=f"simulator of system {1 + i} (sim-control endpoint)")
            res.connections.append(sim)
            sims.append(sim)
            h._wait_heartbeat(sim, kids[:1], opts.startup_timeout_s)
        for ap_child in aps:
            ap_child.start(env)
        vehicles = []
        for i, p, conn, sim, kids in zip(instances, ports, conns, sims, group_of):
            h._wait_heartbeat(conn, kids, opts.startup_timeout_s)
            h._wait_sim_time(conn, sim, kids, opts.startup_timeout_s)
            gcs = GcsClient(conn)
            pump = threading.Thread(target=h._pump, args=(gcs, sim, res.pump_stop), daemon=True,
                                    name=f"qball fleet vehicle {i} link reader")
            res.pumps.append(pump)
            pump.start()
            vehicles.append(h.SitlStack(
                options=h.StackOptions(**{**options, "seed": opts.seed + i - first}),
                instance=i, ports=p, log_dir=log_dir / f"vehicle{1 + i}", gcs=gcs, sim=sim,
                _res=res))
        fleet = SitlFleet(vehicles=vehicles, log_dir=log_dir, _res=res)
    except BaseException:
        res.close()
        raise
    # at garbage collection, and at interpreter exit
    weakref.finalize(fleet, res.close, "garbage collection or the interpreter's exit")
    return fleet


def _group_argv(py: str, opts: h.StackOptions, config, speed_text: str, signing, log_dir: Path,
                instances: list[int], ports: list[h.Ports],
                seed: int) -> tuple[list[str], list[str]]:
    """The command lines of one group's two shared processes (consecutive ``instances``; the
    first of them flies ``seed``, the next ones seed + 1, ...)."""

    def plist(attr: str) -> str:
        return ",".join(str(getattr(p, attr)) for p in ports)

    def olist(attr: str) -> str:
        return ",".join(f"127.0.0.1:{getattr(p, attr)}" for p in ports)

    first = instances[0]
    common = ["--count", str(len(instances)), "--instance", str(first), "--speed", speed_text,
              "--log-level", opts.log_level]
    sitl_opts, ap_opts = h._option_argv(opts, config, signing)
    sitl = [py, "-m", "sitl.fleet", *common, "--hil-ports", plist("hil"), "--sim-ports",
            plist("sim_control"), "--seed", str(seed), "--truth-log",
            str(log_dir / "vehicle{sysid}" / "truth.bin"), *sitl_opts]
    ap = [py, "-m", "autopilot.fleet", *common, "--sitl-ports", plist("hil"), "--gcs-ports",
          plist("gcs_link"), "--outs", olist("gcs"), "--outs", olist("mavsdk"), "--outs",
          olist("mavproxy"), "--tlog", str(log_dir / "vehicle{sysid}" / "flight.tlog"),
          *ap_opts]
    return sitl, ap
