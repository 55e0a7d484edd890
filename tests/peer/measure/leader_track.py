"""The leader's planned mission, form-up included, flown on the real ArduPlane and PX4.

    PEERS_DIR=... python tests/peer/measure/leader_track.py [--layouts dense:1,corridor:3]
        [--autopilots arduplane,px4] [--planner hybrid] [--hold 20] [--speedup-arduplane 10]
        [--speedup-px4 8] [--json OUT.json]

For every generated layout (``mission_planner.layouts``, scaled to each real aircraft by
``formup.sized_layout``) the demo's planning step plans the path and its form-up orbit and
exports the mission; a fresh simulator boots at the mission's home (the ground point below the
start, the runway along the takeoff's heading), our uploader uploads and verifies it, and the
leader flies it in AUTO / MISSION: in the orbit (NAV_LOITER_UNLIM) for ``--hold`` sim-s, released
as the demo releases it (MISSION_SET_CURRENT to the next item at the orbit's exit point), on to
the goal's loiter. Prints one table row per flight (``formup.HEADER``); exit 1 when any row fails.
Layouts where the demo finds no form-up orbit are listed and skipped.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import formup  # noqa: E402
import peers  # noqa: E402


def boot(kind: str, planned: formup.Planned, speedup: float) -> tuple[peers.PeerSITL, object]:
    """A fresh simulator at the mission's home, and a pymavlink link after its first HEARTBEAT."""
    from mission_planner.mission import MAV_CMD_NAV_TAKEOFF
    h = planned.mission.home
    tk = next(it for it in planned.mission.items if it.command == MAV_CMD_NAV_TAKEOFF)
    if kind == "arduplane":
        sitl = peers.start_arduplane(speedup=speedup, home=(h.lat, h.lon, h.alt, float(tk.param4)))
    else:
        # PX4 takes off along the NAV_TAKEOFF's yaw; SIH starts facing north
        sitl = peers.start_px4(speedup=speedup, home=(h.lat, h.lon, h.alt))
    conn = peers.connect(sitl)
    return sitl, conn


def ours(kind: str, planned: formup.Planned, speedup: float, **kw) -> formup.Flight:
    """The same mission on our SITL (``sitl_sim``), the flavour of ``kind``, the scenario's
    aircraft, booting like the real one, paced at ``speedup`` on an ephemeral UDP port."""
    from pymavlink import mavutil
    from mission_planner.mission import MAV_CMD_NAV_TAKEOFF
    from sitl_sim import Simulator, VehicleConfig
    from sitl_sim.model import AircraftParams
    h = planned.mission.home
    tk = next(it for it in planned.mission.items if it.command == MAV_CMD_NAV_TAKEOFF)
    flavour = "ardupilot" if kind == "arduplane" else "px4"
    # launched the way the real one is: ArduPlane along the runway we give it, the SIH airplane
    # facing north whatever the mission (its spawn heading)
    heading = float(tk.param4) if kind == "arduplane" else 0.0
    cfg = VehicleConfig(flavour=flavour, home=(h.lat, h.lon, h.alt, heading),
                        aircraft=AircraftParams.from_mapping(planned.scenario.aircraft.as_dict()))
    sim = Simulator([cfg], speedup=speedup, base_port=0)
    sim.start()
    url = f"udpout:127.0.0.1:{sim.vehicles[0].port}"
    conn = mavutil.mavlink_connection(url, source_system=245)
    try:
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)
        peers.wait_heartbeat(conn, 1, 30.0)
        return formup.fly_formup(kind, 1, conn, url, planned, speedup=speedup, flavour=flavour, **kw)
    finally:
        conn.close()
        sim.close()


def main(argv: list[str] | None = None) -> int:
    from mission_planner.layouts import parse_layouts
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--layouts", default="dense:1,corridor:3")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--autopilots", default="arduplane,px4")
    ap.add_argument("--planner", default="hybrid")
    ap.add_argument("--hold", type=float, default=20.0, help="sim-s in the orbit before the release")
    ap.add_argument("--speedup-arduplane", type=float, default=10.0)
    ap.add_argument("--speedup-px4", type=float, default=8.0)
    ap.add_argument("--ours", action="store_true",
                    help="also fly every mission on our SITL's matching flavour (side by side)")
    ap.add_argument("--speedup-ours", type=float, default=20.0)
    ap.add_argument("--no-real", action="store_true", help="only our SITL (with --ours)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    kinds = [k.strip() for k in a.autopilots.split(",") if k.strip()]
    try:
        spec = parse_layouts(a.layouts)
    except ValueError as e:
        print(f"leader_track: --layouts: {e}", file=sys.stderr)
        return 2
    bad = [k for k in kinds if k not in peers.AIRCRAFT]
    if bad or not kinds:
        print(f"leader_track: --autopilots: unknown {', '.join(bad) or '(none given)'} "
              f"(known: {', '.join(peers.AIRCRAFT)})", file=sys.stderr)
        return 2
    for k in kinds:
        if peers.find(k) is None:
            print(peers.missing_reason(k), file=sys.stderr)
            return 2
    work = Path(tempfile.mkdtemp(prefix="leader-track-"))
    rows, skipped, records = [], [], []
    for fam, n in spec:
        for seed in range(a.first_seed, a.first_seed + n):
            for kind in kinds:
                sp = formup.sized_layout(fam, seed, kind, work)
                try:
                    planned = formup.plan_formup(sp, work / sp.stem, kind=kind, planner=a.planner)
                except Exception as e:             # a layout the planner cannot solve: listed
                    skipped.append(f"{sp.stem}: {e}")
                    continue
                if planned.form_up is None:
                    skipped.append(f"{sp.stem}: no form-up ({planned.log.strip().splitlines()[-1]})")
                    continue
                say = (lambda s: print(s, flush=True))
                for real in ([] if a.no_real else [True]) + ([False] if a.ours else []):
                    speed = (a.speedup_arduplane if kind == "arduplane" else a.speedup_px4) if real else a.speedup_ours
                    wall0 = time.monotonic()
                    sitl = None
                    try:
                        if real:
                            sitl, conn = boot(kind, planned, speed)
                            try:
                                fl = formup.fly_formup(kind, sitl.sysid, conn, formup.upload_link(sitl), planned,
                                                       speedup=speed, hold_s=a.hold, progress=say)
                            finally:
                                conn.close()
                        else:
                            fl = ours(kind, planned, speed, hold_s=a.hold, progress=say)
                    except Exception as e:
                        print(f"{kind} {sp.stem}: {type(e).__name__}: {e}\n{sitl.log_tail(15) if sitl else ''}", flush=True)
                        fl = formup.Flight(kind if real else f"ours/{kind}", planned.scenario.name,
                                           float(planned.scenario.planning_buffer),
                                           note=f" {type(e).__name__}: {str(e).splitlines()[0][:120]}")
                    finally:
                        if sitl is not None:
                            sitl.stop()
                    fl.planned_clearance_m = formup.planned_clearance(planned)
                    fl.note += f" {time.monotonic() - wall0:.0f} s wall;"
                    print(formup.row(fl), flush=True)
                    if not fl.ok():
                        print("  STATUSTEXT: " + " | ".join(fl.statustext), flush=True)
                    rows.append(fl)
                    records.append({k: v for k, v in vars(fl).items() if k not in ("track", "statustext")}
                                   | {"ok": fl.ok(), "track_t_enu": fl.track.round(1).tolist()})
    print()
    print(formup.HEADER)
    for fl in rows:
        print(formup.row(fl))
    for s in skipped:
        print(f"skipped: {s}")
    if a.json:
        a.json.write_text(json.dumps(records, default=lambda o: None if isinstance(o, float) and math.isinf(o) else str(o)))
    return 0 if rows and all(f.ok() for f in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
