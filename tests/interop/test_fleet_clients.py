"""MAVSDK-Python and MAVProxy on one vehicle of a fleet in the shared processes
(:func:`qball_flights.fleet_harness.start_fleet`, two groups: vehicles 1-2 in one simulator +
autopilot process pair, vehicle 3 in the second): each finds that vehicle, with its own system
id, on its own address, as it finds a lone one. Bounded in wall time; MAVSDK's test is skipped
without MAVSDK-Python, MAVProxy's (``mavproxy_factory``) without MAVProxy."""
from __future__ import annotations

import asyncio

import pytest

from qball_flights.fleet_harness import start_fleet

from . import mavproxy_factory, warm_kernels

pytestmark = pytest.mark.interop
_FIXTURES = (mavproxy_factory, warm_kernels)  # defined in the package, found by pytest here


@pytest.fixture
def fleet3(tmp_path, warm_kernels):
    with start_fleet(3, groups=2, speed=1, log_dir=tmp_path / "fleet") as fleet:
        yield fleet


def test_mavproxy_reads_the_parameters_of_the_second_vehicle_of_a_fleet(fleet3, request):
    v = fleet3.vehicles[1]
    mp = request.getfixturevalue("mavproxy_factory")(v.mavproxy_master)
    mp.expect(rf"Detected vehicle {v.sysid}:1 on link", 60.0)
    m, _ = mp.expect(r"Received (\d+) parameters", 60.0)
    assert int(m.group(1)) > 50


def test_mavsdk_finds_the_third_vehicle_of_a_fleet_in_its_second_group_on_its_address(fleet3):
    pytest.importorskip("mavsdk", reason="MAVSDK-Python is not installed (pip install "
                                         "'mavsdk>=4.1')")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    v = fleet3.vehicles[2]

    async def main():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(v.mavsdk_address)
            drone = await mavsdk.first_autopilot(timeout_s=10)
            assert drone is not None
            async for health in TelemetryAsync(drone).subscribe_health():
                if health.is_local_position_ok:
                    return True

    assert asyncio.run(asyncio.wait_for(main(), 60.0))
