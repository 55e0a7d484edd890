"""The leader's planned mission, with its form-up orbit, flown on a real autopilot.

Shared by the measurement command (``measure/leader_track.py``: N generated layouts, a table) and
the lean peer test (``test_peer_formup.py``: one small layout per autopilot):

* ``sized_layout``: a generated layout (``mission_planner.layouts``) scaled to the real
  aircraft's speed and turn radius (the generated ones are for 40-80 m/s aircraft);
* ``plan_formup``: the demo's own planning step (``demo._plan``: the formation envelope, the
  form-up orbit, the mission export with its climb steps) for one follower;
* ``fly_formup``: upload with our uploader, arm in AUTO / MISSION, record GLOBAL_POSITION_INT;
  when the orbit is the current item, stay in it for ``hold_s`` sim-s, then release it the way
  the demo does (``MISSION_SET_CURRENT`` to the next item once the leader is within
  ``demo.FORM_UP_EXIT_DEG`` of the exit point, seen from the centre); fly on to the goal's
  loiter (or a sim-time budget). Returns what was seen: the orbit's flown radius and direction,
  the release, and the flown track's clearance from every threat surface.

Every limit is on the vehicle's clock (``time_boot_ms``); wall time is only a hang guard.
"""
from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import peers
from mission_planner.layouts import CLEAR_M, layout_dict, layout_toml
from mission_planner.scenario import Scenario, load_scenario

G = 9.80665
#: the bank the real autopilots' navigation turns at in practice (ArduPlane's L1 with
#: NAVL1_PERIOD 15, PX4's NPFG): the layouts are scaled with the turn radius at this bank
NAV_BANK_DEG = 30.0
#: a real aircraft's track error in a turn is tens of metres: a planning buffer no smaller
MIN_BUFFER_M = 80.0
#: start and goal heights (m above home) for the real aircraft (the SIH airplane climbs ~2.6 m/s)
FLY_ALT_M = (80.0, 140.0)
MARGIN_M = 20.0             # the bound: the flown track stays >= buffer - MARGIN_M from every surface


def turn_radius(speed_mps: float, bank_deg: float) -> float:
    return speed_mps ** 2 / (G * math.tan(math.radians(bank_deg)))


def sized_layout(family: str, seed: int, kind: str, folder: Path, *, followers: int = 1) -> Path:
    """Layout ``seed`` of ``family`` scaled for ``kind``'s aircraft, written to ``folder``.

    Horizontal geometry scales with the ratio of the turn radii (the real aircraft's at its
    cruise and NAV_BANK_DEG over the layout's at its cruise and bank), heights with the same
    factor; start and goal heights are brought into FLY_ALT_M, the buffer to MIN_BUFFER_M at
    least (the scale grows where that needs it to keep start and goal clear); the formation
    slot one turn radius beside and behind."""
    d = layout_dict(family, seed)
    cruise, vmin, vmax = peers.AIRCRAFT[kind]
    a = d["aircraft"]
    r_real = turn_radius(cruise, NAV_BANK_DEG)
    buf0 = d["mission"]["planning_buffer_m"]
    # no smaller than keeps start and goal clear of the floored buffer (the layout keeps them
    # buffer + CLEAR_M from every surface before scaling)
    s = max(r_real / turn_radius(a["cruise_mps"], a["max_bank_deg"]), 1.1 * MIN_BUFFER_M / (buf0 + CLEAR_M))
    d["name"] = f"{family}-{seed}-{kind}"
    d["description"] += f", scaled x{s:.3f} for the real {kind} aircraft"
    d["world"]["size_m"] = [round(v * s, 1) for v in d["world"]["size_m"]]
    z_lo, z_hi = FLY_ALT_M
    for key in ("start_m", "goal_m"):
        p = d["mission"][key]
        z = min(max(p[2] * s, z_lo), z_hi)
        d["mission"][key] = [round(p[0] * s, 1), round(p[1] * s, 1), round(z, 1)]
    d["mission"]["planning_buffer_m"] = round(max(d["mission"]["planning_buffer_m"] * s, MIN_BUFFER_M), 1)
    for t in d["threats"]:
        t["center_m"] = [round(v * s, 1) for v in t["center_m"]]
        for k in ("radius_m", "height_m"):
            if k in t:
                t[k] = round(t[k] * s, 1)
    d["aircraft"] = {"cruise_mps": cruise, "min_speed_mps": vmin, "max_speed_mps": vmax,
                     "max_bank_deg": NAV_BANK_DEG, "max_climb_mps": 3.0, "max_sink_mps": 3.0}
    k = round(r_real)
    d["formation"] = {"offsets_m": [[float(k), -float(k), 0.0]] * max(1, followers)}
    p = folder / f"{d['name']}.toml"
    p.write_text(layout_toml(d))
    return p


@dataclass
class Planned:
    scenario: Scenario
    path: Path                # mission.plan as the demo writes it
    mission: object           # mission.Mission
    form_up: object | None    # formation.FormUp
    waypoints: np.ndarray
    log: str


def plan_formup(scenario_path: Path, out: Path, *, kind: str, planner: str = "hybrid", seed: int = 1,
                iterations: int = 300, formation_aware: bool = True) -> Planned:
    """The demo's planning step (``demo._plan``) for one follower: path, form-up orbit, mission.
    ``formation_aware`` False: the leader's own envelope and buffer (the demo's
    ``--no-formation-aware``): a path that passes the threats at the planning buffer itself and a
    tighter orbit, the sharpest test of the flown clearance."""
    from mission_planner import demo
    sc = load_scenario(scenario_path)
    cfg = demo.DemoConfig(scenario=scenario_path, followers=1, planner=planner, seed=seed,
                          iterations=iterations, out=out, formation_aware=formation_aware,
                          flavour="ardupilot" if kind == "arduplane" else "px4",
                          draw=False)
    out.mkdir(parents=True, exist_ok=True)
    log = io.StringIO()
    plan, mission, _, fu = demo._plan(cfg, sc, out, log)
    return Planned(sc, out / "mission.plan", mission, fu, np.asarray(plan.waypoints, float), log.getvalue())


@dataclass
class Flight:
    """What one flight showed (times: sim-s on the vehicle's clock, from arming)."""

    kind: str
    name: str
    buffer_m: float
    track: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))   # t, E, N, U
    armed_s: float | None = None
    orbit_seq: int | None = None
    orbit_reached_s: float | None = None
    orbit_radius_m: float | None = None      # planned
    orbit_flown_radius_m: float | None = None  # median distance from the centre, hold/2 to the release
    orbit_clockwise: bool | None = None      # planned
    orbit_flown_clockwise: bool | None = None
    orbit_stayed: bool | None = None         # still the current item after hold_s
    released_s: float | None = None          # MISSION_SET_CURRENT sent
    release_taken_s: float | None = None     # MISSION_CURRENT moved on
    goal_reached_s: float | None = None
    min_clearance_m: float = math.inf        # from the bare threat surfaces, over the flown track
    min_clearance_at: tuple = ()
    planned_clearance_m: float | None = None  # the route's own (``planned_clearance``)
    max_deviation_m: float | None = None     # the flown track's farthest from the route, airborne
    p95_deviation_m: float | None = None
    deviation_by_phase: tuple = ()           # max off the route: way in, orbit, after the release
    note: str = ""
    statustext: list = field(default_factory=list)

    @property
    def bound_m(self) -> float:
        return self.buffer_m - MARGIN_M

    def ok(self) -> bool:
        return (self.orbit_stayed is True and self.release_taken_s is not None
                and self.min_clearance_m >= self.bound_m)


def route_points(planned: Planned, step_m: float = 5.0) -> np.ndarray:
    """The route the mission asks for, sampled every ``step_m`` (ENU, (K, 3)): from the launch
    point (the mission's home) the straight legs between its positioned items, each
    NAV_LOITER_UNLIM as its full circle (radius from param3,
    the vehicle's default of 1.2 turn radii where 0), the leg across the form-up orbit replaced
    by the orbit itself."""
    from mission_planner.mission import MAV_CMD_NAV_LOITER_UNLIM, has_position
    sc, m = planned.scenario, planned.mission
    frame = sc.world.frame
    launch = np.atleast_2d(frame.to_enu(np.array([[m.home.lat, m.home.lon, m.home.alt]])))[0]
    pts, loiter_at = [launch], []
    for it in m.items:
        if not has_position(it.frame) or it.command in (20, 21):
            continue
        p = np.atleast_2d(frame.to_enu(np.array([[it.lat, it.lon, it.z + m.home.alt]])))[0]
        if it.command == MAV_CMD_NAV_LOITER_UNLIM:
            r = abs(it.param3) or 1.2 / sc.aircraft.kappa_max
            loiter_at.append((len(pts), p, r))
        else:
            pts.append(p)
    out = []
    after = {i: (c, r) for i, c, r in loiter_at}

    def leg(a: np.ndarray, b: np.ndarray) -> None:
        n = max(2, int(np.linalg.norm(b - a) / step_m) + 1)
        out.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    for i in range(len(pts) - 1):
        if i + 1 not in after:
            leg(pts[i], pts[i + 1])
            continue
        # the leg out of an orbit leaves it on a tangent toward the next point (either one)
        c, r = after[i + 1]
        b = pts[i + 1]
        d = b[:2] - c[:2]
        dist = float(np.hypot(*d))
        if dist <= r:
            leg(c, b)
            continue
        base, half = math.atan2(d[1], d[0]), math.acos(r / dist)
        for sgn in (1.0, -1.0):
            t = np.array([c[0] + r * math.cos(base + sgn * half), c[1] + r * math.sin(base + sgn * half), c[2]])
            leg(t, b)
    for _, c, r in loiter_at:
        n = max(12, int(2 * math.pi * r / step_m))
        ang = np.linspace(0, 2 * math.pi, n, endpoint=False)
        out.append(np.column_stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang), np.full(n, c[2])]))
    return np.vstack(out)


def planned_clearance(planned: Planned) -> float:
    """The least distance of the mission's route (``route_points``, airborne part) from a bare
    threat surface: what a vehicle on the route exactly would keep."""
    r = route_points(planned)
    r = r[r[:, 2] > 10.0]
    return float(planned.scenario.world.inflated(0.0).clearance(r).min()) if len(r) else math.inf


def route_deviation(planned: Planned, track: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) of each flown sample (t, E, N, U) from the route."""
    r = route_points(planned)[:, :2]
    out = np.empty(len(track))
    for k in range(0, len(track), 500):           # bounded memory: 500 x K at a time
        d = track[k:k + 500, None, 1:3] - r[None]
        out[k:k + 500] = np.sqrt((d ** 2).sum(axis=2)).min(axis=1)
    return out


def closest_leg_end(planned: Planned, autopilot) -> int:
    """The vehicle's seq of the item that ends the leg (after the form-up orbit) passing closest
    to a threat surface: a flight past it has flown the mission's tightest part."""
    from mission_planner.mission import MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT
    sc, m = planned.scenario, planned.mission
    bare, frame = sc.world.inflated(0.0), sc.world.frame
    items = autopilot.layout(m)
    off = len(items) - len(m.items)            # ArduPilot's home at seq 0
    orbit = next((i for i, it in enumerate(m.items) if it.command == MAV_CMD_NAV_LOITER_UNLIM), 0)
    best, end = math.inf, len(m.items) - 1
    prev = None
    for i, it in enumerate(m.items):
        if it.command != MAV_CMD_NAV_WAYPOINT:
            prev = None
            continue
        p = np.atleast_2d(frame.to_enu(np.array([[it.lat, it.lon, it.z + m.home.alt]])))[0]
        if prev is not None and i > orbit:
            seg = prev + np.linspace(0, 1, 50)[:, None] * (p - prev)
            c = float(bare.clearance(seg).min())
            if c < best:
                best, end = c, i
        prev = p
    return end + off


def upload_link(peer: peers.PeerSITL) -> str:
    """Where our uploader talks to ``peer`` while the flight's own link holds the API one:
    ArduPlane's SERIAL1 (TCP 5762+10N; SERIAL0 takes one client), PX4's GCS link (quietened to
    real-aircraft rates first: ``peers.quiet_px4_gcs_link``)."""
    if peer.kind == "arduplane":
        return f"tcp:127.0.0.1:{5762 + 10 * peer.instance}"
    if not peer.extra.get("gcs_quiet"):
        peers.quiet_px4_gcs_link(peer)
        peer.extra["gcs_quiet"] = True
    return f"udpin:0.0.0.0:{peer.extra['gcs_port']}"


def _signed_turns(c: np.ndarray, xy: np.ndarray) -> float:
    """Net angle (rad) swept about ``c`` by the points ``xy``; > 0 counter-clockwise (ENU)."""
    a = np.unwrap(np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0]))
    return float(a[-1] - a[0]) if len(a) > 1 else 0.0


def fly_formup(kind: str, sysid: int, conn, upload_url: str, planned: Planned, *, speedup: float,
               hold_s: float = 20.0, via: str = "pymavlink", to_goal: bool = True,
               budget_s: float | None = None, after_release_s: float = 30.0, progress=None,
               flavour: str | None = None, until_seq: int | None = None) -> Flight:
    """Upload ``planned`` with our uploader (to ``upload_url``), fly it on the pymavlink ``conn``
    to system ``sysid`` (``kind`` 'arduplane' | 'px4': the real one; ``flavour`` names our SITL's
    flavour when that flies it instead), release the orbit (see the module). ``until_seq``: stop
    once MISSION_CURRENT is past that item (the vehicle's numbering) instead of at the goal."""
    from mission_planner.autopilots import ArduPilot, PX4
    from mission_planner.demo import FORM_UP_EXIT_DEG
    from mission_planner.mavlink.session import upload_file
    from mission_planner.mavlink.vehicle import Vehicle, mavlink as C

    w_start = time.monotonic()
    say = (lambda s: progress(f"{s} [{time.monotonic() - w_start:.1f} s wall]")) if progress else (lambda s: None)
    sc, fu = planned.scenario, planned.form_up
    ap = ArduPilot() if kind == "arduplane" else PX4()
    fl = Flight(kind if flavour is None else f"ours/{flavour}", sc.name, float(sc.planning_buffer))
    notes: list[str] = []
    upload_file(planned.path, upload_url, via=via, timeout=60, progress=notes.append)
    if not any("as its storage model predicts" in n for n in notes):
        raise AssertionError(f"upload not verified: {notes}")
    say(f"{kind}: uploaded and verified ({via})")
    layout = ap.layout(planned.mission)
    loiters = [it.seq for it in layout if it.command == C.MAV_CMD_NAV_LOITER_UNLIM]
    fl.orbit_seq = loiters[0] if fu is not None and len(loiters) > 1 else None
    goal_seq = loiters[-1]
    v = Vehicle(conn, sysid, speedup=speedup, autopilot=ap)
    if kind == "arduplane" and flavour is None:     # the real one's SITL pre-arm checks
        v.set_param("ARMING_CHECK", 0)
        conn.mav.request_data_stream_send(sysid, 1, C.MAV_DATA_STREAM_ALL, 4, 1)
    for mid, us in ((C.MAVLINK_MSG_ID_MISSION_CURRENT, 2e5), (C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5),
                    (C.MAVLINK_MSG_ID_HEARTBEAT, 5e5),
                    *((m, -1) for m in (C.MAVLINK_MSG_ID_LOCAL_POSITION_NED, C.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                                        C.MAVLINK_MSG_ID_ATTITUDE_TARGET, C.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                        C.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED))):
        conn.mav.command_long_send(sysid, 1, C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, us, 0, 0, 0, 0, 0)
    frame = sc.world.frame
    samples: list[tuple[float, float, float, float]] = []

    def on_pos(tb: int, lla: np.ndarray, _vel) -> None:
        if abs(float(lla[0])) < 1e-3 and abs(float(lla[1])) < 1e-3:
            return                     # ArduPlane before its GPS fix: 0,0 (garbage, not absent)
        samples.append((tb / 1000.0, float(lla[0]), float(lla[1]), float(lla[2])))
    v.on_position = on_pos
    a = sc.aircraft
    # PX4 armed 12-67 sim-s after its boot here (its checks settling), once not within 90
    t_armed = peers.start_mission(v, within_sim_s=150.0, climb_limits=(a.max_climb_mps, a.max_sink_mps))
    fl.armed_s = t_armed
    say(f"{fl.kind} {sc.name}: armed in mission mode at {t_armed:.1f} sim-s")
    if budget_s is None:
        length = float(np.sum(np.linalg.norm(np.diff(planned.waypoints, axis=0), axis=1)))
        extra = 0.0 if fu is None else 2 * math.pi * fu.radius_m * 2 + max(fu.detour_m, 0.0)
        budget_s = 120.0 + hold_s + (length + extra) / a.min_speed_mps * 1.5
    wall0, guard = time.monotonic(), budget_s / speedup * 4 + 90.0
    hold_from = None
    sent_at = -math.inf
    centre = None if fu is None else np.asarray(fu.centre, float)
    exit_pt = None if fu is None or fu.exit_point is None else np.asarray(fu.exit_point, float)
    if fu is not None:
        fl.orbit_radius_m, fl.orbit_clockwise = float(fu.radius_m), bool(fu.clockwise)
    while True:
        v.pump(0.05)
        now = v.clock()
        if time.monotonic() - wall0 > guard:
            fl.note += f" hang guard ({guard:.0f} s wall);"
            break
        if now - t_armed > budget_s:
            fl.note += f" sim budget {budget_s:.0f} s out at MISSION_CURRENT {v.tm.mission_current};"
            break
        if not (v.tm.armed and v.in_mode("mission")):
            fl.note += f" left mission mode ({ap.mode_name(v.tm.custom_mode)}, armed {v.tm.armed});"
            break
        cur = v.tm.mission_current
        if fl.orbit_seq is not None and fl.release_taken_s is None:
            if cur == fl.orbit_seq and fl.orbit_reached_s is None:
                fl.orbit_reached_s = now - t_armed
                hold_from = now
                say(f"  orbit item {cur} current at {fl.orbit_reached_s:.1f} sim-s")
            if fl.released_s is not None and cur != fl.orbit_seq:
                fl.release_taken_s = now - t_armed
                say(f"  release taken: MISSION_CURRENT {cur} at {fl.release_taken_s:.1f} sim-s")
            elif hold_from is not None and now - hold_from >= hold_s and cur == fl.orbit_seq:
                if fl.orbit_stayed is None:
                    fl.orbit_stayed = True
                    say(f"  held {hold_s:g} sim-s")
                here = v.position_enu(frame) if v.tm.lla is not None else None
                at_exit = True
                if exit_pt is not None and here is not None:
                    p, b = here[:2] - centre[:2], exit_pt[:2] - centre[:2]
                    at_exit = math.degrees(abs(math.atan2(p[0] * b[1] - p[1] * b[0], float(p @ b)))) <= FORM_UP_EXIT_DEG
                if (fl.released_s is None and at_exit) or (fl.released_s is not None and now - sent_at > 2.0):
                    v.set_mission_current(fl.orbit_seq + 1)
                    sent_at = now
                    if fl.released_s is None:
                        fl.released_s = now - t_armed
                        # from the hold's second half (the first may still be the way into the
                        # circle) to the release: up to a lap more while it waits for the exit
                        _orbit_figures(fl, samples, frame, centre, hold_from + hold_s / 2, now)
                        say(f"  flown radius {fl.orbit_flown_radius_m or math.nan:.0f} m (planned "
                            f"{fl.orbit_radius_m:.0f}), clockwise {fl.orbit_flown_clockwise} (planned "
                            f"{fl.orbit_clockwise})")
                        say(f"  release sent at {fl.released_s:.1f} sim-s")
            elif hold_from is not None and cur != fl.orbit_seq and fl.released_s is None:
                fl.orbit_stayed = False
                fl.note += f" left the orbit by itself (MISSION_CURRENT {cur});"
                break
        if cur == goal_seq and fl.goal_reached_s is None:
            fl.goal_reached_s = now - t_armed
            say(f"  goal loiter current at {fl.goal_reached_s:.1f} sim-s")
        done_release = fl.orbit_seq is None or fl.release_taken_s is not None
        if until_seq is not None and done_release and cur > until_seq:
            break
        if until_seq is None and done_release and (fl.goal_reached_s is not None if to_goal else
                             now - t_armed - (fl.release_taken_s or 0.0) >= after_release_s):
            break
    say(f"  flight ends at MISSION_CURRENT {v.tm.mission_current}, {v.clock() - t_armed:.1f} sim-s")
    fl.statustext = list(v.tm.statustext[-15:])
    v.on_position = None
    if samples:
        arr = np.array(samples)
        enu = np.atleast_2d(frame.to_enu(arr[:, 1:4]))
        fl.track = np.column_stack([arr[:, 0] - t_armed, enu])
        bare = sc.world.inflated(0.0)
        # only airborne samples: the threats have no business with the runway
        air = fl.track[:, 3] > 10.0
        if air.any():
            cl = bare.clearance(fl.track[air, 1:4])
            i = int(np.argmin(cl))
            fl.min_clearance_m = float(cl[i])
            fl.min_clearance_at = tuple(round(float(x)) for x in fl.track[air][i])
            dev = route_deviation(planned, fl.track[air])
            fl.max_deviation_m, fl.p95_deviation_m = float(dev.max()), float(np.percentile(dev, 95))
            t = fl.track[air, 0]
            edges = [-math.inf, fl.orbit_reached_s or math.inf, fl.release_taken_s or math.inf, math.inf]
            fl.deviation_by_phase = tuple(round(float(dev[(t >= a) & (t < b)].max()), 1)
                                          if ((t >= a) & (t < b)).any() else None
                                          for a, b in zip(edges[:-1], edges[1:]))
    return fl


def _orbit_figures(fl: Flight, samples: list, frame, centre: np.ndarray, t0: float, t1: float) -> None:
    """The flown radius (median distance from the planned centre) and direction between the
    vehicle's clock t0 and t1."""
    arr = np.array([s for s in samples if t0 <= s[0] <= t1])
    if len(arr) < 3:
        return
    enu = np.atleast_2d(frame.to_enu(arr[:, 1:4]))
    fl.orbit_flown_radius_m = float(np.median(np.linalg.norm(enu[:, :2] - centre[:2], axis=1)))
    fl.orbit_flown_clockwise = _signed_turns(centre, enu[:, :2]) < 0


def row(f: Flight) -> str:
    """One line of the measurement table."""
    def n(x, fmt="{:.0f}"):
        return "-" if x is None else fmt.format(x)
    return (f"| {f.kind} | {f.name} | {n(f.orbit_radius_m)} / {n(f.orbit_flown_radius_m)} | "
            f"{'cw' if f.orbit_clockwise else 'ccw' if f.orbit_clockwise is not None else '-'} / "
            f"{'cw' if f.orbit_flown_clockwise else 'ccw' if f.orbit_flown_clockwise is not None else '-'} | "
            f"{n(f.orbit_reached_s)} | {n(f.orbit_stayed, '{}')} | {n(f.released_s)} -> {n(f.release_taken_s)} | "
            f"{n(f.goal_reached_s)} | {n(f.planned_clearance_m)} / {f.min_clearance_m:.0f} (>= {f.bound_m:.0f}) | "
            f"{n(f.p95_deviation_m)} / {n(f.max_deviation_m)} | "
            f"{'pass' if f.ok() else 'FAIL'} | max off the route way in / orbit / after: "
            f"{' / '.join(n(x) for x in f.deviation_by_phase) or '-'};{f.note} |")


HEADER = ("| autopilot | layout | orbit radius planned / flown (m) | direction planned / flown | orbit current "
          "(sim-s) | stayed | release sent -> taken (sim-s) | goal (sim-s) | clearance route / flown (bound) m | "
          "off the route p95 / max (m) | | notes |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
