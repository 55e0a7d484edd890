"""Pop-up threats without a simulator: the schema, the announcement's encoding, the listener,
the replanner from an aircraft state, the hold, and the report's time-aware entry count."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mission_planner.cli import main
from mission_planner.mavlink.threats import (PAYLOAD_SIZE, PAYLOAD_TYPE, PopupAnnouncer, ThreatListener,
                                             announcement_for, decode, encode)
from mission_planner.planning.replan import replan_from_state
from mission_planner.popups import active_clearance, count_entries
from mission_planner.scenario import load_scenario
from mission_planner.world import AAA, Radar

sys.path.insert(0, str(Path(__file__).resolve().parent))
from popup_cases import GOAL, START, popup_scenario  # noqa: E402


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    d = tmp_path_factory.mktemp("popup")
    return {k: load_scenario(popup_scenario(d, *a, **kw)) for k, a, kw in
            (("radar", ("radar", 2000.0), {}), ("aaa", ("aaa", 1000.0), {}),
             ("block", ("radar", 0.0), {"block": True}))}


def test_popups_are_kept_apart_from_the_known_threats(cases):
    sc = cases["aaa"]
    assert [t.name for t in sc.world.threats] == ["K1"]
    assert len(sc.popups) == 1 and sc.popups[0].threat.name == "P1" and sc.popups[0].appears_at_s > 90
    assert isinstance(sc.popups[0].threat, AAA)
    assert [t.name for t in sc.full_world.threats] == ["K1", "P1"]
    # a pop-up over the goal is allowed: the leader must find out in flight and hold
    assert cases["block"].popups[0].threat.signed_distance(np.array(GOAL))[()] < 0


def test_bad_appears_at_s_names_file_and_field(tmp_path, capsys):
    path = popup_scenario(tmp_path, "radar", 1000.0)
    path.write_text(path.read_text().replace("appears_at_s = ", "appears_at_s = -"))
    assert main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: threats[1].appears_at_s: must be >= 0" in err, err


def test_announcement_round_trip_and_bad_payloads(cases):
    sc = cases["aaa"]
    t = sc.popups[0].threat
    a = announcement_for(t, sc.world.frame)
    body = encode(a)
    assert len(body) == PAYLOAD_SIZE == 42
    b = decode(list(body) + [0] * (128 - len(body)), len(body))
    assert b == replace(a, lat=b.lat, lon=b.lon, alt_amsl=b.alt_amsl, radius=b.radius, height=b.height)
    back = b.to_threat(sc.world.frame)
    assert isinstance(back, AAA) and back.name == t.name
    assert np.allclose(back.center, t.center, atol=0.05) and abs(back.height - t.height) < 1e-3
    for broken in (b"\x02" + body[1:], body[:1] + b"\x07" + body[2:], body[:20]):
        with pytest.raises(ValueError):
            decode(broken)


class _Msg:
    def __init__(self, body: bytes, ptype: int = PAYLOAD_TYPE) -> None:
        self.payload_type, self.payload_length = ptype, len(body)
        self.payload = list(body) + [0] * (128 - len(body))

    def get_type(self) -> str:
        return "TUNNEL"


class _Mav:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def tunnel_send(self, ts, tc, ptype, length, payload) -> None:
        assert (ts, tc, ptype) == (0, 0, PAYLOAD_TYPE)
        self.sent.append(bytes(payload[:length]))


def test_listener_keeps_the_first_copy_and_survives_garbage(cases):
    sc = cases["radar"]
    a = announcement_for(sc.popups[0].threat, sc.world.frame)
    heard = []
    lis = ThreatListener(heard.append)
    assert lis.offer(_Msg(b"\x09" * 43)) is None and lis.bad == 1
    assert lis.offer(_Msg(encode(a), ptype=7)) is None            # another payload type: not ours
    assert lis.offer(_Msg(encode(a))) is not None
    assert lis.offer(_Msg(encode(a))) is None                     # a repeat
    assert heard == [lis.known[a.threat_id]] and lis.copies == 2


def test_announcer_repeats_on_its_clock():
    mav = _Mav()
    a = announcement_for(Radar("X", (100.0, 200.0, 0.0), 500.0), load_scenario("scenario1").world.frame)
    ann = PopupAnnouncer(mav, [(a, 10.0)], repeats=3, interval_s=1.0)
    sent = [len(ann.tick(t)) for t in (9.0, 10.0, 10.5, 11.0, 12.0, 13.0, 14.0)]
    assert sent == [0, 1, 0, 0, 0, 0, 0] and len(mav.sent) == 3
    assert ann.first_sent_s == {"X": 10.0}


def _state_before(sc, distance_m: float):
    """Leader state on the straight route, ``distance_m`` short of the pop-up's surface."""
    t = sc.popups[0].threat
    d = np.array(GOAL) - np.array(START)
    d[2] = 0.0
    u = d / np.linalg.norm(d)
    p = np.array([START[0], START[1], 500.0])
    s = np.linspace(0.0, np.linalg.norm(d), 4000)
    pts = p + s[:, None] * u
    k = int(np.argmin(np.abs(t.signed_distance(pts) - distance_m)))
    return pts[k], 60.0 * u


@pytest.mark.parametrize("case", ["radar", "aaa"])
def test_replan_goes_around_the_popup_from_the_current_heading(cases, case):
    sc = cases[case]
    p, v = _state_before(sc, 1500.0)
    threats = sc.full_world.threats
    r = replan_from_state(sc, threats, p, v, seed=1)
    assert r.ok, r.reason
    wp = r.waypoints
    # first leg: straight ahead along the current heading (a turn the aircraft can fly)
    lead = wp[0] - p
    assert np.dot(lead[:2], v[:2]) / (np.linalg.norm(lead[:2]) * 60.0) > 0.999
    assert np.allclose(wp[-1], sc.goal)
    bare = replace(sc.full_world, buffer=0.0)
    path = np.vstack([p[None], wp])
    assert bare.segment_clearance(path[:-1], path[1:]).min() >= sc.planning_buffer - 1.0
    assert r.buffer_m == sc.planning_buffer and r.plan_ms > 0


def test_replan_too_close_relaxes_the_margin_and_says_so(cases):
    sc = cases["radar"]
    p, v = _state_before(sc, 300.0)          # inside buffer + formation margin (200 + 212 m)
    r = replan_from_state(sc, sc.full_world.threats, p, v, seed=1)
    assert r.ok and (r.buffer_m < sc.planning_buffer or not r.formation_aware), r
    assert "within" in r.reason


def test_no_path_gives_a_hold_clear_of_every_threat(cases):
    sc = cases["block"]
    p, v = _state_before(sc, 3000.0)
    r = replan_from_state(sc, sc.full_world.threats, p, v, seed=1)
    assert not r.ok and "goal" in r.reason
    c = r.hold_center
    loiter_r = 1.2 / sc.aircraft.kappa_max
    assert c is not None and sc.full_world.inflated(sc.planning_buffer + loiter_r).clearance(c[None])[0] > 0
    assert np.linalg.norm(c - p) < 3000.0


def test_entries_count_popups_only_from_their_appearance(cases):
    sc = cases["radar"]
    t_pop = sc.popups[0].appears_at_s
    centre = np.array(sc.popups[0].threat.center) + [0, 0, 100.0]
    outside = np.array([100.0, 100.0, 500.0])
    t = np.array([0.0, 1.0, 2.0, t_pop + 5.0, t_pop + 6.0])
    p = np.array([centre, outside, centre, centre, outside])   # inside P1 before and after T
    d = active_clearance(sc, t, p, mission_start_s=0.0)
    assert count_entries(d < 0) == 1 and np.isfinite(d[0])
    assert count_entries(active_clearance(sc, t, p, None) < 0) == 2


def test_track_entry_looks_along_the_track_and_straight_on_past_its_end(cases):
    from mission_planner.planning.replan import track_entry_m

    sc = cases["radar"]
    world = sc.full_world.inflated(sc.planning_buffer)
    pop = sc.popups[0].threat
    start = np.array(START)
    # the straight route north meets the buffered dome where its surface is `buffer` away
    d = track_entry_m(world, np.array([start, GOAL]), 9000.0)
    u = (np.array(GOAL) - start) / np.linalg.norm(np.array(GOAL) - start)
    surface = float(pop.signed_distance((start + u * d)[None])[0])
    assert d is not None and 0.0 < sc.planning_buffer - surface <= 10.0      # within one 10 m step
    assert track_entry_m(world, np.array([start, GOAL]), d - 50.0) is None     # not that far yet
    short = np.array([start, start + 100.0 * u])                                # straight on past the end
    assert abs(track_entry_m(world, short, 9000.0) - d) <= 10.0
    # a turn away before the dome: clear
    away = np.array([start, start + [0.0, 1000.0, 0.0], start + [-3000.0, 1000.0, 0.0]])
    assert track_entry_m(world, away, 3500.0) is None
    assert track_entry_m(world, start[None], 5000.0) is None


def test_interim_target_is_on_the_new_path_or_a_clear_hold(cases):
    from mission_planner.planning.replan import interim_target

    sc = cases["radar"]
    world = sc.full_world.inflated(sc.planning_buffer)
    p, v = np.array([START[0], START[1] + 2500.0, START[2]]), np.array([0.0, 60.0, 0.0])
    r = replan_from_state(sc, sc.full_world.threats, p, v, seed=1)
    idx, q = interim_target(world, p, r.waypoints, 150.0, heading=v)
    assert idx in (0, 1) and np.allclose(q, r.waypoints[idx])
    assert world.segment_clear_one(*p, *q) and world.clearance(q[None])[0] > 150.0
    inside = np.array(sc.popups[0].threat.center) + [0.0, 0.0, 100.0]
    idx, q = interim_target(world, p, np.array([inside, inside]), 150.0, heading=v)
    assert idx is None and world.clearance(q[None])[0] > 150.0
