"""Scenario files: the bundled ones load; every kind of bad input is one clear line, exit 2."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission_planner.cli import main
from mission_planner.errors import InputError
from mission_planner.scenario import load_scenario
from mission_planner.world import World

MISSIONS = Path(__file__).resolve().parent.parent / "missions"
SCENARIOS = sorted(MISSIONS.glob("scenario*.toml"))
GOOD = (MISSIONS / "scenario1.toml").read_text()


PAPER_SCENARIOS = [MISSIONS / f"scenario{i}.toml" for i in (1, 2, 3)]


def test_three_bundled_scenarios_block_the_straight_line():
    assert set(PAPER_SCENARIOS) <= set(SCENARIOS)
    for path in PAPER_SCENARIOS:
        sc = load_scenario(path)
        assert sc.straight_line_length() == pytest.approx(16173, abs=5)
        assert not sc.world.segment_clear(sc.start, sc.goal)[0]
        assert sc.world.clearance(np.vstack([sc.start, sc.goal])).min() > 0
        assert sc.aircraft.kappa_max == pytest.approx(1 / 367, rel=0.01)
        assert sc.offsets.shape == (1, 3)


def test_scenario3_is_the_densest():
    counts = []
    for path in PAPER_SCENARIOS:
        sc = load_scenario(path)
        w = sc.world
        counts.append(sum(not World(w.size, (t,), w.home, w.buffer).segment_clear(sc.start, sc.goal)[0]
                          for t in w.threats))
    assert counts[2] == max(counts) and counts[2] >= 3


def _edit(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


BAD = {
    "unknown kind": (_edit('kind = "aaa"', 'kind = "laser"'), "threats[1].kind"),
    "negative radius": (_edit("radius_m = 1900", "radius_m = -5"), "threats[0].radius_m"),
    "zero height": (_edit("height_m = 4200", "height_m = 0"), "threats[1].height_m"),
    "missing start": (_edit("start_m = [1500, 2000, 800]\n", ""), "mission.start_m"),
    "missing world": (_edit("[world]", "[wrld]"), "world"),
    "start outside box": (_edit("start_m = [1500, 2000, 800]", "start_m = [-10, 2000, 800]"), "mission.start_m"),
    "goal above box": (_edit("goal_m = [9210, 16200, 1500]", "goal_m = [9210, 16200, 6000]"), "mission.goal_m"),
    "start inside threat": (_edit("start_m = [1500, 2000, 800]", "start_m = [3592, 4909, 800]"), "mission.start_m"),
    "goal inside buffer only": (_edit("goal_m = [9210, 16200, 1500]", "goal_m = [9953, 13919, 100]"), "mission.goal_m"),
    "vector of 2": (_edit("start_m = [1500, 2000, 800]", "start_m = [1500, 2000]"), "mission.start_m"),
    "string radius": (_edit("radius_m = 1900", 'radius_m = "big"'), "threats[0].radius_m"),
    "unknown aircraft field": (_edit("cruise_mps = 60", "cruise_mps = 60\nwingspan_m = 3"), "aircraft.wingspan_m"),
    "cruise above max": (_edit("cruise_mps = 60", "cruise_mps = 90"), "aircraft.cruise_mps"),
    "bad latitude": (_edit("lat = -35.363261", "lat = -135.0"), "world.home.lat"),
    "bad offset": (_edit("offsets_m = [[150, -150, -150]]", "offsets_m = [[150, -150]]"), "formation.offsets_m[0]"),
    "negative buffer": (_edit("planning_buffer_m = 200", "planning_buffer_m = -1"), "mission.planning_buffer_m"),
    "not toml": ("this is [not toml", "not valid TOML"),
    "duplicate name": (_edit('name = "A1"', 'name = "R1"'), "threats[1].name"),
}

# A misspelt or newer key in any table is refused: the file would mean something else.
UNKNOWN_KEYS = {
    "top level": (_edit('name = "scenario1"', 'name = "scenario1"\nauthor = "me"'), "author",
                  "name, description, world, mission, aircraft, formation, threats"),
    "world": (_edit("size_m = [15000, 20000, 5000]", "size_m = [15000, 20000, 5000]\nterrain = 1"),
              "world.terrain", "size_m, home"),
    "world.home": (_edit("alt_amsl_m = 584.0", "alt_amsl_m = 584.0, alt_m = 3"), "world.home.alt_m",
                   "lat, lon, alt_amsl_m"),
    "mission": (_edit("planning_buffer_m = 200", "planning_buffer_m = 200\nbuffer_m = 300"),
                "mission.buffer_m", "start_m, goal_m, planning_buffer_m"),
    "aircraft": (_edit("cruise_mps = 60", "cruise_mps = 60\ncruise_speed = 70"), "aircraft.cruise_speed",
                 "cruise_mps, min_speed_mps"),
    "formation": (_edit("[formation]", "[formation]\nspacing_m = 50"), "formation.spacing_m", "offsets_m"),
    "formation.followers": (_edit("offsets_m = [[150, -150, -150]]",
                                  "[[formation.followers]]\noffset_m = [1, 2, 3]\nslot = 2"),
                            "formation.followers[0].slot", "offset_m, aircraft"),
    "formation.followers.aircraft": (
        _edit("offsets_m = [[150, -150, -150]]", "[[formation.followers]]\noffset_m = [1, 2, 3]\n"
              "[formation.followers.aircraft]\ncruise = 50"),
        "formation.followers[0].aircraft.cruise", "cruise_mps, min_speed_mps"),
    "radar": (_edit("radius_m = 1900", "radius_m = 1900\nappears_at = 60"), "threats[0].appears_at",
              "kind, name, center_m, radius_m, appears_at_s"),
    "radar with a height": (_edit("radius_m = 1900", "radius_m = 1900\nheight_m = 3000"),
                            "threats[0].height_m", "kind, name, center_m, radius_m, appears_at_s"),
    "aaa": (_edit("height_m = 4200", "height_m = 4200\nradius = 5"), "threats[1].radius",
            "kind, name, center_m, radius_m, height_m"),
}


@pytest.mark.parametrize("case", sorted(UNKNOWN_KEYS))
def test_unknown_keys_in_every_table_are_refused(case, tmp_path, capsys):
    text, field, known = UNKNOWN_KEYS[case]
    path = tmp_path / "typo.toml"
    path.write_text(text)
    assert main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {field}: unknown field (known: {known}" in err, err
    assert len(err.strip().splitlines()) == 1


def test_bundled_scenarios_by_name_from_any_folder(tmp_path, monkeypatch, capsys):
    from mission_planner.scenario import bundled_scenarios, resolve_scenario
    monkeypatch.chdir(tmp_path)                           # nothing here: names are not paths
    bundled = bundled_scenarios()
    assert sorted(bundled) == [p.stem for p in SCENARIOS]
    assert resolve_scenario("scenario2") == resolve_scenario("scenario2.toml") == bundled["scenario2"]
    assert load_scenario("scenario3").name == "scenario3"
    own = tmp_path / "scenario1.toml"                      # a file of that name here wins
    own.write_text(GOOD.replace('name = "scenario1"', 'name = "mine"'))
    assert resolve_scenario("scenario1.toml").resolve() == own.resolve()
    assert resolve_scenario("scenario1") == bundled["scenario1"]
    assert main(["scenario", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "threats", "description"] and len(lines) == 1 + len(SCENARIOS)
    for line, path in zip(lines[1:], SCENARIOS):
        sc = load_scenario(path)
        assert line.split()[:2] == [sc.name, str(len(sc.world.threats))] and line.endswith(sc.description)


@pytest.mark.parametrize("arg, says", [("scenario9", "unknown scenario 'scenario9'"),
                                       ("nope.toml", "nope.toml: no such file"),
                                       ("sub/scenario1.toml", "sub/scenario1.toml: no such file")])
def test_unknown_scenario_names_the_bundled_ones(arg, says, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for argv in (["scenario", "check", arg], ["plan", arg, "-o", "out.json"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert says in err and "scenario1, scenario2, scenario3" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenarios_name_file_and_field(case, tmp_path):
    text, field = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_scenario(path)
    assert str(path) in str(err.value) and field in str(err.value)


def test_cli_bad_input_is_one_line_exit_2_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_bytes(b"\xff\xfe garbage")
    out = tmp_path / "view.png"
    r = subprocess.run([sys.executable, "-m", "mission_planner.cli", "scenario", "show", str(path), "-o", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and str(path) in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()
    assert main(["scenario", "check", str(tmp_path / "missing.toml")]) == 2


def test_check_and_show(tmp_path, capsys):
    assert main(["scenario", "check", str(SCENARIOS[0])]) == 0
    assert "blocked by 2 threat(s): R1, A1" in capsys.readouterr().out
    out = tmp_path / "view.png"
    assert main(["scenario", "show", str(SCENARIOS[2]), "-o", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert [p.name for p in tmp_path.iterdir()] == ["view.png"]   # no temp file left behind


def test_vector_options_may_start_with_a_minus_sign():
    from mission_planner.cli import attach_negative_values
    assert attach_negative_values(["follow", "--offset", "-150,-150,-150", "--rate", "5"]) == \
        ["follow", "--offset=-150,-150,-150", "--rate", "5"]
    assert attach_negative_values(["--offset", "--rate"]) == ["--offset", "--rate"]


def test_stale_editable_install_falls_back_to_the_source_tree(monkeypatch):
    """An editable install made before missions/ became a package cannot import it: the source
    tree's folder (found from the package's own file, not the current folder) serves instead."""
    from mission_planner import scenario
    monkeypatch.setattr(scenario, "BUNDLED_PACKAGE", "mission_planner._no_such_package")
    assert scenario.bundled_dir().resolve() == MISSIONS.resolve()
    assert sorted(scenario.bundled_scenarios()) == [p.stem for p in SCENARIOS]


# ------------------------------------------------------------------ heterogeneous followers
_FOLLOWER = "[[formation.followers]]\noffset_m = [{x}, -150, -150]\n"
_FOLLOWERS_BAD = {
    "both forms": (_edit("offsets_m = [[150, -150, -150]]",
                         "offsets_m = [[150, -150, -150]]\n" + _FOLLOWER.format(x=150)),
                   "formation.followers: give either offsets_m or [[formation.followers]], not both"),
    "nine followers": (_edit("offsets_m = [[150, -150, -150]]",
                             "".join(_FOLLOWER.format(x=150 * k) for k in range(9))),
                       "formation.followers: at most 8 followers, got 9"),
    "nine offsets": (_edit("offsets_m = [[150, -150, -150]]", "offsets_m = [" + ", ".join(
        f"[{150 * k}, -150, -150]" for k in range(9)) + "]"), "formation.offsets_m: at most 8"),
    "missing offset": (_edit("offsets_m = [[150, -150, -150]]", _FOLLOWER.format(x=1) +
                             "[[formation.followers]]\n[formation.followers.aircraft]\ncruise_mps = 50\n"),
                       "formation.followers[1].offset_m: missing field"),
    "cruise above its max": (_edit("offsets_m = [[150, -150, -150]]", _FOLLOWER.format(x=1) +
                                   "[formation.followers.aircraft]\ncruise_mps = 85\n"),
                             "formation.followers[0].aircraft.cruise_mps: cruise_mps 85 must lie"),
    "negative bank": (_edit("offsets_m = [[150, -150, -150]]", _FOLLOWER.format(x=1) +
                            "[formation.followers.aircraft]\nmax_bank_deg = -5\n"),
                      "formation.followers[0].aircraft.max_bank_deg: must be > 0"),
    "not a table": (_edit("offsets_m = [[150, -150, -150]]", "followers = [1, 2]"),
                    "formation.followers: must be an array of tables"),
}


@pytest.mark.parametrize("case", sorted(_FOLLOWERS_BAD))
def test_bad_follower_entries_exit_2_naming_file_and_key(case, tmp_path, capsys):
    text, expected = _FOLLOWERS_BAD[case]
    path = tmp_path / "f.toml"
    path.write_text(text)
    assert main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {expected}" in err, err


def test_heterogeneous_followers_override_the_leaders_aircraft():
    sc = load_scenario(MISSIONS / "scenario4.toml")
    assert sc.offsets.shape == (3, 3)
    slow, fast, heavy = (sc.aircraft_of(i) for i in range(3))
    assert (slow.cruise_mps, slow.max_speed_mps, slow.max_bank_deg) == (50, 65, 35)
    assert slow.max_climb_mps == sc.aircraft.max_climb_mps          # not overridden: the leader's
    assert fast.min_speed_mps == 50 and heavy.max_climb_mps == 6
    assert sc.aircraft_of(3) == sc.aircraft                         # an extra follower: the leader's
    # the leader flies a speed all can hold: band 50..65, 7.5 m/s headroom each side
    speed = sc.formation_speed()
    assert speed.feasible and speed.speed_mps == pytest.approx(57.5)
    assert sc.formation_speed(0).speed_mps == sc.aircraft.cruise_mps
    # and the mission tells the autopilot so
    from mission_planner.mission import MAV_CMD_DO_CHANGE_SPEED, mission_for_scenario
    m = mission_for_scenario(np.vstack([sc.start, sc.goal]), sc)
    assert [it.param2 for it in m.items if it.command == MAV_CMD_DO_CHANGE_SPEED] == [57.5]


def test_formation_speed_says_why_when_no_speed_fits():
    from mission_planner.scenario import AircraftLimits, formation_speed
    lead = AircraftLimits()
    slow = AircraftLimits(cruise_mps=35, min_speed_mps=25, max_speed_mps=40)
    s = formation_speed(lead, [AircraftLimits(), slow])
    assert not s.feasible and s.speed_mps == lead.cruise_mps
    assert "follower 2 flies at most 40 m/s" in s.note and "the leader at least 45 m/s" in s.note


def test_formation_envelope_keeps_every_slot_flyable():
    from mission_planner.scenario import formation_envelope
    sc = load_scenario(MISSIONS / "scenario1.toml")
    env = formation_envelope(sc)
    # slot 150 m to the side at 60 m/s: the inner one must not drop below 45 m/s -> R >= 600 m
    assert 1.0 / env.kappa_max == pytest.approx(600.0, rel=1e-6)
    assert formation_envelope(sc, 0) == sc.aircraft
    het = load_scenario(MISSIONS / "scenario4.toml")
    e4 = formation_envelope(het)
    # the slow follower outside a turn may fly at most 65 m/s: R >= 150 * 57.5 / 7.5 = 1150 m
    assert 1.0 / e4.kappa_max == pytest.approx(1150.0, rel=1e-6)
    assert (e4.cruise_mps, e4.max_climb_mps, e4.max_sink_mps) == (57.5, 6, 7)


def test_generated_layouts_are_written_into_a_folder_made_for_them(tmp_path):
    """``write_layouts`` makes its folder (nested too) and writes scenarios that load."""
    from mission_planner.layouts import write_layouts

    paths = write_layouts([("dense", 1), ("corridor", 1)], tmp_path / "new" / "deeper", first_seed=3)
    assert [p.name for p in paths] == ["dense-3.toml", "corridor-3.toml"]
    for p in paths:
        assert load_scenario(p).world.threats
