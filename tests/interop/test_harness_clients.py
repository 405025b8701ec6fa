"""MAVSDK-Python on the address the harness gives it (``SitlStack.mavsdk_address``): the
snippet of docs/TESTING.md "Writing SITL tests", bounded in wall time."""
from __future__ import annotations

import asyncio

import pytest

pytest.importorskip("mavsdk", reason="MAVSDK-Python is not installed (pip install 'mavsdk>=4.1')")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.interop


def test_mavsdk_sees_the_vehicle_on_the_harness_address(qball_stack):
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
