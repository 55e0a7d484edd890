"""A fast first feasible path for the hybrid planner: round every threat's footprint, in 2-D.

Both threat solids are height fields over a bounded footprint (a radar's dome over its base disk,
an AAA cylinder over its disk; buffered, the disks grow by the buffer). A ground track that misses
every buffered footprint is therefore clear at *any* altitude, so the 3-D problem collapses to
the shortest track round disks (``visgraph.shortest_track``, coarse circumscribed polygons) with
the altitude taken linearly along it from the start's to the goal's: the only 3-D condition left
is that this even climb or sink stays within the gradient limit. Every edge is still checked with
the exact directed edge test before the path is returned.

It costs one small visibility graph (milliseconds) where the tree needs tens of milliseconds on
cluttered layouts, and it is not tuned to any box: the disks are the threats' own. It is a
*first* path only (it never flies over a dome); the finishing stage finds the short routes.
Where the footprints close every way round (a wall of overlapping threats across the box) there
is none, and the tree's first path is the first path.
"""
from __future__ import annotations

import numpy as np

from ..world import AAA, Radar, World
from .tree import EdgeCheck
from .visgraph import shortest_track

__all__ = ["footprint_disks", "footprint_path", "FOOTPRINT_SIDES", "FOOTPRINT_EXTRA_M"]

#: Polygon sides round each footprint: coarse is enough for a first path (a detour at most
#: 1/cos(pi/8) - 1 = 8 % longer locally) and keeps the graph small.
FOOTPRINT_SIDES = 8
#: The polygons' edges touch their disks; this much extra keeps them strictly clear of the world
#: the edge test uses.
FOOTPRINT_EXTRA_M = 1.5


def footprint_disks(world: World) -> np.ndarray:
    """Disks ``(K, 3)`` [cx, cy, radius]: each buffered threat's full horizontal extent."""
    B = world.buffer
    out = []
    for t in world.threats:
        if isinstance(t, (Radar, AAA)):
            out.append((t.center[0], t.center[1], t.radius + B))
        else:                                    # an unknown solid: no footprint, no first path
            raise TypeError(f"no footprint for threat {t!r}")
    return np.array(out, dtype=float).reshape(-1, 3)


def footprint_path(world: World, start: np.ndarray, goal: np.ndarray, climb: float, sink: float,
                   edge_ok: EdgeCheck, *, sides: int = FOOTPRINT_SIDES) -> np.ndarray | None:
    """A feasible polyline start->goal round every footprint of ``world`` (None when none).

    ``world`` is the planning world (its buffer included); the disks are taken
    ``FOOTPRINT_EXTRA_M`` wider. ``climb``/``sink`` are the gradients the even altitude change
    may use; ``edge_ok`` is the planning stages' exact directed edge test every edge must pass.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    wide = world.inflated(world.buffer + FOOTPRINT_EXTRA_M)
    track = shortest_track(start, goal, footprint_disks(wide), (world.size[0], world.size[1]), sides)
    if track is None:
        return None
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track, axis=0).T))])
    if s[-1] <= 0.0:
        return None
    dz = goal[2] - start[2]
    if dz > s[-1] * climb or -dz > s[-1] * sink:
        return None
    path = np.column_stack([track, start[2] + (s / s[-1]) * dz])
    path[0], path[-1] = start, goal
    pts = [tuple(p) for p in path.tolist()]
    if not all(edge_ok(*pts[k], *pts[k + 1]) for k in range(len(pts) - 1)):
        return None
    return path
