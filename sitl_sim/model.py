"""Pure point-mass fixed-wing model: the limits that make fixed-wing flight what it is.

Frame: local NED (metres), heading clockwise from north (rad). ``heading`` is the nose
(air-relative) direction; with wind the ground course differs (``AircraftState.course``).
Coordinated turn: heading rate = g * tan(bank) / V. No MAVLink, no sockets: the planner's
offline studies import this module.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

G = 9.80665


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def clamp(x: float, lo: float, hi: float) -> float:
    """Clamp ``x`` into [lo, hi]."""
    return lo if x < lo else hi if x > hi else x


@dataclass(frozen=True)
class AircraftParams:
    """Per-aircraft limits. The first six names match a scenario's ``[aircraft]`` table."""

    cruise_mps: float = 60.0
    min_speed_mps: float = 45.0
    max_speed_mps: float = 80.0
    max_bank_deg: float = 45.0
    max_climb_mps: float = 10.0
    max_sink_mps: float = 10.0
    max_roll_rate_dps: float = 30.0
    max_accel_mps2: float = 3.0          # airspeed change rate
    max_vert_accel_mps2: float = 3.0     # climb-rate change rate
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    loiter_radius_m: float = 0.0         # 0: 1.3 x the minimum turn radius at cruise
    acceptance_radius_m: float = 100.0   # waypoint reached within this horizontal distance
    takeoff_alt_m: float = 50.0          # default takeoff altitude above home
    rtl_alt_m: float = 100.0             # return altitude above home
    heading_gain: float = 0.5            # heading-hold: commanded turn rate per rad of error (1/s)
    height_gain: float = 0.3             # height-hold: commanded climb per m of error (1/s)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "wind_ned_mps":
                try:
                    w = tuple(float(x) for x in v)
                except TypeError:
                    raise ValueError("wind_ned_mps must be 3 numbers (north, east, down) m/s") from None
                if len(w) != 3 or not all(math.isfinite(x) for x in w):
                    raise ValueError("wind_ned_mps must be 3 finite numbers (north, east, down) m/s")
                object.__setattr__(self, f.name, w)
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"aircraft parameter {f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
            if f.name not in ("loiter_radius_m",) and v < 0:
                raise ValueError(f"aircraft parameter {f.name} must be >= 0, got {v!r}")
        if not 0 < self.min_speed_mps <= self.cruise_mps <= self.max_speed_mps:
            raise ValueError("aircraft speeds must satisfy 0 < min_speed_mps <= cruise_mps <= max_speed_mps")
        if not 0 < self.max_bank_deg < 89:
            raise ValueError("aircraft parameter max_bank_deg must be in (0, 89)")
        for name in ("max_climb_mps", "max_sink_mps", "max_roll_rate_dps", "max_accel_mps2",
                     "max_vert_accel_mps2", "heading_gain", "height_gain"):
            if getattr(self, name) <= 0:
                raise ValueError(f"aircraft parameter {name} must be > 0")
        if self.loiter_radius_m < 0:
            raise ValueError("aircraft parameter loiter_radius_m must be >= 0 (0 = automatic)")
        # derived constants for the hot path (not fields: not part of equality or the TOML names)
        object.__setattr__(self, "_bank_rad", math.radians(self.max_bank_deg))
        object.__setattr__(self, "_roll_rate_rad", math.radians(self.max_roll_rate_dps))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "AircraftParams":
        """Build from a scenario ``[aircraft]`` table; unknown keys raise ValueError naming the key."""
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ValueError(f"unknown aircraft parameter {key!r} (known: {', '.join(sorted(known))})")
        return cls(**dict(data))

    def with_changes(self, **changes: Any) -> "AircraftParams":
        """A validated copy with some fields changed."""
        return replace(self, **changes)

    @property
    def max_bank_rad(self) -> float:
        return self._bank_rad

    def turn_radius(self, speed_mps: float | None = None, bank_rad: float | None = None) -> float:
        """Coordinated-turn radius V**2 / (g tan(bank)), by default at cruise and max bank."""
        v = self.cruise_mps if speed_mps is None else speed_mps
        phi = self.max_bank_rad if bank_rad is None else bank_rad
        return v * v / (G * math.tan(phi))

    @property
    def loiter_radius(self) -> float:
        """Effective loiter radius (m)."""
        return self.loiter_radius_m if self.loiter_radius_m > 0 else 1.3 * self.turn_radius()


@dataclass(slots=True)
class AircraftState:
    """Point-mass state in a local NED frame."""

    n: float = 0.0            # m north
    e: float = 0.0            # m east
    d: float = 0.0            # m down (negative = above the origin)
    airspeed: float = 60.0    # m/s true airspeed
    heading: float = 0.0      # rad, nose direction, clockwise from north
    climb: float = 0.0        # m/s, positive up
    bank: float = 0.0         # rad, positive = right wing down (turning right)
    turn_rate: float = 0.0    # rad/s, last step's heading rate (for telemetry)
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)  # NED m/s, copied from the params

    @property
    def alt(self) -> float:
        """Height above the frame origin (m)."""
        return -self.d

    @property
    def position_ned(self) -> tuple[float, float, float]:
        return (self.n, self.e, self.d)

    @property
    def horizontal_airspeed(self) -> float:
        return math.sqrt(max(self.airspeed * self.airspeed - self.climb * self.climb, 0.0))

    @property
    def velocity_ned(self) -> tuple[float, float, float]:
        """Ground velocity (m/s), including the wind."""
        vh = self.horizontal_airspeed
        w = self.wind
        return (vh * math.cos(self.heading) + w[0], vh * math.sin(self.heading) + w[1], -self.climb + w[2])

    @property
    def groundspeed(self) -> float:
        vn, ve, _ = self.velocity_ned
        return math.hypot(vn, ve)

    @property
    def course(self) -> float:
        """Ground course (rad); the heading when the ground speed is ~0."""
        vn, ve, _ = self.velocity_ned
        if vn * vn + ve * ve < 1e-6:
            return self.heading
        return math.atan2(ve, vn)

    @property
    def pitch(self) -> float:
        """Flight-path angle (rad), used as pitch (no angle of attack in a point mass)."""
        if self.airspeed <= 0:
            return 0.0
        return math.asin(clamp(self.climb / self.airspeed, -1.0, 1.0))


@dataclass(slots=True)
class Command:
    """Low-level command: airspeed, climb rate and either a bank angle or a heading to hold."""

    airspeed_mps: float
    climb_mps: float = 0.0
    bank_rad: float | None = None
    heading_rad: float | None = None


def heading_hold_bank(state: AircraftState, params: AircraftParams, heading_rad: float) -> float:
    """Bank (rad, within limits) that turns toward ``heading_rad`` at a rate proportional to the error."""
    err = wrap_pi(heading_rad - state.heading)
    v = max(state.airspeed, params.min_speed_mps)
    phi = math.atan(params.heading_gain * err * v / G)
    lim = params.max_bank_rad
    return clamp(phi, -lim, lim)


def step(state: AircraftState, params: AircraftParams, cmd: Command, dt: float) -> AircraftState:
    """Advance the aircraft by ``dt`` seconds under ``cmd``; returns a new state (pure)."""
    if cmd.bank_rad is not None:
        phi_c = cmd.bank_rad
    elif cmd.heading_rad is not None:
        phi_c = heading_hold_bank(state, params, cmd.heading_rad)
    else:
        phi_c = 0.0
    lim = params._bank_rad
    phi_c = lim if phi_c > lim else -lim if phi_c < -lim else phi_c
    dphi = params._roll_rate_rad * dt
    phi0 = state.bank
    x = phi_c - phi0
    phi1 = phi0 + (dphi if x > dphi else -dphi if x < -dphi else x)

    v0 = state.airspeed
    v_c = cmd.airspeed_mps
    v_c = params.min_speed_mps if v_c < params.min_speed_mps else params.max_speed_mps if v_c > params.max_speed_mps else v_c
    dv = params.max_accel_mps2 * dt
    x = v_c - v0
    v1 = v0 + (dv if x > dv else -dv if x < -dv else x)

    h0 = state.climb
    h_c = cmd.climb_mps
    h_c = -params.max_sink_mps if h_c < -params.max_sink_mps else params.max_climb_mps if h_c > params.max_climb_mps else h_c
    dh = params.max_vert_accel_mps2 * dt
    x = h_c - h0
    h1 = h0 + (dh if x > dh else -dh if x < -dh else x)

    # Average bank and speed over the step, then integrate the constant-rate arc exactly:
    # this keeps the turn radius right even at coarse steps.
    phi_m = 0.5 * (phi0 + phi1)
    v_m = max(0.5 * (v0 + v1), 1e-3)
    h_m = 0.5 * (h0 + h1)
    vh = math.sqrt(max(v_m * v_m - h_m * h_m, 0.0))
    omega = G * math.tan(phi_m) / v_m
    psi0 = state.heading
    dpsi = omega * dt
    if abs(dpsi) > 1e-9:
        r = vh / omega
        dn = r * (math.sin(psi0 + dpsi) - math.sin(psi0))
        de = r * (math.cos(psi0) - math.cos(psi0 + dpsi))
    else:
        dn = vh * dt * math.cos(psi0)
        de = vh * dt * math.sin(psi0)
    w = params.wind_ned_mps
    return AircraftState(
        state.n + dn + w[0] * dt,
        state.e + de + w[1] * dt,
        state.d - h_m * dt + w[2] * dt,
        v1,
        wrap_pi(psi0 + dpsi),
        h1,
        phi1,
        omega,
        w,
    )


__all__ = ["G", "AircraftParams", "AircraftState", "Command", "step", "heading_hold_bank", "wrap_pi", "clamp"]
