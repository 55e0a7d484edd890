"""Campaign engine: grid parsing, the results table, local pool vs Dask (LocalCluster and an
external scheduler + worker on loopback), timeouts and failures, kill and resume, summary.

Runs are bounded by iterations (a wall budget makes the planner's result depend on the load), so
two executions of the same grid give the same rows apart from the timing columns. Lean on purpose:
one 20-run grid (plan + formation on a short mission) is the local-pool reference that a Dask
LocalCluster (one per module, its runner processes reused across tests), an external scheduler +
worker pair and a killed-and-resumed campaign must reproduce.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from mission_planner.campaign import (TIMING_COLUMNS, ResultStore, campaign_from_dict, execute,
                                      generated_scenarios, load_campaign, local_executor, run_campaign,
                                      scenario_to_toml, summarise)
from mission_planner.cli import main
from mission_planner.errors import InputError
from mission_planner.scenario import load_scenario

# a short mission (about 2.7 km) so that a formation run flies under a sim-minute
TINY = """name = "{name}"
[world]
size_m = [2400, 2400, 2500]
home = {{ lat = -35.363261, lon = 149.165230, alt_amsl_m = 584.0 }}
[mission]
start_m = [300, 300, 400]
goal_m = [2150, 2150, 550]
planning_buffer_m = 80
[formation]
offsets_m = [[150, -150, -150]]
[[threats]]
kind = "radar"
name = "R1"
center_m = [{cx}, {cy}, 0]
radius_m = 330
[[threats]]
kind = "aaa"
name = "A1"
center_m = [1600, 1500, 0]
radius_m = 220
height_m = 2000
"""


# shorter still (a 2.0-2.7 km path, a formation run flies 35-45 sim-s): the campaign grids' scenario
MINI = """name = "{name}"
[world]
size_m = [1700, 1700, 2500]
home = {{ lat = -35.363261, lon = 149.165230, alt_amsl_m = 584.0 }}
[mission]
start_m = [250, 250, 400]
goal_m = [1450, 1450, 500]
planning_buffer_m = 60
[formation]
offsets_m = [[120, -120, -120]]
[[threats]]
kind = "radar"
name = "R1"
center_m = [{cx}, {cy}, 0]
radius_m = 260
[[threats]]
kind = "aaa"
name = "A1"
center_m = [1150, 1000, 0]
radius_m = 120
height_m = 2000
"""


def _scenarios(folder: Path) -> Path:
    d = folder / "scen"
    d.mkdir(exist_ok=True)
    (d / "tiny_a.toml").write_text(TINY.format(name="tiny_a", cx=900, cy=1000))
    (d / "mini_a.toml").write_text(MINI.format(name="mini_a", cx=780, cy=820))
    (d / "mini_b.toml").write_text(MINI.format(name="mini_b", cx=850, cy=720))
    return d


def _campaign_file(folder: Path, seeds: int = 5, extra: str = "", scenarios: str = "scen/mini_a.toml") -> Path:
    """The contract grid: 2 planners x ``seeds`` x plan + formation (20 runs by default)."""
    _scenarios(folder)
    p = folder / "c.toml"
    p.write_text(f'name = "t"\nscenarios = ["{scenarios}"]\nplanners = ["rrt", "rrtstar"]\n'
                 f'kinds = ["plan", "formation"]\nseeds = {seeds}\niterations = 200\ntimeout_s = 300\n{extra}')
    return p


def _comparable(rows: list[dict]) -> dict[str, dict]:
    return {r["run_id"]: {k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows}


def _assert_same(a: list[dict], b: list[dict]) -> None:
    ca, cb = _comparable(a), _comparable(b)
    assert ca.keys() == cb.keys()
    for rid in ca:
        for k, v in ca[rid].items():
            w = cb[rid][k]
            if isinstance(v, float) and isinstance(w, float) and np.isnan(v) and np.isnan(w):
                continue
            assert v == w, (rid, k, v, w)


# ---------------------------------------------------------------------------- parsing (fast)
def test_grid_expansion_and_identity(tmp_path: Path) -> None:
    c = load_campaign(_campaign_file(tmp_path, seeds=3, scenarios="scen/mini_*.toml",
                                     extra='followers = [1, 2]\nlaws = ["paper", "smooth"]\n'))
    plan = [r for r in c.runs if r.kind == "plan"]
    form = [r for r in c.runs if r.kind == "formation"]
    assert len(plan) == 2 * 2 * 3 and len(form) == 2 * 2 * 3 * 2 * 2
    assert len({r.run_id for r in c.runs}) == len(c.runs)
    # identity: stable across parses, independent of the timeout and the campaign's name
    again = campaign_from_dict({"name": "other", "scenarios": [str(tmp_path / "scen" / "mini_a.toml")],
                                "planners": ["rrt"], "kinds": ["plan"], "seeds": [0], "iterations": 200,
                                "timeout_s": 5})
    assert again.runs[0].run_id in {r.run_id for r in plan}
    # the scenario's content is part of the identity
    (tmp_path / "scen" / "mini_a.toml").write_text(MINI.format(name="mini_a", cx=790, cy=820))
    changed = load_campaign(tmp_path / "c.toml")
    assert len({r.run_id for r in changed.runs} & {r.run_id for r in c.runs}) == len(c.runs) // 2


@pytest.mark.parametrize("text, field", [
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["rrt"]\nbogus = 1\n', "bogus"),
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["nope"]\n', "planners"),
    ('name = "x"\nscenarios = ["none/*.toml"]\nplanners = ["rrt"]\n', "scenarios[0]"),
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["rrt"]\nkinds = ["walk"]\n', "kinds"),
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["rrt"]\nseeds = 0\n', "seeds"),
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["rrt"]\nfollowers = [0]\n', "followers"),
    ('name = "x"\nlayouts = { family = "dense", count = 0 }\nplanners = ["rrt"]\n', "layouts.count"),
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["rrt"]\napf = { k0 = -1 }\n', "apf"),
    ('name = "x"\nscenarios = ["scen/*.toml"]\nplanners = ["rrt"]\ndemo = { form_up = "yes" }\n', "demo.form_up"),
])
def test_bad_campaign_file(tmp_path: Path, text: str, field: str, capsys) -> None:
    _scenarios(tmp_path)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        load_campaign(p)
    assert e.value.field == field and e.value.file == str(p)
    out = tmp_path / "out"
    assert main(["campaign", str(p), "--out", str(out)]) == 2
    assert f"{p}: {field}" in capsys.readouterr().err
    assert not out.exists()                      # nothing written


def test_generated_layouts_are_seeded_and_valid(tmp_path: Path) -> None:
    a = generated_scenarios("dense", 3, 7)
    b = generated_scenarios("dense", 3, 7)
    assert [scenario_to_toml(x) for x in a] == [scenario_to_toml(x) for x in b]
    assert scenario_to_toml(a[0]) != scenario_to_toml(a[1])
    assert scenario_to_toml(a[0]) != scenario_to_toml(generated_scenarios("dense", 1, 8)[0])
    for i, sc in enumerate(a):                    # the file form reloads to the same scenario
        p = tmp_path / f"l{i}.toml"
        p.write_text(scenario_to_toml(sc))
        back = load_scenario(p)
        assert len(back.world.threats) == len(sc.world.threats)
        np.testing.assert_array_equal(back.start, sc.start)
        assert [t.center for t in back.world.threats] == [t.center for t in sc.world.threats]


# ---------------------------------------------------------------------------- runs
def test_failure_and_timeout_are_recorded_and_the_campaign_goes_on(tmp_path: Path) -> None:
    _scenarios(tmp_path)

    def one(**kw) -> dict:
        return campaign_from_dict({"name": "f", "scenarios": ["scen/mini_a.toml"], "seeds": [0],
                                   "timeout_s": 60, **kw}, base=tmp_path).runs[0]

    ok = execute(one(planners=["rrt"], kinds=["plan"], iterations=200))
    assert ok["status"] == "ok" and ok["error"] == "" and ok["length_m"] > ok["straight_line_m"]
    assert ok["min_threat_distance_m"] >= 60.0            # the buffer holds
    assert ok["length_raw_m"] > 0 and ok["length_smooth_m"] > 0            # the bench's stages too
    plan = one(planners=["rrtstar"], kinds=["plan"], iterations=5)
    row = execute(plan)                                   # 5 iterations: no path
    assert row["status"] == "failed" and "no feasible path" in row["error"]
    assert row["run_id"] == plan.run_id and row["seed"] == 0 and row["kind"] == "plan"
    from mission_planner import campaign as campaign_mod
    warm = campaign_mod._runner()                         # the runner the plan runs used
    row = execute(one(planners=["rrtstar"], kinds=["formation"], iterations=200, timeout_s=0.05))
    assert row["status"] == "timeout" and "timeout" in row["error"] and "run killed" in row["error"]
    # not waited for: the runner was killed at the timeout (whatever the machine's load), and
    # the next run gets a fresh one
    assert not warm.alive() and getattr(campaign_mod._LOCAL, "runner", None) is None


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> tuple[Path, list[dict]]:
    """The reference: the contract grid on the local process pool."""
    folder = tmp_path_factory.mktemp("campaign")
    f = _campaign_file(folder)
    ex = local_executor(2)
    try:
        res = run_campaign(load_campaign(f), folder / "local", ex, progress=None)
    finally:
        ex.shutdown()
    return f, res.rows


@pytest.fixture(scope="module")
def dask_cluster():
    """One in-process LocalCluster (two worker threads) for the module: its start-up and its
    threads' runner processes are paid once. Yields ``(executor, client)``."""
    distributed = pytest.importorskip("distributed")
    from mission_planner.campaign import dask_executor

    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        ex, client = dask_executor(cluster.scheduler_address)
        try:
            yield ex, client
        finally:
            client.close()


@pytest.mark.slow
def test_local_pool_campaign_table_and_summary(local_run) -> None:
    f, rows = local_run
    c = load_campaign(f)
    assert len(rows) == len(c.runs) == 20
    assert {r["kind"] for r in rows} == {"plan", "formation"}
    assert [r["run_id"] for r in rows] == [s.run_id for s in c.runs]
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) >= 16
    for r in ok:
        assert r["length_m"] >= r["straight_line_m"] and r["wall_s"] > 0
        if r["kind"] == "formation":
            assert r["formation_rms_m"] is not None and r["off_min_threat_distance_m"] is not None
    s = summarise(rows, "t")
    g = next(g for g in s["groups"] if g["kind"] == "formation" and g["planner"] == "rrt"
             and g["scenario_set"] == "mini_a")
    v = [r["min_threat_distance_m"] for r in ok if r["kind"] == "formation" and r["planner"] == "rrt"]
    assert g["metrics"]["min_threat_distance_m"]["mean"] == pytest.approx(np.mean(v))
    assert g["metrics"]["min_threat_distance_m"]["p50"] == pytest.approx(np.median(v))


@pytest.mark.slow
def test_dask_local_cluster_gives_the_local_pool_rows(local_run, dask_cluster, tmp_path: Path) -> None:
    f, rows = local_run
    ex, _ = dask_cluster
    res = run_campaign(load_campaign(f), tmp_path / "dask", ex, progress=None)
    assert res.executed == 20 and {r["worker"] for r in res.rows} != {r["worker"] for r in rows}
    _assert_same(rows, res.rows)


@pytest.mark.slow
def test_external_dask_scheduler_and_worker_give_the_local_pool_rows(local_run, tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    f, rows = local_run
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
             "--no-dashboard", "--scheduler-file", str(sched_file)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 300
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "2",
             "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
             "--local-directory", str(tmp_path / "worker")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = tmp_path / "ext"
        r = subprocess.run([sys.executable, "-m", "mission_planner.cli", "campaign", str(f), "--out", str(out),
                            "--scheduler", address], capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr
        assert "campaign t: 20 runs" in r.stdout and (out / "summary.json").exists()
        assert (out / "length_gap.png").stat().st_size > 0 and (out / "min_threat_distance.png").exists()
    finally:
        for p in reversed(procs):        # no graceful shutdown to wait for: the results are in
            p.kill()                     # the table, the worker's runners die with its threads
            p.wait()
    ext = ResultStore(out).read()
    assert len(ext) == 20 and len(ResultStore(out).parts()) == 1
    assert not {r["worker"] for r in ext} & {r["worker"] for r in rows}
    _assert_same(rows, ext)


def _alive(pids: list[int]) -> list[int]:
    import psutil

    out = []
    for k in pids:
        try:
            if psutil.Process(k).status() != psutil.STATUS_ZOMBIE:
                out.append(k)
        except psutil.NoSuchProcess:
            pass
    return out


def _kill_when(f: Path, out: Path, log: Path, sig: int, ready: Callable[[], bool]) -> None:
    """Run the campaign CLI (one local worker), send ``sig`` once ``ready()``; check that what it
    started dies with it (pool worker, runner) and, for SIGTERM, that it said so and exited 130."""
    psutil = pytest.importorskip("psutil")
    err = open(log, "w")
    p = subprocess.Popen([sys.executable, "-m", "mission_planner.cli", "campaign", str(f), "--out", str(out),
                          "--workers", "1"], stdout=subprocess.DEVNULL, stderr=err)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 900
        while time.monotonic() < deadline and not ready():
            kids = [c.pid for c in psutil.Process(p.pid).children(recursive=True)] or kids
            time.sleep(0.05)
        kids = [c.pid for c in psutil.Process(p.pid).children(recursive=True)] or kids
        assert p.poll() is None, "the campaign ended before it was killed"
        p.send_signal(sig)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        err.close()
    if sig == signal.SIGTERM:                        # written what it had, said so, exit 130
        assert p.returncode == 130, log.read_text()[-2000:]
        assert "interrupted" in log.read_text()
    deadline = time.monotonic() + 30                 # nothing it started outlives it
    while time.monotonic() < deadline and _alive(kids):
        time.sleep(0.1)
    assert kids and not _alive(kids)


@pytest.mark.slow
def test_killed_campaign_resumes_with_only_the_missing_runs(local_run, dask_cluster, tmp_path: Path) -> None:
    """SIGTERM mid-way, a re-run SIGKILLed mid-way, a third run completes: each computes only the
    runs not in the table, never one twice, and the result is the local pool's."""
    import pyarrow.parquet as pq

    f, reference = local_run
    out = tmp_path / "out"
    store = ResultStore(out)
    c = load_campaign(f)

    def ids_in_parts() -> list[str]:
        return [i for p in store.parts() for i in pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist()]

    _kill_when(f, out, tmp_path / "term.txt", signal.SIGTERM, lambda: len(store.done_ids()) >= 3)
    first = {r["run_id"]: r for r in store.read()}
    assert 3 <= len(first) < len(c.runs)
    _kill_when(f, out, tmp_path / "kill.txt", signal.SIGKILL, lambda: len(store.done_ids()) > len(first))
    second = {r["run_id"]: r for r in store.read()}
    assert len(first) < len(second) < len(c.runs)
    assert not list(store.dir.glob(".*"))            # no half-written part left behind
    ids = ids_in_parts()
    assert len(ids) == len(set(ids))                 # the re-run recomputed none of the first's runs
    assert all(second[k]["started_unix"] == r["started_unix"] for k, r in first.items())
    assert main(["campaign", str(f), "--out", str(out), "--summary-only"]) == 0   # runs nothing
    assert json.loads((out / "summary.json").read_text())["runs"] == len(second)
    assert set(ids_in_parts()) == set(second)
    executed: list[str] = []
    ex, _ = dask_cluster
    res = run_campaign(c, out, ex, progress=None, on_row=lambda r: executed.append(r["run_id"]))
    assert res.skipped == len(second) and res.executed == len(c.runs) - len(second)
    assert sorted(executed) == sorted(s.run_id for s in c.runs if s.run_id not in second)
    after = {r["run_id"]: r for r in store.read()}
    assert len(after) == len(c.runs)
    for rid, r in second.items():                    # never recomputed
        assert after[rid]["started_unix"] == r["started_unix"]
    _assert_same(reference, res.rows)                # three sessions, two executors: the same rows


@pytest.mark.slow
def test_bench_is_a_front_end_of_the_engine(tmp_path: Path, capsys) -> None:
    """`bench --out DIR`: its runs are plan rows of the table, its JSON the bench's own numbers,
    and a re-run computes nothing."""
    from dataclasses import asdict

    from mission_planner.planning.bench import Task, run_task

    _scenarios(tmp_path)
    sc = str(tmp_path / "scen" / "mini_a.toml")
    out, js = tmp_path / "bench", tmp_path / "b.json"
    argv = ["bench", sc, "--runs", "2", "--iterations", "200", "--planners", "rrt,rrtstar", "--workers", "1",
            "--out", str(out), "--json", str(js)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "Table 4" in text and "mini_a" in text
    rows = ResultStore(out).read()
    assert len(rows) == 4 and {(r["kind"], r["campaign"]) for r in rows} == {("plan", "bench")}
    doc = json.loads(js.read_text())
    timing = {"first_time_s", "time_s", "first_cpu_s"}
    direct = [asdict(run_task(Task(sc, p, s, None, 200))) for p in ("rrt", "rrtstar") for s in (0, 1)]
    assert [{k: v for k, v in r.items() if k not in timing} for r in doc["runs"]] == \
        [{k: v for k, v in r.items() if k not in timing} for r in direct]
    assert [r["runs"] for r in doc["records"]] == [2, 2]
    parts = ResultStore(out).parts()
    assert main(argv) == 0                           # everything in the table: nothing computed
    assert ResultStore(out).parts() == parts and json.loads(js.read_text())["runs"] == doc["runs"]


@pytest.mark.slow
@pytest.mark.sitl
def test_demo_run_as_a_campaign_task(tmp_path: Path) -> None:
    """One closed-loop run (SITL + follower process on their own free ports) as one row."""
    _scenarios(tmp_path)
    c = campaign_from_dict({"name": "d", "scenarios": ["scen/tiny_a.toml"], "planners": ["hybrid"],
                            "kinds": ["demo"], "seeds": [1], "iterations": 300, "timeout_s": 600},
                           base=tmp_path)
    row = execute(c.runs[0])
    assert row["status"] == "ok", row["error"]
    assert row["kind"] == "demo" and row["followers"] == 1 and row["mission_completed"]
    assert row["sim_time_s"] > 0 and row["length_m"] > row["straight_line_m"]
    # a 2.7 km mission is over before the follower has climbed to join: the leader's numbers
    assert row["threat_entries"] == 0 and row["leader_min_threat_distance_m"] > 0
    assert row["min_threat_distance_m"] is not None
