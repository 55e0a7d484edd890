"""The bundled planned missions in ``missions/``: how they are planned, and their regeneration.

Each ``missions/scenario*.toml`` is planned with the hybrid planner (the default), a fixed seed and an
iteration budget (deterministic; a wall-clock budget would not be) and written as ``.plan`` and
``.waypoints`` beside it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from .errors import InputError
from .mission import mission_for_scenario
from .mission_files import plan_text, waypoints_text
from .scenario import bundled_dir

__all__ = ["BUNDLE_PLANNER", "BUNDLE_SEED", "BUNDLE_ITERATIONS", "MISSIONS_DIR",
           "bundled_mission_texts", "regen_missions"]

BUNDLE_PLANNER = "hybrid"
BUNDLE_SEED = 1
BUNDLE_ITERATIONS = 3000
#: the bundled scenarios' folder (package data, found wherever the package is installed)
MISSIONS_DIR = bundled_dir()


def bundled_mission_texts(missions_dir: Path = MISSIONS_DIR,
                          progress: Callable[[str], None] | None = None) -> dict[Path, str]:
    """Freshly planned ``.plan``/``.waypoints`` text for every scenario TOML in ``missions_dir``."""
    from .planning import plan_path
    from .scenario import load_scenario
    say = progress or (lambda s: None)
    out: dict[Path, str] = {}
    tomls = sorted(Path(missions_dir).glob("scenario*.toml"))
    if not tomls:
        raise InputError("no scenario*.toml files", file=str(missions_dir))
    for toml in tomls:
        sc = load_scenario(toml)
        plan = plan_path(sc, BUNDLE_PLANNER, seed=BUNDLE_SEED, iterations=BUNDLE_ITERATIONS)
        mission = mission_for_scenario(plan.waypoints, sc)
        say(f"{toml.name}: {len(plan.waypoints)} waypoints, {len(mission)} items, "
            f"{plan.metrics['length_m']:.0f} m")
        out[toml.with_suffix(".plan")] = plan_text(mission)
        out[toml.with_suffix(".waypoints")] = waypoints_text(mission)
    return out


def regen_missions(missions_dir: Path = MISSIONS_DIR, *, check: bool = False,
                   progress: Callable[[str], None] | None = None) -> list[Path]:
    """Write the bundled missions (or, with ``check``, only list the stale ones)."""
    from .atomic import write_text_atomic
    stale = []
    for path, text in bundled_mission_texts(missions_dir, progress).items():
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current != text:
            stale.append(path)
            if not check:
                write_text_atomic(path, text)
    return stale
