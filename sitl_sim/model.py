"""Pure point-mass fixed-wing model: the limits that make fixed-wing flight what it is.

Frame: local NED (metres), heading clockwise from north (rad). ``heading`` is the nose
(air-relative) direction; with wind the ground course differs (``AircraftState.course``).
Coordinated turn: heading rate = g * tan(bank) / V. No MAVLink, no sockets: the planner's
offline studies import this module.

Energy: thrust and drag per unit weight (a parabolic drag polar), so climbing costs speed and
diving gains it; the inner speed/height loop is total-energy style (throttle for the total
energy rate, pitch for the split between climb and acceleration). Lift is bounded by the stall
speed, which rises with the load factor: V_s * sqrt(n). The autopilot's envelope protection
(``Command.protect``) keeps the bank within what the speed supports; a forced command stalls.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

G = 9.80665

STALL_MARGIN = 1.1        # protected flight keeps V >= 1.1 * V_s * sqrt(n)
MIN_DRAG_SPEED_RATIO = 1.3  # speed of best lift/drag = 1.3 x stall speed
AUTO_STALL_RATIO = 0.8    # automatic stall speed = 0.8 x min_speed_mps
SPEED_GAIN = 1.0          # 1/s: speed error -> demanded acceleration (then limited to max_accel_mps2)
POST_STALL_LIFT = 0.7     # fraction of the maximum lift left once the wing has stalled
SPEED_PROTECT_BAND = 2.0  # m/s: within this of min/max speed the pitch loop turns to speed priority


_cos, _sin, _tan, _acos, _asin, _sqrt = math.cos, math.sin, math.tan, math.acos, math.asin, math.sqrt
_PI, _TWO_PI = math.pi, 2.0 * math.pi
_SM2 = STALL_MARGIN * STALL_MARGIN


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
    min_speed_mps: float = 45.0          # slowest speed the autopilot flies (above the stall speed)
    max_speed_mps: float = 80.0          # fastest speed the autopilot flies (a dive can exceed it)
    max_bank_deg: float = 45.0
    max_climb_mps: float = 10.0
    max_sink_mps: float = 10.0
    max_roll_rate_dps: float = 30.0
    max_accel_mps2: float = 3.0          # largest acceleration the speed loop asks for
    max_vert_accel_mps2: float = 3.0     # climb-rate change rate
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    loiter_radius_m: float = 0.0         # 0: 1.3 x the minimum turn radius at cruise
    acceptance_radius_m: float = 100.0   # waypoint reached within this horizontal distance
    takeoff_alt_m: float = 50.0          # default takeoff altitude above home
    rtl_alt_m: float = 100.0             # return altitude above home
    heading_gain: float = 0.5            # heading-hold: commanded turn rate per rad of error (1/s)
    height_gain: float = 0.3             # height-hold: commanded climb per m of error (1/s)
    stall_speed_mps: float = 0.0         # wings-level stall speed; 0: 0.8 x min_speed_mps
    glide_ratio: float = 0.0             # best lift/drag (at 1.3 x stall); 0: idle descent at cruise = max_sink_mps
    thrust_to_weight: float = 0.0        # full thrust / weight; 0: max_climb_mps anywhere in the envelope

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
        vs = self.stall_speed_mps or AUTO_STALL_RATIO * self.min_speed_mps
        if vs >= self.min_speed_mps:
            raise ValueError(f"aircraft parameter stall_speed_mps ({vs:g}) must be below min_speed_mps "
                             f"({self.min_speed_mps:g}): the autopilot would fly at the stall")
        vmd = MIN_DRAG_SPEED_RATIO * vs
        f_cruise = (self.cruise_mps / vmd) ** 2 + (vmd / self.cruise_mps) ** 2
        # the scenario's limits are what the aircraft can do: idle descends at max_sink_mps at cruise
        # (unless a glide ratio is given), and full thrust sustains max_climb_mps wherever the
        # autopilot flies -- at min, cruise and max speed, in the steepest turn it allows there
        k = 0.5 / self.glide_ratio if self.glide_ratio > 0 else self.max_sink_mps / (self.cruise_mps * f_cruise)
        d_cruise = k * f_cruise
        tw = self.thrust_to_weight
        if not tw:
            for v in (self.min_speed_mps, self.cruise_mps, self.max_speed_mps):
                c = min((STALL_MARGIN * vs / v) ** 2, 1.0)
                bank = min(math.radians(self.max_bank_deg), math.acos(c))
                r = vmd / v
                n = 1.0 / math.cos(bank)
                tw = max(tw, k * (1.0 / (r * r) + n * n * r * r) + self.max_climb_mps / v)
        if tw <= d_cruise:
            raise ValueError(f"aircraft parameter thrust_to_weight ({tw:g}) cannot hold level flight at cruise "
                             f"(drag/weight there is {d_cruise:.3f})")
        # derived constants for the hot path (not fields: not part of equality or the TOML names)
        object.__setattr__(self, "_bank_rad", math.radians(self.max_bank_deg))
        object.__setattr__(self, "_roll_rate_rad", math.radians(self.max_roll_rate_dps))
        object.__setattr__(self, "_vs", vs)
        object.__setattr__(self, "_vmd", vmd)
        object.__setattr__(self, "_k", k)
        object.__setattr__(self, "_tw", tw)
        # what ``step`` reads every step, in one tuple (one attribute lookup instead of thirteen)
        object.__setattr__(self, "_hot", (self.min_speed_mps, self.max_speed_mps, self.max_climb_mps,
                                          self.max_sink_mps, self.max_vert_accel_mps2, vs, self._bank_rad,
                                          self._roll_rate_rad, self.max_accel_mps2, vmd, k, tw, self.wind_ned_mps))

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

    @property
    def stall_speed(self) -> float:
        """Wings-level (n = 1) stall speed (m/s)."""
        return self._vs

    @property
    def thrust_weight(self) -> float:
        """Full thrust per weight (explicit or derived)."""
        return self._tw

    def turn_radius(self, speed_mps: float | None = None, bank_rad: float | None = None) -> float:
        """Coordinated-turn radius V**2 / (g tan(bank)), by default at cruise and max bank."""
        v = self.cruise_mps if speed_mps is None else speed_mps
        phi = self.max_bank_rad if bank_rad is None else bank_rad
        return v * v / (G * math.tan(phi))

    @property
    def loiter_radius(self) -> float:
        """Effective loiter radius (m)."""
        return self.loiter_radius_m if self.loiter_radius_m > 0 else 1.3 * self.turn_radius()


def drag_to_weight(params: AircraftParams, speed_mps: float, load_factor: float = 1.0) -> float:
    """Drag / weight from the parabolic polar: parasitic ~ V**2, induced ~ (n / V)**2."""
    r = params._vmd / max(speed_mps, 1e-3)
    return params._k * (1.0 / (r * r) + load_factor * load_factor * r * r)


def stall_speed(params: AircraftParams, bank_rad: float = 0.0) -> float:
    """Stall speed in a level turn at ``bank_rad``: V_s * sqrt(n), n = 1 / cos(bank)."""
    c = math.cos(bank_rad)
    return math.inf if c <= 0 else params._vs / math.sqrt(c)


def max_bank_for_speed(params: AircraftParams, speed_mps: float) -> float:
    """Largest bank (rad) the protected autopilot flies at ``speed_mps``: within ``max_bank_deg`` and
    with V >= STALL_MARGIN * V_s * sqrt(n); 0 when even wings level is inside the margin."""
    r = STALL_MARGIN * params._vs / max(speed_mps, 1e-3)
    c = r * r
    if c >= 1.0:
        return 0.0
    return min(params._bank_rad, math.acos(c))


def sustained_climb(params: AircraftParams, speed_mps: float, bank_rad: float = 0.0) -> float:
    """Steady climb rate (m/s) at full thrust, constant ``speed_mps`` and ``bank_rad``."""
    return speed_mps * (params._tw - drag_to_weight(params, speed_mps, 1.0 / math.cos(bank_rad)))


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
    roll_rate: float = 0.0    # rad/s, last step's bank rate
    pitch_rate: float = 0.0   # rad/s, last step's flight-path-angle rate
    throttle: float = 0.0     # 0..1, last step's throttle
    load_factor: float = 1.0  # lift / weight in the last step
    stalled: bool = False     # the wing could not give the lift asked of it in the last step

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

    @property
    def body_rates(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) body rates (rad/s) from the Euler-angle rates of the last step.

        In a steady coordinated turn the heading rate shows up as pitch rate ψ̇·sinφ and yaw
        rate ψ̇·cosφ, as a gyro would measure it.
        """
        phi, theta = self.bank, self.pitch
        dphi, dtheta, dpsi = self.roll_rate, self.pitch_rate, self.turn_rate
        sphi, cphi = math.sin(phi), math.cos(phi)
        sth, cth = math.sin(theta), math.cos(theta)
        return (dphi - dpsi * sth, dtheta * cphi + dpsi * sphi * cth, -dtheta * sphi + dpsi * cphi * cth)


@dataclass(slots=True)
class Command:
    """Low-level command to the inner loops: airspeed, climb rate and a bank angle or heading.

    ``throttle`` None: the speed/height controller sets it; a number in [0, 1] holds it (the pitch
    loop then shares what that thrust gives). ``speed_weight`` is the pitch loop's priority when
    thrust cannot give both (0 height first, 1 shared, 2 speed first). ``climb_min_mps``: a pitch
    floor (takeoff). ``protect`` False switches off envelope protection (bank limited for the
    speed, speed held in [min, max], stall recovery): the model then stalls if asked to.
    """

    airspeed_mps: float
    climb_mps: float = 0.0
    bank_rad: float | None = None
    heading_rad: float | None = None
    throttle: float | None = None
    speed_weight: float = 1.0
    climb_min_mps: float | None = None
    protect: bool = True

    def with_climb(self, climb_mps: float) -> "Command":
        """A copy with another climb rate (``dataclasses.replace`` costs ~15x more: hot path)."""
        return Command(self.airspeed_mps, climb_mps, self.bank_rad, self.heading_rad, self.throttle,
                       self.speed_weight, self.climb_min_mps, self.protect)


def heading_hold_bank(state: AircraftState, params: AircraftParams, heading_rad: float) -> float:
    """Bank (rad, within limits) that turns toward ``heading_rad`` at a rate proportional to the error."""
    err = wrap_pi(heading_rad - state.heading)
    v = max(state.airspeed, params.min_speed_mps)
    phi = math.atan(params.heading_gain * err * v / G)
    lim = params.max_bank_rad
    return clamp(phi, -lim, lim)


def step(state: AircraftState, params: AircraftParams, cmd: Command, dt: float) -> AircraftState:
    """Advance the aircraft by ``dt`` seconds under ``cmd``; returns a new state (pure).

    Inner loops first (bank with roll-rate limit; total-energy speed/height control), then the
    point-mass physics: V' = g (T/W - D/W - sin(gamma)), lift bounded by (V / V_s)**2.
    """
    # the hot path of the simulator (every vehicle, every 0.02 s step): parameters are read
    # into locals once (``AircraftParams._hot``), ``clamp``, ``min`` and ``max`` are written out
    # (with the builtins' semantics) and ``math`` is bound at import; the arithmetic is that of
    # the plain form, operation for operation, so the states are the same bit for bit
    p = params
    protect = cmd.protect
    v0 = state.airspeed if state.airspeed > 1.0 else 1.0
    h0 = state.climb
    recovering = protect and state.stalled
    v_min, v_max, climb_max, sink_max, vert_max, vs, lim, roll_rate, a_lim, vmd, k, tw, wnd = p._hot

    # -- lateral: bank demand, envelope limit, roll-rate limit
    if recovering:
        phi_c = 0.0
    elif cmd.bank_rad is not None:
        phi_c = cmd.bank_rad
    elif cmd.heading_rad is not None:
        phi_c = heading_hold_bank(state, p, cmd.heading_rad)
    else:
        phi_c = 0.0
    if protect:                   # max_bank_for_speed, inlined
        c = STALL_MARGIN * vs / v0
        c *= c
        if c >= 1.0:
            lim = 0.0
        elif _cos(lim) < c:
            lim = _acos(c)
    phi_c = lim if phi_c > lim else -lim if phi_c < -lim else phi_c
    dphi = roll_rate * dt
    phi0 = state.bank
    x = phi_c - phi0
    phi1 = phi0 + (dphi if x > dphi else -dphi if x < -dphi else x)
    phi_m = 0.5 * (phi0 + phi1)
    cos_phi = _cos(phi_m)

    # -- longitudinal demands
    v_c = cmd.airspeed_mps
    if protect:
        v_c = v_min if v_c < v_min else v_max if v_c > v_max else v_c
    vdot_c = SPEED_GAIN * (v_c - v0)
    vdot_c = a_lim if vdot_c > a_lim else -a_lim if vdot_c < -a_lim else vdot_c
    h_c = cmd.climb_mps
    h_c = climb_max if h_c > climb_max else -sink_max if h_c < -sink_max else h_c
    if recovering:
        h_c, vdot_c = -sink_max, a_lim
    sg = h0 / v0
    cos_g0 = _sqrt(1.0 - sg * sg) if sg * sg < 1.0 else 0.0
    r2 = vmd / v0
    r2 *= r2
    par, ind = k / r2, k * r2          # drag_to_weight = par + ind * n**2, inlined
    n0 = cos_g0 / cos_phi
    d0 = par + ind * n0 * n0
    # total energy rate per (V g): climb share x plus acceleration share y
    x, y = h_c / v0, vdot_c / G
    if recovering:
        s = tw - d0
    elif cmd.throttle is not None:
        thr_c = cmd.throttle
        s = (0.0 if thr_c < 0.0 else 1.0 if thr_c > 1.0 else thr_c) * tw - d0
    else:
        s = x + y
        s = -d0 if s < -d0 else tw - d0 if s > tw - d0 else s
    short = s - (x + y)           # < 0: thrust cannot give it all; > 0: idle cannot shed it all
    w = cmd.speed_weight
    w = 0.0 if w < 0.0 else 2.0 if w > 2.0 else w
    if protect:                   # near the speed limits the pitch loop protects the speed first
        under = (v_min + SPEED_PROTECT_BAND - v0) / SPEED_PROTECT_BAND
        over = (v0 - v_max + SPEED_PROTECT_BAND) / SPEED_PROTECT_BAND
        guard = under if under > over else over
        if guard > 0.0:
            w = w + (2.0 - w) * (guard if guard < 1.0 else 1.0)
    h_dem = v0 * (x + 0.5 * w * short)
    h_dem = -sink_max if h_dem < -sink_max else climb_max if h_dem > climb_max else h_dem
    floor = cmd.climb_min_mps
    if floor is not None and not recovering:
        floor = climb_max if climb_max < floor else floor               # min(floor, climb_max)
        h_dem = floor if floor > h_dem else h_dem                       # max(h_dem, floor)

    # -- vertical acceleration within the rate limit and, protected, within the lift margin
    n_max = (v0 / vs) ** 2
    up = vert_max
    if protect:
        x = G * (n_max / _SM2 * cos_phi - cos_g0)
        up = x if x < up else up                                        # min(up, x)
        up = -vert_max if -vert_max > up else up                        # max(up, -vert_max)
    x = h_dem - h0
    lo, hi = -vert_max * dt, up * dt
    h1 = h0 + (lo if x < lo else hi if x > hi else x)
    # load factor this needs (lift along the flight path, turn and pull-up); the wing gives at most n_max
    n_req = (cos_g0 + (h1 - h0) / (dt * G)) / cos_phi
    stalled = n_req > n_max
    if stalled:
        n_lift = POST_STALL_LIFT * n_max
        h1 = h0 + G * (n_lift * cos_phi - cos_g0) * dt
        omega = G * n_lift * _sin(phi_m) / (v0 * (0.1 if 0.1 > cos_g0 else cos_g0))
    else:
        n_lift = n_req if n_req > 0.0 else 0.0
        omega = G * _tan(phi_m) / v0
    h_m = 0.5 * (h0 + h1)

    # -- speed from the energy equation; throttle for the energy the pitch loop left to speed
    d_m = par + ind * n_lift * n_lift
    if recovering:
        thr = 1.0
    elif cmd.throttle is not None:
        thr = cmd.throttle
        thr = 0.0 if thr < 0.0 else 1.0 if thr > 1.0 else thr
    else:
        y_eff = y + (1.0 - 0.5 * w) * short
        thr = (h_m / v0 + y_eff + d_m) / tw
        thr = 0.0 if thr < 0.0 else 1.0 if thr > 1.0 else thr
    v1 = v0 + G * (thr * tw - d_m - h_m / v0) * dt
    if v1 < 1.0:
        v1 = 1.0
    if h1 > v1:
        h1 = v1
    elif h1 < -v1:
        h1 = -v1

    # Average bank and speed over the step, then integrate the constant-rate arc exactly:
    # this keeps the turn radius right even at coarse steps.
    v_m = 0.5 * (v0 + v1)
    x = v_m * v_m - h_m * h_m
    vh = _sqrt(0.0 if 0.0 > x else x)                                   # max(x, 0.0)
    psi0 = state.heading
    dpsi = omega * dt
    if abs(dpsi) > 1e-9:
        r = vh / omega
        dn = r * (_sin(psi0 + dpsi) - _sin(psi0))
        de = r * (_cos(psi0) - _cos(psi0 + dpsi))
    else:
        dn = vh * dt * _cos(psi0)
        de = vh * dt * _sin(psi0)
    g0 = h0 / v0
    g1 = h1 / v1
    gamma0 = _asin(-1.0 if g0 < -1.0 else 1.0 if g0 > 1.0 else g0)
    gamma1 = _asin(-1.0 if g1 < -1.0 else 1.0 if g1 > 1.0 else g1)
    return AircraftState(
        state.n + dn + wnd[0] * dt,
        state.e + de + wnd[1] * dt,
        state.d - h_m * dt + wnd[2] * dt,
        v1,
        (psi0 + dpsi + _PI) % _TWO_PI - _PI,     # wrap_pi
        h1,
        phi1,
        omega,
        wnd,
        (phi1 - phi0) / dt,
        (gamma1 - gamma0) / dt,
        thr,
        n_lift,
        stalled,
    )


__all__ = ["G", "AircraftParams", "AircraftState", "Command", "step", "heading_hold_bank", "wrap_pi", "clamp",
           "drag_to_weight", "stall_speed", "max_bank_for_speed", "sustained_climb", "STALL_MARGIN"]
