"""The port map of a fleet: which UDP port each link of instance ``i`` uses by default.

Instance ``i`` (0, 1, ...) is one simulator + autopilot pair with MAVLink system id ``1 + i``:

==================  ============  ========================================================
link                port          who listens
==================  ============  ========================================================
HIL                 4560 + i      qball-sitl (its autopilot sends HEARTBEAT there first)
sim-control         14560 + i     qball-sitl (SIM_* parameters, the gust command)
GCS telemetry out   14550 + i     the ground station (QGC, MAVProxy, qball-gcs listen there)
GCS link            18570 + i     qball-autopilot (a ground station may send to it directly)
==================  ============  ========================================================

Every command line takes its defaults and its help text from here (:func:`ports_for_instance`,
:data:`PORT_MAP_HELP`), so the numbers live in one place.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["HIL_BASE_PORT", "SIM_BASE_PORT", "GCS_OUT_BASE_PORT", "GCS_LINK_BASE_PORT",
           "LOOPBACK", "InstancePorts", "ports_for_instance", "sysid_for_instance",
           "PORT_MAP_HELP"]

HIL_BASE_PORT = 4560
SIM_BASE_PORT = 14560
GCS_OUT_BASE_PORT = 14550
GCS_LINK_BASE_PORT = 18570
#: where the default links of one machine meet
LOOPBACK = "127.0.0.1"

#: one line for help texts
PORT_MAP_HELP = (f"instance i: HIL port {HIL_BASE_PORT}+i, sim-control {SIM_BASE_PORT}+i, "
                 f"GCS output {GCS_OUT_BASE_PORT}+i, GCS link {GCS_LINK_BASE_PORT}+i, "
                 f"system id 1+i")


@dataclass(frozen=True)
class InstancePorts:
    """The default UDP ports of instance ``instance``."""
    instance: int
    hil: int
    sim: int
    gcs_out: int
    gcs_link: int

    @property
    def sysid(self) -> int:
        """The MAVLink system id of the instance's vehicle (and of its simulator)."""
        return sysid_for_instance(self.instance)


def ports_for_instance(i: int) -> InstancePorts:
    """The default ports of instance ``i`` (>= 0; ValueError otherwise or past the port range)."""
    if isinstance(i, bool) or not isinstance(i, int) or i < 0:
        raise ValueError(f"instance must be an integer >= 0, got {i!r}")
    if max(HIL_BASE_PORT, SIM_BASE_PORT, GCS_OUT_BASE_PORT, GCS_LINK_BASE_PORT) + i > 65535:
        raise ValueError(f"instance {i} puts a port past 65535")
    return InstancePorts(i, HIL_BASE_PORT + i, SIM_BASE_PORT + i, GCS_OUT_BASE_PORT + i,
                         GCS_LINK_BASE_PORT + i)


def sysid_for_instance(i: int) -> int:
    """MAVLink system id of instance ``i``: 1 + i."""
    return 1 + i
