"""`mission-planner scenario check|show FILE`: validate a scenario, print a summary, draw it."""
from __future__ import annotations

import argparse


from ..scenario import Scenario, load_scenario
from ..world import AAA, World

__all__ = ["register", "summary"]


def summary(sc: Scenario) -> str:
    """A few lines describing the scenario: box, mission, threats and which block the line."""
    w = sc.world
    blocked = [t.name for t in w.threats
               if not World(w.size, (t,), w.home, w.buffer).segment_clear(sc.start, sc.goal)[0]]
    lines = [
        f"scenario {sc.name}: {sc.description}",
        f"  box {w.size[0]:g} x {w.size[1]:g} x {w.size[2]:g} m, home "
        f"{w.home.lat:.6f}, {w.home.lon:.6f}, {w.home.alt:g} m AMSL",
        f"  start {sc.start.tolist()}  goal {sc.goal.tolist()}  buffer {w.buffer:g} m",
        f"  straight line {sc.straight_line_length():.0f} m, blocked by {len(blocked)} "
        f"threat(s){': ' + ', '.join(blocked) if blocked else ''}",
        f"  aircraft cruise {sc.aircraft.cruise_mps:g} m/s, speed {sc.aircraft.min_speed_mps:g}-"
        f"{sc.aircraft.max_speed_mps:g}, bank {sc.aircraft.max_bank_deg:g} deg, climb "
        f"{sc.aircraft.max_climb_mps:g} / sink {sc.aircraft.max_sink_mps:g} m/s, "
        f"min turn radius {1.0 / sc.aircraft.kappa_max:.0f} m",
        f"  formation: {len(sc.offsets)} follower(s) {sc.offsets.tolist()}",
        f"  threats ({len(w.threats)}):",
    ]
    for t in w.threats:
        extra = f" height {t.height:g} m" if isinstance(t, AAA) else ""
        lines.append(f"    {t.kind:5s} {t.name:4s} centre {list(t.center)} radius {t.radius:g} m{extra}")
    return "\n".join(lines)


def _check(args: argparse.Namespace) -> int:
    print(summary(load_scenario(args.file)))
    return 0


def _show(args: argparse.Namespace) -> int:
    from ..plot import draw_world, save_figure

    sc = load_scenario(args.file)
    fig = draw_world(sc.world, points={"start": sc.start, "goal": sc.goal},
                     title=f"{sc.name}: {sc.description}")
    save_figure(fig, args.output)
    print(f"wrote {args.output}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="validate or draw a scenario file")
    ss = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    c = ss.add_parser("check", help="validate and print a summary")
    c.add_argument("file")
    c.set_defaults(func=_check)
    s = ss.add_parser("show", help="draw the top view and a 3-D view (PNG)")
    s.add_argument("file")
    s.add_argument("-o", "--output", default="scenario.png", help="PNG to write")
    s.set_defaults(func=_show)
