"""The follower loop: a companion-computer process beside one follower's autopilot.

Each tick (``rate_hz`` in the follower vehicle's *sim* time, default 10 Hz) it reads the leader's
and its own telemetry (GLOBAL_POSITION_INT, ATTITUDE), runs the APF (``apf.follower_command``)
and sends the commanded motion the way the follower's autopilot family flies it (its
``Autopilot.guidance`` strategy, chosen from the follower's HEARTBEAT or by ``profile``):

* PX4: OFFBOARD, ``SET_POSITION_TARGET_GLOBAL_INT`` in path mode every tick (the direction) and
  the trim airspeed parameter (the speed): PX4 fixed-wing ignores the velocity's magnitude;
* ArduPilot: GUIDED, COMMAND_INT ``DO_REPOSITION`` to a lead point ahead along the commanded
  velocity plus ``GUIDED_CHANGE_SPEED``: ArduPlane takes only the altitude of a position target.

``--launch`` takes off the family's way (ArduPlane: TAKEOFF mode; PX4: NAV_TAKEOFF). Nothing is
built on a vehicle's position before it has a 3D GPS fix and a home position.

Leader-telemetry loss: no leader position for ``leader_timeout_s`` of the *follower's* clock
(the leader's messages are stamped on arrival with it) -> the follower commands LOITER, says
so, and rejoins (back to OFFBOARD/GUIDED) when telemetry returns. If the follower's own
telemetry stops, nothing can be ticked: the autopilot's own setpoint-loss failsafe takes over;
the loop reports it after ``leader_timeout_s / speedup`` wall seconds.

Every tick can be logged to CSV (forces, commanded velocity, distances) for ``forces.png``.

The slot preview's plan (``leader_mission``) is kept current: when the leader's mission may have
changed (a threat announced, MISSION_CURRENT's count changed or its item went back) the preview is
off until the mission has been read again from the leader's autopilot (``PlanWatch``;
docs/threat-announce.md, "The follower's plan after a replan").

Lock-step (``lockstep=True``, against ``sitl-sim --lockstep``): the loop is driven by the sim
clock alone. It ticks on the first own telemetry at or after each period boundary, once the
leader's and the peers' telemetry of that instant has arrived too, and after every such update
it sends a tick-done marker (SYSTEM_TIME, time_unix_usec 0, time_boot_ms = the instant
answered) to its own vehicle; the simulator does not step past a boundary before it has it.
On the way out it sends the leave marker (time_boot_ms 0xFFFFFFFF). See ``docs/lockstep.md``.
"""
from __future__ import annotations

import asyncio
import csv
import math
import os
import select
import signal
import sys
import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO

import numpy as np

from .apf import (ApfParams, LeaderPlan, follower_command_one, ideal_position_one,
                  previewed_feedforward_one, previewed_slot_velocity_one, slot_velocity_one,
                  smooth_turn_rate, steady_turn_rate)
from .autopilots import NAMES as AUTOPILOT_NAMES
from .autopilots import Guidance, by_name
from .errors import InputError, LinkError, VehicleError
from .floats import dot3
from .frames import GeoPoint, LocalFrame
from .mavlink.link import connect_pymavlink, wait_heartbeat
from .mavlink.vehicle import FAST_IDS, Vehicle, mavlink, send_fast
from .scenario import AircraftLimits
from .world import World, nearest_threat_is_left

__all__ = ["FollowerConfig", "Follower", "LOG_COLUMNS"]

LOITER_RADIUS_FACTOR = 1.3  # autopilot loiter radius ~ this x the minimum turn radius (SITL default)
HOLD_MARGIN_M = 200.0       # a hold circle keeps this much clear of every threat surface
PREFLIGHT_SIM_S = 120.0     # sim s for every vehicle's GPS fix and home (real ArduPlane: ~10 s)
#: environment variable: a directory where each follower process writes a cProfile of its run
PROFILE_ENV = "MISSION_PLANNER_FOLLOW_PROFILE"
PREFLIGHT_POKE_MS = 1000    # lock-step pre-flight: ask for the fix and home every this many sim ms
#: sim s after the leader's mission changed (MISSION_CURRENT's total or a jump back) before it
#: is read again: a replan's writes, set-current and verify are over by then (in lock-step the
#: leader's companion holds the clock while they run)
PLAN_SETTLE_S = 1.0
PLAN_RETRY_S = 5.0          # sim s before a failed read of the leader's mission is tried again
PLAN_AWAIT_S = 30.0         # after an announcement, sim s of reads that find the old plan before only changes read

LOG_COLUMNS = [
    "t_s", "state", "x", "y", "z", "lead_x", "lead_y", "lead_z", "ideal_x", "ideal_y", "ideal_z",
    "slot_error_m", "f_form_x", "f_form_y", "f_form_z", "f_lead_x", "f_lead_y", "f_lead_z",
    "f_nb_x", "f_nb_y", "f_nb_z", "f_threat_x", "f_threat_y", "f_threat_z", "threat_weight",
    "nearest_threat_m", "lead_dist_m", "min_peer_dist_m", "v_x", "v_y", "v_z", "speed_mps",
    "own_vx", "own_vy", "own_vz", "lead_vx", "lead_vy", "lead_vz", "lead_azimuth_deg",
]


@dataclass
class FollowerConfig:
    """Everything one follower process needs; times in sim seconds."""

    leader_url: str
    follower_url: str
    offset: np.ndarray                                  # leader body frame: x right, y forward, z up
    leader_sysid: int | None = None                     # None: the first autopilot heard
    follower_sysid: int | None = None
    peers: list[tuple[str, int | None]] = field(default_factory=list)   # other aircraft to keep clear of
    rate_hz: float = 10.0
    profile: str = "auto"                               # autopilot family; auto: from the HEARTBEAT
    leader_timeout_s: float = 3.0
    speedup: float = 1.0                                # scales the few wall-clock guards
    world: World | None = None                          # threats (bare) and the ENU origin
    limits: AircraftLimits = field(default_factory=AircraftLimits)
    apf: ApfParams = field(default_factory=ApfParams)
    launch: bool = False
    takeoff_alt_m: float = 300.0
    join_min_leader_alt_m: float = 300.0                # join only once the leader is this high
    hold_alt_m: float | None = None                     # circle at this height above home until joining (None: where the climb-out ends)
    log_path: Path | None = None
    connect_timeout_s: float = 30.0                     # wall seconds to find the vehicles
    duration_s: float | None = None                     # stop after this much sim time (tests)
    signing_key: bytes | None = None                    # MAVLink 2 signing on every link
    lockstep: bool = False                              # answer the simulator's lock-step gate
    leader_mission: Path | None = None                  # the leader's mission file: the slot preview (leader_plan)

    def __post_init__(self) -> None:
        if self.profile != "auto":
            try:
                by_name(self.profile)
            except ValueError:
                raise InputError(f"unknown profile {self.profile!r} (auto, {', '.join(AUTOPILOT_NAMES)})",
                                 field="--profile") from None
        if not self.rate_hz > 0:
            raise InputError(f"must be > 0, got {self.rate_hz}", field="--rate")
        if not self.leader_timeout_s > 0:
            raise InputError(f"must be > 0, got {self.leader_timeout_s}", field="--leader-timeout")


class Follower:
    """One follower's APF loop over MAVLink (asyncio; sockets read as they become readable)."""

    def __init__(self, cfg: FollowerConfig, out: IO[str] = sys.stdout,
                 progress: IO[str] | None = sys.stderr) -> None:
        self.cfg = cfg
        self.out, self.progress = out, progress
        # starting -> [launching -> waiting ->] joining -> following <-> holding
        self.state = "starting"
        self.ticks = 0
        self.events: list[tuple[float, str]] = []
        self._stop = False
        self._log: csv.writer | None = None
        self._log_file: IO[str] | None = None
        self._next_mode_try = 0.0
        self.guidance: Guidance | None = None
        self._hold_at: np.ndarray | None = None
        self.frame: LocalFrame | None = None
        self.world: World | None = cfg.world.inflated(0.0) if cfg.world is not None else None
        self._step: _LockstepSchedule | None = None       # lock-step: the sim-clock schedule
        self._ff_rate = 0.0                                # the leader's turn rate, low-passed (slot feed-forward)
        self.plan: LeaderPlan | None = None                # the leader's legs, for the slot preview
        self._lead_track: deque = deque()                  # (t, x, y, azimuth) of the leader, the preview's past
        self.plan_watch = PlanWatch()                      # when the plan is in doubt, when to read it again
        self._plan_conn = None                             # a link of its own to the leader, for the reads
        self._plan_items: list | None = None               # the items the plan was built from
        self._plan_read = None                             # paced: the read running in its thread
        self._plan_client = None                           # the mission client on that link (or the telemetry one)
        self._offset: tuple[float, float, float] | None = None  # cfg.offset as floats

    # ------------------------------------------------------------------ reporting
    def say(self, text: str) -> None:
        """An event line on stdout (the demo and tests read these)."""
        t = self.own.clock() if hasattr(self, "own") else 0.0
        self.events.append((t, text))
        print(f"event t={t:.1f} {text}", file=self.out, flush=True)

    def stop(self) -> None:
        self._stop = True

    # ------------------------------------------------------------------ set-up
    def _connect(self, url: str, sysid: int | None) -> Vehicle:
        conn = connect_pymavlink(url, signing_key=self.cfg.signing_key)
        hb = wait_heartbeat(conn, sysid, timeout=self.cfg.connect_timeout_s)
        v = Vehicle(conn, hb.get_srcSystem(), hb.get_srcComponent(), speedup=self.cfg.speedup)
        v.handle(hb)
        return v

    def _request_streams(self, v: Vehicle) -> None:
        # PX4 streams these at up to 50 Hz of sim time on its API link (500 Hz wall at a 10x
        # speed-up): unused here, and parsing them delays what is (per-link setting, no ACK
        # awaited); switched off first, so that the answers below are not lost in them
        # and what this link's reader never decodes (skip_ids): the autopilot need not send it
        v.streams_off(_UNUSED_FLOODS + tuple(sorted(v.skip_ids - _NOT_STREAMS)))
        hz = max(self.cfg.rate_hz, 10.0)
        answered = True
        for msg_id, rate in ((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, hz), (mavlink.MAVLINK_MSG_ID_ATTITUDE, hz),
                             (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1.0), (mavlink.MAVLINK_MSG_ID_VFR_HUD, 2.0)):
            if msg_id in v.skip_ids:
                continue
            if not answered:
                # still asked, unconfirmed: an ACK lost in a flood (PX4's API link streams ATTITUDE
                # at 100 Hz of sim time) does not mean the request was
                v.conn.mav.command_long_send(v.sysid, v.compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             msg_id, 1e6 / rate, 0, 0, 0, 0, 0)
                continue
            try:
                v.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / rate), check=False,
                          timeout_sim_s=1.0, retries=2)
            except LinkError:
                # a link that only carries telemetry (e.g. a GCS feed) may never answer: its
                # default streams are used; a silent vehicle is caught by the position wait
                self.say(f"vehicle {v.sysid}: no answer to a stream request; using its default streams")
                answered = False

    def setup(self) -> None:
        cfg = self.cfg
        self.own = self._connect(cfg.follower_url, cfg.follower_sysid)
        if cfg.profile != "auto":
            self.own.autopilot = by_name(cfg.profile)
        self.leader = self._connect(cfg.leader_url, cfg.leader_sysid)
        self.peers = [self._connect(u, s) for u, s in cfg.peers]
        for v in [self.leader, *self.peers]:
            v.clock = self.own.clock       # stamp arrivals with the follower's sim clock
        # what the loop never reads is not decoded (a third of the telemetry of 4 aircraft)
        self.own.skip_ids = _UNREAD
        self.leader.skip_ids = _UNREAD_FROM_LEADER
        for v in self.peers:
            v.skip_ids = _UNREAD_FROM_PEERS
        for v in [self.own, self.leader, *self.peers]:
            v.fast_ids = FAST_IDS     # the positions, attitudes, homes ..., unpacked straight into the cache
        for v in [self.own, self.leader, *self.peers]:
            self._request_streams(v)
        # a real autopilot's position is garbage until its GPS/EKF is ready (~30 sim-s after boot)
        everyone = [self.own, self.leader, *self.peers]
        if cfg.lockstep:
            # the clock waits for us: the wait itself must answer every instant, or no fix comes
            self._step = _LockstepSchedule(self, 1.0 / cfg.rate_hz)
            self._step.wait_until(lambda: all(v.position_valid() for v in everyone), PREFLIGHT_SIM_S,
                                  "a 3D GPS fix and a home position on every vehicle")
        else:
            for v in everyone:
                v.wait_valid_position(PREFLIGHT_SIM_S)
        if self.world is not None:
            self.frame = self.world.frame
        else:
            lat, lon, alt = self.leader.tm.lla
            self.frame = LocalFrame(GeoPoint(float(lat), float(lon), float(alt - self.leader.tm.relative_alt)))
        if cfg.log_path is not None:
            self._log_file = open(cfg.log_path, "w", newline="")
            self._log = csv.writer(self._log_file)
            self._log.writerow(LOG_COLUMNS)
        self._listen_for_threats()
        if cfg.leader_mission is not None:
            from .mission_files import read_mission
            self._plan_items = list(read_mission(cfg.leader_mission).for_flavour(self.leader.autopilot))
            self.plan = plan_from_items(self._plan_items, self.frame)
            self.say(f"leader's plan: {sum(len(r) for r in self.plan.runs)} waypoints in "
                     f"{len(self.plan.runs)} run(s) for the slot preview")
            self._open_plan_link()
        lim = cfg.limits
        self.guidance = self.own.autopilot.guidance(self.own, self.frame, cfg.rate_hz,
                                                    lambda: self._try_mode("offboard"))
        self.guidance.report = self.say
        self.guidance.start((lim.min_speed_mps, lim.cruise_mps, lim.max_speed_mps))
        lo, hi = self.guidance.speed_limits
        self.say(f"connected follower sysid {self.own.sysid} ({self.own.flavour}) leader sysid "
                 f"{self.leader.sysid} profile {self.own.flavour}; airspeed {lo:g}..{hi:g} m/s")
        try:        # the climb the formation envelope assumes (PX4's defaults climb at 3 m/s)
            got = self.own.autopilot.set_climb_limits(self.own, lim.max_climb_mps, lim.max_sink_mps)
            if got:
                self.say("climb limits " + ", ".join(f"{k} {v:g}" for k, v in got.items()))
        except (VehicleError, LinkError) as err:
            self.say(f"climb limits not set ({err}); the autopilot's own are flown")

    def _listen_for_threats(self) -> None:
        """Announced threats (docs/threat-announce.md) join the APF's world at once, heard on
        any of our links (repeats and copies from other links are dropped by the listener)."""
        from .mavlink.threats import ThreatListener, tap

        self.threats_heard = ThreatListener(self.add_threat)
        for v in [self.own, self.leader, *self.peers]:
            tap(v, self.threats_heard)

    def add_threat(self, announcement) -> None:
        """Add one announced threat to the field (in our ENU frame)."""
        threat = announcement.to_threat(self.frame)
        if self.world is None:
            self.world = World((1e7, 1e7, 1e5), (threat,), self.frame.origin, 0.0)
        elif all(t.name != threat.name for t in self.world.threats):
            self.world = replace(self.world, threats=self.world.threats + (threat,))
        self.say(f"threat announced: {threat.kind} {threat.name} radius {threat.radius:g} m")
        if self.plan is not None and self.plan_watch.announced(self.own.clock()):
            # the leader replans on every new threat: its plan as we hold it is outdated
            self.say("leader's plan in doubt (a replan follows the announcement): no slot preview "
                     "until its new mission is read")

    def launch(self) -> None:
        """Arm and take off to ``takeoff_alt_m`` above home, then hand over to the APF."""
        self.state = "launching"
        # lock-step: the takeoff's waits (PX4's altitude-controller reset holds a mode for sim
        # seconds) must answer the clock, which stands until we do
        self.own.idle = self._step.answer_only if self._step is not None else None
        try:
            self.own.takeoff(self.cfg.takeoff_alt_m)
        finally:
            self.own.idle = None
        self.say(f"launched, climbing to {self.cfg.takeoff_alt_m:g} m")

    # ------------------------------------------------------------------ one tick
    def _leader_fresh(self, now: float) -> bool:
        """Leader position newer than the timeout, on the follower's clock -- or, when that
        clock has just jumped (the follower's own telemetry was lost and is back), by wall time
        scaled by the speed-up, so that a gap in our own link is not taken for the leader's."""
        tm = self.leader.tm
        if now - tm.last_position_clock_s <= self.cfg.leader_timeout_s:
            return True
        return (time.monotonic() - tm.last_position_wall) * self.cfg.speedup <= self.cfg.leader_timeout_s

    def safe_loiter_center(self, p: np.ndarray) -> np.ndarray | None:
        """Where to circle while the leader is lost: here, unless a loiter circle here would come
        within ``HOLD_MARGIN_M`` of a threat; then the nearest point outward that keeps it clear.
        None means "here" (plain LOITER)."""
        if self.world is None or not self.world.threats:
            return None
        radius = LOITER_RADIUS_FACTOR / self.cfg.limits.kappa_max
        need = radius + HOLD_MARGIN_M
        c = np.array(p, dtype=float)
        best, best_d = c, float(self.world.clearance(c)[0])
        if best_d >= need - 1.0:
            return None
        for _ in range(20):
            _, d, n = self.world.nearest_threat(c)
            if d[0] > best_d:
                best, best_d = c, float(d[0])
            if d[0] >= need - 1.0:
                break
            c = c + n[0] * (need - d[0]) * 1.05
        # in a gap narrower than the circle there is no clear centre: the clearest one found
        return best

    def _hold(self, alt_m: float | None = None) -> None:
        """Circle clear of threats: at a centre that keeps the circle HOLD_MARGIN_M off every
        threat surface, turning away from the nearest threat; plain LOITER with no threats.
        ``alt_m``: at that height above home instead of the current one (the pre-join hold:
        followers circling near each other get one height each; with no threats the plain
        LOITER stays at the current height: nothing pushes two circles together there). Sets
        ``_hold_at`` when commanded (None: retry on a later tick)."""
        own = self.own
        p = own.position_enu(self.frame)
        if alt_m is not None:
            p = np.array(p, float)
            p[2] += alt_m - float(own.tm.relative_alt)
        if self.world is None or not self.world.threats:
            with self._streaming_to(p):
                self._hold_at = p if self._try_mode("loiter") else None
            return
        center = self.safe_loiter_center(p)
        center = p if center is None else center
        v = own.velocity_enu()
        clockwise = nearest_threat_is_left(self.world, p, p + v)
        try:
            with self._streaming_to(center):
                own.reposition(self.frame.to_geodetic(center), ack=True,
                               radius_m=LOITER_RADIUS_FACTOR / self.cfg.limits.kappa_max, clockwise=clockwise)
            self._hold_at = center
            self.say(f"holding {'clockwise' if clockwise else 'counter-clockwise'}, "
                     f"{float(np.linalg.norm(center - p)):.0f} m from here, clear of threats")
        except (VehicleError, LinkError) as err:
            self._hold_at = None
            self.say(f"hold refused ({err}); retrying")

    @contextmanager
    def _streaming_to(self, target: np.ndarray):
        """While the hold's command waits for its answer: where the guided mode needs a setpoint
        stream (``Autopilot.offboard_stream``, PX4 OFFBOARD) and the vehicle is still in it, a
        position setpoint at ``target`` (ENU) every tick period of the vehicle's clock. A lost
        command is resent only after its timeout (seconds), and a gap longer than PX4's
        COM_OF_LOSS_T (1 sim-s) would start PX4's offboard-loss failsafe at the current
        position instead of the hold's; once the vehicle has left OFFBOARD it ignores them."""
        own = self.own
        ap = own.autopilot
        if ap is None or not ap.offboard_stream or not own.in_mode("offboard"):
            yield
            return
        lla = self.frame.to_geodetic(np.asarray(target, float))
        period = 1.0 / self.cfg.rate_hz
        due = [own.clock()]
        previous = own.idle

        def keep() -> None:
            if own.clock() >= due[0] and own.in_mode("offboard"):
                due[0] = own.clock() + period
                own.send_position_target(lla, None)
            if previous is not None:
                previous()

        keep()
        own.idle = keep
        try:
            yield
        finally:
            own.idle = previous

    def tick(self, now: float) -> None:
        """Compute the APF from the latest telemetry and send one setpoint (or hold)."""
        cfg, own, lead = self.cfg, self.own, self.leader
        if self.state == "launching":
            if own.tm.relative_alt < 0.8 * cfg.takeoff_alt_m:
                return
            self.state = "waiting"
            # the climb-out ends wherever the runway heading took it: circle clear of threats
            self._hold(cfg.hold_alt_m)
        if self.state == "waiting":
            # a slot below a leader still on the runway is underground: join once it is up
            if lead.tm.relative_alt < cfg.join_min_leader_alt_m:
                return
            self.state = "joining"
            self._hold_at = None
            self.say(f"leader at {lead.tm.relative_alt:.0f} m: joining")
        if not self._leader_fresh(now):
            if self.state != "holding":
                self.state = "holding"
                # the last position's arrival on our clock: the delay to this event is checkable
                self.say(f"leader telemetry lost for {cfg.leader_timeout_s:g} s: loitering "
                         f"(last leader position at t={lead.tm.last_position_clock_s:.1f})")
                self._next_mode_try = now
            if now >= self._next_mode_try and self._hold_at is None:
                self._next_mode_try = now + 1.0
                self._hold()
            return
        if self.state == "holding":
            self.state = "joining"
            self._hold_at = None
            self.say("leader telemetry back: rejoining")
        frame = self.frame
        # the ENU states as floats (Vehicle.enu_state: position_enu's and velocity_enu's numbers),
        # and the APF and the slot preview in floats (apf.follower_command_one: the array path's
        # numbers without an array per tick)
        pt, vt = own.enu_state(frame)
        lpt, lvt = lead.enu_state(frame)
        # the leader's pitch from its flight path (ATTITUDE.pitch includes angle of attack)
        lead_pitch = math.atan2(lvt[2], max(math.hypot(lvt[0], lvt[1]), 1.0))
        timeout = cfg.leader_timeout_s
        peer_states = [q.enu_state(frame) for q in self.peers if now - q.tm.last_position_clock_s <= timeout]
        others_p = [q for q, _ in peer_states]
        others_v = [w for _, w in peer_states]
        world = self.world if self.world is not None else _EMPTY_WORLD
        turn_rate = lead.turn_rate_enu()
        self._ff_rate = smooth_turn_rate(self._ff_rate, turn_rate, 1.0 / cfg.rate_hz,
                                         cfg.apf.slot_feedforward_tau_s)
        steady = steady_turn_rate(turn_rate, self._ff_rate)
        lead_az = lead.azimuth_enu()
        offset = self._offset
        if offset is None:
            offset = self._offset = tuple(float(x) for x in cfg.offset)
        ideal = ideal_position_one(lpt, lead_az, lead_pitch, offset, cfg.apf.rotation)
        # with the leader's plan: the previewed speed (also the speed loop's slot speed), the
        # course turned ahead by the follower's lag; without it the steady turn's slot velocity
        speed_v, slot_v = self._previewed(now, lpt, lvt, lead_az, steady, offset, ideal)
        cmd = follower_command_one(pt, vt, lpt, lvt, lead_az, lead_pitch, offset, world, cfg.limits,
                                   cfg.apf, others_p, others_v, lead_turn_rate=steady, slot_velocity=slot_v,
                                   ideal=ideal)
        self.guidance.set_slot(cmd.ideal, speed_v if speed_v is not None else
                               slot_velocity_one(lvt, cmd.ideal, lpt, turn_rate))
        self._send(now, pt, cmd.velocity)
        self.ticks += 1
        if self.state == "joining" and cmd.slot_error < 100.0 and self._in_control():
            self.state = "following"
            self.say(f"joined: slot error {cmd.slot_error:.0f} m")
        if self._log is not None:
            self._write_log(now, pt, lpt, cmd, others_p, vt, lvt, lead_az)

    def _previewed(self, now: float, lp, lv, azimuth: float, steady: float, offset,
                   ideal) -> tuple[tuple | None, tuple | None]:
        """(the slot's previewed velocity, the wish's feed-forward), 3 floats each
        (``apf.previewed_slot_velocity_one``, ``apf.previewed_feedforward_one``; ``lp``, ``lv``,
        ``offset``, ``ideal`` -- the slot now --: 3 floats each): the past from the leader's own
        track, the future from its plan at its ground speed; (None, None) -- the steady-turn
        feed-forward then -- without a plan, where the leader is not on a leg of it (in a
        loiter, off its legs), or while the plan is in doubt (``PlanWatch``: the leader's
        mission may have changed and has not been read again yet)."""
        prm = self.cfg.apf
        tau = prm.slot_preview_s
        if self.plan is None or tau <= 0.0 or not prm.slot_feedforward:
            return None, None
        track = self._lead_track
        track.append((now, lp[0], lp[1], azimuth))
        while len(track) > 1 and track[1][0] <= now - prm.slot_preview_past_s:
            track.popleft()
        speed = math.hypot(lv[0], lv[1])
        current = self._plan_current(now)
        if speed < 1.0 or not current:
            return None, None
        ahead = self.plan.ahead(lp[0], lp[1], self.leader.tm.mission_current, speed * tau)
        if ahead is None:
            return None, None
        t0, x0, y0, az0 = track[0]
        span = now - t0 + tau
        prev = previewed_slot_velocity_one(x0, y0, az0, ahead[0], ahead[1], ahead[2], span, offset, lv[2],
                                           prm.rotation)
        if steady != 0.0:
            base = slot_velocity_one(lv, ideal, lp, steady)
        else:
            base = lv
        rate = ((ahead[2] - az0 + math.pi) % (2.0 * math.pi) - math.pi) / span
        speed_v = previewed_feedforward_one(prev, base, azimuth, rate, 0.0)
        return speed_v, previewed_feedforward_one(prev, base, azimuth, rate, prm.slot_course_lead_s)

    # ------------------------------------------------------------------ the leader's plan, kept current
    def _open_plan_link(self) -> None:
        """A second link to the leader's autopilot for reading its mission: the transfer client
        drops what else it reads, which on the telemetry link would lose leader samples. Only
        behind ``udpout`` (a second socket on a listening port would split the vehicle's
        datagrams; TCP is one stream) and only when paced: in lock-step the telemetry link is used,
        since the clock stands during the read; paced without it a changed plan is only dropped."""
        from .mavlink.link import parse_url
        from .mavlink.mission_transfer import PymavlinkMissionClient
        from .mavlink.vehicle import streams_off

        conn = None
        if self.cfg.lockstep:
            # the clock stands while we read: nothing else arrives on the telemetry link meanwhile,
            # and a second link would be three more clients of the leader's vehicle per boundary
            conn = self.leader.conn
        elif parse_url(self.cfg.leader_url).kind == "udpout":
            try:
                conn = connect_pymavlink(self.cfg.leader_url, signing_key=self.cfg.signing_key)
                wait_heartbeat(conn, self.leader.sysid, timeout=self.cfg.connect_timeout_s)
            except LinkError as err:
                self.say(f"no second link to the leader for its mission ({err})")
                conn = None
            else:
                # it only reads missions: the telemetry every client is sent by default is not wanted
                streams_off(conn, self.leader.sysid, self.leader.compid, _PLAN_LINK_QUIET)
                self._plan_conn = conn
        self._plan_client = (PymavlinkMissionClient(conn, self.leader.sysid, self.leader.compid)
                             if conn is not None else None)

    def _plan_current(self, now: float) -> bool:
        """Whether ``self.plan`` is the leader's mission as far as we can tell (``PlanWatch``);
        reads the mission again when the watch says so (lock-step: here and now, while the clock
        stands; paced: in a thread, taken up by a later tick)."""
        w = self.plan_watch
        tm = self.leader.tm
        why = w.observe(now, tm.mission_current, tm.mission_total)
        if why is not None:
            self.say(f"leader's plan in doubt ({why}): no slot preview until its mission is read")
        job = self._plan_read
        if job is not None and not job.is_alive():
            self._plan_read = None
            self._plan_taken(now, job.result, job.started_s)
        if job is None and w.due(now):
            if self._plan_client is None:
                if not w.said_unreadable:
                    w.said_unreadable = True
                    self.say("leader's mission cannot be read on this link: no slot preview after a change")
            elif self.cfg.lockstep:
                self._plan_taken(now, _read_mission(self._plan_client, self._plan_conn), now)
            else:
                self._plan_read = _MissionRead(self._plan_client, self._plan_conn, now)
                self._plan_read.start()
        return not w.stale

    def _plan_taken(self, now: float, got: "list | str | None", started_s: float) -> None:
        """A read of the leader's mission (started at ``started_s``) is back: its items, or an
        error text."""
        took = f"read in {now - started_s:.1f} sim-s"
        if not isinstance(got, list):
            self.plan_watch.read(now, None)
            self.say(f"leader's mission not read ({got}; {took}); trying again in {PLAN_RETRY_S:g} s")
            return
        same = self._plan_items is not None and _same_plan(got, self._plan_items)
        self.plan_watch.read(now, same)
        if same:
            if self.plan_watch.stale:
                self.say(f"leader's mission {took}: unchanged so far (its replan has not landed)")
            return
        self._plan_items = got
        self.plan = plan_from_items(got, self.frame)
        self.say(f"leader's plan read from its autopilot: {sum(len(r) for r in self.plan.runs)} waypoints "
                 f"in {len(self.plan.runs)} run(s) of {len(got)} items ({took}); slot preview on it")

    def _try_mode(self, name: str) -> bool:
        """Ask for a mode; a refusal or a lost confirmation is reported and retried by the caller
        on a later tick, never fatal (the loop must keep streaming)."""
        try:
            self.own.set_mode(name, timeout_sim_s=5.0)
            return True
        except (VehicleError, LinkError) as err:
            self.say(f"mode {name} not confirmed ({err}); retrying")
            return False

    def _in_control(self) -> bool:
        return self.guidance.in_control()

    def _send(self, now: float, p, vel) -> None:
        """The tick's setpoint (``p``, ``vel``: ENU, 3 floats each) the family's way."""
        self.guidance.send(now, p, vel)

    def _write_log(self, now: float, p, lp, cmd, others_p, v, lv, lead_az) -> None:
        """One CSV row; ``p``, ``lp``, ``v``, ``lv``: 3 floats each, ``cmd``: the tick's
        ``apf.OneCommand``, ``others_p``: the peers' positions (3 floats each)."""
        px, py, pz = p
        # the same text as numpy's np.round / np.linalg.norm would give, in plain floats (a
        # numpy call per field cost more than the rest of the tick's log)
        peer_d = min((math.sqrt((q[0] - px) * (q[0] - px) + (q[1] - py) * (q[1] - py) + (q[2] - pz) * (q[2] - pz))
                      for q in others_p), default=math.nan)
        vx, vy, vz = cmd.velocity
        pos = _rounded((px, py, pz, *lp, *cmd.ideal), 100.0)
        vels = _rounded((vx, vy, vz, *v, *lv), 1000.0)
        dx, dy, dz = lp[0] - px, lp[1] - py, lp[2] - pz
        nums = [*pos, round(cmd.slot_error, 2),
                *cmd.formation, *cmd.leader, *cmd.neighbours, *cmd.threat,
                round(cmd.threat_weight, 3), round(cmd.nearest_threat_m, 2),
                round(math.sqrt(dot3(dx, dy, dz, dx, dy, dz)), 2), peer_d, *vels[:3],
                round(math.sqrt(dot3(vx, vy, vz, vx, vy, vz)), 3), *vels[3:], round(math.degrees(lead_az), 2)]
        # csv.writer's text (a float is written as its repr, nothing here needs quoting, rows end
        # in CRLF) without its per-field work: half of the row's cost
        self._log_file.write(",".join([f"{now:.2f}", self.state, *map(repr, nums)]) + "\r\n")

    # ------------------------------------------------------------------ the loop
    async def run(self) -> int:
        """Connect, optionally launch, then tick until stopped; leaves the aircraft loitering."""
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.setup)
        readable = asyncio.Event()
        vehicles = [self.own, self.leader, *self.peers]
        fds = {v.conn.fd for v in vehicles if v.conn.fd is not None}
        for fd in fds:
            loop.add_reader(fd, readable.set)
        try:
            if self.cfg.launch:
                self.launch()
            else:
                self.state = "waiting"
            period = 1.0 / self.cfg.rate_hz
            next_tick = self.own.clock()
            t0 = self.own.clock()
            last_own_wall = time.monotonic()
            lost_reported = False
            last_progress = time.monotonic()
            step = self._step if self.cfg.lockstep else None
            if step is not None:
                step.advance()          # the simulator may be waiting for our first answer now
            fd_list = sorted(fds)
            own_fd = self.own.conn.fd
            all_fds = set(fd_list)
            own_only, others = vehicles[:1], vehicles[1:]
            other_fds = sorted({v.conn.fd for v in others if v.conn.fd is not None})
            readable_fds: set[int] | None = None      # lock-step: this wake-up's readable links
            sliced: set[Vehicle] = set()
            last_yield = time.monotonic()
            while not self._stop:
                if step is not None:
                    # lock-step: every wake-up is on the clock's critical path, and an asyncio
                    # wake-up costs several times a plain select's latency; the loop still
                    # yields every 50 ms for its signal handlers
                    # only the links with something to read: pymavlink leaves nothing buffered
                    # after a pump, and an empty read is a system call per link per wake-up
                    # until our own vehicle's next instant is here, wake on its link alone: the
                    # simulator sends a boundary's telemetry to each participant's own link
                    # after every other vehicle's (loopback: already in our buffers by then),
                    # so one wake-up finds the whole instant; then (or after a timeout) every
                    # link is read, the others a datagram at a time (no select to find them)
                    if own_fd is not None and self.own.tm.time_boot_ms <= step.answered_ms \
                            and not sliced:
                        select.select((own_fd,), [], [], 0.05)
                        readable_fds = all_fds
                    else:
                        readable_fds = set(select.select(fd_list, [], [], 0.05)[0])
                    if time.monotonic() - last_yield > 0.05:
                        last_yield = time.monotonic()
                        await asyncio.sleep(0)
                else:
                    try:
                        await asyncio.wait_for(readable.wait(), timeout=0.2)
                    except asyncio.TimeoutError:
                        pass
                readable.clear()
                for v in (own_only if step is not None else vehicles):
                    if readable_fds is None or v.conn.fd in readable_fds or v.conn.fd is None or v in sliced:
                        n = v.pump()
                        # a pump cut short under a flood may leave parsed bytes behind: read it again
                        if n and n % 200 == 0:
                            sliced.add(v)
                        else:
                            sliced.discard(v)
                if step is not None:
                    # lock-step: the own link is drained first (its clock stamps the others'
                    # arrivals), then the other links a datagram per readable socket until
                    # select finds none readable: no read that finds a socket empty (the
                    # simulator stands until we answer, so nothing more arrives meanwhile)
                    batch = [v for v in others if v.conn.fd is None or v.conn.fd in readable_fds]
                    for _ in range(200):
                        for v in batch:
                            v.pump_datagram()
                        if not other_fds:
                            break
                        ready = select.select(other_fds, [], [], 0)[0]
                        if not ready:
                            break
                        batch = [v for v in others if v.conn.fd in ready]
                now = self.own.clock()
                if step is not None:
                    step.advance()      # ticks on the sim clock and answers the gate
                else:
                    if self.own.tm.last_position_wall > last_own_wall:
                        last_own_wall = self.own.tm.last_position_wall
                        if lost_reported:
                            lost_reported = False
                            self.say("follower vehicle telemetry back")
                    elif (time.monotonic() - last_own_wall) * self.cfg.speedup > self.cfg.leader_timeout_s \
                            and not lost_reported:
                        lost_reported = True
                        print("event follower vehicle telemetry lost: its own failsafe takes over",
                              file=self.out, flush=True)
                    if now >= next_tick:
                        self.tick(now)
                        next_tick = max(next_tick + period, now - period)
                if self.cfg.duration_s is not None and now - t0 >= self.cfg.duration_s:
                    break
                if self.progress is not None and time.monotonic() - last_progress > 2.0:
                    last_progress = time.monotonic()
                    print(f"follower {self.own.sysid}: t={now:.0f} s state {self.state} ticks {self.ticks}",
                          file=self.progress, flush=True)
        finally:
            for fd in fds:
                loop.remove_reader(fd)
            self.shutdown()
            if self.cfg.lockstep:
                _LockstepSchedule.leave(self.own, self._step)
        return 0

    def shutdown(self) -> None:
        """Leave the follower loitering (best effort) and close the log."""
        # lock-step: the loiter command and the settings restore wait for sim time, and the
        # clock stands at our instant until we answer it (as in the launch)
        step = getattr(self, "_step", None)
        if hasattr(self, "own"):
            self.own.idle = step.answer_only if step is not None else None
        try:
            if hasattr(self, "own") and self.own.tm.armed and self.state != "holding":
                self.own.set_mode("loiter", timeout_sim_s=5.0)
                self.say("stopped: loitering")
        except Exception as err:  # the link may be gone; stopping must still succeed
            print(f"event stop: could not command loiter ({err})", file=self.out, flush=True)
        try:
            if self.guidance is not None:
                self.guidance.release()
        except Exception as err:
            print(f"event stop: could not restore the vehicle's settings ({err})", file=self.out, flush=True)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self._plan_conn is not None:
            self._plan_conn.close()
            self._plan_conn = None


def leader_plan(path: Path, autopilot, frame: LocalFrame) -> LeaderPlan:
    """The leader's mission file as ``apf.LeaderPlan``: runs of consecutive NAV_WAYPOINT items,
    numbered as ``autopilot`` (the leader's family) numbers them in MISSION_CURRENT, in ENU."""
    from .mission_files import read_mission

    return plan_from_items(read_mission(path).for_flavour(autopilot), frame)


def plan_from_items(items, frame: LocalFrame) -> LeaderPlan:
    """``apf.LeaderPlan`` of mission items in the vehicle's own layout and numbering (a file laid
    out for the family, or what a download from the vehicle returned), in ENU."""
    from .mission import MAV_CMD_NAV_WAYPOINT, has_position

    runs: list[list[tuple[int, float, float]]] = [[]]
    for it in items:
        if it.command == MAV_CMD_NAV_WAYPOINT and has_position(it.frame):
            e = frame.to_enu(np.array([it.lat, it.lon, 0.0]))
            runs[-1].append((it.seq, float(e[0]), float(e[1])))
        elif runs[-1]:
            runs.append([])
    return LeaderPlan(runs)


class PlanWatch:
    """When the follower's copy of the leader's plan is in doubt, and when to read it again.

    Pure: sim times and the leader's MISSION_CURRENT (seq, total) in, decisions out. The plan is
    *stale* (no slot preview) from the moment the leader's mission may have changed: a threat
    announcement (the leader replans on every new one), a change of MISSION_CURRENT's ``total``
    (a new upload, a partial write that added items) or a jump back of its ``seq`` (a new mission
    started from its first item). A read is due ``PLAN_SETTLE_S`` after the announcement or the
    change, and after every later change of MISSION_CURRENT while stale (the set-current that
    ends a replan's write usually changes the current item). A read that returns the plan held
    clears a doubt that came from the mission counts, not one from an announcement: that waits
    for a mission that differs (read again every ``PLAN_RETRY_S`` for ``PLAN_AWAIT_S``, and on
    every change)."""

    def __init__(self) -> None:
        self.stale = False
        self.awaiting = False                   # an announcement: a new mission is coming
        self.seen: tuple[int, int] | None = None
        self.read_at: float | None = None
        self.announced_at = -math.inf
        self.said_unreadable = False

    def announced(self, now: float) -> bool:
        """A new threat was announced; True when this made the plan stale. A read is due after
        the settle time, and -- while it keeps returning the plan held -- every ``PLAN_RETRY_S``
        up to ``PLAN_AWAIT_S`` after the announcement: a replan need not change MISSION_CURRENT
        (a full upload of as many items while the leader flies to item 0), and paced, a read
        may come before the leader's write has ended."""
        was = self.stale
        self.stale = self.awaiting = True
        self.announced_at = now
        if self.read_at is None:
            self.read_at = now + PLAN_SETTLE_S
        return not was

    def observe(self, now: float, seq: int, total: int) -> str | None:
        """The leader's latest MISSION_CURRENT; the reason when it has just made the plan stale."""
        if seq < 0:
            return None                         # none heard yet
        prev, self.seen = self.seen, (seq, total)
        if prev is None or prev == self.seen:
            return None
        why = None
        if total != prev[1]:
            why = f"its mission count went from {prev[1]} to {total}"
        elif seq < prev[0]:
            why = f"its current item went back from {prev[0]} to {seq}"
        if why is None and not self.stale:
            return None
        self.read_at = now + PLAN_SETTLE_S      # read once the change has settled
        if self.stale:
            return None
        self.stale = True
        return why

    def due(self, now: float) -> bool:
        """Whether a read should start now (at most once per ``read_at``)."""
        if self.read_at is not None and now >= self.read_at:
            self.read_at = None
            return True
        return False

    def read(self, now: float, same: bool | None) -> None:
        """A read came back: ``same`` (the plan held), False (a new one, now held) or None (failed)."""
        if same is None:
            self.read_at = now + PLAN_RETRY_S
        elif not (same and self.awaiting):
            self.stale = self.awaiting = False
        elif self.read_at is None and now + PLAN_RETRY_S <= self.announced_at + PLAN_AWAIT_S:
            self.read_at = now + PLAN_RETRY_S       # the replan may not have landed yet


def _same_plan(a: list, b: list) -> bool:
    """Two item lists lay out the same path (same numbering, commands and positions to 1e-7 deg)."""
    def key(items):
        return [(it.seq, it.command, it.x, it.y) for it in items]
    return key(a) == key(b)


class _MissionRead(threading.Thread):
    """Paced: ``_read_mission`` in a thread of its own (a download over a radio link takes
    seconds, and the loop must keep streaming); ``result`` once it has ended."""

    def __init__(self, client, conn, started_s: float) -> None:
        super().__init__(daemon=True, name="leader-mission")
        self.client, self.conn, self.started_s = client, conn, started_s
        self.result: "list | str | None" = None

    def run(self) -> None:
        self.result = _read_mission(self.client, self.conn)


def _read_mission(client, conn) -> "list | str":
    """The leader's mission items (its layout), or the error's text; ``conn``: the link of its
    own whose telemetry backlog is dropped first (None: the telemetry link, kept as it is)."""
    if conn is not None:
        from .lead import _discard_backlog
        _discard_backlog(conn)
    try:
        return client.download()
    except (LinkError, VehicleError, OSError) as err:
        return str(err) or type(err).__name__


def _request_now(v: Vehicle, msg_ids: tuple[int, ...]) -> None:
    """REQUEST_MESSAGE each of ``msg_ids`` and wait until every one has arrived (its ACK may
    come before or after it)."""
    got: set[int] = set()
    previous = v.on_message

    def on_message(msg) -> None:
        if msg.get_srcSystem() == v.sysid and msg.get_msgId() in msg_ids:
            got.add(msg.get_msgId())
        if previous is not None:
            previous(msg)

    v.on_message = on_message
    try:
        for msg_id in msg_ids:
            v.command(mavlink.MAV_CMD_REQUEST_MESSAGE, (msg_id,), check=False, timeout_sim_s=5.0, retries=2)
        v.wait(lambda: got >= set(msg_ids), 5.0, "the requested messages")
    finally:
        v.on_message = previous


# telemetry the follower reads from nobody (it streams by default; Vehicle.pump skips it)
_UNREAD = frozenset((mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
                     mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS))
# and from the peers, whose position and velocity (GLOBAL_POSITION_INT) are all the APF uses
_UNREAD_FROM_PEERS = _UNREAD | {mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_VFR_HUD,
                                mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink.MAVLINK_MSG_ID_PARAM_VALUE}
# ... nor the leader's parameters: every PARAM_VALUE goes to every client of a vehicle (each
# follower's trim airspeed, up to 5 a sim-s, reached the other followers' peer links)
_UNREAD_FROM_LEADER = _UNREAD | {mavlink.MAVLINK_MSG_ID_PARAM_VALUE}
#: events, not streams: skipped where unread, but never asked off (a real autopilot's parameter
#: answers on that link must not be switched off)
_NOT_STREAMS = frozenset((mavlink.MAVLINK_MSG_ID_PARAM_VALUE,))
_PREFLIGHT_MSGS = (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
_UNUSED_FLOODS = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                  mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
                  # the rest of PX4's API-link defaults at >= 10 Hz of sim time (its "onboard"
                  # stream set: HIGHRES_IMU 50, ODOMETRY 30, RC_CHANNELS 20, ALTITUDE, NAV_CONTROLLER_OUTPUT
                  # and WIND_COV 10): ~700 messages a wall second at 5x that the follower does not read
                  mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 331,      # 331: ODOMETRY (a MAVLink 2 message)
                  mavlink.MAVLINK_MSG_ID_RC_CHANNELS, mavlink.MAVLINK_MSG_ID_ALTITUDE,
                  mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, mavlink.MAVLINK_MSG_ID_WIND_COV)


#: what the plan link is sent by default and never reads (it reads missions only)
_PLAN_LINK_QUIET = tuple(sorted({mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                                 mavlink.MAVLINK_MSG_ID_VFR_HUD, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                                 mavlink.MAVLINK_MSG_ID_HOME_POSITION, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
                                 mavlink.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, *_UNREAD, *_UNUSED_FLOODS}))


def _round(x: float, scale: float) -> float:
    """``np.round(x, decimals)`` (``scale`` = 10**decimals) of one float: rint(x * scale) / scale,
    the sign of a zero kept."""
    y = x * scale
    if not math.isfinite(y):
        return y / scale
    k = round(y)
    return (k if k else math.copysign(0.0, y)) / scale


def _rounded(xs, scale: float) -> list[float]:
    """``_round`` of each of ``xs`` (one call for a row's group of fields)."""
    out = []
    for x in xs:
        y = x * scale
        if y - y != 0.0:               # inf or nan
            out.append(y / scale)
            continue
        k = round(y)
        out.append((k if k else math.copysign(0.0, y)) / scale)
    return out


class _WriteBatch:
    """Lock-step: everything written to a connection goes out in one datagram, at ``flush()`` or
    before the connection is next read (so a command that waits for its reply is never held
    back). A tick's setpoint, speed command and tick-done marker then cost one ``sendto`` --
    on loopback the system call (it wakes the simulator) costs more than the encoding. MAVLink
    over UDP is a byte stream cut into datagrams: several frames in one are parsed in order."""

    def __init__(self, conn) -> None:
        self.conn = conn
        self.pending: list[bytes] = []
        self._write, self._recv = conn.write, conn.recv
        conn.write = self.pending.append
        conn.recv = self._recv_flushed

    def flush(self) -> None:
        if self.pending:
            data = b"".join(self.pending)
            self.pending.clear()
            self._write(data)

    def _recv_flushed(self, n=None):
        self.flush()
        return self._recv(n)


class _LockstepSchedule:
    """The follower's clock in lock-step: sim time only, one tick per period, a marker per instant.

    An instant is answered once the own telemetry of it has arrived and every other vehicle's
    too (the simulator sends them all at a boundary; see ``STRAGGLER_WAIT_S`` for a lost link).
    Times are the vehicles' ``time_boot_ms``, compared with 1 ms slack (they are truncated to
    whole milliseconds).
    """

    LEAVE_MS = 0xFFFFFFFF
    # wall seconds to wait for another vehicle's telemetry of an instant; one that misses it
    # (a cut link: sim time stands still while we wait, so no sim-time timeout can fire) is
    # not waited for again until it has caught up
    STRAGGLER_WAIT_S = 2.0
    STALL_WALL_S = 120.0    # pre-flight: wall s of a standing clock before we give up (a dead simulator)

    def __init__(self, follower: "Follower", period_s: float) -> None:
        self.f = follower
        self.period_ms = period_s * 1000.0
        self.others = [follower.leader, *follower.peers]
        self.answered_ms = -1
        self.next_ms: float | None = None
        self.stragglers: set[int] = set()
        self._waiting_since: float | None = None
        self._idle_seen: int | None = None   # ``answer_only``: the instant the waiter has acted at
        self.batch = _WriteBatch(follower.own.conn)

    def _others_arrived(self, ms: int) -> bool:
        late = []
        for v in self.others:
            behind = ms - v.tm.time_boot_ms
            if behind <= 1:
                self.stragglers.discard(id(v))
            elif id(v) not in self.stragglers:
                late.append(v)
        if not late:
            self._waiting_since = None
            return True
        now = time.monotonic()
        if self._waiting_since is None:
            self._waiting_since = now
        if now - self._waiting_since < self.STRAGGLER_WAIT_S:
            return False                    # its message of this instant is still on the way
        self.stragglers.update(id(v) for v in late)
        self._waiting_since = None
        return True

    def advance(self) -> None:
        f = self.f
        ms = f.own.tm.time_boot_ms
        if ms <= self.answered_ms or f.own.tm.lla_f is None or not self._others_arrived(ms):
            return
        if self.next_ms is None:
            self.next_ms = float(ms)
        if ms + 1 >= self.next_ms:
            f.tick(ms / 1000.0)
            while self.next_ms <= ms + 1:
                self.next_ms += self.period_ms
        self.answered_ms = ms
        send_fast(f.own.conn.mav, mavlink.MAVLink_system_time_message, 0, ms)
        self.batch.flush()

    def answer_only(self) -> None:
        """The ``Vehicle.idle`` of a wait on the own link before the loop runs (the launch): the
        own vehicle's instant is answered (no tick) once the wait has run a whole round at it (its
        check and its requests), then the links are read until the next instant has arrived:
        every request goes out while the clock stands, at the same sim instant on every run."""
        f = self.f
        ms = f.own.tm.time_boot_ms
        if not self._at_boundary(ms):
            return
        if self._idle_seen != ms:
            self._idle_seen = ms            # the wait acts at this instant first
            return
        self.answered_ms = ms
        f.own.conn.mav.system_time_send(0, ms)
        self.batch.flush()
        fds = sorted({v.conn.fd for v in [f.own, *self.others] if v.conn.fd is not None})
        wall0 = time.monotonic()
        while not self._at_boundary(f.own.tm.time_boot_ms) and time.monotonic() - wall0 < self.STALL_WALL_S:
            select.select(fds, [], [], 0.05)
            for v in [f.own, *self.others]:
                v.pump()
        self._idle_seen = f.own.tm.time_boot_ms

    def _at_boundary(self, ms: int) -> bool:
        """``ms`` is at or past one of our period boundaries not answered yet (where the
        simulator stands until we answer; 1 ms slack for the truncated stamps)."""
        p = self.period_ms
        last = -1 if self.answered_ms < 0 else (self.answered_ms + 1) // p     # boundary 0 too
        return ms > self.answered_ms and (ms + 1) // p > last

    def wait_until(self, ready, timeout_sim_s: float, what: str) -> None:
        """Pre-flight: answer every instant until ``ready()`` holds at one of our tick instants
        (the simulator stands there until we answer it, so what follows -- launch commands, the
        first tick -- happens at that instant on every run). LinkError after ``timeout_sim_s``
        of the own vehicle's clock, or when that clock stands still for ``STALL_WALL_S`` wall s
        (the simulator gone)."""
        f = self.f
        fds = sorted({v.conn.fd for v in [f.own, *self.others] if v.conn.fd is not None})
        t0 = f.own.tm.time_boot_ms
        last_ms, last_move = t0, time.monotonic()
        next_poke_ms = t0
        while True:
            for v in [f.own, *self.others]:
                v.pump()
            ms = f.own.tm.time_boot_ms
            now = time.monotonic()
            if ms != last_ms:
                last_ms, last_move = ms, now
            if ms > self.answered_ms and f.own.tm.lla_f is not None and self._others_arrived(ms):
                if self.next_ms is None:
                    self.next_ms = float(ms)
                if ms + 1 >= self.next_ms:
                    if not ready() and ms >= next_poke_ms:
                        # the clock stands here until we answer: what the autopilots can tell at
                        # once is asked now, and their answers (of this instant) awaited
                        next_poke_ms = ms + PREFLIGHT_POKE_MS
                        for v in [f.own, *self.others]:
                            if not v.position_valid():
                                _request_now(v, _PREFLIGHT_MSGS)
                    if ready():
                        return              # unanswered: run() ticks this instant, then answers it
                    while self.next_ms <= ms + 1:
                        self.next_ms += self.period_ms
                self.answered_ms = ms
                send_fast(f.own.conn.mav, mavlink.MAVLink_system_time_message, 0, ms)
                self.batch.flush()
            if (ms - t0) / 1000.0 > timeout_sim_s or now - last_move > self.STALL_WALL_S:
                raise LinkError(f"vehicle {f.own.sysid}: timed out after {(ms - t0) / 1000.0:g} sim-s "
                                f"waiting for {what}")
            select.select(fds, [], [], 0.05)

    @classmethod
    def leave(cls, own: Vehicle, step: "_LockstepSchedule | None" = None) -> None:
        """Tell the simulator not to wait for us any more (best effort)."""
        try:
            own.conn.mav.system_time_send(0, cls.LEAVE_MS)
            if step is not None:
                step.batch.flush()
        except Exception:   # the link may be gone already
            pass


_EMPTY_WORLD = World((1e9, 1e9, 1e9), (), GeoPoint(0.0, 0.0, 0.0))


def run_follower(cfg: FollowerConfig, install_signals: bool = True) -> int:
    """Run one follower until SIGINT/SIGTERM (or ``duration_s``); returns the exit code."""
    follower = Follower(cfg)

    async def main() -> int:
        if install_signals:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, follower.stop)
        return await follower.run()

    prof_dir = os.environ.get(PROFILE_ENV)
    if not prof_dir:
        return asyncio.run(main())
    # a deterministic profile of this process (the demo passes its environment on to every
    # follower): one file per follower, read with `python -m pstats`
    import cProfile
    prof = cProfile.Profile(time.process_time)     # CPU, not a loaded machine's waits
    try:
        return prof.runcall(asyncio.run, main())
    finally:
        name = f"follow-{cfg.follower_sysid if cfg.follower_sysid is not None else os.getpid()}.prof"
        prof.dump_stats(str(Path(prof_dir) / name))
