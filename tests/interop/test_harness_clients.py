"""MAVSDK-Python and MAVProxy on the addresses the harness gives them
(``SitlStack.mavsdk_address``, ``SitlStack.mavproxy_master``): the snippets of docs/TESTING.md
"Writing SITL tests", bounded in wall time. MAVSDK's test is skipped without MAVSDK-Python;
MAVProxy's (``mavproxy_factory``) without MAVProxy."""
from __future__ import annotations

import asyncio

import pytest

from . import mavproxy_factory

pytestmark = pytest.mark.interop
_FIXTURES = (mavproxy_factory,)  # defined in the package, found by pytest here


def test_mavsdk_sees_the_vehicle_on_the_harness_address(qball_stack):
    pytest.importorskip("mavsdk", reason="MAVSDK-Python is not installed (pip install "
                                         "'mavsdk>=4.1')")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def main():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(qball_stack.mavsdk_address)
            drone = await mavsdk.first_autopilot(timeout_s=10)
            assert drone is not None
            async for health in TelemetryAsync(drone).subscribe_health():
                if health.is_local_position_ok:
                    return True

    assert qball_stack.mavsdk_address.startswith("udpin://127.0.0.1:")
    assert asyncio.run(asyncio.wait_for(main(), 60.0))


# (a client attached: a finite speed, as docs/TESTING.md says; at "max" the telemetry of every
# simulated second comes in a few milliseconds, and MAVProxy, flooded, lost parameters and
# took 60 s and more to fetch them on a loaded machine)
@pytest.mark.qball_stack(speed=5)
def test_mavproxy_reads_the_parameters_on_the_harness_address(qball_stack, request):
    mp = request.getfixturevalue("mavproxy_factory")(qball_stack.mavproxy_master)
    mp.expect(rf"Detected vehicle {qball_stack.sysid}:1 on link", 60.0)
    m, _ = mp.expect(r"Received (\d+) parameters", 60.0)
    assert int(m.group(1)) > 50
    mp.command("param show CTL_VARIANT", r"CTL_VARIANT\s+2\b")  # rbf, the default controller
