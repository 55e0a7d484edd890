"""Our SITL's px4 flavour flies what PX4 1.16 was measured to do (docs/real-autopilots/guidance.md).

The fixed-wing altitude controller's reference (TECS) starts at 0 m AMSL at boot and climbs at
3 m/s, so a takeoff right after boot at a field above sea level climbs out, then sinks at the
maximum sink rate; an attitude-only OFFBOARD of more than 1 s on the ground re-initialises it at
the field. Lock-step in sim time on the pure autopilot (no sockets): the end-to-end reset over UDP
is tests/test_px4_tecs_reset.py.
"""
from __future__ import annotations

from sitl_sim.autopilot import Autopilot, Setpoint
from sitl_sim.flavours import get_flavour
from sitl_sim.geo import LocalFrame
from sitl_sim.model import AircraftParams, AircraftState

FIELD_AMSL = 584.0
DT = 0.02


class _Run:
    def __init__(self, flavour: str = "px4", tecs: bool = True) -> None:
        self.ap = Autopilot(get_flavour(flavour), AircraftParams(), LocalFrame(-35.36, 149.16, FIELD_AMSL),
                            AircraftState(airspeed=0.0), on_ground=True, tecs=tecs)
        self.t = 0.0

    def run(self, sim_s: float) -> list[tuple[float, float, str]]:
        out = []
        for _ in range(int(round(sim_s / DT))):
            self.ap.tick(self.t, DT)
            self.t += DT
            out.append((self.t, self.ap.state.alt, self.ap.mode))
        return out

    def attitude_offboard(self, sim_s: float) -> None:
        """What PX4.before_takeoff does: level attitude at zero thrust, OFFBOARD, then hold."""
        self.ap.set_setpoint(Setpoint(attitude=(0.0, 0.0), thrust=0.0, t_rx=self.t))
        assert self.ap.set_mode("GUIDED") == 0
        for _ in range(int(round(sim_s / 0.1))):
            self.ap.set_setpoint(Setpoint(attitude=(0.0, 0.0), thrust=0.0, t_rx=self.t))
            self.run(0.1)
        assert self.ap.set_mode("LOITER") == 0

    def takeoff(self, alt: float, sim_s: float) -> list[tuple[float, float, str]]:
        assert self.ap.command_takeoff(alt) == 0 and self.ap.arm(True) == 0
        return self.run(sim_s)


def _after_climb_out(trace):
    i = next(k for k, (_, _, m) in enumerate(trace) if m == "LOITER")
    return trace[i][1], trace[i:]


def test_takeoff_right_after_boot_sinks_after_the_climb_out():
    r = _Run()
    r.run(5.0)
    assert r.ap.tecs_reference_m < -FIELD_AMSL + 20.0        # 0 m AMSL at boot, 3 m/s since
    top, rest = _after_climb_out(r.takeoff(100.0, 90.0))
    assert top > 95.0                                          # the takeoff pitch floor climbs out
    t_top = rest[0][0]
    alt_10 = next(a for t, a, _ in rest if t >= t_top + 10.0)
    assert top - alt_10 > 30.0                                 # then near the max sink (5 m/s)
    sink = [(a0 - a1) / DT for (_, a0, _), (_, a1, _) in zip(rest, rest[1:])]
    assert max(sink) <= 5.0 + 0.05                             # never beyond FW_T_SINK_MAX
    assert r.ap.crashed                                        # into the ground, as the field did


def test_an_attitude_offboard_before_the_takeoff_resets_the_reference():
    r = _Run()
    r.run(5.0)
    r.attitude_offboard(1.5)                                   # > 1 s without the altitude loop
    r.run(0.1)                                                 # re-initialised at its next run
    assert abs(r.ap.tecs_reference_m) < 1.0
    top, rest = _after_climb_out(r.takeoff(100.0, 90.0))
    assert min(a for _, a, _ in rest) > top - 3.0              # holds, no sink
    assert not r.ap.crashed and abs(rest[-1][1] - 100.0) < 3.0


def test_a_short_attitude_offboard_does_not_reset_it():
    r = _Run()
    r.run(5.0)
    r.attitude_offboard(0.8)                                   # under TECS's 1 s: no re-init
    r.run(0.1)
    assert r.ap.tecs_reference_m < -FIELD_AMSL + 30.0


def test_the_ardupilot_flavour_and_the_model_off_fly_the_setpoint():
    for r in (_Run("ardupilot"), _Run(tecs=False)):
        r.run(5.0)
        assert r.ap.tecs_reference_m is None and not r.ap._tecs
        if r.ap.flavour.name == "ardupilot":
            assert r.ap.set_mode("TAKEOFF") == 0 and r.ap.arm(True) == 0
            rest = r.run(90.0)
        else:
            rest = _after_climb_out(r.takeoff(100.0, 90.0))[1]
        assert not r.ap.crashed and rest[-1][1] > 40.0


def test_tecs_rates_are_px4_parameters_set_by_param_set():
    """FW_T_CLMB_R_SP, FW_T_CLMB_MAX, FW_T_SINK_R_SP, FW_T_SINK_MAX, FW_T_SINK_MIN are served with
    PX4's defaults and a PARAM_SET changes the reference's rate at once: it rises at
    min(R_SP, MAX), as measured on the real PX4 (2.9, 4.4 and 7.5 m/s for (3, 5), (6, 5), (20, 8)).
    Over MAVLink to a lock-step simulator, stepped here."""
    from pymavlink import mavutil

    from sitl_sim import Simulator, VehicleConfig
    C = mavutil.mavlink

    sim = Simulator([VehicleConfig(flavour="px4", home=(-35.36, 149.16, FIELD_AMSL, 0.0), gps_ready_s=0.0)],
                    base_port=0)          # not started: stepped here
    try:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.ports[0]}", source_system=255)
        conn.mav.heartbeat_send(C.MAV_TYPE_GCS, C.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        def value(name: str, set_to: float | None = None) -> float:
            if set_to is None:
                conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            else:
                conn.mav.param_set_send(1, 1, name.encode(), set_to, C.MAV_PARAM_TYPE_REAL32)
            for _ in range(200):
                sim.poll()
                m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
                if m is not None and m.param_id == name:
                    return m.param_value
            raise AssertionError(f"no PARAM_VALUE {name}")

        def rate(sim_s: float = 5.0) -> float:
            ap = sim.vehicles[0].ap
            r0 = ap.tecs_reference_m
            sim.step(sim_s)
            return (ap.tecs_reference_m - r0) / sim_s

        assert [value(n) for n in ("FW_T_CLMB_R_SP", "FW_T_CLMB_MAX", "FW_T_SINK_R_SP", "FW_T_SINK_MAX",
                                   "FW_T_SINK_MIN")] == [3.0, 5.0, 2.0, 5.0, 2.0]
        assert abs(rate() - 3.0) < 1e-6                     # on the ground, far below the field
        assert value("FW_T_CLMB_R_SP", 6.0) == 6.0
        assert abs(rate() - 5.0) < 1e-6                     # capped by FW_T_CLMB_MAX
        assert value("FW_T_CLMB_MAX", 8.0) == 8.0
        assert abs(rate() - 6.0) < 1e-6
        assert value("FW_T_SINK_MAX", 0.0) == 5.0            # out of range: refused, the old value echoed
        conn.close()
    finally:
        sim.close()
