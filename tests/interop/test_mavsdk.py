"""MAVSDK (4.x, the native Python binding: ``mavsdk.asyncio``, no mavsdk_server) against
qball-autopilot and qball-sitl.

Under the default identity (``--identity px4``) MAVSDK treats the vehicle as PX4
(``set_takeoff_altitude`` sets the MIS_TAKEOFF_ALT parameter). Under ``--identity generic`` it
talks to the MAV_AUTOPILOT_GENERIC vehicle partly like PX4 (flight modes decoded from the
PX4 custom_mode layout, DO_SET_MODE with PX4 numbers and NaN for unused parameters, parameters
read bytewise by type) and partly like ArduPilot (``set_takeoff_altitude`` is kept in the
client and sent as NAV_TAKEOFF param7). The tests that depend on it run under both. Every
MAVSDK call is bounded by ``asyncio.wait_for``; the ``Mavsdk`` instance is destroyed when each
test's event loop ends.
"""
from __future__ import annotations

import asyncio
import math
import time
import numpy as np

import pytest

from . import (MISSIONS, ORIGIN, SYSID, check_landed_flight, float32,  # noqa: F401
               stack_factory, wait_hover, warm_kernels)

# Skipped only when MAVSDK-Python is not installed at all. Installed, it must be the native
# 4.x binding the test extra pins (mavsdk>=4.1): the gRPC-based 3.x line, or a native library
# that does not load, is a broken test environment and an error here, never a silent skip.
pytest.importorskip("mavsdk", reason="MAVSDK-Python is not installed (pip install 'mavsdk>=4.1')")
try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.offboard import (OffboardAsync, OffboardError, PositionNedYaw,
                                                 VelocityBodyYawspeed, VelocityNedYaw)
    from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
    from mavsdk.autopilot import Autopilot
    from mavsdk.vehicle import Vehicle
except ImportError as exc:
    from importlib.metadata import version as _version
    raise ImportError(f"mavsdk {_version('mavsdk')} is installed but is not the native 4.x "
                      f"binding these tests need (pip install 'mavsdk>=4.1'): {exc}") from exc

from autopilot.params import ParamStore  # noqa: E402

pytestmark = pytest.mark.interop

CALL_S = 10.0  # wall-clock bound of one MAVSDK call
IDENTITIES = ("px4", "generic")
DISCOVER_S = 15.0


async def call(coro, timeout_s: float = CALL_S):
    return await asyncio.wait_for(coro, timeout_s)


async def until(get, pred, timeout_s: float, what: str, interval_s: float = 0.1):
    """Poll the async getter ``get`` until ``pred(value)``; returns the value."""
    deadline = time.monotonic() + timeout_s
    value = None
    while True:
        value = await call(get())
        if pred(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} "
                                 f"(last: {getattr(value, '__dict__', value)!r})")
        await asyncio.sleep(interval_s)


class Client:
    """One MAVSDK ground station listening on a UDP port, with the plugins the tests use."""

    def __init__(self, port: int):
        self.port = port

    async def __aenter__(self) -> "Client":
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self.mavsdk = Mavsdk(cfg)
        try:
            await call(self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{self.port}"))
            self.system = await call(self.mavsdk.first_autopilot(timeout_s=DISCOVER_S),
                                     DISCOVER_S + 5.0)
            assert self.system is not None, f"no autopilot discovered within {DISCOVER_S} s"
            self.telemetry = TelemetryAsync(self.system)
            self.action = ActionAsync(self.system)
            self.param = ParamAsync(self.system)
            self.mission_raw = MissionRawAsync(self.system)
        except BaseException:
            self.mavsdk.destroy()
            raise
        return self

    async def __aexit__(self, *exc) -> None:
        self.mavsdk.destroy()

    async def estimate_ready(self) -> None:
        """The autopilot's estimate is valid (SYS_STATUS vision-position health, which MAVSDK
        reports as ``is_local_position_ok``): arming's preflight check will pass."""
        await until(self.telemetry.health, lambda h: h.is_local_position_ok, 15.0,
                    "health.is_local_position_ok")


    async def hold_at_1_m(self) -> None:
        """Arm, take off to 1 m (MAVSDK's takeoff altitude) and wait for HOLD."""
        await self.estimate_ready()
        await call(self.action.set_takeoff_altitude(1.0))
        await call(self.action.arm())
        await call(self.action.takeoff())
        await until(self.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 30.0, "HOLD")


def run(coro, timeout_s: float = 60.0):
    """Run one test's coroutine in a fresh event loop, bounded in wall time."""
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


@pytest.mark.parametrize("identity", IDENTITIES)
def test_mavsdk_discovers_the_vehicle_and_reads_telemetry_and_parameters(stack_factory,
                                                                         identity):
    stack = stack_factory(identity=identity)

    async def scenario():
        async with Client(stack.client_port) as c:
            # Then the system is a multicopter of the chosen autopilot type with our system id
            assert await call(c.system.get_system_id()) == SYSID
            assert await call(c.system.autopilot_type()) == \
                (Autopilot.PX4 if identity == "px4" else Autopilot.GENERIC)
            assert await call(c.system.vehicle_type()) == Vehicle.MULTICOPTER

            # and its position is the configured origin, on the ground
            pos = await until(c.telemetry.position, lambda p: math.isfinite(p.latitude_deg),
                              10.0, "a GLOBAL_POSITION_INT")
            assert pos.latitude_deg == pytest.approx(ORIGIN[0], abs=1e-6)
            assert pos.longitude_deg == pytest.approx(ORIGIN[1], abs=1e-6)
            assert pos.absolute_altitude_m == pytest.approx(ORIGIN[2], abs=0.05)
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.05)
            # disarmed, in POSCTL (PX4 main mode 3 decoded from the heartbeat)
            assert await call(c.telemetry.armed()) is False
            assert await until(c.telemetry.flight_mode, lambda m: m == FlightMode.POSCTL, 5.0,
                               "flight mode POSCTL") == FlightMode.POSCTL
            assert await call(c.telemetry.in_air()) is False

            # and the parameters read with their types: under the px4 identity the integer
            # ones are INT32 (bytewise, as PX4's), under the generic one every one is REAL32
            defaults = ParamStore()
            integers = [n for n in defaults.names if defaults.spec(n).integer]
            k1 = await call(c.param.get_param_float("POS_XY_K1"))
            assert k1 == float32(defaults.get("POS_XY_K1"))
            if identity == "px4":
                assert await call(c.param.get_param_int("CTL_VARIANT")) == 2
                await call(c.param.set_param_int("NAV_GCS_ACT", 1))
                assert await call(c.param.get_param_int("NAV_GCS_ACT")) == 1
                with pytest.raises(ParamError, match="VALUE_OUT_OF_RANGE"):
                    await call(c.param.set_param_int("NAV_GCS_ACT", 7))
                assert await call(c.param.get_param_int("NAV_GCS_ACT")) == 1
                # an INT32 parameter set as REAL32 is refused: by MAVSDK itself (WRONG_TYPE)
                # when its cache already holds the type, else by the vehicle's PARAM_ERROR
                # TYPE_MISMATCH (which MAVSDK's timing decides; the vehicle's answer is pinned
                # with pymavlink in the GCS link's tests), and nothing changes
                with pytest.raises(ParamError, match="TYPE_MISMATCH|WRONG_TYPE"):
                    await call(c.param.set_param_float("NAV_GCS_ACT", 2.0))
                assert await call(c.param.get_param_int("NAV_GCS_ACT")) == 1
                await call(c.param.set_param_int("NAV_GCS_ACT", 3))
            else:
                assert await call(c.param.get_param_float("CTL_VARIANT")) == 2.0
            # and a set is confirmed by the echo and reads back
            await call(c.param.set_param_float("POS_XY_K1", 1.31))
            assert await call(c.param.get_param_float("POS_XY_K1")) == float32(1.31)
            # and a value out of range is refused at once (PARAM_ERROR), nothing changed
            # (without PARAM_ERROR, MAVSDK retries and reports TIMEOUT)
            with pytest.raises(ParamError, match="VALUE_OUT_OF_RANGE"):
                await call(c.param.set_param_float("POS_XY_K1", 1e6))
            assert await call(c.param.get_param_float("POS_XY_K1")) == float32(1.31)
            every = await call(c.param.get_all_params(), 20.0)
            if identity == "px4":
                assert sorted(p.name for p in every.int_params) == sorted(integers)
                assert {p.name: p.value for p in every.int_params}["CTL_VARIANT"] == 2
                assert len(every.float_params) == len(defaults) - len(integers)
            else:
                assert len(every.float_params) == len(defaults) and not every.int_params

    run(scenario())


@pytest.mark.parametrize("identity", IDENTITIES)
def test_mavsdk_arms_takes_off_to_1_m_lands_and_the_vehicle_disarms(stack_factory, identity):
    stack = stack_factory(identity=identity)

    async def scenario():
        async with Client(stack.client_port) as c:
            # Given a different takeoff altitude on the vehicle, and MAVSDK's set to 1 m
            await call(c.param.set_param_float("MIS_TAKEOFF_ALT", 0.7))
            await call(c.action.set_takeoff_altitude(1.0))
            await c.estimate_ready()

            # When arming
            await call(c.action.arm())
            # Then the heartbeat says armed
            await until(c.telemetry.armed, bool, 5.0, "armed")

            # When taking off
            await call(c.action.takeoff())
            # Then it climbs through TAKEOFF to HOLD at MAVSDK's altitude (NAV_TAKEOFF param7,
            # or MIS_TAKEOFF_ALT set by MAVSDK for a PX4 autopilot)
            await until(c.telemetry.flight_mode,
                        lambda m: m in (FlightMode.TAKEOFF, FlightMode.HOLD), 5.0, "TAKEOFF")
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 30.0, "HOLD")
            assert await call(c.telemetry.in_air()) is True
            pos = await until(c.telemetry.position,
                              lambda p: abs(p.relative_altitude_m - 1.0) < 0.1, 10.0,
                              "relative altitude 1 m")
            assert pos.latitude_deg == pytest.approx(ORIGIN[0], abs=1e-6)
            await asyncio.get_running_loop().run_in_executor(
                None, lambda: wait_hover(stack, 1.0, 0.1))

            # When landing
            await call(c.action.land())
            # Then it descends in LAND, touches down and disarms by itself
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.LAND, 5.0, "LAND")
            await until(c.telemetry.armed, lambda a: a is False, 30.0, "disarmed")
            await until(c.telemetry.in_air, lambda a: a is False, 5.0, "on the ground")
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.POSCTL, 5.0,
                        "POSCTL after disarming")
            pos = await call(c.telemetry.position())
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.05)

    run(scenario(), 90.0)
    check_landed_flight(stack, 1.0)


def test_mavsdk_offboard_needs_a_setpoint_first_then_flies_to_it_and_the_fence_holds(
        stack_factory):
    """PX4's offboard rule, as MAVSDK expects it: ``start()`` without a setpoint fails, with
    one (MAVSDK streams it at 20 Hz) it enters OFFBOARD and the vehicle flies there; a
    setpoint outside the geofence is refused and the vehicle stays where it is."""
    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            offboard = OffboardAsync(c.system)
            await c.hold_at_1_m()
            # MAVSDK itself refuses start() before a setpoint was set
            with pytest.raises(OffboardError):
                await call(offboard.start())
            # With a setpoint 1 m north at 1 m, OFFBOARD starts and the vehicle flies there
            await call(offboard.set_position_ned(PositionNedYaw(1.0, 0.0, -1.0, 90.0)))
            await call(offboard.start())
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 5.0,
                        "OFFBOARD")
            await until(c.telemetry.position_velocity_ned,
                        lambda pv: abs(pv.position.north_m - 1.0) < 0.1, 20.0, "1 m north")
            # A setpoint 100 m north is refused: the vehicle stays about 1 m north
            await call(offboard.set_position_ned(PositionNedYaw(100.0, 0.0, -1.0, 90.0)))
            await asyncio.sleep(2.0 / stack.speed)  # 2 s of sim time at the stack's speed
            pv = await call(c.telemetry.position_velocity_ned())
            assert abs(pv.position.north_m - 1.0) < 0.2, pv.position
            # the stream goes on but is refused: OFFBOARD ends in HOLD after 1 s without a
            # valid setpoint
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 10.0, "HOLD")
            await call(c.action.land())
            await until(c.telemetry.armed, lambda a: a is False, 30.0, "disarmed")

    run(scenario(), 120.0)
    assert "offboard refused" in stack.autopilot.log() and "GF_MAX_HOR_DIST" in \
        stack.autopilot.log()


def test_mavsdk_offboard_velocity_ned_and_body_fly_the_vehicle(stack_factory):
    """``set_velocity_ned`` flies north at the velocity and stops at zero; ``set_velocity_body``
    flies along the vehicle's heading (here north: yaw 0 deg of the NED setpoint before)."""
    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            offboard = OffboardAsync(c.system)
            await c.hold_at_1_m()
            await call(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
            await call(offboard.start())
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 5.0,
                        "OFFBOARD")
            await until(c.telemetry.attitude_euler, lambda e: abs(e.yaw_deg) < 3.0, 20.0,
                        "facing north")
            p0 = (await call(c.telemetry.position_velocity_ned())).position
            await call(offboard.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0)))
            await until(c.telemetry.position_velocity_ned,
                        lambda pv: pv.position.north_m - p0.north_m > 1.0, 30.0,
                        "1 m north by velocity")
            # it settles at the commanded velocity (the step's transient overshoots it: the
            # shaper limits the reference, not the flown speed; a sample right at 1 m caught
            # 0.67 m/s once)
            pv = await until(c.telemetry.position_velocity_ned,
                             lambda pv: abs(pv.velocity.north_m_s - 0.5) < 0.1, 10.0,
                             "flying north at 0.5 m/s")
            assert abs(pv.velocity.east_m_s) < 0.1
            assert abs(pv.position.down_m - p0.down_m) < 0.15  # the altitude held
            await call(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
            await until(c.telemetry.position_velocity_ned,
                        lambda pv: abs(pv.velocity.north_m_s) < 0.05, 20.0, "stopped")
            p1 = (await call(c.telemetry.position_velocity_ned())).position
            # forward (= north) at 0.4 m/s in the body frame
            await call(offboard.set_velocity_body(VelocityBodyYawspeed(0.4, 0.0, 0.0, 0.0)))
            await until(c.telemetry.position_velocity_ned,
                        lambda pv: pv.position.north_m - p1.north_m > 0.8, 30.0,
                        "0.8 m forward")
            pv = await call(c.telemetry.position_velocity_ned())
            assert abs(pv.position.east_m - p1.east_m) < 0.2, (p1, pv.position)
            await call(offboard.stop())
            await call(c.action.land())
            await until(c.telemetry.armed, lambda a: a is False, 40.0, "disarmed")

    run(scenario(), 150.0)
    assert "offboard refused" not in stack.autopilot.log()


def test_mavsdk_health_says_ready_to_fly_when_arming_would_succeed(stack_factory):
    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            await c.estimate_ready()
            health = await until(
                c.telemetry.health,
                lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
                5.0, "health: global position, home and armable")
            assert health.is_local_position_ok
            assert await call(c.telemetry.health_all_ok()) is True

    run(scenario())


def test_mavsdk_reads_the_simulated_battery_and_the_global_origin(stack_factory):
    """Given the stack on the ground, Then MAVSDK's battery is the simulated 3-cell pack, full
    (3 x 4.05 V, 100 %: it read 65.5 V from SYS_STATUS's "unknown" before there was one), and
    ``get_gps_global_origin`` (REQUEST_MESSAGE GPS_GLOBAL_ORIGIN: it was DENIED) gives the
    origin both processes use."""
    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            bat = await until(c.telemetry.battery, lambda b: b.voltage_v > 0.0, 10.0,
                              "a battery reading")
            assert bat.voltage_v == pytest.approx(3 * 4.05, abs=0.01)
            assert bat.remaining_percent == pytest.approx(100.0, abs=0.5)
            origin = await call(c.telemetry.get_gps_global_origin(), 10.0)
            assert origin.latitude_deg == pytest.approx(ORIGIN[0], abs=1e-7)
            assert origin.longitude_deg == pytest.approx(ORIGIN[1], abs=1e-7)
            assert origin.altitude_m == pytest.approx(ORIGIN[2], abs=1e-3)

    run(scenario())


def test_mavsdk_mission_raw_round_trip_of_the_paper_spiral(stack_factory):
    stack = stack_factory()
    plan = MISSIONS / "paper_spiral.plan"

    async def scenario():
        async with Client(stack.client_port) as c:
            # Given the paper's spiral imported from its QGC plan
            imported = await call(c.mission_raw.import_qgroundcontrol_mission(str(plan)))
            items = imported.mission_items
            assert items, "the plan has no mission items"
            # When uploading it (the autopilot must answer with MISSION_REQUEST_INT)
            await call(c.mission_raw.upload_mission(items), 60.0)
            # Then downloading gives the same items
            got = await call(c.mission_raw.download_mission(), 60.0)
            assert len(got) == len(items)
            for a, b in zip(items, got):
                assert (a.seq, a.frame, a.command, a.autocontinue, a.x, a.y, a.mission_type) == \
                       (b.seq, b.frame, b.command, b.autocontinue, b.x, b.y, b.mission_type), a.seq
                for name in ("param1", "param2", "param3", "param4", "z"):
                    x, y = getattr(a, name), getattr(b, name)
                    assert (math.isnan(x) and math.isnan(y)) or \
                        abs(x - y) <= 1e-6 * max(1.0, abs(x)), f"item {a.seq} {name}: {x} vs {y}"

    run(scenario(), 150.0)


def test_mavsdk_review_flows_flight_info_odometry_geofence_goto_yaw_and_reboot(stack_factory):
    """What a review with MAVSDK found missing or wrong, each as MAVSDK does it:
    ``Info.subscribe_flight_information`` (FLIGHT_INFORMATION at 1 Hz, asked for by SET_MESSAGE_
    INTERVAL: it was refused), ``set_rate_odometry`` + ``odometry`` (ODOMETRY), a
    ``clear_geofence`` after an empty download (it raised), ``goto_location`` with a yaw (sent
    in radians: 90 deg arrived as 1.6 deg), and ``reboot`` lifting a flight termination
    (nothing but a process restart did)."""
    from mavsdk.asyncio.plugins.action import ActionError
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.info import InfoAsync

    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            info = InfoAsync(c.system)
            flights = info.subscribe_flight_information()
            first = await call(flights.__anext__(), 10.0)
            assert first.flight_uid == 0  # no arming yet
            await call(c.telemetry.set_rate_odometry(10.0))
            odo = await call(c.telemetry.odometry(), 10.0)
            assert abs(odo.position_body.z_m) < 0.05  # on the ground at the origin
            geofence = GeofenceAsync(c.system)
            await call(geofence.clear_geofence())
            # a go-to with a yaw of 90 deg (east): the heading turns there
            await c.hold_at_1_m()
            pos = await call(c.telemetry.position())
            await call(c.action.goto_location(pos.latitude_deg, pos.longitude_deg,
                                              pos.absolute_altitude_m, 90.0))
            await until(c.telemetry.heading, lambda h: abs(h.heading_deg - 90.0) < 5.0, 20.0,
                        "heading 90 deg")
            await call(c.action.land())
            await until(c.telemetry.armed, lambda a: a is False, 30.0, "disarmed")
            # a termination locks arming; a reboot lifts it
            await call(c.action.terminate())
            with pytest.raises(ActionError):
                await call(c.action.arm())
            await call(c.action.reboot())
            # the reboot restarts the estimator: arming is refused (preflight) until it has
            # converged again, which the 1 Hz SYS_STATUS MAVSDK reads may not say yet
            deadline = time.monotonic() + 20.0
            while True:
                try:
                    await call(c.action.arm())
                    break
                except ActionError:
                    assert time.monotonic() < deadline, "no arming within 20 s of the reboot"
                    await asyncio.sleep(0.2)
            # (the ACK may come before MAVSDK has read the HEARTBEAT that says armed)
            await until(c.telemetry.armed, lambda a: a is True, 5.0, "armed")
            await call(c.action.disarm())
            later = await call(flights.__anext__(), 10.0)
            assert later.flight_uid >= 1

    run(scenario(), 150.0)


def test_mavsdk_do_orbit_flies_the_circle_about_its_centre(stack_factory):
    """MAVSDK's ``do_orbit`` (DO_ORBIT with the centre's latitude, longitude and AMSL
    altitude): the vehicle circles the centre at the radius, clockwise for MAVSDK's positive
    radius, facing the centre; ``hold`` ends it."""
    from mavsdk.asyncio.plugins.action import OrbitYawBehavior
    from qball_common.geodesy import DEFAULT_ORIGIN, enu_to_geodetic, geodetic_to_enu

    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            await c.hold_at_1_m()
            pos = await call(c.telemetry.position())
            e0, n0, _ = geodetic_to_enu(pos.latitude_deg, pos.longitude_deg,
                                        pos.absolute_altitude_m, DEFAULT_ORIGIN)
            lat, lon, alt = enu_to_geodetic((e0, n0 + 1.0, 1.0), DEFAULT_ORIGIN)  # 1 m north
            await call(c.action.do_orbit(1.0, 0.5,
                                         OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER,
                                         float(lat), float(lon), float(alt)))
            await asyncio.sleep(0.5)
            # MAVSDK shows PX4's POSCTL.ORBIT as POSCTL
            assert await call(c.telemetry.flight_mode()) == FlightMode.POSCTL
            samples = []
            deadline = time.monotonic() + 25.0  # 12 s of sim time at --speed 1 and more
            while time.monotonic() < deadline and len(samples) < 40:
                p = await call(c.telemetry.position_velocity_ned())
                h = await call(c.telemetry.heading())
                samples.append((p.position.north_m, p.position.east_m, p.velocity.north_m_s,
                                p.velocity.east_m_s, h.heading_deg))
                await asyncio.sleep(0.3)
            await call(c.action.hold())
            await until(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 5.0, "HOLD")
            return np.array(samples), (n0 + 1.0, e0)

    samples, (cn, ce) = run(scenario(), 120.0)
    late = samples[len(samples) // 2:]  # after the approach and the ramp
    dn, de = late[:, 0] - cn, late[:, 1] - ce
    assert np.max(np.abs(np.hypot(dn, de) - 1.0)) < 0.1
    # clockwise seen from above: in ENU (east, north), r x v < 0
    assert np.all(de * late[:, 2] - dn * late[:, 3] < 0.0)
    # facing the centre: the heading (from north, clockwise) of the line to it
    to_centre = np.degrees(np.arctan2(-de, -dn)) % 360.0
    off = (late[:, 4] - to_centre + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(off)) < 15.0


def test_mavsdk_manual_control_flies_the_sticks_in_position_control(stack_factory):
    """MAVSDK's ``ManualControl``: sticks sent (MANUAL_CONTROL), then
    ``start_position_control`` (POSCTL): full forward stick flies the vehicle along its heading
    at the ground speed limit (MPC_XY_VEL_MAX 1 m/s), centred sticks stop it and it holds
    there; the throttle above centre climbs."""
    from mavsdk.asyncio.plugins.manual_control import ManualControlAsync

    stack = stack_factory()

    async def scenario():
        async with Client(stack.client_port) as c:
            await c.hold_at_1_m()
            manual = ManualControlAsync(c.system)
            sticks = [0.0, 0.0, 0.5, 0.0]  # x forward, y right, z throttle (0.5 hover), r

            async def joystick():
                while True:
                    await call(manual.set_manual_control_input(*sticks))
                    await asyncio.sleep(0.05)

            stick_task = asyncio.create_task(joystick())
            try:
                await asyncio.sleep(0.5)
                await call(manual.start_position_control())
                await until(c.telemetry.flight_mode, lambda m: m == FlightMode.POSCTL, 5.0,
                            "POSCTL")
                heading = math.radians((await call(c.telemetry.heading())).heading_deg)
                p0 = (await call(c.telemetry.position_velocity_ned())).position
                sticks[0] = 1.0

                def along(pv) -> float:
                    return ((pv.position.north_m - p0.north_m) * math.cos(heading)
                            + (pv.position.east_m - p0.east_m) * math.sin(heading))

                # (sim time runs faster than the wall here: wait for the distance, not a time;
                # the speed limit is reached within about 1.5 m)
                pv = await until(c.telemetry.position_velocity_ned,
                                 lambda pv: along(pv) > 2.0, 30.0, "2 m along the heading")
                speed_along = (pv.velocity.north_m_s * math.cos(heading)
                               + pv.velocity.east_m_s * math.sin(heading))
                sticks[0] = 0.0
                await asyncio.sleep(4.0)
                p1 = (await call(c.telemetry.position_velocity_ned())).position
                await asyncio.sleep(2.0)
                p2 = (await call(c.telemetry.position_velocity_ned())).position
                sticks[2] = 1.0  # full throttle: climb
                await asyncio.sleep(2.0)
                p3 = (await call(c.telemetry.position_velocity_ned())).position
                sticks[2] = 0.5
            finally:
                stick_task.cancel()
            await call(c.action.land())
            await until(c.telemetry.armed, lambda a: a is False, 40.0, "disarmed")
            return heading, speed_along, p0, p1, p2, p3

    heading, speed_along, p0, p1, p2, p3 = run(scenario(), 120.0)
    moved = ((p1.north_m - p0.north_m) * math.cos(heading)
             + (p1.east_m - p0.east_m) * math.sin(heading))
    across = (-(p1.north_m - p0.north_m) * math.sin(heading)
              + (p1.east_m - p0.east_m) * math.cos(heading))
    assert speed_along == pytest.approx(1.0, abs=0.15)  # the ground speed limit
    assert moved > 2.0 and abs(across) < 0.3
    assert math.hypot(p2.north_m - p1.north_m, p2.east_m - p1.east_m) < 0.1  # it holds
    assert p2.down_m - p3.down_m > 0.3  # it climbed
