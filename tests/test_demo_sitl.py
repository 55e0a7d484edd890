"""End to end: `mission-planner demo` as a user runs it -- real processes (sitl-sim, one
`follow` per follower), real UDP, real mission protocol -- and its report. Lock-step (the
default) everywhere but one paced `--realtime` case; in lock-step the report must be the same
on every run. The lock-step runs go two at a time in the background (``lockstep_runs``); the
paced one runs alone once they are done.

Bounds (see tests/test_follow_sitl.py for the follower's own): zero threat entries; every
follower >= 200 m from every threat surface (the paper's Table 3 figure); >= 50 m between any
two aircraft after the join; settled formation RMS (not in a threat's 500 m influence shell in
the last 45 s) <= 100 m (the follower test has 60 m over three turns; the scenarios turn far more,
with transients up to ~130 m at each turn); and the RMS over the whole flight after the
join <= 400 m: it includes every shell pass, where the paper's on/off APF deliberately takes
the follower out of its slot (by up to the shell depth) and the 12.5 s correction brings it back.
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mission_planner.procs import free_udp_port_block

sys.path.insert(0, str(Path(__file__).resolve().parent))
from demo_runs import LockstepRuns, no_child_outlived  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FORMATION_RMS_BOUND_M = 400.0     # every shell pass included: bounded by the shell depth
SETTLED_RMS_BOUND_M = 100.0       # settled, over a flight of many turns (the follower test: 60 m over 3)

#: scenario 1 with 3 followers runs twice in the determinism test (the default command, with the
#: form-up, and the same checks); the 1-follower runs of scenarios 2 and 3 are covered by their
#: 3-follower runs (each follower is judged alone) and by the follower's own end-to-end test
CASES = [("scenario2", 3, "px4", False),
         # scenario 3: its start is boxed in by a threat and the box's edge; the form-up's way in
         # turns on an arc to reach an orbit (docs/formation.md), the followers join there
         ("scenario3", 3, "px4", False),
         ("scenario1", 1, "px4", False), ("scenario1", 1, "ardupilot", False),
         ("scenario1", 1, "px4", True)]


def _demo_cmd(out: Path, scenario: str, followers: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mission_planner.cli", "demo", str(ROOT / "missions" / f"{scenario}.toml"),
            "--followers", str(followers), "--out", str(out), "--base-port", str(free_udp_port_block(followers + 1)),
            *extra]


def _demo(tmp_path: Path, out: Path, scenario: str, followers: int, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    r = subprocess.run(_demo_cmd(out, scenario, followers, *extra), capture_output=True, text=True,
                       timeout=600, cwd=tmp_path)
    print(r.stdout)
    assert r.returncode == 0, r.stderr[-3000:]
    return r, json.loads((out / "report.json").read_text())


def _check_report(report: dict, out: Path, scenario: str, followers: int, realtime: bool) -> None:
    """The demo's bounds: mission completed, no threat entry, every follower joined, clear of
    threats and of each other, in formation; the output files written."""
    assert report["clock"] == ("realtime" if realtime else "lockstep")
    assert report["mission_completed"] is True
    assert report["threat_entries"] == 0
    assert report["scenario"] == scenario and report["planner"] == "hybrid"
    assert report["leader"]["min_threat_distance_m"] > 0
    assert len(report["followers"]) == followers
    for f in report["followers"]:
        assert f["joined"], f
        assert f["min_threat_distance_m"] >= 200.0, f
        assert f["min_separation_m"] >= 50.0, f
        assert f["formation_rms_after_join_m"] <= FORMATION_RMS_BOUND_M, f
        assert f["formation_rms_settled_m"] is not None and f["formation_rms_settled_m"] <= SETTLED_RMS_BOUND_M, f
    for name in ("tracks.kml", "mission.plan", "report.json") + (("tracks.png", "forces.png") if followers == 1 else ()):
        assert (out / name).stat().st_size > 500, name
    if "timing" in report:      # the wall-clock timeline (demo --timeline): every phase, in order
        events = [e["event"] for e in report["timing"]["timeline"]]
        order = ["demo: run_demo", "demo: plan in hand, mission.plan written", "sitl-sim: arguments given",
                 "sitl-sim: ready", "demo: observer connected to every aircraft",
                 "demo: flight over (the leader at its last waypoint)", "sitl-sim: exited", "demo: report computed"]
        assert [events.index(e) for e in order] == sorted(events.index(e) for e in order), events
        assert sum(e.endswith(": exited") for e in events) == 1 + followers, events


def _extra(followers: int, flavour: str, realtime: bool) -> list[str]:
    extra = ["--flavour", flavour] + (["--no-plots"] if followers > 1 else [])  # drawing: the 1-follower runs
    # these cases measure the demo's own bounds; the default form-up (longer flights) has its
    # own end-to-end test (tests/test_formation_sitl.py)
    extra += ["--no-form-up"]
    if realtime:
        extra += ["--realtime", "--speedup", "20"]
    return extra


def _key(scenario: str, followers: int, flavour: str) -> str:
    return f"{scenario}-{followers}-{flavour}"


#: the determinism test's two runs: the default command (scenario 1, 3 followers, the form-up)
SAME_EVERY_RUN = ("scenario1", 3, "--no-plots")


@pytest.fixture(scope="module")
def lockstep_runs(request, tmp_path_factory):
    """Every selected lock-step demo of this module, started at once and run two at a time."""
    runs = LockstepRuns(tmp_path_factory.mktemp("demos"))
    here = [it for it in request.session.items if it.module is request.module]
    for it in here:
        params = getattr(getattr(it, "callspec", None), "params", {})
        if it.originalname == "test_demo_report" and not params["realtime"]:
            key = _key(params["scenario"], params["followers"], params["flavour"])
            runs.submit(key, lambda key=key, p=params: _demo_cmd(
                runs.out(key), p["scenario"], p["followers"], *_extra(p["followers"], p["flavour"], False)))
        elif it.originalname == "test_demo_lockstep_report_is_the_same_every_run":
            for k in range(2):
                key = f"same-every-run-{k}"
                runs.submit(key, lambda key=key: _demo_cmd(runs.out(key), *SAME_EVERY_RUN))
    yield runs
    runs.close()


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(1300)    # hang guards: a run's own subprocess timeout is 600 s, two at a time
@pytest.mark.parametrize("scenario, followers, flavour, realtime", CASES)
def test_demo_report(tmp_path, lockstep_runs, scenario, followers, flavour, realtime):
    if realtime:
        # paced by the wall clock: alone on the machine, as the other cases' runs have finished
        lockstep_runs.idle()
        out = tmp_path / "out"
        _, report = _demo(tmp_path, out, scenario, followers, *_extra(followers, flavour, True))
        assert no_child_outlived(out) == ""
    else:
        key = _key(scenario, followers, flavour)
        _, report = lockstep_runs.take(key)
        out = lockstep_runs.out(key)
    _check_report(report, out, scenario, followers, realtime)


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(1300)    # two demos
def test_demo_lockstep_report_is_the_same_every_run(lockstep_runs):
    """Same scenario, seed and follower count: the same report.json, apart from the wall-clock
    figures (``wall_time_s`` and the ``timing`` object), and the same follower logs until the
    first follower is stopped (after the flight, at a wall-clock moment). The two runs ran side
    by side, with the form-up: its decisions (arrival, followers on station, release) are taken
    at the observer's boundaries and its release reaches the followers at the next step."""
    reports, outs = [], []
    for k in range(2):
        _, report = lockstep_runs.take(f"same-every-run-{k}")
        out = lockstep_runs.out(f"same-every-run-{k}")
        assert set(report["timing"]) >= {"wall_time_s", "sim_per_wall", "plan_time_s"}
        assert report.pop("wall_time_s") == report.pop("timing")["wall_time_s"]
        reports.append(report)
        outs.append(out)
    _check_report(reports[0], outs[0], "scenario1", 3, False)
    assert reports[0]["leader"]["samples"] > 1000
    fu = reports[0]["form_up"]
    assert fu is not None and fu["reason"] == "every follower in its slot", fu
    assert fu["arrived_s"] < fu["ready_s"] <= fu["released_s"], fu
    assert reports[0]["form_up"] == reports[1]["form_up"]
    assert reports[0]["followers"] == reports[1]["followers"]
    assert reports[0] == reports[1]
    logs = [{p.name: list(csv.reader(p.open())) for p in sorted(out.glob("follower*.csv"))} for out in outs]
    assert sorted(logs[0]) == sorted(logs[1]) == [f"follower{i}.csv" for i in (1, 2, 3)]
    t_stop = min(float(rows[-1][0]) for log in logs for rows in log.values())
    assert t_stop > fu["released_s"] + 60.0       # the logs cover the flight after the form-up
    for name in logs[0]:
        flown = [[r for r in log[name][1:] if float(r[0]) <= t_stop] for log in logs]
        assert len(flown[0]) > 1000, name
        assert flown[0] == flown[1], name
