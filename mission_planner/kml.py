"""KML export for map tools (Google Earth): threats as extruded circles, paths and tracks as lines.

Threat footprints are sampled circles extruded to the zone's top (a radar's dome is drawn as its
footprint extruded to the dome's height: KML has no spheres). Tracks use absolute altitude.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Sequence

import numpy as np

from .atomic import write_text_atomic
from .world import World

__all__ = ["write_kml"]

_NS = "http://www.opengis.net/kml/2.2"
_COLORS = {"radar": "5a2727d6", "aaa": "5abd6794"}   # aabbggrr
_TRACK_COLORS = ["ff0000ff", "ffff7f00", "ff00c000", "ff00a5ff", "ffff00ff", "ff808080"]


def _coords(lla: np.ndarray) -> str:
    # plain floats (numpy's float64 formats as float does, but a row at a time costs twice as much)
    lat, lon, alt = np.asarray(lla, dtype=float).reshape(-1, 3).T.tolist()
    return " ".join(map("{:.7f},{:.7f},{:.1f}".format, lon, lat, alt))


def _style(doc: ET.Element, sid: str, line: str, poly: str | None = None, width: float = 2.0) -> None:
    st = ET.SubElement(doc, "Style", id=sid)
    ls = ET.SubElement(st, "LineStyle")
    ET.SubElement(ls, "color").text = line
    ET.SubElement(ls, "width").text = f"{width:g}"
    if poly is not None:
        ps = ET.SubElement(st, "PolyStyle")
        ET.SubElement(ps, "color").text = poly


def write_kml(path: str | Path, world: World, lines: Sequence[tuple[str, np.ndarray]],
              name: str = "mission") -> None:
    """Write threats of ``world`` and named ENU polylines ``lines`` as one KML document."""
    frame = world.frame
    root = ET.Element("kml", xmlns=_NS)
    doc = ET.SubElement(root, "Document")
    ET.SubElement(doc, "name").text = name
    for kind, color in _COLORS.items():
        _style(doc, kind, "ff" + color[2:], color, 1.0)
    for i, c in enumerate(_TRACK_COLORS):
        _style(doc, f"track{i}", c, None, 3.0)
    threats = ET.SubElement(doc, "Folder")
    ET.SubElement(threats, "name").text = "threats"
    ang = np.linspace(0, 2 * np.pi, 73)
    for t in world.threats:
        cx, cy, cz = t.center
        ring = np.stack([cx + t.radius * np.cos(ang), cy + t.radius * np.sin(ang), np.full_like(ang, t.top())], -1)
        pm = ET.SubElement(threats, "Placemark")
        ET.SubElement(pm, "name").text = f"{t.kind} {t.name}"
        ET.SubElement(pm, "styleUrl").text = f"#{t.kind}"
        poly = ET.SubElement(pm, "Polygon")
        ET.SubElement(poly, "extrude").text = "1"
        ET.SubElement(poly, "altitudeMode").text = "absolute"
        lr = ET.SubElement(ET.SubElement(poly, "outerBoundaryIs"), "LinearRing")
        ET.SubElement(lr, "coordinates").text = _coords(frame.to_geodetic(ring))
    tracks = ET.SubElement(doc, "Folder")
    ET.SubElement(tracks, "name").text = "paths and tracks"
    for i, (label, pts) in enumerate(lines):
        pts = np.asarray(pts, dtype=float).reshape(-1, 3)
        if len(pts) < 2:
            continue
        pm = ET.SubElement(tracks, "Placemark")
        ET.SubElement(pm, "name").text = label
        ET.SubElement(pm, "styleUrl").text = f"#track{i % len(_TRACK_COLORS)}"
        ls = ET.SubElement(pm, "LineString")
        ET.SubElement(ls, "altitudeMode").text = "absolute"
        ET.SubElement(ls, "coordinates").text = _coords(frame.to_geodetic(pts))
    ET.indent(root)
    write_text_atomic(path, '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n")
