"""Figures (PNG): a top view and a 3-D view of the threats, with optional paths and tracks.

One drawing function serves the scenario view, the plan view and the demo's flown tracks:
callers pass named polylines (ENU metres) and get both views side by side.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # no display: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .atomic import atomic_path  # noqa: E402
from .errors import InputError  # noqa: E402
from .world import AAA, Radar, World  # noqa: E402

__all__ = ["Line", "draw_world", "save_figure", "add_tree"]

_RADAR = "#d62728"
_AAA = "#9467bd"


@dataclass
class Line:
    """A polyline to draw: ``points`` (N, 3) ENU metres."""

    points: np.ndarray
    label: str
    color: str | None = None
    width: float = 1.5
    style: str = "-"
    alpha: float = 1.0


def _draw_top(ax, world: World) -> None:
    for t in world.threats:
        color = _RADAR if isinstance(t, Radar) else _AAA
        cx, cy, _ = t.center
        ax.add_patch(plt.Circle((cx, cy), t.radius, color=color, alpha=0.25, lw=0))
        if world.buffer > 0:
            ax.add_patch(plt.Circle((cx, cy), t.radius + world.buffer, fill=False, ls="--",
                                    color=color, lw=0.8, alpha=0.7))
        ax.annotate(t.name, (cx, cy), ha="center", va="center", fontsize=8)
    ax.set_xlim(0, world.size[0])
    ax.set_ylim(0, world.size[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east x (m)")
    ax.set_ylabel("north y (m)")
    ax.grid(alpha=0.3)


def _draw_3d(ax, world: World) -> None:
    u = np.linspace(0, 2 * np.pi, 36)
    for t in world.threats:
        cx, cy, cz = t.center
        if isinstance(t, Radar):
            v = np.linspace(0, np.pi / 2, 12)
            x = cx + t.radius * np.outer(np.cos(u), np.cos(v))
            y = cy + t.radius * np.outer(np.sin(u), np.cos(v))
            z = cz + t.radius * np.outer(np.ones_like(u), np.sin(v))
            ax.plot_surface(x, y, z, color=_RADAR, alpha=0.18, linewidth=0)
        elif isinstance(t, AAA):
            zz = np.array([cz, cz + t.height])
            x = cx + t.radius * np.outer(np.cos(u), np.ones(2))
            y = cy + t.radius * np.outer(np.sin(u), np.ones(2))
            z = np.outer(np.ones_like(u), zz)
            ax.plot_surface(x, y, z, color=_AAA, alpha=0.18, linewidth=0)
    ax.set_xlim(0, world.size[0])
    ax.set_ylim(0, world.size[1])
    ax.set_zlim(0, world.size[2])
    ax.set_box_aspect((world.size[0], world.size[1], world.size[2] * 2))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def draw_world(world: World, lines: Sequence[Line] = (), points: dict[str, np.ndarray] | None = None,
               title: str = "") -> plt.Figure:
    """Top view and 3-D view of ``world`` with ``lines`` and labelled ``points`` (e.g. start, goal)."""
    fig = plt.figure(figsize=(15, 8))
    top = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    _draw_top(top, world)
    _draw_3d(ax3, world)
    for ln in lines:
        p = np.asarray(ln.points, dtype=float).reshape(-1, 3)
        kw = dict(color=ln.color, lw=ln.width, ls=ln.style, alpha=ln.alpha, label=ln.label)
        top.plot(p[:, 0], p[:, 1], **kw)
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], **kw)
    for name, p in (points or {}).items():
        p = np.asarray(p, dtype=float)
        top.plot(p[0], p[1], "o", ms=7, label=name)
        ax3.scatter([p[0]], [p[1]], [p[2]], s=30)
    if lines or points:
        top.legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_figure(fig: plt.Figure, path: str | Path) -> None:
    """Write a PNG atomically (temp file + rename), so a failed draw leaves nothing half written."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    except OSError as e:      # a missing directory or a read-only place: the -o argument is at fault
        raise InputError(f"cannot write the figure: {e.strerror or e}", file=str(path),
                         field="-o") from None
    finally:
        plt.close(fig)


def add_tree(fig: plt.Figure, points: np.ndarray, parent: np.ndarray, color: str = "0.6",
             alpha: float = 0.35, max_edges: int = 20000) -> None:
    """Draw a planner's tree (edges parent -> child) on both views of a ``draw_world`` figure."""
    from matplotlib.collections import LineCollection
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    pts = np.asarray(points, dtype=float)
    par = np.asarray(parent)
    child = np.nonzero(par >= 0)[0][:max_edges]
    seg = np.stack([pts[par[child]], pts[child]], axis=1)
    top, ax3 = fig.axes[0], fig.axes[1]
    top.add_collection(LineCollection(seg[:, :, :2], colors=color, linewidths=0.4, alpha=alpha,
                                      label=f"tree ({len(pts)} nodes)"))
    ax3.add_collection3d(Line3DCollection(seg, colors=color, linewidths=0.3, alpha=alpha * 0.6))
    top.legend(loc="upper left", fontsize=8)


# ---------------------------------------------------------------------------- forces over time
@dataclass
class ForceSeries:
    """One follower's APF record: force components, nearest-threat distance, slot error over time."""

    label: str
    t: np.ndarray                               # (T,) seconds
    components: dict[str, np.ndarray]           # name -> (T,) magnitudes or (T, 3) vectors
    nearest_threat_m: np.ndarray                # (T,) signed distance to the nearest threat surface
    slot_error_m: np.ndarray | None = None      # (T,) |P - P_ideal|


def draw_forces(series: Sequence[ForceSeries], shell_m: float | None = 500.0,
                floor_m: float | None = 200.0, title: str = "") -> plt.Figure:
    """Per follower (one column each): force magnitudes (log scale, the threat term is ~1e10
    against ~5) above, distance to the nearest threat (and slot error) below, over time."""
    n = max(len(series), 1)
    fig, axes = plt.subplots(2, n, figsize=(6.5 * n, 7), sharex="col", squeeze=False)
    for j, s in enumerate(series):
        top, bot = axes[0, j], axes[1, j]
        t = np.asarray(s.t, dtype=float)
        for name, val in s.components.items():
            v = np.asarray(val, dtype=float)
            mag = np.linalg.norm(v, axis=1) if v.ndim == 2 else v
            top.plot(t, np.where(mag > 0, mag, np.nan), lw=1.0, label=name)
        top.set_yscale("log")
        top.set_ylabel("|F| (force units)")
        top.set_title(s.label)
        top.grid(alpha=0.3, which="both")
        top.legend(loc="upper right", fontsize=8)
        bot.plot(t, s.nearest_threat_m, color="k", lw=1.2, label="nearest threat surface")
        if s.slot_error_m is not None:
            bot.plot(t, s.slot_error_m, color="tab:blue", lw=1.0, alpha=0.8, label="slot error")
        if shell_m is not None:
            bot.axhline(shell_m, color=_RADAR, ls="--", lw=0.8, label=f"influence shell {shell_m:g} m")
        if floor_m is not None:
            bot.axhline(floor_m, color=_RADAR, ls=":", lw=1.0, label=f"{floor_m:g} m")
        bot.axhline(0.0, color=_RADAR, lw=0.8)
        # far from every threat the distance runs to kilometres: keep the shell region readable
        bot.set_ylim(min(-50.0, float(np.nanmin(s.nearest_threat_m)) - 50.0), 2.5 * (shell_m or 500.0))
        bot.set_xlabel("time (s)")
        bot.set_ylabel("distance (m)")
        bot.grid(alpha=0.3)
        bot.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


__all__ += ["ForceSeries", "draw_forces"]
