"""The whole loop in one command: SITL, plan, upload, leader in AUTO, followers, report.

Everything runs as it would for real, as separate processes talking MAVLink over UDP:

* ``sitl-sim`` flies 1 + N aircraft (leader = system 1, follower i = system i + 2);
* this process plans the leader's path, writes ``mission.plan``, uploads it with the mission
  protocol and verifies it by download, arms the leader and starts the mission, and watches
  every aircraft as a ground station would (its tracks are the truth the report is made of);
* one ``mission-planner follow`` process per follower runs the APF and steers its aircraft.

It stops when the leader reaches the last waypoint of its mission (or a sim-time bound), stops
every child (no orphans: see ``procs``) and writes the report, the figures and the KML.
"""
from __future__ import annotations

import csv
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from .apf import heading_and_pitch, ideal_positions
from .atomic import write_text_atomic
from .errors import InputError, MissionPlannerError
from .formation import formation_slots
from .frames import enu_azimuth_to_ned_yaw
from .mavlink.link import connect_pymavlink, wait_heartbeat
from .mavlink.signing import read_signing_key
from .mavlink.vehicle import Vehicle, mavlink
from .procs import Children
from .scenario import DEFAULT_SCENARIO, Scenario, load_scenario

__all__ = ["DemoConfig", "run_demo", "summarise_tracks"]

FOLLOWER_TAKEOFF_M = 100.0
DELTA_R_M = 500.0          # the APF's threat influence range (paper, Table 2)
JOIN_HOLD_S = 10.0
SETTLE_S = 45.0            # after a shell pass, 3.6 time constants of the APF's slot correction
SPAWN_SPACING_M = 150.0


@dataclass
class DemoConfig:
    """Options of ``mission-planner demo`` (times in sim seconds unless named wall)."""

    scenario: str | Path = DEFAULT_SCENARIO   # bundled name or TOML file (scenario.resolve_scenario)
    followers: int = 1
    speedup: float = 20.0
    planner: str = "hybrid"
    seed: int = 1
    budget_s: float = 1.0
    out: Path = Path("demo-out")
    flavour: str = "px4"                 # autopilot flavour of every aircraft = follower profile
    base_port: int = 14660
    formation_aware: bool = True
    rate_hz: float = 10.0
    signing_key: Path | None = None
    max_sim_s: float | None = None       # default: 3x the planned flight time
    draw: bool = True

    def __post_init__(self) -> None:
        if self.followers < 0:
            raise InputError(f"must be >= 0, got {self.followers}", field="--followers")
        if not self.speedup > 0:
            raise InputError(f"must be > 0, got {self.speedup}", field="--speedup")
        if self.flavour not in ("px4", "ardupilot"):
            raise InputError(f"unknown flavour {self.flavour!r}", field="--flavour")
        if not 1024 <= self.base_port <= 65535 - 10 * (self.followers + 1):
            raise InputError(f"ports {self.base_port}.. must lie in 1024..65535", field="--base-port")


@dataclass
class Track:
    """Observed positions of one aircraft (its own sim clock, ENU metres)."""

    t: list[float] = field(default_factory=list)
    p: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)

    def add(self, t: float, p: np.ndarray, v: np.ndarray) -> None:
        if not self.t or t > self.t[-1]:
            self.t.append(t)
            self.p.append(p)
            self.v.append(v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.t), np.array(self.p).reshape(-1, 3), np.array(self.v).reshape(-1, 3))


def _say(text: str, stream: IO[str] = sys.stderr) -> None:
    print(text, file=stream, flush=True)


def _aircraft_toml(sc: Scenario, path: Path) -> None:
    body = "[aircraft]\n" + "".join(f"{k} = {float(v)!r}\n" for k, v in sc.aircraft.as_dict().items())
    path.write_text(body)


def _last_waypoint_seq(items) -> int:
    seqs = [it.seq for it in items if it.command == mavlink.MAV_CMD_NAV_WAYPOINT]
    return max(seqs)


def summarise_tracks(sc: Scenario, leader: Track, followers: list[Track], offsets: np.ndarray,
                     dt: float = 0.5) -> dict:
    """Report metrics from observed tracks on a common time grid.

    Formation error is measured against the APF's own ideal slot (leader position and
    flight-path attitude); "after the join" starts when a follower first comes within 100 m of
    its slot while the leader is at or above its first waypoint's altitude band.
    """
    bare = sc.world.inflated(0.0)
    lt, lp, lv = leader.arrays()
    out: dict = {"leader": {}, "followers": []}
    all_tracks = [leader] + followers
    entries = 0
    for tr in all_tracks:
        _, p, _ = tr.arrays()
        if len(p):
            inside = bare.clearance(p) < 0.0
            entries += int(inside[0]) + int(np.count_nonzero(inside[1:] & ~inside[:-1]))
    seg = np.linalg.norm(np.diff(lp, axis=0), axis=1) if len(lp) > 1 else np.zeros(0)
    airborne = lp[:, 2] > 50.0 if len(lp) else np.zeros(0, bool)
    out["leader"] = {
        "path_length_m": float(seg[airborne[1:]].sum()) if len(seg) else 0.0,
        "min_threat_distance_m": float(bare.clearance(lp[airborne]).min()) if airborne.any() else None,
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
    for i, (tr, fp) in enumerate(zip(followers, fpos)):
        ideal = np.array([ideal_positions(lpos[k], float(az[k]), float(pitch[k]), offsets[i:i + 1])[0]
                          for k in range(len(grid))])
        err = np.linalg.norm(fp - ideal, axis=1)
        # joined: within 100 m of the slot for JOIN_HOLD_S in a row (a crossing is not a join)
        near = (err < 100.0) & (lpos[:, 2] > FOLLOWER_TAKEOFF_M)
        k = int(round(JOIN_HOLD_S / dt))
        run = np.convolve(near.astype(int), np.ones(k, int), "valid") == k if len(near) >= k else np.zeros(0, bool)
        join = np.nonzero(run)[0]
        others = [lpos] + [q for j, q in enumerate(fpos) if j != i]
        sep = np.min([np.linalg.norm(fp - q, axis=1) for q in others], axis=0)
        _, p_obs, _ = tr.arrays()
        air = p_obs[:, 2] > 50.0
        # settled: not within the APF's influence shell (Delta R) in the last SETTLE_S seconds,
        # the same definition as the follower's end-to-end test
        shell = bare.clearance(fp) <= DELTA_R_M
        last_shell = np.maximum.accumulate(np.where(shell, grid, -np.inf))
        settled = (grid - last_shell) > SETTLE_S
        after = np.zeros(len(grid), bool)
        if len(join):
            after[join[0]:] = True
        rec = {
            "sysid": i + 2,
            "formation_rms_settled_m": (float(np.sqrt(np.mean(err[after & settled] ** 2)))
                                        if np.any(after & settled) else None),
            "formation_max_settled_m": float(err[after & settled].max()) if np.any(after & settled) else None,
            "settled_fraction": float(np.mean(settled[after])) if np.any(after) else None,
            "offset_m": offsets[i].tolist(),
            "min_threat_distance_m": float(bare.clearance(p_obs[air]).min()) if air.any() else None,
            "joined": bool(len(join)),
            "join_time_s": float(grid[join[0]]) if len(join) else None,
            "formation_rms_m": float(np.sqrt(np.mean(err[join[0]:] ** 2))) if len(join) else None,
            "formation_max_m": float(err[join[0]:].max()) if len(join) else None,
            "min_separation_m": float(sep[join[0]:].min()) if len(join) else float(sep.min()),
            "min_separation_overall_m": float(sep.min()),
        }
        out["followers"].append(rec)
    out["threat_entries"] = entries
    return out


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


def run_demo(cfg: DemoConfig, stream: IO[str] = sys.stderr) -> dict:
    """Run the whole loop; returns the report (also written to ``cfg.out/report.json``)."""
    from .mission import mission_for_scenario
    from .world import nearest_threat_is_left
    from .mission_files import write_plan
    from .mavlink.session import upload_file
    from .planning import plan_path

    wall0 = time.monotonic()
    sc = load_scenario(cfg.scenario)
    offsets = formation_slots(sc.offsets, cfg.followers) if cfg.followers else np.zeros((0, 3))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    _say(f"demo: {sc.name}, {cfg.followers} follower(s), planner {cfg.planner}, speed-up {cfg.speedup:g}", stream)

    plan = plan_path(sc, cfg.planner, seed=cfg.seed, budget_s=cfg.budget_s,
                     formation_aware=cfg.formation_aware)
    m = plan.metrics
    _say(f"plan: {m['length_smooth_m']:.0f} m smoothed, {m['n_waypoints']} waypoints, "
         f"min clearance {m['min_clearance_m']:.0f} m, {m['time_s'] * 1000:.0f} ms", stream)
    mission = mission_for_scenario(plan.waypoints, sc, end="loiter", launch_below_start=True)
    write_plan(mission, out / "mission.plan", firmware=cfg.flavour)
    expected_flight_s = (m["length_smooth_m"] + np.linalg.norm(sc.start[:2])) / sc.aircraft.cruise_mps \
        + sc.start[2] / sc.aircraft.max_climb_mps
    max_sim_s = cfg.max_sim_s or 3.0 * expected_flight_s

    n = 1 + cfg.followers
    home = mission.home
    first_leg = plan.waypoints[min(1, len(plan.waypoints) - 1)] - plan.waypoints[0]
    runway_deg = math.degrees(float(enu_azimuth_to_ned_yaw(math.atan2(first_leg[1], first_leg[0])))) % 360.0
    tmp = Path(tempfile.mkdtemp(prefix="demo-"))
    aircraft_file = tmp / "aircraft.toml"
    _aircraft_toml(sc, aircraft_file)
    urls = [f"udpout://127.0.0.1:{cfg.base_port + 10 * i}" for i in range(n)]
    sim_argv = [sys.executable, "-m", "sitl_sim.cli", "--vehicles", str(n), "--speedup", f"{cfg.speedup:g}",
                "--base-port", str(cfg.base_port), "--flavour", cfg.flavour,
                f"--home={home.lat:.9f},{home.lon:.9f},{home.alt:.3f},{runway_deg:.1f}",
                "--aircraft", str(aircraft_file),
                # followers line up beside the leader on the side away from the nearest threat
                f"--spacing-m={SPAWN_SPACING_M if nearest_threat_is_left(sc.world, plan.waypoints[0], plan.waypoints[min(1, len(plan.waypoints) - 1)]) else -SPAWN_SPACING_M:g}"]
    if cfg.signing_key:
        sim_argv += ["--signing-key", str(cfg.signing_key)]
    report: dict = {"scenario": sc.name, "planner": cfg.planner, "seed": cfg.seed,
                    "followers_requested": cfg.followers, "flavour": cfg.flavour,
                    "speedup_requested": cfg.speedup, "mission_completed": False,
                    "plan": {k: m.get(k) for k in ("length_smooth_m", "length_pruned_m", "length_raw_m",
                                                    "min_clearance_m", "max_curvature", "n_waypoints",
                                                    "first_time_s", "time_s")}}
    leader_track, follower_tracks = Track(), [Track() for _ in range(cfg.followers)]
    logs = [out / f"follower{i + 1}.csv" for i in range(cfg.followers)]
    observers: list[Vehicle] = []
    key = read_signing_key(cfg.signing_key) if cfg.signing_key else None
    with Children() as kids, open(out / "processes.log", "w") as plog:
        sim = kids.start("sitl-sim", sim_argv, log=plog)
        sim.wait_for_line("ready", timeout_s=30.0)
        _say(f"sitl-sim: {n} aircraft on UDP {cfg.base_port}..{cfg.base_port + 10 * (n - 1)}", stream)
        for i, url in enumerate(urls):
            conn = connect_pymavlink(url, signing_key=key)
            hb = wait_heartbeat(conn, i + 1, timeout=10.0)
            v = Vehicle(conn, i + 1, speedup=cfg.speedup)
            v.handle(hb)
            observers.append(v)
        for v in observers:
            v.wait_position()
        lead = observers[0]
        for v in observers[1:]:
            v.clock = lead.clock

        _, items, flavour = upload_file(out / "mission.plan", urls[0], sysid=1, flavour=cfg.flavour,
                                        progress=lambda s: None, signing_key=key)
        last_seq = _last_waypoint_seq(items)
        _say(f"mission: {len(items)} items uploaded and verified ({flavour} layout)", stream)
        lead.arm()
        lead.start_mission()
        _say("leader: armed, AUTO", stream)
        for i in range(cfg.followers):
            argv = [sys.executable, "-m", "mission_planner.cli", "follow", "--leader", urls[0],
                    "--follower", urls[i + 1], "--leader-sysid", "1", "--follower-sysid", str(i + 2),
                    "--scenario", str(cfg.scenario), "--offset=" + ",".join(f"{x:g}" for x in offsets[i]),
                    "--profile", cfg.flavour, "--rate", f"{cfg.rate_hz:g}", "--speedup", f"{cfg.speedup:g}",
                    "--launch", "--takeoff-alt", f"{FOLLOWER_TAKEOFF_M:g}", "--log", str(logs[i]),
                    # join once the leader has climbed out of its start circle: no slot can be
                    # held beside a fixed wing circling at its loiter radius
                    "--join-alt", f"{max(FOLLOWER_TAKEOFF_M, sc.start[2] - 50.0):g}"]
            for j, u in enumerate(urls[1:]):
                if j != i:
                    argv += ["--peer", f"{u}#{j + 2}"]
            if cfg.signing_key:
                argv += ["--signing-key", str(cfg.signing_key)]
            kids.start(f"follower{i + 1}", argv, log=plog)

        t_start = lead.clock()
        frame = sc.world.frame          # built once: the observer loop runs at every datagram
        last_print = 0.0
        goal = sc.goal
        while True:
            for v in observers:
                v.pump()
            lead.pump(0.01)
            now = lead.clock()
            if lead.tm.lla is not None:
                leader_track.add(now, lead.position_enu(frame), lead.velocity_enu())
            for v, tr in zip(observers[1:], follower_tracks):
                if v.tm.lla is not None:
                    tr.add(v.tm.time_boot_ms / 1000.0, v.position_enu(frame), v.velocity_enu())
            if last_seq in lead.tm.reached:
                report["mission_completed"] = True
                break
            if now - t_start > max_sim_s:
                _say(f"demo: leader did not finish within {max_sim_s:.0f} sim-s", stream)
                break
            for child in kids.children:
                if not child.alive():
                    raise MissionPlannerError(f"{child.name} exited with code {child.proc.returncode} "
                                              f"(see {out / 'processes.log'})")
            if time.monotonic() - last_print > 1.0:
                last_print = time.monotonic()
                p = leader_track.p[-1] if leader_track.p else np.zeros(3)
                errs = []
                for i, tr in enumerate(follower_tracks):
                    if tr.p and len(leader_track.v):
                        az, pitch = heading_and_pitch(np.atleast_2d(leader_track.v[-1]))
                        ideal = ideal_positions(p, float(az[0]), float(pitch[0]), offsets[i:i + 1])[0]
                        errs.append(f"{np.linalg.norm(tr.p[-1] - ideal):.0f}")
                _say(f"t={now - t_start:6.1f} s  leader wp {max(lead.tm.mission_current, 0)}/{last_seq}  "
                     f"to goal {np.linalg.norm(goal - p) / 1000:5.1f} km  alt {p[2]:5.0f} m"
                     + (f"  follower slot errors (m): {', '.join(errs)}" if errs else ""), stream)
        sim_time = lead.clock() - t_start
        for child in kids.children[1:]:
            kids.stop(child)
        for v in observers:
            v.conn.close()
    wall = time.monotonic() - wall0
    summary = summarise_tracks(sc, leader_track, follower_tracks, offsets)
    report.update({
        "sim_time_s": sim_time, "wall_time_s": wall, "sim_per_wall": sim_time / wall if wall > 0 else None,
        "leader": summary["leader"], "followers": summary["followers"],
        "threat_entries": summary["threat_entries"],
    })
    _write_outputs(cfg, sc, plan, report, leader_track, follower_tracks, logs, out)
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    return report


def _write_outputs(cfg: DemoConfig, sc: Scenario, plan, report: dict, leader: Track,
                   followers: list[Track], logs: list[Path], out: Path) -> None:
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
    write_text_atomic(out / "report.json", json.dumps(report, indent=2) + "\n")


def summary_table(report: dict) -> str:
    """A short text table of the report."""
    rows = [f"scenario {report['scenario']}  planner {report['planner']}  completed "
            f"{report['mission_completed']}  threat entries {report['threat_entries']}",
            f"sim {report['sim_time_s']:.0f} s in {report['wall_time_s']:.1f} s wall "
            f"({report['sim_per_wall']:.0f}x)  leader flew {report['leader']['path_length_m']:.0f} m, "
            f"min threat distance {report['leader']['min_threat_distance_m']:.0f} m"]
    if report["followers"]:
        rows.append(f"{'follower':>8} {'min threat m':>13} {'rms m':>8} {'max m':>8} {'settled rms':>12} "
                    f"{'min sep m':>10} {'joined s':>9}")
        for i, f in enumerate(report["followers"]):
            def fmt(x, w):
                return f"{x:{w}.0f}" if isinstance(x, (int, float)) and x is not None else f"{'-':>{w}}"
            rows.append(f"{i + 1:>8} {fmt(f['min_threat_distance_m'], 13)} {fmt(f['formation_rms_m'], 8)} "
                        f"{fmt(f['formation_max_m'], 8)} {fmt(f['formation_rms_settled_m'], 12)} "
                        f"{fmt(f['min_separation_m'], 10)} {fmt(f['join_time_s'], 9)}")
    return "\n".join(rows)
