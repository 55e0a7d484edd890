"""`mission-planner threat announce`: inject a pop-up threat (docs/threat-announce.md)."""
from __future__ import annotations

import argparse

__all__ = ["register"]


def _run_announce(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..scenario import load_scenario
    from ..threat_tool import announce
    from .follow_cmd import parse_vector

    sc = load_scenario(args.scenario)
    center = parse_vector(args.center_m, "--center-m")
    if not args.radius_m > 0:
        raise InputError(f"must be > 0, got {args.radius_m}", field="--radius-m")
    if args.kind == "aaa" and (args.height_m is None or not args.height_m > 0):
        raise InputError("an AAA threat needs a height > 0", field="--height-m")
    if args.kind == "radar" and args.height_m is not None:
        raise InputError("a radar is a hemisphere: no height", field="--height-m")
    if args.repeat < 1:
        raise InputError(f"must be >= 1, got {args.repeat}", field="--repeat")
    if not args.interval_s >= 0:
        raise InputError(f"must be >= 0, got {args.interval_s}", field="--interval-s")
    return announce(args.connect, sc, args.kind, center, args.radius_m, args.height_m, name=args.name,
                    repeat=args.repeat, interval_s=args.interval_s, fence_sysid=args.fence)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("threat", help="threat announcements over MAVLink")
    tsub = p.add_subparsers(dest="threat_command", required=True, metavar="ACTION")
    a = tsub.add_parser("announce", help="broadcast one pop-up threat (TUNNEL, repeated)",
                        description="Broadcasts a threat announcement (a TUNNEL message, see "
                        "docs/threat-announce.md) on the link, repeated --repeat times; every "
                        "`lead` and `follow` process that hears it adds the threat. With --fence "
                        "SYSID the threat's footprint is also added to that vehicle's geofence as "
                        "an exclusion circle.")
    a.add_argument("--connect", required=True, metavar="URL")
    a.add_argument("--kind", required=True, choices=("radar", "aaa"))
    a.add_argument("--center-m", required=True, metavar="X,Y,Z", help="ground centre, scenario ENU metres")
    a.add_argument("--radius-m", required=True, type=float)
    a.add_argument("--height-m", type=float, default=None, help="AAA only")
    a.add_argument("--scenario", required=True, metavar="SCENARIO", help="whose frame the centre is in")
    a.add_argument("--name", default=None, help="threat name (default: POP-<kind>-<x>-<y>)")
    a.add_argument("--repeat", type=int, default=5, help="copies sent (5)")
    a.add_argument("--interval-s", type=float, default=0.2, help="wall seconds between copies (0.2)")
    a.add_argument("--fence", type=int, default=None, metavar="SYSID",
                   help="also add an exclusion circle to this vehicle's geofence")
    a.set_defaults(func=_run_announce)
