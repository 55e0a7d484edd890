"""End-to-end tests with the mavsdk 4.x native binding (real-time loop at a speed-up)."""
from __future__ import annotations

import asyncio
import math

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync, PositionGlobalYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

from sitl_helpers import HOME, zigzag_mission  # noqa: E402
from sitl_sim import VehicleConfig  # noqa: E402
from sitl_sim.geo import LocalFrame  # noqa: E402

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(120)]
SPEEDUP = 10.0


def _raw(it) -> MissionItem:
    return MissionItem(it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2,
                       it.param3, it.param4, it.x, it.y, it.z, it.mission_type)


async def _connect(port: int):
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
    system = await sdk.first_autopilot(timeout_s=10)
    assert system is not None, "no autopilot found"
    return sdk, system


async def _until(sim, pred, sim_timeout: float, what: str):
    deadline = sim.sim_time + sim_timeout
    while not pred():
        assert sim.sim_time < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


async def _px4_before_takeoff(sim, system, v) -> None:
    """What a MAVSDK user does before a PX4 fixed-wing takeoff: the altitude controller's climb
    and sink parameters set to the airframe's (PX4's defaults climb at 3 m/s), then its reset --
    OFFBOARD with level attitude setpoints for over 1 s (no altitude control: TECS re-initialises
    at the field), then hold. Without it PX4 1.16 sinks after the climb-out."""
    param = ParamAsync(system)
    p = v.ap.params
    for name, value in (("FW_T_CLMB_MAX", p.max_climb_mps), ("FW_T_CLMB_R_SP", p.max_climb_mps),
                        ("FW_T_SINK_MAX", p.max_sink_mps), ("FW_T_SINK_R_SP", p.max_sink_mps)):
        await param.set_param_float(name, value)
        assert await param.get_param_float(name) == pytest.approx(value)
    offboard = OffboardAsync(system)
    await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
    await offboard.start()
    await _until(sim, lambda: v.mode == "GUIDED", 5.0, "offboard (attitude)")
    t = sim.sim_time
    await _until(sim, lambda: sim.sim_time - t >= 1.5, 5.0, "1.5 sim-s in offboard")
    await offboard.stop()
    await _until(sim, lambda: v.mode == "LOITER", 5.0, "hold")


def test_mavsdk_mission_raw_arm_start_telemetry(make_sim):
    sim = make_sim([VehicleConfig(home=HOME)], speedup=SPEEDUP)
    sim.start()
    v = sim.vehicles[0]
    items, wps = zigzag_mission("px4", n_waypoints=4)

    async def run():
        sdk, system = await _connect(v.port)
        try:
            assert await system.is_connected()
            mission = MissionRawAsync(system)
            await mission.upload_mission([_raw(it) for it in items])
            got = await mission.download_mission()
            assert [(g.seq, g.command, g.frame, g.x, g.y) for g in got] == \
                   [(i.seq, i.command, i.frame, i.x, i.y) for i in items]
            assert all(math.isclose(g.z, i.z, abs_tol=1e-4) for g, i in zip(got, items))
            action, telemetry = ActionAsync(system), TelemetryAsync(system)
            await _px4_before_takeoff(sim, system, v)
            await action.arm()
            await mission.start_mission()
            await _until(sim, lambda: v.mode == "AUTO" and not v.on_ground, 60.0, "takeoff in AUTO")
            await _until(sim, lambda: v.mission_current >= 3, 200.0, "waypoint 2")
            assert await telemetry.flight_mode() == FlightMode.MISSION
            pos = await telemetry.position()
            lat, lon, alt = v.position_geodetic
            # telemetry is at most ~0.1 sim s old: within 10 m
            assert abs(pos.latitude_deg - lat) < 1e-4 and abs(pos.longitude_deg - lon) < 1.5e-4
            assert pos.relative_altitude_m > 30
            assert await telemetry.armed()
        finally:
            sdk.destroy()

    asyncio.run(run())


def test_mavsdk_offboard_position_global_60_sim_seconds(make_sim):
    sim = make_sim([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], speedup=SPEEDUP)
    sim.start()
    v = sim.vehicles[0]
    frame = LocalFrame(*HOME[:3])
    target_ne = (-1500.0, 2500.0)
    lat, lon, _ = frame.ned_to_geodetic(target_ne[0], target_ne[1], 0.0)

    async def run():
        sdk, system = await _connect(v.port)
        try:
            offboard, telemetry = OffboardAsync(system), TelemetryAsync(system)
            await offboard.set_position_global(PositionGlobalYaw(lat, lon, 200.0, 0.0,
                                                                 PositionGlobalYaw.AltitudeType.REL_HOME))
            await asyncio.sleep(0.3)
            await offboard.start()
            t0 = sim.sim_time
            await _until(sim, lambda: v.mode == "GUIDED", 5.0, "offboard")
            d0 = math.dist(v.position_ned[:2], target_ne)
            modes = set()
            while sim.sim_time < t0 + 60.0:
                modes.add(v.mode)
                await asyncio.sleep(0.05)
            assert modes == {"GUIDED"}, modes                 # never dropped out of offboard
            assert await telemetry.flight_mode() == FlightMode.OFFBOARD
            d1 = math.dist(v.position_ned[:2], target_ne)
            assert d0 > 2500 and d1 < v.ap.params.loiter_radius * 1.3   # got there, now circling it
            assert abs(v.state.alt - 200.0) < 10.0
            await offboard.stop()
        finally:
            sdk.destroy()

    asyncio.run(run())
