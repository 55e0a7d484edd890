"""The leader's companion process (``mission-planner lead``): fly the mission, replan on threats.

It uploads and verifies the leader's mission, arms it and starts it (AUTO / MISSION), then
listens for threat announcements (``mavlink.threats``, docs/threat-announce.md). On a new one it
replans from the aircraft's current state around every threat known by then
(``planning.replan``) and replaces the remaining mission without leaving AUTO/MISSION: where the
autopilot serves partial writes (``Autopilot.partial_mission_write``: ArduPilot) the new items
are written behind the item being flown (``mission_transfer.write_partial``), else the new
remainder is uploaded in full (no takeoff; its first item is the lead-in waypoint straight ahead
of the aircraft); either is verified by download and its first item made current with
MISSION_SET_CURRENT. When the old mission would take the aircraft into a known threat before the
new items land (predicted from the transfer link's measured round trip and loss), an interim
action comes first: the lead-in written and made current on its own (partial writes), or a
DO_REPOSITION onto the new path while the full upload runs, then AUTO/MISSION again. With no
safe path it says so and replaces the mission by a hold: a loiter clear of every known threat
(``replan.safe_hold_center``).

Every replan is recorded in ``Leader.replans`` (sim time, threat, plan ms wall, upload ms wall,
upload sim s, items). The class is driven by whoever reads the link (``service`` after each
read): the ``lead`` command's own loop, or the demo's ground station, which holds the
lock-step clock while a replan runs.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace
from typing import IO, Callable

import numpy as np

from .errors import LinkError
from .frames import GeoPoint, LocalFrame
from .mavlink.threats import ThreatAnnouncement, ThreatListener, tap
from .mavlink.vehicle import Vehicle
from .mission import (MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                      Mission, MissionItem, has_position, mission_from_waypoints)
from .planning.replan import Replan, interim_target, replan_from_state, track_entry_m

__all__ = ["LeadConfig", "Leader", "last_waypoint_seq", "AIRBORNE_M"]

#: height above home from which announcements are acted on (below it the takeoff runs on)
AIRBORNE_M = 30.0


@dataclass
class LeadConfig:
    """Options of the replanning (times in sim seconds unless named wall)."""

    planner: str = "improved"            # fast and deterministic for an iteration budget
    iterations: int | None = 300
    budget_s: float | None = None        # wall budget instead (paced runs)
    seed: int = 0
    formation_aware: bool = True
    lead_time_s: float = 0.0             # how far ahead to start the new path (0: clock held)
    attempts: int = 3
    partial: bool = True                 # partial writes where the autopilot serves them
    #: an interim goto while a full upload is in flight (on a partial write: the new path's
    #: first item written and made current before the rest): "auto" when the track ahead enters
    #: a buffered threat within the predicted upload time (x ``interim_margin``), "always", "never"
    interim: str = "auto"
    interim_margin: float = 2.0


def last_waypoint_seq(items: list[MissionItem], home_at_seq0: bool) -> int | None:
    """Seq of the last NAV_WAYPOINT of an uploaded item list (where the mission is 'done')."""
    first = 1 if home_at_seq0 else 0
    seqs = [it.seq for it in items if it.command == MAV_CMD_NAV_WAYPOINT and it.seq >= first]
    return max(seqs) if seqs else None


def _discard_backlog(conn) -> None:
    """Drop, unparsed, the datagrams a UDP transfer link has queued since its last use: the
    vehicle streams telemetry to every peer, and parsing minutes of it (the transfer client
    drains before it starts) cost seconds of a replan's upload on a loaded machine."""
    from pymavlink import mavutil

    if not isinstance(conn, mavutil.mavudp):
        return                      # a stream link (TCP) cannot drop part of a frame safely
    sock = conn.port
    sock.setblocking(False)
    try:
        for _ in range(100000):
            sock.recv(65535)
    except (BlockingIOError, InterruptedError):
        pass
    except OSError:
        pass


@dataclass
class _Pending:
    announcement: ThreatAnnouncement
    heard_s: float


class Leader:
    """Mission upload, start, and in-flight replans for one leader vehicle (see module doc)."""

    def __init__(self, vehicle: Vehicle, sc, frame: LocalFrame, home: GeoPoint, cfg: LeadConfig | None = None,
                 say: Callable[[str], None] | None = None, transfer_conn=None) -> None:
        """``transfer_conn``: a second connection to the vehicle for the mission protocol (the
        transfer client drops what else it reads, which on the telemetry link would lose the
        samples a lock-step answer is built on); None: ``vehicle``'s own link."""
        from .mavlink.mission_transfer import PymavlinkMissionClient

        self.v, self.sc, self.frame, self.home = vehicle, sc, frame, home
        self.cfg = cfg or LeadConfig()
        self.say = say or (lambda s: print(s, file=sys.stderr, flush=True))
        self.known = list(sc.world.threats)
        self.pending: list[_Pending] = []
        self.replans: list[dict] = []
        self.items: list[MissionItem] = []
        self.last_seq: int | None = None
        self.mission_start_s: float | None = None
        self.holding = False
        self._resume_mission_at: float | None = None    # after an interim goto: back to AUTO/MISSION
        self.current_seq: int | None = None             # the item last made current by a replacement
        self._current_sent_at = 0.0
        self.listener = ThreatListener(lambda a: self.pending.append(_Pending(a, vehicle.clock())))
        tap(vehicle, self.listener)
        self.transfer_conn = transfer_conn if transfer_conn is not None else vehicle.conn
        self.client = PymavlinkMissionClient(self.transfer_conn, vehicle.sysid, vehicle.compid)

    # ------------------------------------------------------------------ mission
    def upload(self, mission: Mission) -> list[MissionItem]:
        """Lay out for the vehicle's family, upload, verify; the items the vehicle holds."""
        from .mavlink.mission_transfer import upload_and_verify

        ap = self.v.autopilot
        items = ap.layout(mission)
        got = upload_and_verify(self.client, items, autopilot=ap, attempts=self.cfg.attempts)
        self.items = list(items)
        self.last_seq = last_waypoint_seq(self.items, ap.home_at_seq0)
        return got

    def start(self, mission: Mission) -> None:
        """Upload and verify ``mission``, arm, AUTO/MISSION; the pop-up clock starts here."""
        self.upload(mission)
        self.say(f"lead: mission of {len(self.items)} items uploaded and verified ({self.v.autopilot.name} layout)")
        self.set_climb_limits()
        # PX4 re-initialises its altitude controller here (its reference starts at 0 m AMSL at
        # boot and a takeoff soon after sinks after the climb-out); a no-op for ArduPilot.
        self.v.autopilot.before_takeoff(self.v)
        self.v.arm()
        self.v.start_mission()
        self.mission_start_s = self.v.clock()
        self.say(f"lead: armed, mission started at t={self.mission_start_s:.1f} s")

    def set_climb_limits(self) -> None:
        """The autopilot's climb and sink rates set to the scenario aircraft's (the mission was
        planned for them; PX4's defaults climb at 3 m/s); a refusal is reported, not fatal."""
        from .errors import LinkError, VehicleError
        a = self.sc.aircraft
        try:
            got = self.v.autopilot.set_climb_limits(self.v, a.max_climb_mps, a.max_sink_mps)
        except (VehicleError, LinkError) as err:
            self.say(f"lead: climb limits not set ({err}); the autopilot's own are flown")
            return
        if got:
            self.say("lead: climb limits " + ", ".join(f"{k} {v:g}" for k, v in got.items()))

    # ------------------------------------------------------------------ replanning
    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.v.position_enu(self.frame), self.v.velocity_enu()

    def _mission_for(self, r: Replan) -> Mission:
        a = self.sc.aircraft
        world = replace(self.sc.world, threats=tuple(self.known), buffer=0.0)
        loiter_r = float(math.ceil(1.2 / a.kappa_max))
        if r.ok:
            return mission_from_waypoints(r.waypoints, world, cruise_mps=a.cruise_mps, takeoff=False,
                                          end="loiter", change_speed=False, home=self.home,
                                          loiter_radius_m=loiter_r)
        c = np.array(r.hold_center if r.hold_center is not None else self._state()[0], float)
        c[2] = max(c[2], float(self.sc.start[2]))      # never hold below the mission's start height
        lat, lon, alt = self.frame.to_geodetic(c)
        pos = dict(x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=float(alt - self.home.alt))
        rel = MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        return Mission((MissionItem(0, rel, MAV_CMD_NAV_WAYPOINT, **pos),
                        MissionItem(0, rel, MAV_CMD_NAV_LOITER_UNLIM, param3=loiter_r, **pos)),
                       home=self.home, cruise_mps=a.cruise_mps)

    # ------------------------------------------------------------------ the track ahead
    def _item_enu(self, it: MissionItem) -> np.ndarray:
        from .mission import MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT
        alt = it.z if it.frame in (MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT) else self.home.alt + it.z
        return self.frame.to_enu(np.array([it.lat, it.lon, alt]))

    def track_ahead(self) -> np.ndarray:
        """The aircraft's position, then the positioned items it flies next (to the first loiter)."""
        pts = [self._state()[0]]
        first = 1 if self.v.autopilot.home_at_seq0 else 0
        for it in self.items[max(self.v.tm.mission_current, first):]:
            if has_position(it.frame) and (it.x, it.y) != (0, 0):
                pts.append(self._item_enu(it))
            if it.command == MAV_CMD_NAV_LOITER_UNLIM:
                break
        return np.array(pts)

    def predicted_upload_sim_s(self, n_items: int) -> float:
        """Sim seconds the aircraft flies on before ``n_items`` written items take over: an
        exchange per item and two more, each a round trip plus the timeouts of the tries its
        loss makes likely (loss / (1 - loss) of them), from what the transfer link measured,
        times the speed-up, plus the replan's lead time; 0 when the clock waits for us
        (lock-step). (PX4's link at 10x lost every second exchange on a loaded machine:
        docs/threat-announce.md.)"""
        if self.cfg.lead_time_s <= 0.0:
            return 0.0
        est = self.client.link
        rtt = est.srtt if est.srtt is not None else est.rto
        loss = min(est.loss, 0.9)
        per = rtt + loss / (1.0 - loss) * est.rto
        return (n_items + 2) * per * self.v.speedup + self.cfg.lead_time_s

    def _buffered_world(self):
        return replace(self.sc.world, threats=tuple(self.known)).inflated(self.sc.planning_buffer)

    def _interim_needed(self, n_items: int) -> tuple[bool, float | None, float]:
        """(interim?, metres ahead to the first entry into a buffered threat along the track within
        the predicted upload time x margin or None, that predicted time)."""
        t_up = self.predicted_upload_sim_s(n_items)
        if self.cfg.interim == "never":
            return False, None, t_up
        speed = float(np.linalg.norm(self._state()[1]))
        entry = track_entry_m(self._buffered_world(), self.track_ahead(), speed * t_up * self.cfg.interim_margin)
        return self.cfg.interim == "always" or entry is not None, entry, t_up

    # ------------------------------------------------------------------ replacing the mission
    def replace_mission(self, mission: Mission, r: Replan | None = None) -> dict:
        """Replace the rest of the flying mission by ``mission`` (see the module doc): a partial
        write after the item being flown where the autopilot serves it, else a full upload; an
        interim action first when the aircraft would enter a threat before the new items take
        over. A dict: ``wall_s``/``sim_s`` of the write up to the set-current, ``write``
        ('partial' | 'full'), ``interim`` (None | 'first item' | 'reposition'), ``entry_ahead_m``,
        ``predicted_upload_sim_s``."""
        ap = self.v.autopilot
        w0, s0 = time.perf_counter(), self.v.clock()
        if self.transfer_conn is not self.v.conn:
            _discard_backlog(self.transfer_conn)
        partial = (self.cfg.partial and ap.partial_mission_write and bool(self.items)
                   and self.v.tm.mission_current >= 0)
        n = len(mission.items) + (0 if partial or not ap.home_at_seq0 else 1)
        interim, entry, t_up = self._interim_needed(n)
        out = {"write": "partial" if partial else "full", "interim": None, "entry_ahead_m": entry,
               "predicted_upload_sim_s": t_up}
        done = False
        if partial:
            try:
                self._replace_partial(mission, interim)
                out["interim"] = "first item" if interim else None
                done = True
            except Exception as e:                 # noqa: BLE001 -- the full upload decides
                self.say(f"lead: partial write failed ({e}); uploading the whole mission")
                out["write"] = "full"
        if not done:
            out["interim"] = self._replace_full(mission, r, interim)
        out["wall_s"] = self._current_sent_at - w0
        out["total_wall_s"] = time.perf_counter() - w0
        out["current_seq"] = self.current_seq
        out["items"] = len(mission.items) + (1 if out["write"] == "full" and ap.home_at_seq0 else 0)
        if self.cfg.lead_time_s > 0:
            # paced: the vehicle's clock ran during the upload; read it from fresh telemetry
            ms0 = self.v.tm.time_boot_ms
            try:
                self.v.wait(lambda: self.v.tm.time_boot_ms > ms0, 5.0, "telemetry after the upload")
            except LinkError:
                pass
        out["sim_s"] = self.v.clock() - s0
        return out

    def _replace_partial(self, mission: Mission, first_item_first: bool) -> None:
        """Write ``mission``'s items after the one being flown (MISSION_WRITE_PARTIAL_LIST), make
        the first of them current, verify by download. ``first_item_first``: that first item
        (the lead-in, straight ahead and clear) is written and made current on its own first,
        so the aircraft turns onto the new path one round trip after the replan."""
        from .mavlink.mission_transfer import MissionRefused, verify, write_partial

        ap = self.v.autopilot
        first = 1 if ap.home_at_seq0 else 0
        start = min(max(self.v.tm.mission_current + 1, first), len(self.items))
        new = [replace(it, seq=start + i, current=0) for i, it in enumerate(mission.items)]
        full = self.items[:start] + new + self.items[start + len(new):]
        refusal = ap.refusal(full)
        if refusal is not None:
            raise MissionRefused(ap, refusal)
        count = len(self.items)
        if first_item_first and len(new) > 1:
            count = write_partial(self.client, new[:1], count)
            self._set_current(start)
            count = write_partial(self.client, new[1:], count)
        else:
            count = write_partial(self.client, new, count)
            self._set_current(start)
        verify(ap.normalise(full), self.client.download(), home_at_seq0=ap.home_at_seq0)
        self.items = full
        self.last_seq = last_waypoint_seq(new, ap.home_at_seq0)

    def _replace_full(self, mission: Mission, r: Replan | None, interim: bool) -> str | None:
        """Upload the new remainder, make its first item current at once (the aircraft flies it
        from the ACK on), then verify by download (a mismatch: upload and verify again). With
        ``interim`` and a path: a DO_REPOSITION first to a point of the new path (``interim_target``),
        where the autopilot holds if the upload is slower; the item of that point is then made
        current and AUTO/MISSION asked for again. The interim action taken, if any."""
        from .mavlink.mission_transfer import UploadUnconfirmed, upload_and_verify, verify

        ap = self.v.autopilot
        items = ap.layout(mission)
        first = 1 if ap.home_at_seq0 else 0
        how, current = None, first
        if interim and r is not None and r.ok:
            a = self.sc.aircraft
            loiter_r = float(math.ceil(1.2 / a.kappa_max))
            p, vel = self._state()
            idx, q = interim_target(self._buffered_world(), p, r.waypoints, loiter_r, heading=vel)
            if q is not None:
                self.v.reposition(self.frame.to_geodetic(np.asarray(q, float)))
                how, current = "reposition", first + (idx or 0)
        try:
            refusal = ap.refusal(items)
            if refusal is not None:
                raise ValueError(str(refusal))
            self.client.upload(items)
        except UploadUnconfirmed:
            pass                                   # judged by the download below
        except Exception as e:                     # noqa: BLE001 -- the full procedure decides
            self.say(f"lead: upload failed ({e}); uploading with verify and retries")
            upload_and_verify(self.client, items, autopilot=ap, attempts=self.cfg.attempts)
        self._set_current(current)
        if how is not None:
            self.v.request_mode("mission")
            self._resume_mission_at = self.v.clock()
        self.items = list(items)
        self.last_seq = last_waypoint_seq(self.items, ap.home_at_seq0)
        try:
            verify(ap.normalise(items), self.client.download(), home_at_seq0=ap.home_at_seq0)
        except Exception as e:                     # noqa: BLE001
            self.say(f"lead: verify after the replacement failed ({e}); uploading again")
            upload_and_verify(self.client, items, autopilot=ap, attempts=self.cfg.attempts)
            self.transfer_conn.mav.mission_set_current_send(self.v.sysid, self.v.compid, current)
        return how

    def _set_current(self, seq: int) -> None:
        """MISSION_SET_CURRENT on the transfer link (the new items take over from here)."""
        self.transfer_conn.mav.mission_set_current_send(self.v.sysid, self.v.compid, seq)
        self._current_sent_at = time.perf_counter()
        self.current_seq = seq

    def _resume(self) -> None:
        """After an interim goto: ask for AUTO/MISSION again every sim second until the HEARTBEAT
        shows it (a lost COMMAND_ACK or mode request must not leave the aircraft holding)."""
        if self._resume_mission_at is None:
            return
        if self.v.in_mode("mission"):
            self._resume_mission_at = None
        elif self.v.clock() - self._resume_mission_at >= 1.0:
            self.v.request_mode("mission")
            self._resume_mission_at = self.v.clock()

    def service(self) -> int:
        """Handle every announcement heard since the last call; the number of replans made."""
        n = 0
        self._resume()
        # on the runway or in the first metres of the climb the mission's own takeoff must run:
        # a replacement (which has none) waits until the aircraft is up
        if self.pending and self.v.tm.relative_alt < AIRBORNE_M:
            return 0
        while self.pending:
            job = self.pending.pop(0)
            a = job.announcement
            threat = a.to_threat(self.frame)
            if any(t.name == threat.name for t in self.known):
                continue
            self.known.append(threat)
            if self.holding:
                self.say(f"lead: {a.kind} {a.name} announced while holding; hold kept")
                continue
            t = self.v.clock()
            p, vel = self._state()
            c = self.cfg
            r = replan_from_state(self.sc, tuple(self.known), p, vel, planner=c.planner, seed=c.seed,
                                  iterations=c.iterations, budget_s=c.budget_s,
                                  formation_aware=c.formation_aware, lead_time_s=c.lead_time_s)
            mission = self._mission_for(r)
            w = self.replace_mission(mission, r)
            up_wall, up_sim = w["wall_s"], w["sim_s"]
            rec = {"time_s": t, "since_mission_start_s": (t - self.mission_start_s) if self.mission_start_s is not None else None,
                   "heard_s": job.heard_s, "threat": a.name, "kind": a.kind, "ok": r.ok,
                   "plan_ms": r.plan_ms, "plan_cpu_ms": r.plan_cpu_ms, "upload_ms": up_wall * 1000.0, "upload_sim_s": up_sim,
                   "items": w["items"], "buffer_m": r.buffer_m, "formation_aware": r.formation_aware,
                   "reason": r.reason, "write": w["write"], "interim": w["interim"],
                   "entry_ahead_m": w["entry_ahead_m"], "predicted_upload_sim_s": w["predicted_upload_sim_s"],
                   "current_seq": w["current_seq"],
                   "distance_m": float(threat.signed_distance(p[None])[0])}
            self.replans.append(rec)
            if r.ok:
                self.say(f"lead: {a.kind} {a.name} at {rec['distance_m']:.0f} m: replanned in "
                         f"{r.plan_ms:.0f} ms, {len(mission.items)} items written ({w['write']}"
                         + (f", interim {w['interim']}" if w["interim"] else "") + f") in {up_wall * 1000:.0f} ms"
                         + (f" ({r.reason})" if r.reason else ""))
            else:
                self.holding = True
                self.say(f"lead: {r.reason}; holding at {np.round(r.hold_center).tolist() if r.hold_center is not None else 'here'}")
            n += 1
        return n


def run_lead(url: str, sc, *, sysid: int = 1, cfg: LeadConfig | None = None, lockstep: bool = False,
             speedup: float = 1.0, signing_key: bytes | None = None, max_sim_s: float | None = None,
             out: IO[str] = sys.stdout) -> int:
    """``mission-planner lead``: plan, upload, start, then replan on announcements until the
    leader reaches its last waypoint (or holds, or ``max_sim_s``). Exit code 0 when the mission
    completed, 1 when it ended in a hold or the time ran out."""
    import json

    from .mavlink.link import connect_pymavlink, parse_url, wait_heartbeat
    from .mission import mission_for_scenario
    from .planning import plan_path

    say = (lambda s: print(s, file=sys.stderr, flush=True))
    cfg = cfg or LeadConfig()
    plan = plan_path(sc, "hybrid" if cfg.iterations is None else cfg.planner, seed=cfg.seed,
                     iterations=cfg.iterations, budget_s=cfg.budget_s, formation_aware=cfg.formation_aware)
    mission = mission_for_scenario(plan.waypoints, sc, end="loiter", launch_below_start=True)
    conn = connect_pymavlink(url, signing_key=signing_key)
    try:
        hb = wait_heartbeat(conn, sysid, timeout=30.0)
        v = Vehicle(conn, hb.get_srcSystem(), hb.get_srcComponent(), speedup=speedup)
        v.handle(hb)
        transfer = None
        # a vehicle we send to over UDP serves every peer: a link of its own for the transfers.
        # Not on a listening socket (udpin, PX4's API link): a second one on the same port would
        # split the vehicle's datagrams between the two; nor on TCP (one stream)
        if parse_url(url).kind == "udpout":
            transfer = connect_pymavlink(url, signing_key=signing_key)
            wait_heartbeat(transfer, v.sysid, timeout=30.0)
        lead = Leader(v, sc, sc.world.frame, mission.home, cfg, say, transfer_conn=transfer)
        answered = -1

        def answer() -> None:
            nonlocal answered
            if lockstep and v.tm.time_boot_ms > answered:
                answered = v.tm.time_boot_ms
                conn.mav.system_time_send(0, answered)

        v.wait_valid_position()
        v.idle = answer          # lock-step: the takeoff's waits let the clock run
        try:
            lead.start(mission)
        finally:
            v.idle = None
        done_s = None
        while done_s is None:
            v.pump(0.05)
            lead.service()
            answer()
            now = v.clock()
            if lead.last_seq is not None and lead.last_seq in v.tm.reached[-3:] and not lead.holding:
                done_s = now
            elif lead.holding and v.tm.mission_current >= (lead.last_seq or 0):
                done_s = now
            elif max_sim_s is not None and now - (lead.mission_start_s or 0.0) > max_sim_s:
                break
        if lockstep:
            conn.mav.system_time_send(0, 0xFFFFFFFF)
        if transfer is not None:
            transfer.close()
        print(json.dumps({"completed": done_s is not None and not lead.holding, "holding": lead.holding,
                          "replans": lead.replans}), file=out, flush=True)
        return 0 if done_s is not None and not lead.holding else 1
    finally:
        conn.close()
