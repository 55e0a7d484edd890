"""The whole loop in one command: SITL, plan, upload, leader in AUTO, followers, report.

Everything runs as it would for real, as separate processes talking MAVLink over UDP:

* ``sitl-sim`` flies 1 + N aircraft (leader = system 1, follower i = system i + 2);
* this process plans the leader's path, writes ``mission.plan``, uploads it with the mission
  protocol and verifies it by download, arms the leader and starts the mission, and watches
  every aircraft as a ground station would (its tracks are the truth the report is made of);
* one ``mission-planner follow`` process per follower runs the APF and steers its aircraft.

It stops when the leader reaches the last waypoint of its mission (or a sim-time bound), stops
every child (no orphans: see ``procs``) and writes the report, the figures and the KML.

By default the simulator runs in lock-step (``docs/lockstep.md``): every follower gates its
clock every control period and this observer every ``OBSERVER_PERIOD_S``, the planner has an
iteration budget, so a run is as fast as the CPU allows and its report is the same every time
(wall-clock figures apart, under ``timing``). ``realtime=True`` paces it by the wall clock.
"""
from __future__ import annotations

import csv
import json
import math
import os
import resource
import select
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from .apf import THREAT_LAWS, ApfParams, heading_and_pitch, ideal_positions, ideal_track
from .atomic import write_text_atomic
from .autopilots import NAMES as AUTOPILOT_NAMES
from .errors import InputError, MissionPlannerError
from .formation import formation_slots, meets_a_shell, planning_scenario
from .frames import enu_azimuth_to_ned_yaw, ned_to_enu
from .mavlink.link import connect_pymavlink, wait_heartbeat
from .mavlink.signing import read_signing_key
from .mavlink.vehicle import FAST_IDS, Vehicle, mavlink, streams_off
from .procs import Children
from .scenario import (DEFAULT_SCENARIO, MAX_FOLLOWERS, AircraftLimits, Scenario,
                       load_scenario)

__all__ = ["DemoConfig", "Timeline", "format_timeline", "run_demo", "summarise_tracks"]

FOLLOWER_TAKEOFF_M = 100.0
#: follower i circles at 0.8 x FOLLOWER_TAKEOFF_M + i x this until it joins: after the climb-out
#: each circles where it is, clear of threats, and two such circles near a threat are pushed out
#: to about the same place (scenario 3: two followers 35 m apart there, at the same height)
HOLD_STAGGER_M = 60.0
LEADER_TAKEOFF_M = 100.0   # the mission's NAV_TAKEOFF height (mission_from_waypoints' default)
JOIN_ABOVE_TAKEOFF_M = 50.0  # with a form-up: join once the slot is this far above the takeoff height
DELTA_R_M = 500.0          # the APF's threat influence range (paper, Table 2)
JOIN_HOLD_S = 10.0
FORM_UP_SLOT_M = 100.0     # form-up: a follower is in its slot within this distance (the join test) ...
FORM_UP_HOLD_S = 20.0      # ... for this long (sim s, every follower at once)
FORM_UP_CLIMB_SHARE = 0.35  # the orbit's choice: a follower climbs to its slot at this share of its climb limit
FORM_UP_TIMEOUT_S = 600.0  # sim s in the orbit before the leader goes on without the missing
FORM_UP_RADIUS_FACTOR = 1.6  # orbit radius over the formation envelope's min turn radius
FORM_UP_EXIT_DEG = 5.0     # leave the orbit this close (seen from the centre) to its exit point
FORM_UP_ALT_M = 30.0       # ... and only once the leader is this close to the orbit's height
CLIMB_STEP_M = 25.0        # mission export: no leg climbs more than this (mission.split_climbs)
REJOIN_M = 150.0           # report: the leader is back on the path within this of the rejoin waypoint
OFF_SLOT_M = 100.0         # report: time spent farther than this from the slot
SETTLE_S = 45.0            # after a shell pass, 3.6 time constants of the APF's slot correction
SPAWN_SPACING_M = 150.0
OBSERVER_PERIOD_S = 1.0    # lock-step: the observer lets the clock run at most this far ahead of it
DEFAULT_ITERATIONS = 300   # lock-step planner budget (deterministic for a seed)
FOLLOW_MODULE = "mission_planner.commands.follow_cmd"
LOCKSTEP_TIMEOUT_S = 300.0  # wall s before sitl-sim drops a silent participant (see _sim_argv)


@dataclass
class DemoConfig:
    """Options of ``mission-planner demo`` (times in sim seconds unless named wall)."""

    scenario: str | Path = DEFAULT_SCENARIO   # bundled name or TOML file (scenario.resolve_scenario)
    followers: int = 1
    speedup: float = 20.0                # --realtime only: sim seconds per wall second
    planner: str = "hybrid"
    seed: int = 1
    budget_s: float = 1.0                # --realtime only: planning budget, wall seconds
    iterations: int = DEFAULT_ITERATIONS  # lock-step: planning budget, tree iterations
    realtime: bool = False               # paced by the wall clock (for a ground station) vs lock-step
    out: Path = Path("demo-out")
    flavour: str = "px4"                 # autopilot flavour of every aircraft = follower profile
    base_port: int = 14660
    formation_aware: bool = True
    rate_hz: float = 10.0
    signing_key: Path | None = None
    max_sim_s: float | None = None       # default: 3x the planned flight time
    draw: bool = True
    form_up: bool = True                 # orbit before the first threat until the followers hold their slots
    form_up_timeout_s: float = FORM_UP_TIMEOUT_S   # sim s in the orbit before going on without the missing
    threat_law: str = ApfParams().threat_law       # every follower's APF threat term (apf.THREAT_LAWS)
    fork: bool = True                    # children and the plan forked from this process (False: fresh interpreters, plan here)

    def __post_init__(self) -> None:
        if not 0 <= self.followers <= MAX_FOLLOWERS:
            raise InputError(f"must be within 0..{MAX_FOLLOWERS}, got {self.followers}", field="--followers")
        if not self.speedup > 0:
            raise InputError(f"must be > 0, got {self.speedup}", field="--speedup")
        if self.iterations < 1:
            raise InputError(f"must be >= 1, got {self.iterations}", field="--iterations")
        if not self.form_up_timeout_s > 0:
            raise InputError(f"must be > 0, got {self.form_up_timeout_s}", field="--form-up-timeout")
        if self.threat_law not in THREAT_LAWS:
            raise InputError(f"must be one of {', '.join(THREAT_LAWS)}, got {self.threat_law!r}",
                             field="--threat-law")
        if not self.rate_hz > 0:
            raise InputError(f"must be > 0, got {self.rate_hz}", field="--rate")
        if self.flavour not in AUTOPILOT_NAMES:
            raise InputError(f"unknown flavour {self.flavour!r} (known: {', '.join(AUTOPILOT_NAMES)})",
                             field="--flavour")
        if not 1024 <= self.base_port <= 65535 - 10 * (self.followers + 1):
            raise InputError(f"ports {self.base_port}.. must lie in 1024..65535", field="--base-port")


@dataclass
class Track:
    """Observed positions of one aircraft (its own sim clock). Kept as received (geodetic, NED
    velocity) and converted to ENU metres in one vectorised call when read: the observer must
    keep up with every sample, and a conversion per message costs more than the rest of it."""

    frame: object = None                      # frames.LocalFrame of the ENU origin
    t: list[float] = field(default_factory=list)
    lla: list[np.ndarray] = field(default_factory=list)
    vel_ned: list[np.ndarray] = field(default_factory=list)

    def add(self, t: float, lla: np.ndarray, vel_ned: np.ndarray) -> None:
        if not self.t or t > self.t[-1]:
            self.t.append(t)
            self.lla.append(lla)
            self.vel_ned.append(vel_ned)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, ENU positions, ENU velocities), read-only (the report reads them ~10 times:
        converted once per length of the track)."""
        if not self.t:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        cached = self.__dict__.get("_arrays")
        if cached is not None and cached[0] == len(self.t):
            return cached[1]
        out = (np.array(self.t), self.frame.to_enu(np.array(self.lla)).reshape(-1, 3),
               ned_to_enu(np.array(self.vel_ned)).reshape(-1, 3))
        for a in out:
            a.flags.writeable = False
        self.__dict__["_arrays"] = (len(self.t), out)
        return out

    def last(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The newest (ENU position, ENU velocity), or None."""
        if not self.t:
            return None
        return self.frame.to_enu(self.lla[-1]), ned_to_enu(self.vel_ned[-1])

    def truncate(self, t_end: float) -> None:
        """Drop the samples after ``t_end``."""
        k = int(np.searchsorted(np.array(self.t), t_end, side="right"))
        del self.t[k:], self.lla[k:], self.vel_ned[k:]


def _cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) a live process has used so far; None where /proc is absent."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def process_start_monotonic(pid: int | str = "self") -> float | None:
    """``time.monotonic()`` at which a process started (Linux /proc, 10 ms ticks); None elsewhere."""
    try:
        ticks = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
        age = time.clock_gettime(time.CLOCK_BOOTTIME) - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None
    return time.monotonic() - age if 0.0 <= age < 3600.0 else None


class Timeline:
    """Wall-clock stamps of a demo from its process's start (``timing.timeline`` of the report,
    printed by ``demo --timeline``): where the command's wall time outside the flight goes."""

    def __init__(self) -> None:
        start = process_start_monotonic()
        self.t0 = start if start is not None else time.monotonic()
        self.events: list[tuple[float, str, float | None]] = []
        self.planner_cpu_s: float | None = None   # the forked planner's (``_plan_aside``)
        if start is not None:
            self.events.append((start, "demo: process started", None))

    def mark(self, event: str, sim_s: float | None = None, at: float | None = None) -> None:
        self.events.append((time.monotonic() if at is None else at, event, sim_s))

    def add_children(self, kids: Children) -> None:
        """Each child's stamps (``procs.Child``): started, imported, given its arguments, its
        first output line (sitl-sim: its vehicles bound), told to stop, exited."""
        for c in kids.children:
            for at, what in ((c.started_at, "started"), (c.imported_at, "imported"),
                             (c.go_at, "arguments given"),
                             (c.line_times[0] if c.line_times else None, "first output line"),
                             (c.stop_at, "told to stop"), (c.exited_at, "exited")):
                if at is not None:
                    self.mark(f"{c.name}: {what}", at=at)

    def rows(self) -> list[dict]:
        """``[{"t_s", "event", "sim_s"}]`` sorted by time, t_s from the process's start."""
        return [{"t_s": round(at - self.t0, 4), "event": what, "sim_s": sim}
                for at, what, sim in sorted(self.events, key=lambda e: e[0])]


def format_timeline(rows: list[dict]) -> str:
    """``timing.timeline`` as text: wall s from the demo's start, the step since the previous
    line, the event, its sim time where it has one."""
    out, prev = [f"{'wall s':>8} {'+s':>7}  event"], 0.0
    for r in rows:
        sim = f"  (sim t={r['sim_s']:.1f} s)" if r.get("sim_s") is not None else ""
        out.append(f"{r['t_s']:8.3f} {r['t_s'] - prev:7.3f}  {r['event']}{sim}")
        prev = r["t_s"]
    return "\n".join(out)


def _say(text: str, stream: IO[str] = sys.stderr) -> None:
    print(text, file=stream, flush=True)


def _aircraft_toml(limits: AircraftLimits, path: Path) -> None:
    body = "[aircraft]\n" + "".join(f"{k} = {float(v)!r}\n" for k, v in limits.as_dict().items())
    path.write_text(body)


def _aircraft_files(sc: Scenario, followers: int, folder: Path) -> list[str]:
    """``sitl-sim --aircraft`` values: the scenario's aircraft for every vehicle, and
    ``SYSID=FILE`` for each follower whose airframe differs (follower i is system i + 2)."""
    files = [folder / "aircraft.toml"]
    _aircraft_toml(sc.aircraft, files[0])
    values = [str(files[0])]
    for i in range(followers):
        limits = sc.aircraft_of(i)
        if limits != sc.aircraft:
            path = folder / f"aircraft{i + 2}.toml"
            _aircraft_toml(limits, path)
            values.append(f"{i + 2}={path}")
    return values


def summarise_tracks(sc: Scenario, leader: Track, followers: list[Track], offsets: np.ndarray,
                     dt: float = 0.5, mission_start_s: float | None = None,
                     formed_up_s: float | None = None, rejoined_s: float | None = None) -> dict:
    """Report metrics from observed tracks on a common time grid.

    Formation error is measured against the APF's own ideal slot (leader position and
    flight-path attitude); "after the join" starts when a follower first comes within 100 m of
    its slot while the leader is at or above its first waypoint's altitude band.
    Pop-up threats count from their appearance (``mission_start_s`` + appears_at_s) on.
    ``first_shell_entry_s`` (top level) is when the leader first comes within the APF's
    influence shell (``DELTA_R_M`` of a bare threat surface): the formation's defended part.
    From then to the end a follower's ``formation_rms_m``, ``formation_max_m`` and
    ``time_off_slot_s`` (more than ``OFF_SLOT_M`` from its slot) are measured, whether it had
    joined by then or not (``joined_before_shell``); with no shell entry, from its join or the
    end of the form-up -- the leader back on the path (``rejoined_s``) or the formation's first
    threat (``first_slot_shell_entry_s``: a slot within the shell after the release
    ``formed_up_s``), whichever comes first -- whichever is later. ``formation_rms_settled_m`` is the
    RMS over that window after the join where the follower has been out of every shell for
    SETTLE_S (the form-up orbit, where the slots lag by design, is not the formation's flight);
    ``formation_window_s`` and ``formation_settled_s`` say how long that window and its settled
    part are; where the settled part is empty, ``formation_settled_note`` says why.
    ``formation_rms_after_join_m`` and ``formation_rms_settled_after_join_m`` keep the whole
    flight after the join.
    """
    from .popups import active_clearance

    bare = sc.world.inflated(0.0)

    def clearance(t: np.ndarray, p: np.ndarray) -> np.ndarray:
        return active_clearance(sc, t, p, mission_start_s) if sc.popups else bare.clearance(p)

    lt, lp, lv = leader.arrays()
    out: dict = {"leader": {}, "followers": []}
    all_tracks = [leader] + followers
    entries = 0
    for tr in all_tracks:
        t_tr, p, _ = tr.arrays()
        if len(p):
            inside = clearance(t_tr, p) < 0.0
            entries += int(inside[0]) + int(np.count_nonzero(inside[1:] & ~inside[:-1]))
    seg = np.linalg.norm(np.diff(lp, axis=0), axis=1) if len(lp) > 1 else np.zeros(0)
    airborne = lp[:, 2] > 50.0 if len(lp) else np.zeros(0, bool)
    shell_lead = (bare.clearance(lp) <= DELTA_R_M) & airborne if len(lp) else np.zeros(0, bool)
    first_shell = float(lt[np.argmax(shell_lead)]) if shell_lead.any() else None
    out["first_shell_entry_s"] = first_shell
    out["first_slot_shell_entry_s"] = None
    out["leader"] = {
        "path_length_m": float(seg[airborne[1:]].sum()) if len(seg) else 0.0,
        "min_threat_distance_m": float(clearance(lt[airborne], lp[airborne]).min()) if airborne.any() else None,
        "samples": int(len(lt)),
    }
    if not followers or len(lt) < 2:
        out["threat_entries"] = entries
        return out
    t0 = max([lt[0]] + [np.array(f.t)[0] for f in followers if f.t])
    t1 = min([lt[-1]] + [np.array(f.t)[-1] for f in followers if f.t])
    grid = np.arange(t0, t1, dt)

    def interp(tr: Track) -> np.ndarray:
        t, p, _ = tr.arrays()
        return np.column_stack([np.interp(grid, t, p[:, k]) for k in range(3)])

    lpos = interp(leader)
    lvel = np.column_stack([np.interp(grid, lt, lv[:, k]) for k in range(3)])
    az, pitch = heading_and_pitch(lvel)
    fpos = [interp(f) for f in followers]
    ideals = [ideal_track(lpos, az, pitch, offsets[i]) for i in range(len(followers))]
    # the formation's own first threat: a slot within the shell (a formation-aware plan keeps the
    # leader itself out of it), after the form-up's release
    slot_shell = np.any([bare.clearance(q) <= DELTA_R_M for q in ideals], axis=0) & (lpos[:, 2] > 50.0)
    if formed_up_s is not None:
        slot_shell &= grid >= formed_up_s
    first_slot_shell = float(grid[np.argmax(slot_shell)]) if slot_shell.any() else None
    out["first_slot_shell_entry_s"] = first_slot_shell
    out["rejoined_s"] = rejoined_s
    for i, (tr, fp) in enumerate(zip(followers, fpos)):
        ideal = ideals[i]
        err = np.linalg.norm(fp - ideal, axis=1)
        # joined: within 100 m of the slot for JOIN_HOLD_S in a row (a crossing is not a join)
        near = (err < 100.0) & (lpos[:, 2] > FOLLOWER_TAKEOFF_M)
        k = int(round(JOIN_HOLD_S / dt))
        run = np.convolve(near.astype(int), np.ones(k, int), "valid") == k if len(near) >= k else np.zeros(0, bool)
        join = np.nonzero(run)[0]
        others = [lpos] + [q for j, q in enumerate(fpos) if j != i]
        sep = np.min([np.linalg.norm(fp - q, axis=1) for q in others], axis=0)
        t_obs, p_obs, v_obs = tr.arrays()
        air = p_obs[:, 2] > 50.0
        speed = np.linalg.norm(v_obs[air], axis=1)
        # settled: not within the APF's influence shell (Delta R) in the last SETTLE_S seconds,
        # the same definition as the follower's end-to-end test
        shell = clearance(grid, fp) <= DELTA_R_M
        last_shell = np.maximum.accumulate(np.where(shell, grid, -np.inf))
        settled = (grid - last_shell) > SETTLE_S
        after = np.zeros(len(grid), bool)
        if len(join):
            after[join[0]:] = True
        # the defended part: from the leader's first shell entry (or, with none, the join) on
        formed = min([x for x in (rejoined_s, first_slot_shell) if x is not None] or [formed_up_s or -math.inf])
        start = first_shell if first_shell is not None else (
            max(grid[join[0]], formed) if len(join) else None)
        window = grid >= start if start is not None else np.zeros(len(grid), bool)
        calm = window & after & settled          # settled: joined, and out of every shell for SETTLE_S
        rec = {
            "sysid": i + 2,
            "formation_rms_settled_m": float(np.sqrt(np.mean(err[calm] ** 2))) if calm.any() else None,
            # how much flight the settled figure stands on, and why there is none (a null alone
            # reads like a failure; a window spent in back-to-back shell passes is not one)
            "formation_window_s": float(np.count_nonzero(window) * dt),
            "formation_settled_s": float(np.count_nonzero(calm) * dt),
            "formation_settled_note": _settled_note(window, after, settled, dt),
            "formation_max_settled_m": float(err[calm].max()) if calm.any() else None,
            "formation_rms_settled_after_join_m": (float(np.sqrt(np.mean(err[after & settled] ** 2)))
                                                   if np.any(after & settled) else None),
            "settled_fraction": float(np.mean(settled[after])) if np.any(after) else None,
            "offset_m": offsets[i].tolist(),
            "aircraft": sc.aircraft_of(i).as_dict(),
            # ground speed (no wind: airspeed) airborne, against the follower's own limits
            "speed_flown_mps": [float(speed.min()), float(speed.max())] if len(speed) else None,
            "min_threat_distance_m": float(clearance(t_obs[air], p_obs[air]).min()) if air.any() else None,
            "joined": bool(len(join)),
            "join_time_s": float(grid[join[0]]) if len(join) else None,
            "joined_before_shell": bool(len(join)) and bool(first_shell is None or grid[join[0]] <= first_shell),
            "joined_before_slot_shell": bool(len(join)) and bool(first_slot_shell is None
                                                                 or grid[join[0]] <= first_slot_shell),
            "formation_rms_m": float(np.sqrt(np.mean(err[window] ** 2))) if window.any() else None,
            "formation_max_m": float(err[window].max()) if window.any() else None,
            "time_off_slot_s": float(np.count_nonzero(err[window] > OFF_SLOT_M) * dt) if window.any() else None,
            "formation_rms_after_join_m": float(np.sqrt(np.mean(err[join[0]:] ** 2))) if len(join) else None,
            "min_separation_m": float(sep[join[0]:].min()) if len(join) else float(sep.min()),
            "min_separation_overall_m": float(sep.min()),
        }
        out["followers"].append(rec)
    out["threat_entries"] = entries
    return out


def _settled_note(window: np.ndarray, after: np.ndarray, settled: np.ndarray, dt: float) -> str | None:
    """Why a follower's ``formation_rms_settled_m`` is None (None when it is not)."""
    if np.any(window & after & settled):
        return None
    if not window.any():
        return "no window (the formation never reached its defended part)"
    if not np.any(window & after):
        return f"not joined within the {np.count_nonzero(window) * dt:.0f} s window"
    return (f"no settled sample: all {np.count_nonzero(window & after) * dt:.0f} s of the window after the join "
            f"lie within {SETTLE_S:.0f} s of the follower's last pass within {DELTA_R_M:.0f} m of a threat surface")


def _rejoined_s(leader: Track, released_s: float | None, rejoin: np.ndarray | None) -> float | None:
    """When the leader, released from the form-up orbit, reaches the rejoin waypoint (within
    REJOIN_M): the end of the form-up's way out (its arc is flown at the orbit's radius)."""
    if released_s is None or rejoin is None:
        return None
    t, p, _ = leader.arrays()
    near = (t >= released_s) & (np.linalg.norm(p[:, :2] - np.asarray(rejoin)[None, :2], axis=1) <= REJOIN_M)
    return float(t[np.argmax(near)]) if near.any() else None


def _read_log(path: Path) -> dict[str, np.ndarray] | None:
    if not path.exists():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    cols = {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])
            for k in rows[0] if k != "state"}
    return cols


def _plan(cfg: DemoConfig, sc: Scenario, out: Path, stream: IO[str], tl: Timeline | None = None):
    """Plan the leader's path, write ``mission.plan``; (plan, mission, max sim-s of the flight,
    the form-up orbit or None)."""
    from .mission import mission_for_scenario
    from .mission_files import write_plan
    from .planning import plan_path

    if tl is not None:
        tl.mark("plan: planner imported")

    psc = sc
    if cfg.formation_aware and cfg.followers:
        # the leader's path keeps every slot flyable: curvature, climb and speed of the
        # formation (scenario.formation_envelope), not only of the leader's airframe
        psc = planning_scenario(sc, cfg.followers, grow_by_slots=True)
        env = psc.aircraft
        _say(f"plan: formation envelope: min turn radius {1.0 / env.kappa_max:.0f} m "
             f"(leader alone {1.0 / sc.aircraft.kappa_max:.0f} m), climb {env.max_climb_mps:g} m/s, "
             f"buffer {sc.planning_buffer:g} + {psc.formation_extent:.0f} m of slots", stream)
    if cfg.realtime:     # wall budget, as before (the paced mode is for watching, not repeating)
        plan = plan_path(psc, cfg.planner, seed=cfg.seed, budget_s=cfg.budget_s,
                         formation_aware=cfg.formation_aware)
    else:                # iteration budget: the same plan on any machine, at any load
        plan = plan_path(psc, cfg.planner, seed=cfg.seed, iterations=cfg.iterations,
                         formation_aware=cfg.formation_aware)
    m = plan.metrics
    if tl is not None:
        tl.mark("plan: path planned")
    _say(f"plan: {m['length_smooth_m']:.0f} m smoothed, {m['n_waypoints']} waypoints, "
         f"min clearance {m['min_clearance_m']:.0f} m, {m['time_s'] * 1000:.0f} ms", stream)
    speed = sc.formation_speed(cfg.followers)
    _say(("" if speed.feasible else "WARNING: ") + speed.note, stream)
    fu = None
    slots = formation_slots(sc.offsets, cfg.followers) if cfg.followers else np.zeros((0, 3))
    extent = float(np.linalg.norm(slots, axis=1).max()) if len(slots) else 0.0
    if cfg.form_up and cfg.followers and not sc.popups and not meets_a_shell(
            sc.world.inflated(0.0), plan.waypoints, DELTA_R_M + extent):
        # the form-up is there to have the formation formed before its first threat; where no
        # slot meets one, an orbit anywhere only costs time (the cheapest was at the route's end).
        # A scenario with pop-ups forms up anyway: a threat may yet appear on the route
        _say("plan: no form-up: no slot comes within a threat's influence shell on the planned "
             "path; the followers join on the way", stream)
    elif cfg.form_up and cfg.followers:
        from .formation import form_up_orbit
        env = psc.aircraft
        wp0 = plan.waypoints[0]
        # the takeoff climbs at about half the gradient (pitch floor); room for it
        min_entry_m = 2.0 * LEADER_TAKEOFF_M / sc.aircraft.climb_gradient + 0.5 / env.kappa_max
        fu, why = form_up_orbit(sc.world, plan.waypoints, FORM_UP_RADIUS_FACTOR / env.kappa_max,
                                extent, DELTA_R_M, env.climb_gradient,
                                launch=np.array([wp0[0], wp0[1], min(LEADER_TAKEOFF_M, wp0[2])]),
                                min_entry_m=min_entry_m,
                                turn_radius_m=1.0 / env.kappa_max,   # a way in's turn: every slot can follow it
                                ready_m=_ready_m(sc, slots, sc.formation_speed(cfg.followers).speed_mps),
                                # the slots' lag in the orbit decays over 2 / k_p before a slot meets a shell
                                settle_m=2.0 / ApfParams().k_p * sc.formation_speed(cfg.followers).speed_mps,
                                chase_m=_chase_m(sc, slots, speed.speed_mps, wp0[2], min_entry_m,
                                                 FORM_UP_RADIUS_FACTOR / env.kappa_max))
        _say(f"plan: {fu.note}" if fu is not None else
             f"plan: no form-up: {why}; the followers join on the way", stream)
    if tl is not None and cfg.form_up and cfg.followers:
        tl.mark("plan: form-up decided")
    mission = mission_for_scenario(plan.waypoints, sc, end="loiter", launch_below_start=True,
                                   n_followers=cfg.followers, form_up=fu,
                                   climb_step_m=CLIMB_STEP_M if cfg.followers else 0.0)
    write_plan(mission, out / "mission.plan", firmware=cfg.flavour)
    expected_flight_s = (m["length_smooth_m"] + np.linalg.norm(sc.start[:2])) / speed.speed_mps \
        + sc.start[2] / sc.aircraft.max_climb_mps
    if fu is not None:
        expected_flight_s += (cfg.form_up_timeout_s + 4.0 * math.pi * fu.radius_m + max(fu.detour_m, 0.0)) \
            / speed.speed_mps
    return plan, mission, cfg.max_sim_s or 3.0 * expected_flight_s, fu


@dataclass
class PlannedPath:
    """The part of a ``planning.Plan`` the demo reads after planning (``_plan_aside``)."""

    waypoints: np.ndarray
    smooth: np.ndarray
    metrics: dict


def _plan_aside(cfg: DemoConfig, sc: Scenario, out: Path, stream: IO[str], tl: Timeline):
    """``_plan`` in a forked process, started now: the planner's import (scipy) and the plan run
    on the other core while this process imports and starts its children. Returns a function
    that waits for the result, prints the plan's lines and adds its stamps to ``tl``; the CPU
    seconds it used go to ``tl.planner_cpu_s``. Where forking is not safe (``procs.can_fork``),
    or the process fails, the plan runs here (a failure the same way again, with its own error)."""
    import pickle
    import traceback

    from .procs import _die_with_parent, can_fork

    if not can_fork():
        return lambda: _plan(cfg, sc, out, stream, tl)
    for f in (sys.stdout, sys.stderr, stream):
        f.flush()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                       # the planner: never returns into the caller's frames
        try:
            os.close(r)
            if sys.platform.startswith("linux"):
                _die_with_parent()         # a demo killed outright takes its planner along
            import io
            said = io.StringIO()
            mine = Timeline()
            mine.events.clear()
            try:
                plan, mission, max_sim_s, fu = _plan(cfg, sc, out, said, mine)
                # what run_demo reads of the plan, in a class of ours: unpickling a planning.Plan
                # would import the planner (scipy) here, the very import this process is spared
                lite = PlannedPath(plan.waypoints, plan.smooth, plan.metrics)
                payload = ("ok", (lite, mission, max_sim_s, fu))
            except Exception:
                payload = ("failed", traceback.format_exc())
            with os.fdopen(w, "wb") as f:
                pickle.dump((payload, said.getvalue(), mine.events), f)
        finally:
            os._exit(0)
    os.close(w)

    def result():
        with os.fdopen(r, "rb") as f:
            data = f.read()
        _, _, ru = os.wait4(pid, 0)
        tl.planner_cpu_s = ru.ru_utime + ru.ru_stime
        if not data:
            return _plan(cfg, sc, out, stream, tl)
        (kind, value), said, events = pickle.loads(data)
        stream.write(said)
        stream.flush()
        tl.events.extend(events)
        if kind != "ok":
            return _plan(cfg, sc, out, stream, tl)
        return value
    return result


def _station_m(radius_m: float, speed_mps: float, offsets: np.ndarray) -> np.ndarray:
    """Each follower's orbit station (``_FormUpWait``): within FORM_UP_SLOT_M of its slot plus
    the APF's steady lag omega |Delta| / k_p in the orbit's turn. The orbit keeps this much more
    from the threats than its slots need: a follower on station, or still chasing toward it,
    flies up to that far off its slot."""
    omega = speed_mps / radius_m
    return FORM_UP_SLOT_M + omega * np.linalg.norm(np.asarray(offsets, float)[:, :2], axis=1) / ApfParams().k_p


def _chase_m(sc: Scenario, slots: np.ndarray, speed_mps: float, z: float, min_entry_m: float,
             radius_m: float) -> tuple[float, float]:
    """The form-up's way in, (near, catch): at most ``near`` (the takeoff's climb and one orbit
    radius) the followers climb beneath the orbit; at least ``catch`` they catch the leader up
    on the way: the slowest of them climbs to its slot (height ``z``) at its full rate, near
    its minimum speed, falling behind the leader, then makes that up at its maximum speed."""
    t = 0.0
    for i in range(len(slots)):
        a = sc.aircraft_of(i)
        climb_s = max(0.0, z + float(slots[i, 2]) - _hold_alt(i)) / a.max_climb_mps
        behind = max(0.0, speed_mps - a.min_speed_mps) * climb_s
        t = max(t, climb_s + behind / max(a.max_speed_mps - speed_mps, 1.0))
    return min_entry_m + radius_m, speed_mps * t


def _hold_alt(i: int) -> float:
    """Follower i's pre-join hold height above home (``follow --hold-alt``)."""
    return 0.8 * FOLLOWER_TAKEOFF_M + i * HOLD_STAGGER_M


def _ready_m(sc: Scenario, slots: np.ndarray, speed_mps: float):
    """The leader's expected flight (m, from the end of its takeoff) until every follower holds
    its slot in a form-up orbit at height z: the slowest follower's climb from its hold height
    to its slot at FORM_UP_CLIMB_SHARE of its climb limit (it climbs while it chases, near its
    minimum speed, and starts only once the leader is up), then FORM_UP_HOLD_S in the slot."""
    def ready(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, float)
        t = [np.maximum(0.0, z + float(slots[i, 2]) - _hold_alt(i))
             / (FORM_UP_CLIMB_SHARE * sc.aircraft_of(i).max_climb_mps) + FORM_UP_HOLD_S
             for i in range(len(slots))]
        return speed_mps * np.max(t, axis=0)
    return ready


def _sim_argv(cfg: DemoConfig, sc: Scenario, plan, mission, aircraft: list[str], fu=None) -> list[str]:
    """``sitl-sim`` for 1 + N aircraft on the runway heading of the first leg; in lock-step the
    observer (on the leader's link, every OBSERVER_PERIOD_S) and every follower gate the clock."""
    from .world import nearest_threat_is_left

    n = 1 + cfg.followers
    home = mission.home
    wp0, wp1 = plan.waypoints[0], plan.waypoints[min(1, len(plan.waypoints) - 1)]
    if fu is not None and len(fu.entry):      # the takeoff points at the form-up's way in
        wp1 = fu.entry[0]
    runway_deg = math.degrees(float(enu_azimuth_to_ned_yaw(math.atan2((wp1 - wp0)[1], (wp1 - wp0)[0])))) % 360.0
    # followers line up beside the leader on the side away from the nearest threat
    spacing = SPAWN_SPACING_M if nearest_threat_is_left(sc.world, wp0, wp1) else -SPAWN_SPACING_M
    argv = [sys.executable, "-m", "sitl_sim.cli", "--vehicles", str(n), "--base-port", str(cfg.base_port),
            "--flavour", cfg.flavour, f"--home={home.lat:.9f},{home.lon:.9f},{home.alt:.3f},{runway_deg:.1f}",
            *[f"--aircraft={a}" for a in aircraft], f"--spacing-m={spacing:g}"]
    if cfg.realtime:
        argv += ["--speedup", f"{cfg.speedup:g}"]
    else:
        period = 1.0 / cfg.rate_hz
        argv += ["--lockstep", ",".join([f"1:{OBSERVER_PERIOD_S:g}"] + [f"{i + 2}:{period:g}" for i in range(cfg.followers)]),
                 # the demo sees a child die at once (and stops); a live one on a loaded machine
                 # may be starved of CPU for seconds, and dropping it would change the flight
                 "--lockstep-timeout", f"{LOCKSTEP_TIMEOUT_S:g}", "--lockstep-join-timeout", f"{LOCKSTEP_TIMEOUT_S:g}"]
        # no --boot-ready: the followers' pre-flight waits answer the gate, so the vehicles
        # boot as the real ones do (no fix, no mission storage for the first sim seconds)
    if cfg.signing_key:
        argv += ["--signing-key", str(cfg.signing_key)]
    return argv


def _join_alt(sc: Scenario, offset: np.ndarray, fu=None) -> float:
    """The leader's height above home at which a follower starts to chase its slot.

    Without a form-up: once the leader has climbed out of its start circle (no slot can be held
    beside a fixed wing circling at its loiter radius). With one (the climb goes on along the way
    in and in the orbit, both flyable by the slots): as soon as the slot is JOIN_ABOVE_TAKEOFF_M
    above the follower's own takeoff height, so that it climbs with the leader instead of after
    it -- a follower climbing at its limit flies near its minimum speed (energy), so a late
    climb is what made the joins late. Not without one: chasing slots around the start circle
    near a threat was worse (docs/formation.md, form-up)."""
    if fu is None:
        return max(FOLLOWER_TAKEOFF_M, sc.start[2] - 50.0)
    return FOLLOWER_TAKEOFF_M + JOIN_ABOVE_TAKEOFF_M + max(0.0, -float(offset[2]))


def _follower_argv(cfg: DemoConfig, sc: Scenario, i: int, urls: list[str], offsets: np.ndarray,
                   log: Path, fu=None) -> list[str]:
    """One ``follow`` process (started without the other sub-commands' imports)."""
    argv = [sys.executable, "-m", FOLLOW_MODULE, "--leader", urls[0],
            "--follower", urls[i + 1], "--leader-sysid", "1", "--follower-sysid", str(i + 2),
            "--scenario", str(cfg.scenario), "--index", str(i),
            "--offset=" + ",".join(f"{x:g}" for x in offsets[i]),
            "--profile", cfg.flavour, "--rate", f"{cfg.rate_hz:g}", "--threat-law", cfg.threat_law,
            "--launch", "--takeoff-alt", f"{FOLLOWER_TAKEOFF_M:g}", "--log", str(log),
            "--join-alt", f"{_join_alt(sc, offsets[i], fu):g}",
            "--hold-alt", f"{_hold_alt(i):g}",
            # written by _plan before the simulator starts, so before the follower connects
            "--leader-mission", str(Path(cfg.out) / "mission.plan"),
            # started before the plan and the simulator: they wait for it (a dead run is seen at once)
            "--connect-timeout", f"{LOCKSTEP_TIMEOUT_S:g}"]
    argv += ["--speedup", f"{cfg.speedup:g}"] if cfg.realtime else ["--lockstep"]
    for j, u in enumerate(urls[1:]):
        if j != i:
            argv += ["--peer", f"{u}#{j + 2}"]
    if cfg.signing_key:
        argv += ["--signing-key", str(cfg.signing_key)]
    return argv


_UNREAD_BY_OBSERVER = frozenset((mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
                                 mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
                                 mavlink.MAVLINK_MSG_ID_VFR_HUD))
_FOLLOWER_ATTITUDE = frozenset((mavlink.MAVLINK_MSG_ID_ATTITUDE,))
# nor their parameters (each follower's trim airspeed echo, up to 5 a sim-s): skipped, never
# asked off (an event, not a stream; the leader's link needs its own for the launch)
_FOLLOWER_PARAMS = frozenset((mavlink.MAVLINK_MSG_ID_PARAM_VALUE,))
# the leader's transfer and pop-up links carry protocol exchanges, nobody reads their telemetry
_TELEMETRY = (mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
              mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
              mavlink.MAVLINK_MSG_ID_VFR_HUD, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
              mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
              mavlink.MAVLINK_MSG_ID_BATTERY_STATUS)


class _Observer:
    """The demo's ground station: every GLOBAL_POSITION_INT of every aircraft goes into its
    track (on the aircraft's own sim clock), and the leader's arrival at ``last_seq`` is
    stamped with the leader's clock -- so the tracks do not depend on how often we look."""

    def __init__(self, urls: list[str], key: bytes | None, speedup: float, frame, lockstep: bool) -> None:
        self.frame = frame
        self.tracks = [Track(frame) for _ in urls]
        self.vehicles: list[Vehicle] = []
        self.last_seq: int | None = None
        self.end_s: float | None = None
        self.form_up = _FormUpWait() 
        self.lockstep = lockstep
        self._answered = -2            # (ms + 1) // period: boundary 0 is answered too
        self._idle_seen: int | None = None   # ``answer``: the boundary the waiter has acted at
        # called after each read, before the lock-step answer (the leader's replans run there,
        # so the clock waits for them)
        self.before_answer = None
        for i, url in enumerate(urls):
            conn = connect_pymavlink(url, signing_key=key)
            hb = wait_heartbeat(conn, i + 1, timeout=10.0)
            v = Vehicle(conn, i + 1, speedup=speedup)
            self._record(v, self.tracks[i])
            v.fast_ids = FAST_IDS     # positions and attitudes unpacked straight into the cache
            # the tracks are GLOBAL_POSITION_INT; the rest of a follower's streams goes unread
            v.skip_ids = _UNREAD_BY_OBSERVER if i == 0 else _UNREAD_BY_OBSERVER | _FOLLOWER_ATTITUDE
            v.streams_off(sorted(v.skip_ids))      # and need not be sent to us at all
            if i:
                v.skip_ids = v.skip_ids | _FOLLOWER_PARAMS
            v.handle(hb)
            self.vehicles.append(v)
        for v in self.vehicles:
            v.wait_position()
        self.fds = [v.conn.fd for v in self.vehicles]

    def _record(self, v: Vehicle, track: Track) -> None:
        """Every GLOBAL_POSITION_INT of ``v`` into ``track`` (``Vehicle.on_position``: no message
        object, so the fast unpack stays on) and the leader's arrival at ``last_seq`` (its
        ``handle``, which every other message goes through)."""
        v.on_position = lambda ms, lla, vel_ned: track.add(ms / 1000.0, lla, vel_ned)
        if v.sysid != 1:
            return
        inner = v.handle

        def handle(msg) -> None:
            inner(msg)
            if msg.get_type() == "MISSION_ITEM_REACHED" and msg.get_srcSystem() == v.sysid \
                    and msg.seq == self.last_seq and self.end_s is None:
                self.end_s = v.tm.time_boot_ms / 1000.0

        v.handle = handle

    @property
    def lead(self) -> Vehicle:
        return self.vehicles[0]

    def pump(self, timeout_s: float) -> None:
        """Read what has arrived on every link (waiting up to ``timeout_s`` wall s for something),
        then, in lock-step, tell the simulator how far we have read (on the leader's link)."""
        if self.lockstep:
            # wake on the leader's link alone: the simulator sends each instant to its gating
            # participant's link (ours: the leader's) after every other vehicle's, so that
            # wake-up finds the whole instant in our buffers (one wake-up, not four)
            # (a wait elsewhere may have read the leader's link already: after a quiet timeout
            # every link is read)
            ready = self.fds if not select.select(self.fds[:1], [], [], timeout_s)[0] \
                else select.select(self.fds, [], [], 0)[0]
            for v in self.vehicles:
                if v.conn.fd in ready:
                    v.pump()
        else:
            select.select(self.fds, [], [], timeout_s)
            for v in self.vehicles:
                v.pump()
        if self.before_answer is not None:
            self.before_answer()
        self._mark()

    def _due(self) -> int | None:
        """The observer's time (ms) when it stands at one of its boundaries not yet answered."""
        ms = min(v.tm.time_boot_ms for v in self.vehicles)
        period_ms = OBSERVER_PERIOD_S * 1000.0
        if ms > self._answered and (ms + 1) // period_ms > (self._answered + 1) // period_ms:
            return ms
        return None

    def standing(self) -> bool:
        """Lock-step: the clock stands at one of our boundaries, not answered yet -- the one
        moment per boundary at which we have read every sample up to it and nothing after.
        (Once answered, the clock runs on, and a read can bring the next instants' events,
        e.g. the leader taking the next mission item, before any newer position.)"""
        return self._due() is not None

    def _mark(self) -> None:
        if self.lockstep:
            # only our own boundaries need an answer (every OBSERVER_PERIOD_S; the 1 ms slack of
            # the vehicles' truncated stamps): a marker per 0.1 s instant is 10x the datagrams
            ms = self._due()
            if ms is not None:
                self._answered = ms
                self.lead.conn.mav.system_time_send(0, ms)

    def _read_all(self, timeout_s: float) -> None:
        select.select(self.fds, [], [], timeout_s)
        for v in self.vehicles:
            v.pump()

    def sync(self) -> None:
        """Lock-step: read until the clock stands at our next boundary (unanswered), so that what
        is sent next lands at that instant on every run."""
        wall0 = time.monotonic()
        while self.lockstep and self._due() is None and time.monotonic() - wall0 < LOCKSTEP_TIMEOUT_S:
            self._read_all(0.05)
        self._idle_seen = self._due()

    def step(self) -> None:
        """One step of a wait on the observer's side. Lock-step: answer the boundary the clock
        stands at (if it does), then read until it stands at the next one -- a condition checked
        after the step sees every sample up to that instant and none after it, on every run
        (checked after whatever read came first, it was decided one boundary earlier or later
        depending on how the processes were scheduled). Paced: one ``pump``."""
        if not self.lockstep:
            self.pump(0.05)
            return
        if self._due() is not None:
            if self.before_answer is not None:
                self.before_answer()
            self._mark()
        self.sync()

    def answer(self) -> None:
        """``Vehicle.idle`` of the leader while a wait on its link runs (``Leader.start``): the
        clock otherwise stands at our boundary, and the wait for sim time to pass never ends.
        A boundary is answered only once the wait has run a whole round (its check and its
        requests) at it, and then the links are read until the next boundary has arrived: every
        request goes out while the clock stands, at the same sim instant on every run."""
        if not self.lockstep:
            return
        ms = self._due()
        if ms is None:
            return
        if self._idle_seen != ms:
            self._idle_seen = ms            # the wait acts at this instant first
            return
        self._mark()
        wall0 = time.monotonic()
        while self._due() is None and time.monotonic() - wall0 < LOCKSTEP_TIMEOUT_S:
            self._read_all(0.05)
        self._idle_seen = self._due()

    def close(self) -> None:
        for v in self.vehicles:
            v.conn.close()


LEADER_READY_SIM_S = 120.0   # sim s for the leader's GPS fix and home (real ArduPlane: ~10 s)


def _wait_leader_ready(obs: _Observer) -> None:
    """Pump (and, in lock-step, release the clock) until the leader has a 3D fix and a home: a
    real autopilot answers a mission upload before then with MAV_MISSION_NO_SPACE (ArduPlane) and
    its position reads 0,0, so nothing is built on it earlier."""
    lead = obs.lead
    wall0 = time.monotonic()
    obs.sync()
    while not lead.position_valid():
        obs.step()
        if lead.clock() > LEADER_READY_SIM_S or time.monotonic() - wall0 > 2 * LEADER_READY_SIM_S:
            raise MissionPlannerError(f"the leader had no GPS fix and home after "
                                      f"{lead.clock():.0f} sim-s")


FORM_UP_LAUNCH_WAIT_S = 120.0   # sim s the leader waits on the ground for its followers' takeoff


def _wait_followers_airborne(obs: _Observer, stream: IO[str]) -> None:
    """With a form-up the leader takes off once every follower is airborne (or after
    FORM_UP_LAUNCH_WAIT_S sim-s): a follower that starts chasing from kilometres behind can be
    held off its slot by a threat between them for minutes (the safety filter is no path
    planner); one that starts beside the leader's runway follows its way in."""
    lead = obs.lead
    obs.sync()                  # decided at our own boundaries (``_Observer.step``)
    t0 = lead.clock()
    wall0 = time.monotonic()
    while True:
        up = [tr.last() is not None and float(tr.last()[0][2]) - float(lead.position_enu(obs.frame)[2])
              >= 0.5 * FOLLOWER_TAKEOFF_M for tr in obs.tracks[1:]]
        waited = lead.clock() - t0
        if all(up) or waited > FORM_UP_LAUNCH_WAIT_S or time.monotonic() - wall0 > 4 * FORM_UP_LAUNCH_WAIT_S:
            _say(f"form-up: {sum(up)}/{len(up)} follower(s) airborne; the leader takes off "
                 f"after {waited:.0f} sim-s", stream)
            return
        obs.step()


def _launch_leader(cfg: DemoConfig, sc: Scenario, mission, urls: list[str], obs: _Observer,
                   key: bytes | None, stream: IO[str], fu=None, tl: Timeline | None = None):
    """The leader's companion (``lead.Leader``): upload and verify the mission, arm, AUTO, then
    replan on threat announcements; pop-ups are announced by a ground station of ours when they
    appear. Sets the observer's ``last_seq`` (and keeps it in step with every replan)."""
    from .lead import LeadConfig, Leader
    from .mavlink.threats import PopupAnnouncer, announcement_for

    tl = Timeline() if tl is None else tl
    _wait_leader_ready(obs)
    tl.mark("demo: the leader has a fix and a home", obs.lead.clock())
    lc = LeadConfig(seed=cfg.seed, formation_aware=cfg.formation_aware,
                    iterations=None if cfg.realtime else LeadConfig.iterations,
                    budget_s=0.15 if cfg.realtime else None,
                    lead_time_s=0.0 if not cfg.realtime else 2.0)
    transfer = connect_pymavlink(urls[0], signing_key=key)
    wait_heartbeat(transfer, 1, timeout=10.0)
    streams_off(transfer, 1, 1, _TELEMETRY)
    leader = Leader(obs.lead, sc, sc.world.frame, mission.home, lc,
                    lambda s: (_say(s, stream), tl.mark(s, obs.lead.clock())), transfer_conn=transfer)
    if fu is not None:
        _wait_followers_airborne(obs, stream)
        tl.mark("demo: the followers are airborne", obs.lead.clock())
    obs.sync()                           # lock-step: start at a standing boundary ...
    obs.lead.idle = obs.answer           # ... and let the takeoff's waits run the clock
    try:
        leader.start(mission)
    finally:
        obs.lead.idle = None
    obs.last_seq = leader.last_seq
    loiters = [it.seq for it in leader.items if it.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM]
    if fu is not None and len(loiters) > 1:        # the first is the form-up, the last the goal's
        obs.form_up.seq = loiters[0]
        obs.form_up.centre, obs.form_up.exit_point = fu.centre, fu.exit_point
        obs.form_up.radius_m, obs.form_up.speed_mps = fu.radius_m, sc.formation_speed(cfg.followers).speed_mps
    gcs = None
    if sc.popups:
        gcs = connect_pymavlink(urls[0], signing_key=key, source_system=250)
        streams_off(gcs, 1, 1, _TELEMETRY)
        sched = [(announcement_for(p.threat, sc.world.frame), p.appears_at_s) for p in sc.popups]
        announcer = PopupAnnouncer(gcs.mav, sched)

    def before_answer() -> None:
        # lock-step: act only at the observer's own boundary, where the clock waits for us,
        # and once there (``_Observer.standing``)
        if obs.lockstep and not obs.standing():
            return
        if gcs is not None:
            for a in announcer.tick(obs.lead.clock() - leader.mission_start_s):
                wall0 = time.monotonic()       # hang guard only: the copy comes back at once
                while a.threat_id not in leader.listener.known and time.monotonic() - wall0 < 2.0:
                    obs.lead.pump(0.01)
        if leader.pending and leader.service():
            # the new mission has no orbit (and other items at its numbers): the wait is over
            obs.form_up.abandon(obs.lead.clock(), f"a replan replaced the mission ({leader.replans[-1]['threat']})",
                                len(obs.tracks) - 1, stream)
            obs.last_seq = leader.last_seq
            obs.end_s = None
            # the new mission runs from its first item; the cached MISSION_CURRENT is the old one's
            obs.lead.tm.mission_current = 1 if obs.lead.autopilot.home_at_seq0 else 0

    obs.before_answer = before_answer
    leader.gcs = gcs
    return leader


@dataclass
class _FormUpWait:
    """The companion side of the form-up: the leader orbits (mission item ``seq``) until it is at
    the orbit's height and every follower has held its orbit station for FORM_UP_HOLD_S, or the
    timeout; then, once the leader passes the orbit's exit point (within FORM_UP_EXIT_DEG of it,
    seen from the centre), MISSION_SET_CURRENT to the next item sends it on along the tangent.

    A follower's orbit station is its slot within FORM_UP_SLOT_M plus the steady lag the APF
    has in a turn at the orbit's rate omega: its slot correction (gain k_p) makes up the slot's
    speed difference omega |Delta| from the slot error, a lag omega |Delta| / k_p (165 m for
    a slot 424 m out in a 1.9 km orbit at 60 m/s). On the straight way out that lag decays with
    1 / k_p (12.5 s), before the shell: the report's join test (FORM_UP_SLOT_M) sees it."""

    seq: int | None = None
    centre: np.ndarray | None = None
    exit_point: np.ndarray | None = None
    radius_m: float = math.inf
    speed_mps: float = 0.0
    k_p: float = ApfParams().k_p
    station_m: list[float] = field(default_factory=list)
    ready_s: float | None = None
    arrived_s: float | None = None
    released_s: float | None = None
    reason: str = ""
    missing: list[int] = field(default_factory=list)
    over: bool = False         # a replan replaced the mission: nothing more to wait for or command
    _ok_since: dict[int, float] = field(default_factory=dict)
    _sent_s: float = -math.inf

    def abandon(self, now: float, why: str, n_followers: int, stream: IO[str]) -> None:
        """A replan replaced the mission: its items (the orbit among them) are gone, so the
        companion neither waits nor commands from now on; a wait still running ends here."""
        if self.seq is None or self.over:
            return
        self.over = True
        if self.released_s is None:
            self.released_s = now
            self.arrived_s = now if self.arrived_s is None else self.arrived_s
            self.reason = f"abandoned: {why}"
            self.missing = [i + 1 for i in range(n_followers) if i not in self._ok_since]
            _say(f"form-up: {self.reason} at {now:.0f} sim-s", stream)

    def step(self, obs: "_Observer", offsets: np.ndarray, now: float, timeout_s: float,
             stream: IO[str]) -> None:
        lead = obs.lead
        if self.seq is None or self.over or self.released_s is not None and lead.tm.mission_current != self.seq:
            return
        if self.released_s is not None:               # told to go on, not yet: ask again
            if now - self._sent_s > 2.0:
                lead.set_mission_current(self.seq + 1)
                self._sent_s = now
            return
        if lead.tm.mission_current != self.seq:
            return
        if self.arrived_s is None:
            self.arrived_s = now
            _say(f"form-up: the orbit is the leader's current item at {now:.0f} sim-s; waiting for the followers", stream)
        here = obs.tracks[0].last()
        if here is None:
            return
        if not self.station_m:
            self.station_m = [float(x) for x in _station_m(self.radius_m, self.speed_mps, offsets)]
        az, pitch = heading_and_pitch(np.atleast_2d(here[1]))
        ideal = ideal_positions(here[0], float(az[0]), float(pitch[0]), offsets)
        at_height = self.centre is None or abs(float(here[0][2]) - float(self.centre[2])) <= FORM_UP_ALT_M
        in_slot = []
        for i, tr in enumerate(obs.tracks[1:]):
            f = tr.last()
            ok = at_height and f is not None and float(np.linalg.norm(f[0] - ideal[i])) <= self.station_m[i]
            if ok:
                self._ok_since.setdefault(i, now)
            else:
                self._ok_since.pop(i, None)
            in_slot.append(ok and now - self._ok_since[i] >= FORM_UP_HOLD_S)
        if self.ready_s is None:
            if all(in_slot):
                self.reason = "every follower in its slot"
            elif now - self.arrived_s >= timeout_s:
                self.missing = [i + 1 for i, ok in enumerate(in_slot) if not ok]
                self.reason = (f"timeout after {timeout_s:.0f} sim-s: going on without follower(s) "
                               f"{', '.join(map(str, self.missing))}")
            else:
                return
            self.ready_s = now
        if self.centre is not None and self.exit_point is not None:
            a = here[0][:2] - self.centre[:2]
            b = self.exit_point[:2] - self.centre[:2]
            ang = math.degrees(abs(math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))))
            if ang > FORM_UP_EXIT_DEG:
                return                                 # not yet at the tangent toward the path
        self.released_s = now
        _say(f"form-up: {self.reason}; leader goes on at {now:.0f} sim-s", stream)
        lead.set_mission_current(self.seq + 1)
        self._sent_s = now

    def report(self) -> dict | None:
        if self.seq is None:
            return None
        return {"mission_seq": self.seq, "arrived_s": self.arrived_s, "released_s": self.released_s,
                "waited_s": (self.released_s - self.arrived_s) if self.released_s is not None
                and self.arrived_s is not None else None,
                "ready_s": self.ready_s, "reason": self.reason, "missing_followers": self.missing,
                "station_m": self.station_m}


def _watch(obs: _Observer, kids: Children, sc: Scenario, offsets: np.ndarray, max_sim_s: float,
           log_path: Path, stream: IO[str], form_up_timeout_s: float = FORM_UP_TIMEOUT_S
           ) -> tuple[float, float]:
    """Observe until the leader reaches its last waypoint or ``max_sim_s`` passes; (t0, t1) sim s."""
    lead = obs.lead
    t_start = lead.clock()
    last_print = last_check = 0.0
    replans = obs.before_answer

    def before_answer() -> None:
        if replans is not None:
            replans()
        # lock-step: the form-up decides (and commands the leader) only at our own boundary,
        # where the clock waits for us, so its commands land at that instant on every run
        if obs.end_s is None and (not obs.lockstep or obs.standing()):
            obs.form_up.step(obs, offsets, lead.clock(), form_up_timeout_s, stream)

    obs.before_answer = before_answer
    while obs.end_s is None:
        obs.pump(0.05)
        now = lead.clock()
        if obs.end_s is None and lead.tm.mission_current > obs.last_seq:   # paced, behind: REACHED lost
            obs.end_s = now
        if obs.end_s is not None:
            break
        if now - t_start > max_sim_s:
            _say(f"demo: leader did not finish within {max_sim_s:.0f} sim-s", stream)
            return t_start, t_start + max_sim_s
        wall = time.monotonic()
        if wall - last_check > 0.5:
            last_check = wall
            for child in kids.children:
                if not child.alive():
                    raise MissionPlannerError(f"{child.name} exited with code {child.proc.returncode} "
                                              f"(see {log_path})")
        if wall - last_print > 1.0:
            last_print = wall
            _say(_progress_line(obs, offsets, sc.goal, now - t_start), stream)
    return t_start, obs.end_s


def _progress_line(obs: _Observer, offsets: np.ndarray, goal: np.ndarray, t: float) -> str:
    lead = obs.tracks[0].last()
    p = lead[0] if lead is not None else np.zeros(3)
    errs = []
    for i, tr in enumerate(obs.tracks[1:]):
        here = tr.last()
        if here is not None and lead is not None:
            az, pitch = heading_and_pitch(np.atleast_2d(lead[1]))
            ideal = ideal_positions(p, float(az[0]), float(pitch[0]), offsets[i:i + 1])[0]
            errs.append(f"{np.linalg.norm(here[0] - ideal):.0f}")
    return (f"t={t:6.1f} s  leader wp {max(obs.lead.tm.mission_current, 0)}/{obs.last_seq}  "
            f"to goal {np.linalg.norm(goal - p) / 1000:5.1f} km  alt {p[2]:5.0f} m"
            + (f"  follower slot errors (m): {', '.join(errs)}" if errs else ""))


def run_demo(cfg: DemoConfig, stream: IO[str] = sys.stderr, timeline: Timeline | None = None) -> dict:
    """Run the whole loop; returns the report (also written to ``cfg.out/report.json``).
    ``timeline``: where its stamps go (a new one by default; ``timing.timeline`` of the report)."""
    tl = Timeline() if timeline is None else timeline
    wall0 = time.monotonic()
    tl.mark("demo: run_demo", at=wall0)
    cpu0 = time.process_time()
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    children0 = ru.ru_utime + ru.ru_stime
    sc = load_scenario(cfg.scenario)
    offsets = formation_slots(sc.offsets, cfg.followers) if cfg.followers else np.zeros((0, 3))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    clock = f"speed-up {cfg.speedup:g}" if cfg.realtime else "lock-step"
    _say(f"demo: {sc.name}, {cfg.followers} follower(s), planner {cfg.planner}, {clock}", stream)
    n = 1 + cfg.followers
    tmp = Path(tempfile.mkdtemp(prefix="demo-"))
    aircraft = _aircraft_files(sc, cfg.followers, tmp)
    urls = [f"udpout://127.0.0.1:{cfg.base_port + 10 * i}" for i in range(n)]
    logs = [out / f"follower{i + 1}.csv" for i in range(cfg.followers)]
    key = read_signing_key(cfg.signing_key) if cfg.signing_key else None
    # a wait the paused simulator answers comes at once; see follow_cmd.LOCKSTEP_WAIT_SPEEDUP
    wait_speedup = cfg.speedup if cfg.realtime else 20.0
    # the plan first, in a process of its own (before any thread of ours: a fork copies only
    # the calling one); this one meanwhile starts the children
    wall_plan = time.monotonic()
    tl.mark("demo: plan started", at=wall_plan)
    planned = _plan_aside(cfg, sc, out, stream, tl) if cfg.fork else (lambda: _plan(cfg, sc, out, stream, tl))
    with Children(fork=cfg.fork) as kids, open(out / "processes.log", "w") as plog:
        # every child is started now, warm (forked once its module is imported here, see
        # procs): it runs once it has its arguments, some of which come from the plan
        warm = {"sitl-sim": kids.prestart("sitl-sim", "sitl_sim.cli", log=plog)}
        for i in range(cfg.followers):
            warm[f"follower{i + 1}"] = kids.prestart(f"follower{i + 1}", FOLLOW_MODULE, log=plog)
        tl.mark("demo: every child started (warm)")

        def launch(name: str, argv: list[str]):
            child = warm.pop(name)
            assert argv[1:3] == ["-m", child.module], argv
            child.go(argv[3:])
            return child

        def start_followers(fu) -> list:
            return [launch(f"follower{i + 1}", _follower_argv(cfg, sc, i, urls, offsets, logs[i], fu))
                    for i in range(cfg.followers)]

        if sc.popups:        # the leader's replans need the planner here: imported meanwhile
            from . import planning  # noqa: F401
        plan, mission, max_sim_s, fu = planned()
        wall_plan = time.monotonic() - wall_plan
        tl.mark("demo: plan in hand, mission.plan written")
        sim = launch("sitl-sim", _sim_argv(cfg, sc, plan, mission, aircraft, fu))
        sim.wait_for_line("ready", timeout_s=120.0)     # a loaded machine imports slowly
        tl.mark("sitl-sim: ready")
        # the followers once the simulator's ports are bound: a link's first heartbeat sent
        # before is lost, and the next comes 0.5 wall s later (link.wait_heartbeat), while the
        # clock (lock-step) stands at t = 0 until every registered participant is up: the order
        # decides nothing
        followers = start_followers(fu)
        _say(f"sitl-sim: {n} aircraft on UDP {cfg.base_port}..{cfg.base_port + 10 * (n - 1)}", stream)
        obs = _Observer(urls, key, wait_speedup, sc.world.frame, lockstep=not cfg.realtime)
        tl.mark("demo: observer connected to every aircraft", obs.lead.clock())
        leader = None
        try:
            # the leader's autopilot needs sim time (the followers answer the gate) to get its
            # GPS fix before an upload
            leader = _launch_leader(cfg, sc, mission, urls, obs, key, stream, fu, tl)
            wall_fly = time.monotonic()
            wall_launch = wall_fly - wall0 - wall_plan
            t0, t1 = _watch(obs, kids, sc, offsets, max_sim_s, out / "processes.log", stream,
                            cfg.form_up_timeout_s)
            wall_fly = time.monotonic() - wall_fly
            tl.mark("demo: flight over (the leader at its last waypoint)", t1)
            # per-process CPU before they stop (the children's total is read once all are reaped)
            cpu = {c.name: _cpu_s(c.proc.pid) for c in kids.children}
            # they leave their aircraft loitering (all at once), then the SITL stops
            # the observer keeps reading and answering the clock meanwhile: their loiter
            # command and settings restore wait for sim time, which it would otherwise hold
            kids.stop_many(followers, idle=lambda: obs.pump(0.02))
        finally:
            obs.close()
            if leader is not None:
                for c in (leader.gcs, leader.transfer_conn):
                    if c is not None:
                        c.close()
    tl.mark("demo: every child stopped")
    for tr in obs.tracks:        # what arrived after the end (the clock runs on a little) is not the flight
        tr.truncate(t1)
    wall = time.monotonic() - wall0
    cpu["demo"] = time.process_time() - cpu0
    if tl.planner_cpu_s is not None:        # the plan's own process (``_plan_aside``)
        cpu["planner"] = tl.planner_cpu_s
    # the whole demo process, its interpreter start and imports before run_demo included
    me = resource.getrusage(resource.RUSAGE_SELF)
    cpu["demo_process"] = me.ru_utime + me.ru_stime
    cpu["children_total"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime \
        + resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime - children0
    rejoined_s = _rejoined_s(obs.tracks[0], obs.form_up.released_s, None if fu is None else plan.waypoints[fu.rejoin])
    summary = summarise_tracks(sc, obs.tracks[0], obs.tracks[1:], offsets,
                               mission_start_s=leader.mission_start_s, formed_up_s=obs.form_up.released_s,
                               rejoined_s=rejoined_s)
    report = _report(cfg, sc, plan, obs.end_s is not None and not leader.holding, t1 - t0, summary)
    report.update(_popup_part(sc, leader, obs))
    report["form_up"] = None if fu is None else {
        "centre_m": [float(x) for x in fu.centre], "radius_m": fu.radius_m, "clockwise": fu.clockwise,
        "rejoin_waypoint": fu.rejoin, "detour_m": fu.detour_m,
        **(obs.form_up.report() or {})}
    report["wall_time_s"] = wall
    report["timing"] = {"wall_time_s": wall, "sim_per_wall": (t1 - t0) / wall if wall > 0 else None,
                        "flight_wall_s": wall_fly,
                        "flight_sim_per_wall": (t1 - t0) / wall_fly if wall_fly > 0 else None,
                        "plan_wall_s": wall_plan, "plan_time_s": plan.metrics.get("time_s"),
                        "plan_first_time_s": plan.metrics.get("first_time_s"),
                        "launch_wall_s": wall_launch,
                        # CPU seconds per process (Linux /proc; None elsewhere): where the time goes
                        "cpu_s": cpu,
                        "replans": report.pop("_replan_timing")}
    tl.mark("demo: report computed")
    tl.add_children(kids)
    _write_outputs(cfg, sc, plan, report, obs.tracks[0], obs.tracks[1:], logs, out, tl)
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    return report


def _popup_part(sc: Scenario, leader, obs: _Observer) -> dict:
    """The report's pop-up part: every replan (wall-clock figures inside) and per pop-up threat
    the distances once it was known."""
    from .popups import popup_report

    known = {r["threat"]: r["time_s"] for r in leader.replans}
    tracks = [(tr.arrays()[0], tr.arrays()[1]) for tr in obs.tracks]
    # wall-clock figures go under timing: the rest of a lock-step report repeats exactly
    wall = ("plan_ms", "plan_cpu_ms", "upload_ms")
    return {"replans": [{k: v for k, v in r.items() if k not in wall} for r in leader.replans],
            "holding": leader.holding,
            "popups": popup_report(sc, tracks, leader.mission_start_s, known),
            "_replan_timing": [{"time_s": r["time_s"], "threat": r["threat"], **{k: r[k] for k in wall}}
                               for r in leader.replans]}


def _report(cfg: DemoConfig, sc: Scenario, plan, completed: bool, sim_time: float, summary: dict) -> dict:
    """The report's deterministic part (wall-clock figures go under ``timing``)."""
    m = plan.metrics
    return {"scenario": sc.name, "planner": cfg.planner, "seed": cfg.seed,
            "followers_requested": cfg.followers, "flavour": cfg.flavour,
            "clock": "realtime" if cfg.realtime else "lockstep",
            "speedup_requested": cfg.speedup if cfg.realtime else None,
            "planner_budget": {"budget_s": cfg.budget_s} if cfg.realtime else {"iterations": cfg.iterations},
            "mission_completed": completed,
            "plan": {k: m.get(k) for k in ("length_smooth_m", "length_pruned_m", "length_raw_m",
                                            "min_clearance_m", "max_curvature", "n_waypoints")},
            "sim_time_s": sim_time, "first_shell_entry_s": summary["first_shell_entry_s"],
            "first_slot_shell_entry_s": summary.get("first_slot_shell_entry_s"),
            "rejoined_s": summary.get("rejoined_s"),
            "threat_law": cfg.threat_law,
            "formation_speed_mps": sc.formation_speed(cfg.followers).speed_mps,
            "planning_buffer_m": sc.planning_buffer,
            "leader": summary["leader"], "followers": summary["followers"],
            "threat_entries": summary["threat_entries"]}


def _write_outputs(cfg: DemoConfig, sc: Scenario, plan, report: dict, leader: Track,
                   followers: list[Track], logs: list[Path], out: Path, tl: Timeline | None = None) -> None:
    """tracks.kml, the figures (unless ``cfg.draw`` is off), then report.json (with the
    timeline up to that point, when ``tl`` is given)."""
    from .kml import write_kml

    lines = [("planned path", plan.smooth), ("leader", leader.arrays()[1])]
    lines += [(f"follower {i + 1}", f.arrays()[1]) for i, f in enumerate(followers)]
    write_kml(out / "tracks.kml", sc.world, lines, name=f"{sc.name} demo")
    if cfg.draw:
        from .plot import ForceSeries, Line, draw_forces, draw_world, save_figure

        styles = [Line(plan.smooth, "planned path", color="k", width=1.0, style="--")]
        styles.append(Line(leader.arrays()[1], "leader (flown)", color="tab:blue", width=2.0))
        colors = ["tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
        for i, f in enumerate(followers):
            styles.append(Line(f.arrays()[1], f"follower {i + 1} (flown)", color=colors[i % len(colors)]))
        fig = draw_world(sc.world, styles, points={"start": sc.start, "goal": sc.goal},
                         title=f"{sc.name}: flown tracks ({cfg.planner}, {len(followers)} follower(s))")
        save_figure(fig, out / "tracks.png")
        series = []
        for i, path in enumerate(logs):
            cols = _read_log(path)
            if cols is None:
                continue
            comp = {name: np.column_stack([cols[f"{key}_x"], cols[f"{key}_y"], cols[f"{key}_z"]])
                    for name, key in (("formation", "f_form"), ("leader", "f_lead"),
                                      ("neighbours", "f_nb"), ("threat", "f_threat"))}
            series.append(ForceSeries(f"follower {i + 1}", cols["t_s"], comp, cols["nearest_threat_m"],
                                      cols["slot_error_m"]))
        if series:
            save_figure(draw_forces(series, title=f"{sc.name}: APF forces"), out / "forces.png")
    if tl is not None:
        tl.mark("demo: tracks.kml" + (" and figures" if cfg.draw else "") + " written")
        report["timing"]["timeline"] = tl.rows()
    write_text_atomic(out / "report.json", json.dumps(report, indent=2) + "\n")


def summary_table(report: dict) -> str:
    """A short text table of the report."""
    rows = [f"scenario {report['scenario']}  planner {report['planner']}  completed "
            f"{report['mission_completed']}  threat entries {report['threat_entries']}",
            f"sim {report['sim_time_s']:.0f} s in {report['wall_time_s']:.1f} s wall "
            f"({report['timing']['sim_per_wall']:.0f}x, {report['clock']})  leader flew {report['leader']['path_length_m']:.0f} m, "
            f"min threat distance {report['leader']['min_threat_distance_m']:.0f} m"
            + (f" (planning buffer {report['planning_buffer_m']:g} m)" if report.get("planning_buffer_m") is not None else "")]
    fu = report.get("form_up")
    if fu is not None:
        rows.append(f"form-up: orbit r={fu['radius_m']:.0f} m, arrived {fu.get('arrived_s') or 0:.0f} s, "
                    f"released {fu.get('released_s') or 0:.0f} s ({fu.get('reason')}), back on the path "
                    + (f"{report['rejoined_s']:.0f} s" if report.get("rejoined_s") is not None else "-"))
    if report["followers"]:
        shell = report.get("first_shell_entry_s")
        slot = report.get("first_slot_shell_entry_s")
        rows.append("leader's first shell entry " + (f"{shell:.0f} s" if shell is not None else "none")
                    + ", a slot's after the release " + (f"{slot:.0f} s" if slot is not None else "none")
                    + "; rms, max, off-slot time from then (with none: from the end of the form-up)")
        rows.append(f"{'follower':>8} {'min threat m':>13} {'rms m':>8} {'max m':>8} {'settled rms':>12} "
                    f"{'min sep m':>10} {'joined s':>9} {'off slot s':>10} {'before':>7}")
        for i, f in enumerate(report["followers"]):
            def fmt(x, w):
                return f"{x:{w}.0f}" if isinstance(x, (int, float)) and x is not None else f"{'-':>{w}}"
            rows.append(f"{i + 1:>8} {fmt(f['min_threat_distance_m'], 13)} {fmt(f['formation_rms_m'], 8)} "
                        f"{fmt(f['formation_max_m'], 8)} {fmt(f['formation_rms_settled_m'], 12)} "
                        f"{fmt(f['min_separation_m'], 10)} {fmt(f['join_time_s'], 9)} "
                        f"{fmt(f.get('time_off_slot_s'), 10)} "
                        f"{'yes' if f.get('joined_before_shell') and f.get('joined_before_slot_shell') else 'no':>7}")
        rows += [f"follower {i + 1}: settled rms {f['formation_settled_note']}"
                 for i, f in enumerate(report["followers"]) if f.get("formation_settled_note")]
    return "\n".join(rows)
