"""Guidance laws shared by the autopilot and the planner's offline studies.

Every function maps an ``AircraftState`` (local NED) and ``AircraftParams`` to a low-level
``model.Command`` within the aircraft's limits. Courses are ground courses; the wind in
``params.wind_ned_mps`` is corrected for (the autopilot is assumed to know the wind).
"""
from __future__ import annotations

import math
from typing import Sequence

from .model import G, AircraftParams, AircraftState, Command, clamp, heading_hold_bank, wrap_pi

L1_PERIOD_S = 15.0       # ArduPlane NAVL1_PERIOD-like tuning
L1_DAMPING = 0.75
LOITER_CONVERGENCE = 2.0  # vector-field gain of the loiter circle (dimensionless)
GOTO_BLEND_START = 1.5    # goto: loiter field within this many loiter radii of the target ...
GOTO_BLEND_END = 3.0      # ... straight at it beyond this many, blended between
TRACK_GAIN = 0.08         # 1/s, position error -> velocity correction when tracking a moving point
TRACK_MAX_CORRECTION_MPS = 25.0


def climb_for_altitude(state: AircraftState, params: AircraftParams, alt_target_m: float) -> float:
    """Climb rate (m/s, clamped) that captures ``alt_target_m`` (height above the frame origin)."""
    return clamp(params.height_gain * (alt_target_m - state.alt), -params.max_sink_mps, params.max_climb_mps)


def heading_for_course(course_rad: float, airspeed_mps: float, wind_ned: Sequence[float]) -> float:
    """Air heading whose ground track is ``course_rad`` at ``airspeed_mps`` in the wind (wind triangle)."""
    w_cross = -wind_ned[0] * math.sin(course_rad) + wind_ned[1] * math.cos(course_rad)
    return wrap_pi(course_rad - math.asin(clamp(w_cross / max(airspeed_mps, 1e-3), -1.0, 1.0)))


def course_command(state: AircraftState, params: AircraftParams, course_rad: float, airspeed_mps: float,
                   climb_mps: float, bank_ff_rad: float = 0.0) -> Command:
    """Hold a ground course (heading hold with bank limit), plus an optional bank feed-forward."""
    v = clamp(airspeed_mps, params.min_speed_mps, params.max_speed_mps)
    psi = heading_for_course(course_rad, state.airspeed, params.wind_ned_mps)
    lim = params.max_bank_rad
    bank = clamp(heading_hold_bank(state, params, psi) + bank_ff_rad, -lim, lim)
    climb = clamp(climb_mps, -params.max_sink_mps, params.max_climb_mps)
    return Command(v, climb, bank_rad=bank)


def velocity_command(state: AircraftState, params: AircraftParams, v_des_ned: Sequence[float]) -> Command:
    """Fly a desired ground velocity (NED m/s) as well as the limits allow.

    Heading from the wind triangle, airspeed clamped to [min, max], climb clamped. A fixed wing
    cannot fly slower than its stall speed, so a slow request is flown at the minimum speed along
    the requested course.
    """
    vn, ve, vd = float(v_des_ned[0]), float(v_des_ned[1]), float(v_des_ned[2])
    w = params.wind_ned_mps
    an, ae = vn - w[0], ve - w[1]
    climb = clamp(-vd, -params.max_sink_mps, params.max_climb_mps)
    air_h = math.hypot(an, ae)
    air = math.hypot(air_h, climb)
    lim = params.max_bank_rad
    if air_h < 1e-3 and math.hypot(vn, ve) < 1e-3:
        return Command(params.min_speed_mps, climb, bank_rad=0.0)
    if params.min_speed_mps <= air <= params.max_speed_mps:
        psi = math.atan2(ae, an)
        v = air
    else:
        v = clamp(air, params.min_speed_mps, params.max_speed_mps)
        psi = heading_for_course(math.atan2(ve, vn), state.airspeed, w)
    return Command(v, climb, bank_rad=clamp(heading_hold_bank(state, params, psi), -lim, lim))


def l1_leg_command(state: AircraftState, params: AircraftParams, a_ne: Sequence[float], b_ne: Sequence[float],
                   airspeed_mps: float, alt_target_m: float) -> Command:
    """L1 lateral guidance along the leg A->B (Park, Deyst & How; ArduPlane's AP_L1 form)."""
    vn, ve, _ = state.velocity_ned
    vg = max(math.hypot(vn, ve), 1.0)
    ab_n, ab_e = b_ne[0] - a_ne[0], b_ne[1] - a_ne[1]
    ab_len = math.hypot(ab_n, ab_e)
    climb = climb_for_altitude(state, params, alt_target_m)
    if ab_len < 1.0:
        return goto_command(state, params, (b_ne[0], b_ne[1], -alt_target_m), airspeed_mps)
    un, ue = ab_n / ab_len, ab_e / ab_len
    l1 = L1_PERIOD_S * L1_DAMPING * vg / math.pi
    pn, pe = state.n - a_ne[0], state.e - a_ne[1]
    xtrack_err = pn * ue - pe * un          # (A->P) x AB: negative right of track
    xtrack_vel = vn * ue - ve * un
    ltrack_vel = vn * un + ve * ue
    nu2 = math.atan2(xtrack_vel, ltrack_vel)
    nu1 = math.asin(clamp(xtrack_err / l1, -0.7071, 0.7071))
    nu = clamp(nu1 + nu2, -1.5708, 1.5708)
    lat_acc = 4.0 * L1_DAMPING * L1_DAMPING * vg * vg / l1 * math.sin(nu)
    bank = math.atan(lat_acc / G)     # positive = right turn
    lim = params.max_bank_rad
    return Command(clamp(airspeed_mps, params.min_speed_mps, params.max_speed_mps), climb,
                   bank_rad=clamp(bank, -lim, lim))


def loiter_command(state: AircraftState, params: AircraftParams, center_ne: Sequence[float], radius_m: float | None,
                   airspeed_mps: float, alt_target_m: float, clockwise: bool = True) -> Command:
    """Circle ``center_ne`` (vector field to the circle plus a bank feed-forward on it).

    From far away the field points at the centre, so this is also "go to a point, then circle it":
    a fixed wing cannot stop at a target.
    """
    r_ref = params.loiter_radius if not radius_m or radius_m <= 0 else radius_m
    lam = 1.0 if clockwise else -1.0
    dn, de = state.n - center_ne[0], state.e - center_ne[1]
    r = math.hypot(dn, de)
    gamma = math.atan2(de, dn)
    course = gamma + lam * (0.5 * math.pi + math.atan(LOITER_CONVERGENCE * (r - r_ref) / r_ref))
    vg = state.groundspeed
    weight = max(0.0, 1.0 - abs(r - r_ref) / (0.5 * r_ref))
    bank_ff = lam * math.atan(vg * vg / (G * r_ref)) * weight
    return course_command(state, params, course, airspeed_mps, climb_for_altitude(state, params, alt_target_m), bank_ff)


def goto_command(state: AircraftState, params: AircraftParams, target_ned: Sequence[float], airspeed_mps: float,
                 radius_m: float | None = None, clockwise: bool = True) -> Command:
    """Fly to a fixed point (NED) and circle it once there.

    Like ArduPlane's GUIDED, the aircraft heads straight for the point until it is within a few
    loiter radii, and only then blends into the circle's vector field: a target that keeps moving
    ahead (a companion computer's lead point) is flown to, not spiralled around.
    """
    r_ref = params.loiter_radius if not radius_m or radius_m <= 0 else radius_m
    r = math.hypot(target_ned[0] - state.n, target_ned[1] - state.e)
    if r <= GOTO_BLEND_START * r_ref:
        return loiter_command(state, params, (target_ned[0], target_ned[1]), radius_m, airspeed_mps,
                              -float(target_ned[2]), clockwise)
    direct = math.atan2(target_ned[1] - state.e, target_ned[0] - state.n)
    lam = 1.0 if clockwise else -1.0
    field = math.atan2(state.e - target_ned[1], state.n - target_ned[0]) + lam * (
        0.5 * math.pi + math.atan(LOITER_CONVERGENCE * (r - r_ref) / r_ref))
    w = min(1.0, (r - GOTO_BLEND_START * r_ref) / ((GOTO_BLEND_END - GOTO_BLEND_START) * r_ref))
    course = field + w * wrap_pi(direct - field)
    return course_command(state, params, course, airspeed_mps,
                          climb_for_altitude(state, params, -float(target_ned[2])))


def track_command(state: AircraftState, params: AircraftParams, target_ned: Sequence[float],
                  target_vel_ned: Sequence[float]) -> Command:
    """Track a moving point: its velocity as feed-forward plus a bounded position correction."""
    en, ee = target_ned[0] - state.n, target_ned[1] - state.e
    cn, ce = TRACK_GAIN * en, TRACK_GAIN * ee
    c = math.hypot(cn, ce)
    if c > TRACK_MAX_CORRECTION_MPS:
        cn, ce = cn * TRACK_MAX_CORRECTION_MPS / c, ce * TRACK_MAX_CORRECTION_MPS / c
    vd = target_vel_ned[2] + params.height_gain * (target_ned[2] - state.d)
    return velocity_command(state, params, (target_vel_ned[0] + cn, target_vel_ned[1] + ce, vd))


__all__ = ["velocity_command", "course_command", "heading_for_course", "l1_leg_command", "loiter_command",
           "goto_command", "track_command", "climb_for_altitude"]
