"""`mission-planner scenario list|check|show`: the bundled scenarios; validate a scenario, print a
summary, draw it. SCENARIO is a bundled name (``scenario1``) or a TOML file."""
from __future__ import annotations

import argparse


from ..scenario import Scenario, bundled_scenarios, load_scenario
from ..world import AAA, World

__all__ = ["register", "summary", "listing"]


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
        *[f"    follower {i + 1}: cruise {a.cruise_mps:g} m/s, speed {a.min_speed_mps:g}-{a.max_speed_mps:g}, "
          f"bank {a.max_bank_deg:g} deg, climb {a.max_climb_mps:g} / sink {a.max_sink_mps:g} m/s"
          for i, a in enumerate(sc.follower_aircraft)],
        f"  {sc.formation_speed().note}",
        f"  threats ({len(w.threats)}):",
    ]
    for t in w.threats:
        extra = f" height {t.height:g} m" if isinstance(t, AAA) else ""
        lines.append(f"    {t.kind:5s} {t.name:4s} centre {list(t.center)} radius {t.radius:g} m{extra}")
    return "\n".join(lines)


def listing() -> str:
    """One line per bundled scenario: name, number of threats, description."""
    scs = [load_scenario(path) for path in bundled_scenarios().values()]
    width = max([len("name")] + [len(sc.name) for sc in scs])
    lines = [f"{'name':{width}s}  threats  description"]
    lines += [f"{sc.name:{width}s}  {len(sc.world.threats):7d}  {sc.description}" for sc in scs]
    return "\n".join(lines)


def _list(args: argparse.Namespace) -> int:
    print(listing())
    return 0


def _check(args: argparse.Namespace) -> int:
    print(summary(load_scenario(args.scenario)))
    return 0


def _show(args: argparse.Namespace) -> int:
    from ..plot import draw_world, save_figure

    sc = load_scenario(args.scenario)
    fig = draw_world(sc.world, points={"start": sc.start, "goal": sc.goal},
                     title=f"{sc.name}: {sc.description}")
    save_figure(fig, args.output)
    print(f"wrote {args.output}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="list the bundled scenarios, validate or draw a scenario")
    ss = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    lst = ss.add_parser("list", help="the bundled scenarios: name, threats, description")
    lst.set_defaults(func=_list)
    c = ss.add_parser("check", help="validate and print a summary")
    c.add_argument("scenario", help="bundled scenario name (see `scenario list`) or TOML file")
    c.set_defaults(func=_check)
    s = ss.add_parser("show", help="draw the top view and a 3-D view (PNG)")
    s.add_argument("scenario", help="bundled scenario name (see `scenario list`) or TOML file")
    s.add_argument("-o", "--output", default="scenario.png", help="PNG to write")
    s.set_defaults(func=_show)
