"""Seeded benchmark layouts: random boxes, missions, aircraft and threat mixes, as ``Scenario``s.

``generate_layout(family, seed)`` is deterministic per (family, seed). Everything scales with the
random box -- threat radii with its horizontal size, AAA heights and dome radii with its height --
so no figure of the bundled scenarios' box is built in. Families:

* ``sparse``    3-5 threats, about half near the start-goal line;
* ``dense``     10-16 threats of both kinds, clustered along the line, overlapping freely;
* ``corridor``  two rows of threats flanking the line with a gap between them, plus blockers;
* ``domes``     6-10 radar domes (and a few AAA) in overlapping pairs and clusters, low enough to
                be overflown in places: the saddles between two domes are the short routes.

Rules every layout keeps: start and goal lie at least ``buffer + CLEAR_M`` from every threat
surface (so the mission is valid with the planning buffer), no threat is centred deep inside
another one, and the straight start-goal line is blocked (else the layout is redrawn). A
feasible route is not guaranteed: the reference runs decide that.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scenario import Scenario, scenario_from_dict
from .world import AAA, Radar, World

__all__ = ["FAMILIES", "generate_layout", "layout_dict", "layout_toml", "parse_layouts",
           "write_layouts", "CLEAR_M"]

FAMILIES = ("sparse", "dense", "corridor", "domes")
#: Extra clearance of start and goal beyond the planning buffer (room for the first turn).
CLEAR_M = 300.0
_HOME = {"lat": -35.363261, "lon": 149.165230, "alt_amsl_m": 584.0}


@dataclass(frozen=True)
class _Box:
    x: float
    y: float
    z: float

    @property
    def span(self) -> float:
        return min(self.x, self.y)


def _mission(rng: np.random.Generator, box: _Box) -> tuple[np.ndarray, np.ndarray]:
    """Start near one corner, goal near the opposite one (random which), at random altitudes."""
    s = np.array([rng.uniform(0.05, 0.25) * box.x, rng.uniform(0.05, 0.25) * box.y, 0.0])
    g = np.array([rng.uniform(0.7, 0.95) * box.x, rng.uniform(0.7, 0.95) * box.y, 0.0])
    if rng.random() < 0.5:                       # the other diagonal
        s[0], g[0] = box.x - s[0], box.x - g[0]
    if rng.random() < 0.5:                       # the other direction
        s, g = g, s
    s[2] = rng.uniform(0.1, 0.3) * box.z
    g[2] = rng.uniform(0.1, 0.4) * box.z
    return s, g


def _aircraft(rng: np.random.Generator) -> dict:
    cruise = float(rng.uniform(40.0, 80.0))
    return {"cruise_mps": round(cruise, 1), "min_speed_mps": round(0.75 * cruise, 1),
            "max_speed_mps": round(1.35 * cruise, 1), "max_bank_deg": round(float(rng.uniform(30, 50)), 1),
            "max_climb_mps": round(float(rng.uniform(5.0, 12.0)), 1),
            "max_sink_mps": round(float(rng.uniform(5.0, 12.0)), 1)}


def _threat(rng: np.random.Generator, kind: str, c: np.ndarray, box: _Box, r_lo: float, r_hi: float,
            i: int) -> dict:
    r = float(rng.uniform(r_lo, r_hi)) * box.span
    if kind == "radar":
        r = min(r, 0.7 * box.z)                  # the dome's top stays inside the box
        return {"kind": "radar", "name": f"R{i}", "center_m": [round(float(c[0]), 1), round(float(c[1]), 1), 0.0],
                "radius_m": round(r, 1)}
    return {"kind": "aaa", "name": f"A{i}", "center_m": [round(float(c[0]), 1), round(float(c[1]), 1), 0.0],
            "radius_m": round(r, 1), "height_m": round(float(rng.uniform(0.3, 0.9)) * box.z, 1)}


def _as_threat(t: dict):
    c = tuple(float(v) for v in t["center_m"])
    if t["kind"] == "radar":
        return Radar(t["name"], c, float(t["radius_m"]))
    return AAA(t["name"], c, float(t["radius_m"]), float(t["height_m"]))


def _centres(rng: np.random.Generator, family: str, n: int, s: np.ndarray, g: np.ndarray,
             box: _Box) -> list[np.ndarray]:
    """Candidate threat centres (x, y) for a family (more than needed; the caller filters)."""
    d = g[:2] - s[:2]
    L = float(np.linalg.norm(d))
    u = d / L
    nrm = np.array([-u[1], u[0]])
    out = []
    for _ in range(n):
        f = rng.uniform(0.15, 0.85)
        on_line = s[:2] + f * d
        if family == "sparse":
            c = on_line + rng.normal(0, 0.08 * box.span) * nrm if rng.random() < 0.5 else \
                rng.uniform([0, 0], [box.x, box.y])
        elif family == "dense":
            c = on_line + rng.normal(0, 0.07 * box.span) * nrm if rng.random() < 0.8 else \
                rng.uniform([0, 0], [box.x, box.y])
        elif family == "corridor":
            side = rng.choice([-1.0, 1.0])
            if rng.random() < 0.3:
                c = on_line + rng.normal(0, 0.02 * box.span) * nrm          # a blocker in the gap
            else:
                c = on_line + side * rng.uniform(0.07, 0.13) * box.span * nrm
        else:  # domes: pairs and clusters near the line
            c = on_line + rng.normal(0, 0.06 * box.span) * nrm
            if out and rng.random() < 0.6:       # next to an earlier dome: a saddle between them
                prev = out[int(rng.integers(len(out)))]
                ang = rng.uniform(0, 2 * math.pi)
                c = prev + rng.uniform(0.05, 0.09) * box.span * np.array([math.cos(ang), math.sin(ang)])
        out.append(np.clip(c, 0.0, [box.x, box.y]))
    return out


_COUNTS = {"sparse": (3, 6), "dense": (10, 17), "corridor": (8, 13), "domes": (6, 11)}
_RADII = {"sparse": (0.05, 0.11), "dense": (0.045, 0.09), "corridor": (0.04, 0.08), "domes": (0.06, 0.11)}


def layout_dict(family: str, seed: int) -> dict:
    """The scenario mapping (the TOML's shape) of layout ``seed`` of ``family``."""
    if family not in FAMILIES:
        raise ValueError(f"unknown layout family {family!r} (known: {', '.join(FAMILIES)})")
    # One stream per (family, seed): the family's index keeps e.g. dense:3 and sparse:3 unrelated.
    rng = np.random.default_rng([FAMILIES.index(family), seed])
    for _attempt in range(100):
        box = _Box(float(rng.uniform(10e3, 30e3)), float(rng.uniform(10e3, 30e3)), float(rng.uniform(4e3, 6e3)))
        s, g = _mission(rng, box)
        buffer = float(rng.uniform(100.0, 300.0))
        lo, hi = _COUNTS[family]
        n = int(rng.integers(lo, hi))
        threats: list[dict] = []
        home = _geo()
        for c in _centres(rng, family, 6 * n, s, g, box):
            if len(threats) == n:
                break
            kind = "radar" if (family == "domes" and rng.random() < 0.85) or \
                (family != "domes" and rng.random() < 0.5) else "aaa"
            t = _threat(rng, kind, c, box, *_RADII[family], len(threats) + 1)
            tw = World((box.x, box.y, box.z), (_as_threat(t),), home, 0.0)
            if tw.clearance(np.vstack([s, g])).min() < buffer + CLEAR_M:
                continue
            if threats:
                others = World((box.x, box.y, box.z), tuple(_as_threat(x) for x in threats), home, 0.0)
                if others.clearance(np.array([[c[0], c[1], 0.0]]))[0] < -0.5 * t["radius_m"]:
                    continue                     # overlapping yes, centred deep inside no
            threats.append(t)
        w = World((box.x, box.y, box.z), tuple(_as_threat(x) for x in threats), home, buffer)
        if len(threats) < lo or w.segment_clear(s[None], g[None])[0]:
            continue                             # too few threats, or the straight line is clear
        return {"name": f"{family}-{seed}",
                "description": f"generated layout: family {family}, seed {seed}, {len(threats)} threats",
                "world": {"size_m": [round(box.x, 1), round(box.y, 1), round(box.z, 1)], "home": dict(_HOME)},
                "mission": {"start_m": [round(float(v), 1) for v in s], "goal_m": [round(float(v), 1) for v in g],
                            "planning_buffer_m": round(buffer, 1)},
                "aircraft": _aircraft(rng), "formation": {"offsets_m": [[150.0, -150.0, -150.0]]},
                "threats": threats}
    raise RuntimeError(f"no valid {family} layout for seed {seed} in 100 draws")


def _geo():
    from .frames import GeoPoint

    return GeoPoint(_HOME["lat"], _HOME["lon"], _HOME["alt_amsl_m"])


def generate_layout(family: str, seed: int) -> Scenario:
    """Layout ``seed`` of ``family`` as a validated ``Scenario`` (deterministic)."""
    return scenario_from_dict(layout_dict(family, seed), source=f"layout {family}:{seed}")


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def layout_toml(d: dict) -> str:
    """A layout mapping as scenario TOML text (``load_scenario`` reads it back)."""
    lines = [f"name = {_toml_value(d['name'])}", f"description = {_toml_value(d['description'])}"]
    for table in ("world", "mission", "aircraft", "formation"):
        lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in d[table].items()]
    for t in d["threats"]:
        lines += ["", "[[threats]]"] + [f"{k} = {_toml_value(v)}" for k, v in t.items()]
    return "\n".join(lines) + "\n"


def parse_layouts(spec: str) -> list[tuple[str, int]]:
    """``"dense:20,sparse:20"`` -> [("dense", 20), ("sparse", 20)]; ``ValueError`` on bad text."""
    out = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        fam, _, n = part.partition(":")
        if fam not in FAMILIES:
            raise ValueError(f"unknown layout family {fam!r} (known: {', '.join(FAMILIES)})")
        try:
            k = int(n) if n else 10
        except ValueError:
            raise ValueError(f"bad count {n!r} for layout family {fam!r} (expected FAMILY:N)") from None
        if k < 1:
            raise ValueError(f"count for {fam!r} must be >= 1")
        out.append((fam, k))
    if not out:
        raise ValueError("no layout families given (expected e.g. dense:20,sparse:20)")
    return out


def write_layouts(spec: list[tuple[str, int]], directory: str | Path, first_seed: int = 0) -> list[Path]:
    """Write layouts ``first_seed..first_seed+n-1`` of each family as TOML files (the directory
    made if need be); their paths."""
    from .atomic import write_text_atomic

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for fam, n in spec:
        for seed in range(first_seed, first_seed + n):
            p = d / f"{fam}-{seed}.toml"
            write_text_atomic(p, layout_toml(layout_dict(fam, seed)))
            paths.append(p)
    return paths
