"""`mission-planner follow`: the follower's companion process (APF loop over MAVLink)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..apf import THREAT_LAWS, ApfParams
from ..autopilots import NAMES as AUTOPILOT_NAMES
from ..errors import InputError

__all__ = ["register", "parse_vector", "parse_peer"]

# In lock-step every answer the simulator can give while it waits for us comes at once, and a
# sim-s wait that does not end at once never will (sim time stands still): waits end after
# sim_s / this many wall seconds, well inside the simulator's drop timeout (10 s by default).
LOCKSTEP_WAIT_SPEEDUP = 20.0


#: what ``_run`` imports when it runs: a warm child forked by the demo has them imported once
#: for every follower (``procs.Children.prestart``)
WARM_MODULES = ("mission_planner.follower", "mission_planner.mavlink.link", "mission_planner.mavlink.signing",
                "mission_planner.scenario", "mission_planner.mission_files")


def parse_vector(text: str, field: str, n: int = 3) -> np.ndarray:
    """'150,-150,-150' -> array; InputError naming the option otherwise."""
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise InputError(f"expected {n} comma-separated numbers, got {text!r}", field=field) from None
    if len(v) != n or not np.all(np.isfinite(v)):
        raise InputError(f"expected {n} comma-separated finite numbers, got {text!r}", field=field)
    return v


def parse_peer(text: str) -> tuple[str, int | None]:
    """'udpout://127.0.0.1:14580' or 'udpout://127.0.0.1:14580#3' (#sysid)."""
    url, _, sysid = text.partition("#")
    if sysid and not sysid.isdigit():
        raise InputError(f"expected URL[#SYSID], got {text!r}", field="--peer")
    return url, int(sysid) if sysid else None


def _run(args: argparse.Namespace) -> int:
    from ..follower import FollowerConfig, run_follower
    from ..mavlink.link import parse_url
    from ..mavlink.signing import read_signing_key
    from ..scenario import AircraftLimits, load_scenario

    world, limits, offset = None, AircraftLimits(), None
    if args.scenario:
        sc = load_scenario(args.scenario)
        world, limits = sc.world, sc.aircraft_of(args.index)
        if len(sc.offsets) and args.offset is None:
            if not 0 <= args.index < len(sc.offsets):
                raise InputError(f"scenario has {len(sc.offsets)} offset(s), got index {args.index}",
                                 file=args.scenario, field="--index")
            offset = sc.offsets[args.index]
    if args.offset is not None:
        offset = parse_vector(args.offset, "--offset")
    if offset is None:
        offset = np.array([150.0, -150.0, -150.0])    # the paper's slot
    if args.speedup is None:
        args.speedup = LOCKSTEP_WAIT_SPEEDUP if args.lockstep else 1.0
    if args.speedup <= 0:
        raise InputError(f"must be > 0, got {args.speedup}", field="--speedup")
    key = read_signing_key(args.signing_key) if args.signing_key else None
    if args.leader_mission and Path(args.leader_mission).exists():
        # a bad file fails now, before any link (the demo writes it while the follower starts:
        # a missing one is read once the vehicles answer, and must be there then)
        from ..mission_files import read_mission
        read_mission(args.leader_mission)
    for what, url in [("--leader", args.leader), ("--follower", args.follower),
                      *[("--peer", p) for p in args.peer]]:
        try:
            parse_url(parse_peer(url)[0] if what == "--peer" else url)
        except InputError as e:      # before any connection: a typo is not a 30 s link timeout
            raise InputError(e.message, field=what) from None
    cfg = FollowerConfig(
        leader_url=args.leader, follower_url=args.follower, offset=offset,
        leader_sysid=args.leader_sysid, follower_sysid=args.follower_sysid,
        peers=[parse_peer(p) for p in args.peer], rate_hz=args.rate, profile=args.profile,
        leader_timeout_s=args.leader_timeout, speedup=args.speedup, world=world, limits=limits,
        launch=args.launch, takeoff_alt_m=args.takeoff_alt, join_min_leader_alt_m=args.join_alt,
        hold_alt_m=args.hold_alt,
        log_path=Path(args.log) if args.log else None, duration_s=args.duration,
        connect_timeout_s=args.connect_timeout, signing_key=key, lockstep=args.lockstep,
        apf=ApfParams(threat_law=args.threat_law),
        leader_mission=Path(args.leader_mission) if args.leader_mission else None)
    return run_follower(cfg)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("follow", help="run one follower's APF loop against its autopilot",
                       description="Companion process: reads the leader's and the follower's "
                       "telemetry, computes the APF each tick and streams setpoints.")
    p.add_argument("--leader", required=True, metavar="URL", help="leader's MAVLink URL")
    p.add_argument("--follower", required=True, metavar="URL", help="follower's MAVLink URL")
    p.add_argument("--leader-sysid", type=int, default=None)
    p.add_argument("--follower-sysid", type=int, default=None)
    p.add_argument("--offset", metavar="X,Y,Z", help="slot in the leader's body frame: right, forward, up (m)")
    p.add_argument("--index", type=int, default=0,
                   help="which of the scenario's followers: its offset (unless --offset) and its "
                        "aircraft limits; past the listed ones, the scenario's [aircraft] (default 0)")
    p.add_argument("--scenario", metavar="SCENARIO",
                   help="bundled scenario name or TOML file: threats, aircraft limits and offsets")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="ticks per sim second (10)")
    p.add_argument("--profile", choices=("auto", *AUTOPILOT_NAMES), default="auto",
                   help="the follower's autopilot family (auto: from its HEARTBEAT)")
    p.add_argument("--peer", action="append", default=[], metavar="URL[#SYSID]",
                   help="another aircraft to keep separation from (repeatable)")
    p.add_argument("--leader-timeout", type=float, default=3.0, metavar="S",
                   help="sim seconds without leader telemetry before loitering (3)")
    p.add_argument("--speedup", type=float, default=None,
                   help="sim speed-up, scales wall-clock guards (1; with --lockstep "
                        f"{LOCKSTEP_WAIT_SPEEDUP:g}: a reply the paused simulator can give comes at once)")
    p.add_argument("--lockstep", action="store_true",
                   help="answer sitl-sim --lockstep: tick on the sim clock and send a tick-done marker "
                        "for every instant (the simulator waits for it)")
    p.add_argument("--launch", action="store_true", help="arm and take off first")
    p.add_argument("--takeoff-alt", type=float, default=300.0, metavar="M")
    p.add_argument("--join-alt", type=float, default=300.0, metavar="M",
                   help="join only once the leader is this high above its home (300)")
    p.add_argument("--hold-alt", type=float, default=None, metavar="M",
                   help="after the climb-out circle at this height above home until joining "
                        "(default: where the climb-out ends)")
    p.add_argument("--threat-law", choices=THREAT_LAWS, default=ApfParams().threat_law,
                   help="the APF's threat term: 'cbf' safety filter (default), 'smooth' shell, or the "
                        "paper's on/off 'paper' shell")
    p.add_argument("--leader-mission", metavar="FILE",
                   help="the leader's mission (.plan or QGC WPL): the slot feed-forward previews "
                        "the leader's turns along it while the leader flies its legs (read once the "
                        "vehicles answer: the demo writes it while the follower starts)")
    p.add_argument("--log", metavar="CSV", help="log every tick (forces, velocity, distances)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S sim seconds")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="wall seconds to wait for each vehicle's heartbeat (30)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key for every link (32 raw bytes or 64 hex digits, "
                        "the file sitl-sim --signing-key reads)")
    p.set_defaults(func=_run)


def main(argv: list[str] | None = None) -> int:
    """``python -m mission_planner.commands.follow_cmd ARGS`` = ``mission-planner follow ARGS``,
    without importing every other sub-command (the demo starts its followers this way: each
    process is up in about half the time)."""
    import sys

    from ..cli import attach_negative_values
    from ..errors import MissionPlannerError

    parser = argparse.ArgumentParser(prog="mission-planner")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["follow", *attach_negative_values(sys.argv[1:] if argv is None else list(argv))])
    try:
        return int(args.func(args) or 0)
    except MissionPlannerError as err:
        print(f"mission-planner follow: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
