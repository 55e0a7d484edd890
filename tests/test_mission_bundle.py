"""The bundled planned missions (``missions/scenarioN.plan`` / ``.waypoints``) are good missions:
both files parse, round-trip and hold the same mission; the path they fly starts at the start,
ends at the goal, keeps the planning buffer from every threat, climbs and sinks within the
aircraft's limits and stays in the box; and it is as long as a fresh plan (within a tolerance).

No byte compare with a fresh plan: the planner's exact numbers move with a NumPy/SciPy upgrade
without telling anything about correctness. ``mission-planner regen-missions`` rewrites the bundle
(``--check`` lists the files that differ from a fresh plan).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission_planner.mission import MAV_CMD_NAV_WAYPOINT, Mission
from mission_planner.mission_files import read_mission, write_mission
from mission_planner.scenario import Scenario, bundled_dir, bundled_scenarios, load_scenario

BIN = Path(sys.executable).parent
#: fresh plan vs bundle: the improved planner's length spread over seeds at 3000 iterations is
#: well under this (bench: within 0.2 % of the best known on average)
LENGTH_TOLERANCE = 0.03
#: lat/lon are stored in 1e-7 degrees (~1 cm): a path touching the buffer may cross it by that
QUANTUM_M = 1.0


def _mp(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "mission-planner"), *argv], capture_output=True, text=True,
                          timeout=timeout)


def _same_items(a: Mission, b: Mission) -> None:
    assert len(a.items) == len(b.items)
    for x, y in zip(a.items, b.items):
        assert (x.frame, x.command, x.x, x.y) == (y.frame, y.command, y.x, y.y), (x, y)
        np.testing.assert_allclose([x.z, *x.params], [y.z, *y.params], atol=1e-3)


def path_enu(mission: Mission, sc: Scenario) -> np.ndarray:
    """The NAV_WAYPOINT items as (W, 3) ENU metres of the scenario's frame."""
    home = mission.home or sc.home
    lla = np.array([[it.lat, it.lon, it.z + home.alt] for it in mission.items
                    if it.command == MAV_CMD_NAV_WAYPOINT])
    return np.atleast_2d(sc.world.frame.to_enu(lla))


def check_flyable(path: np.ndarray, sc: Scenario) -> float:
    """Assert the path is a flyable leader path for ``sc``; returns its length (m)."""
    ac = sc.aircraft
    np.testing.assert_allclose(path[0], sc.start, atol=QUANTUM_M)
    np.testing.assert_allclose(path[-1], sc.goal, atol=QUANTUM_M)
    w = sc.world.inflated(max(sc.planning_buffer - QUANTUM_M, 0.0))
    assert np.all(w.segment_clear(path[:-1], path[1:])), "a leg enters a threat's planning buffer"
    assert np.all(sc.world.in_box(path))
    d = np.diff(path, axis=0)
    h = np.hypot(d[:, 0], d[:, 1])
    assert np.all(d[:, 2] <= h * ac.climb_gradient + 0.01), "climbs too steeply"
    assert np.all(-d[:, 2] <= h * ac.sink_gradient + 0.01), "sinks too steeply"
    length = float(np.linalg.norm(d, axis=1).sum())
    assert sc.straight_line_length() <= length <= 1.5 * sc.straight_line_length()
    return length


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> Path:
    """A folder with the bundled TOMLs and their missions planned afresh by ``regen-missions``."""
    d = tmp_path_factory.mktemp("fresh")
    for path in bundled_scenarios().values():
        shutil.copy(path, d / path.name)
    r = _mp("regen-missions", "--dir", str(d))
    assert r.returncode == 0, r.stderr
    return d


def test_every_bundled_scenario_has_both_mission_files():
    names = sorted(bundled_scenarios())
    assert names == sorted(p.stem for p in bundled_dir().glob("scenario*.toml")) and len(names) >= 3
    for name in names:
        for suffix in (".plan", ".waypoints"):
            assert (bundled_dir() / f"{name}{suffix}").is_file(), f"{name}{suffix}"


@pytest.mark.parametrize("name", sorted(bundled_scenarios()))
def test_bundled_files_parse_round_trip_and_agree(name, tmp_path):
    plan, wpl = (read_mission(bundled_dir() / f"{name}{s}") for s in (".plan", ".waypoints"))
    _same_items(plan, wpl)
    assert plan.home is not None and wpl.home is not None
    for m, suffix in ((plan, ".plan"), (wpl, ".waypoints")):
        out = tmp_path / f"again{suffix}"
        write_mission(m, out)
        _same_items(read_mission(out), m)


@pytest.mark.slow                     # plans every bundled scenario (3000 iterations each)
@pytest.mark.parametrize("name", sorted(bundled_scenarios()))
def test_bundled_missions_are_flyable_and_as_short_as_a_fresh_plan(name, fresh):
    sc = load_scenario(name)
    bundled = check_flyable(path_enu(read_mission(bundled_dir() / f"{name}.plan"), sc), sc)
    again = check_flyable(path_enu(read_mission(fresh / f"{name}.plan"), sc), sc)
    assert abs(bundled - again) <= LENGTH_TOLERANCE * again, (bundled, again)


def test_plan_command_writes_mission_files(tmp_path):
    wpl, plan = tmp_path / "m.waypoints", tmp_path / "m.plan"
    r = _mp("plan", "scenario2", "--seed", "5", "--iterations", "3000", "-o", str(wpl), "-o", str(plan))
    assert r.returncode == 0, r.stderr
    sc = load_scenario("scenario2")
    a, b = read_mission(plan), read_mission(wpl)
    _same_items(a, b)
    length = check_flyable(path_enu(a, sc), sc)
    bundled = check_flyable(path_enu(read_mission(bundled_dir() / "scenario2.plan"), sc), sc)
    assert abs(length - bundled) <= LENGTH_TOLERANCE * bundled, (length, bundled)


@pytest.mark.slow
def test_regen_check_reports_only_the_stale_file(fresh, tmp_path):
    for f in fresh.glob("scenario1.*"):
        shutil.copy(f, tmp_path / f.name)
    (tmp_path / "scenario1.plan").write_text("{}")
    r = _mp("regen-missions", "--check", "--dir", str(tmp_path))
    assert r.returncode == 1
    assert "stale:" in r.stdout and "scenario1.plan" in r.stdout and "waypoints" not in r.stdout
    assert (tmp_path / "scenario1.plan").read_text() == "{}"          # --check writes nothing
