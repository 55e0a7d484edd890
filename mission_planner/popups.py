"""Pop-up threats in the record of a flight: which threats were real when, and how close each
aircraft came to each pop-up once it was known. Pure (arrays in, numbers out).

A pop-up threat (``Scenario.popups``) is real from ``mission_start_s + appears_at_s`` on; an
entry counts only from then. "Known" is when the announcement reached the fleet: from then on
every follower should keep ``FOLLOWER_MARGIN_M`` from its surface, which it can only do if it
was far enough from it when the warning came (``could_not`` says when it was not).
"""
from __future__ import annotations

import numpy as np

__all__ = ["active_clearance", "count_entries", "popup_report", "FOLLOWER_MARGIN_M"]

FOLLOWER_MARGIN_M = 200.0


def active_clearance(sc, t: np.ndarray, p: np.ndarray, mission_start_s: float | None) -> np.ndarray:
    """Signed distance (bare, m) of samples ``p`` ``(N, 3)`` at sim times ``t`` to the nearest
    threat that exists at that time (pop-ups from their appearance; all of them when
    ``mission_start_s`` is None, i.e. unknown)."""
    p = np.atleast_2d(np.asarray(p, float))
    t = np.asarray(t, float)
    bare = sc.world.inflated(0.0)
    out = bare.clearance(p) if len(p) else np.zeros(0)
    for pop in sc.popups:
        d = pop.threat.signed_distance(p)
        if mission_start_s is not None:
            d = np.where(t >= mission_start_s + pop.appears_at_s, d, np.inf)
        out = np.minimum(out, d)
    return out


def count_entries(inside: np.ndarray) -> int:
    """Entries in a boolean in-threat series: a first sample inside counts, then each rising edge."""
    inside = np.asarray(inside, bool)
    if not len(inside):
        return 0
    return int(inside[0]) + int(np.count_nonzero(inside[1:] & ~inside[:-1]))


def popup_report(sc, tracks: list[tuple[np.ndarray, np.ndarray]], mission_start_s: float | None,
                 known_s: dict[str, float]) -> list[dict]:
    """Per pop-up: when it appeared and became known, and per aircraft (leader first) its
    surface distance when known and its minimum after. A follower's verdict ``ok`` is the
    ``FOLLOWER_MARGIN_M`` rule; ``could_not`` when the warning left less than that plus one turn
    diameter to act in."""
    turn_d = 2.0 / sc.aircraft.kappa_max
    rows = []
    for pop in sc.popups:
        th = pop.threat
        appears = None if mission_start_s is None else mission_start_s + pop.appears_at_s
        known = known_s.get(th.name)
        row = {"threat": th.name, "kind": th.kind, "appears_at_s": pop.appears_at_s,
               "appears_sim_s": appears, "known_sim_s": known, "aircraft": []}
        for i, (t, p) in enumerate(tracks):
            rec: dict = {"role": "leader" if i == 0 else f"follower {i}"}
            if known is not None and len(t):
                after = t >= known
                d = th.signed_distance(p[after]) if after.any() else np.zeros(0)
                rec["at_known_m"] = float(np.interp(known, t, th.signed_distance(p))) if len(t) > 1 else None
                rec["min_after_known_m"] = float(d.min()) if len(d) else None
                if i > 0 and rec["min_after_known_m"] is not None:
                    rec["ok"] = rec["min_after_known_m"] >= FOLLOWER_MARGIN_M
                    w = rec["at_known_m"]
                    if not rec["ok"] and w is not None and w < FOLLOWER_MARGIN_M + turn_d:
                        rec["could_not"] = (f"warned at {w:.0f} m from the surface: less than "
                                            f"{FOLLOWER_MARGIN_M:g} m + one turn diameter ({turn_d:.0f} m)")
            if appears is not None and len(t):
                d_all = th.signed_distance(p)
                rec["entries"] = count_entries((d_all < 0.0) & (t >= appears))
            row["aircraft"].append(rec)
        rows.append(row)
    return rows
