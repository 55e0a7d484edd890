"""KML export: well-formed, threats and tracks present, coordinates round-trip to ENU."""
import xml.etree.ElementTree as ET

import numpy as np

from mission_planner.kml import write_kml
from mission_planner.scenario import load_scenario

NS = {"k": "http://www.opengis.net/kml/2.2"}


def test_kml_has_threats_and_tracks_that_round_trip(tmp_path):
    sc = load_scenario("missions/scenario2.toml")
    track = np.linspace(sc.start, sc.goal, 50)
    out = tmp_path / "t.kml"
    write_kml(out, sc.world, [("leader", track), ("empty", track[:1])], name="t")
    root = ET.parse(out).getroot()
    names = [e.text for e in root.iterfind(".//k:Placemark/k:name", NS)]
    assert names == [f"{t.kind} {t.name}" for t in sc.world.threats] + ["leader"]
    coords = root.findall(".//k:LineString/k:coordinates", NS)[0].text.split()
    lla = np.array([[float(c.split(",")[1]), float(c.split(",")[0]), float(c.split(",")[2])] for c in coords])
    assert np.max(np.abs(sc.world.frame.to_enu(lla) - track)) < 0.1
    assert [p.name for p in tmp_path.iterdir()] == ["t.kml"]
