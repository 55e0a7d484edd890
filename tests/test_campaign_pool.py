"""A campaign survives a pool worker that dies: the runs in flight are retried alone on a fresh
pool, and only a run that breaks the pool by itself is recorded ``failed``.

The scheduling is checked on a fake executor (which run "kills" the pool is then exact); one test
kills a real worker process of the real local pool mid-campaign.
"""
from __future__ import annotations

import os
import signal
from concurrent.futures import Executor, Future
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest

from mission_planner import campaign as cm
from mission_planner.campaign import campaign_from_dict, load_campaign, local_executor, run_campaign

MINI = """name = "m"
[world]
size_m = [1700, 1700, 2500]
home = { lat = -35.363261, lon = 149.165230, alt_amsl_m = 584.0 }
[mission]
start_m = [250, 250, 400]
goal_m = [1450, 1450, 500]
planning_buffer_m = 60
[[threats]]
kind = "radar"
name = "R1"
center_m = [780, 820, 0]
radius_m = 260
"""


def _campaign(tmp_path: Path, seeds: int) -> Path:
    (tmp_path / "m.toml").write_text(MINI)
    p = tmp_path / "c.toml"
    p.write_text(f'name = "p"\nscenarios = ["m.toml"]\nplanners = ["rrt"]\nkinds = ["plan"]\n'
                 f'seeds = {seeds}\niterations = 150\ntimeout_s = 120\n')
    return p


class FakePool(Executor):
    """Runs ``fake_execute`` at once; a poisoned seed breaks the pool for every run in it, as a
    dying worker breaks a ``ProcessPoolExecutor``."""

    def __init__(self, poison: set[int], log: list, workers: int = 2) -> None:
        self.poison, self.log, self._max_workers = poison, log, workers
        self.pending: list[tuple[Future, cm.RunSpec]] = []
        self.broken = False

    def submit(self, fn, spec):  # noqa: ANN001
        if self.broken:
            raise BrokenProcessPool("pool is broken")
        f: Future = Future()
        f.set_running_or_notify_cancel()
        self.pending.append((f, spec))
        self.log.append(("submit", spec.seed, len(self.pending)))
        if len(self.pending) >= self._max_workers or spec.seed in self.poison:
            self._settle()
        return f

    def _settle(self) -> None:
        if any(s.seed in self.poison for _, s in self.pending):
            self.broken = True
            for f, _ in self.pending:
                f.set_exception(BrokenProcessPool("a worker died"))
        else:
            for f, s in self.pending:
                f.set_result(cm._coerce({**s.params(), "status": "ok", "error": "", "length_m": 1.0}))
        self.pending = []

    def respawn(self) -> "FakePool":
        self.log.append(("respawn",))
        return FakePool(self.poison, self.log, self._max_workers)

    def shutdown(self, wait: bool = True, **kw) -> None:  # noqa: ARG002
        self._settle() if self.pending else None


# FakePool is not a ProcessPoolExecutor: give the scheduler its window rule anyway
@pytest.fixture(autouse=True)
def _fake_is_pool(monkeypatch):
    monkeypatch.setattr(cm, "ProcessPoolExecutor", (cm.ProcessPoolExecutor, FakePool))


def test_only_the_run_that_kills_the_pool_fails(tmp_path: Path) -> None:
    c = load_campaign(_campaign(tmp_path, seeds=9))
    log: list = []
    ex = FakePool(poison={4}, log=log)
    res = run_campaign(c, tmp_path / "out", ex, progress=None, flush_s=0.01)
    by_seed = {r["seed"]: r for r in res.rows}
    assert len(res.rows) == 9 and res.executed == 9
    assert by_seed[4]["status"] == "failed" and "worker process died" in by_seed[4]["error"]
    assert all(r["status"] == "ok" for s, r in by_seed.items() if s != 4)
    assert log.count(("respawn",)) == 2          # the shared break, then seed 4's own
    assert [e[1] for e in log if e[0] == "submit"].count(4) == 2     # once with others, once alone
    # resuming runs nothing: the failed row is a result, not a lost run
    again = run_campaign(c, tmp_path / "out", FakePool(set(), []), progress=None)
    assert again.executed == 0 and len(again.rows) == 9


def test_a_pool_that_cannot_be_replaced_stops_with_what_finished(tmp_path: Path) -> None:
    c = load_campaign(_campaign(tmp_path, seeds=6))

    class NoRespawn(FakePool):
        respawn = None

    with pytest.raises(cm.MissionPlannerError, match="cannot be replaced"):
        run_campaign(c, tmp_path / "out", NoRespawn(poison={3}, log=[]), progress=None, flush_s=0.01)
    kept = cm.ResultStore(tmp_path / "out").read()
    assert kept and all(r["status"] == "ok" for r in kept) and 3 not in {r["seed"] for r in kept}


@pytest.mark.slow
def test_killed_worker_of_the_real_pool_loses_no_run(tmp_path: Path) -> None:
    c = load_campaign(_campaign(tmp_path, seeds=4))
    ex = local_executor(2)
    killed: list[int] = []

    def kill_one(row: dict) -> None:               # after the first row: SIGKILL a pool worker
        if not killed:
            pid = next(iter(ex._processes))
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    try:
        res = run_campaign(c, tmp_path / "out", ex, progress=None, on_row=kill_one, flush_s=0.05)
    finally:
        ex.shutdown()
    assert killed
    assert len(res.rows) == 4 and all(r["status"] == "ok" for r in res.rows), \
        [(r["seed"], r["status"], r["error"]) for r in res.rows]
    assert len({r["run_id"] for r in res.rows}) == 4
    one = campaign_from_dict({"name": "x", "scenarios": [str(tmp_path / "m.toml")], "planners": ["rrt"],
                              "kinds": ["plan"], "seeds": [0], "iterations": 150}).runs[0]
    assert one.run_id in {r["run_id"] for r in res.rows}
