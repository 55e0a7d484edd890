"""The follower's doubt about the leader's plan (``follower.PlanWatch``: pure, sim times in) and
its read of the leader's mission on the paced path (a thread; the mission client faked)."""
from __future__ import annotations

import io
import threading
import time
from types import SimpleNamespace

import numpy as np

from mission_planner.follower import PLAN_AWAIT_S, PLAN_RETRY_S, PLAN_SETTLE_S, Follower, FollowerConfig, PlanWatch
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mission import MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MissionItem


def test_progress_along_the_mission_is_no_doubt():
    w = PlanWatch()
    for t, seq in ((0.0, 0), (10.0, 1), (20.0, 2), (30.0, 3)):
        assert w.observe(t, seq, 6) is None
    assert not w.stale and not w.due(100.0)


def test_a_new_count_or_a_jump_back_makes_the_plan_stale_and_a_read_due_after_the_settle_time():
    w = PlanWatch()
    w.observe(0.0, 3, 6)
    why = w.observe(50.0, 3, 9)                     # a partial write that added items
    assert w.stale and "6 to 9" in why
    assert not w.due(50.0 + PLAN_SETTLE_S - 0.1) and w.due(50.0 + PLAN_SETTLE_S)
    assert not w.due(60.0)                          # once per change
    w.read(51.0, same=False)                        # a new mission: held now
    assert not w.stale
    w2 = PlanWatch()
    w2.observe(0.0, 4, 6)
    assert "back from 4 to 0" in w2.observe(5.0, 0, 6)     # a new upload started from its first item
    assert w2.stale


def test_an_announcement_waits_for_a_mission_that_differs():
    w = PlanWatch()
    w.observe(0.0, 2, 6)
    assert w.announced(40.0) and not w.announced(40.5)       # the second copy says nothing new
    assert w.due(40.0 + PLAN_SETTLE_S)
    w.read(41.0, same=True)                         # the replan has not landed yet: still in doubt,
    assert w.stale and not w.due(41.0 + PLAN_RETRY_S - 0.1)  # read again a while later
    assert w.due(41.0 + PLAN_RETRY_S)
    assert w.observe(44.0, 3, 6) is None            # any change while in doubt reads again
    assert w.due(44.0 + PLAN_SETTLE_S)
    w.read(45.0, same=False)
    assert not w.stale


def test_reads_after_an_announcement_stop_after_a_while_then_only_changes_read():
    w = PlanWatch()
    w.observe(0.0, 2, 6)
    w.announced(10.0)
    t, reads = 10.0, 0
    while t < 100.0:
        t += 0.1
        if w.due(t):
            reads += 1
            w.read(t, same=True)                    # the leader never replans (e.g. it holds)
    assert w.stale and reads == 1 + int((PLAN_AWAIT_S - PLAN_SETTLE_S) // PLAN_RETRY_S)
    w.observe(100.0, 3, 6)
    assert w.due(100.0 + PLAN_SETTLE_S)


def test_a_failed_read_is_tried_again():
    w = PlanWatch()
    w.observe(0.0, 1, 5)
    w.observe(1.0, 1, 7)
    assert w.due(1.0 + PLAN_SETTLE_S)
    w.read(2.0, None)
    assert w.stale and not w.due(2.0 + PLAN_RETRY_S - 0.1) and w.due(2.0 + PLAN_RETRY_S)


def _items(frame: LocalFrame, pts) -> list[MissionItem]:
    out = []
    for k, (x, y) in enumerate(pts):
        lat, lon, _ = frame.to_geodetic(np.array([x, y, 0.0]))
        out.append(MissionItem(k, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT,
                               x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=500.0))
    last = out[-1]
    out.append(MissionItem(len(out), last.frame, MAV_CMD_NAV_LOITER_UNLIM, x=last.x, y=last.y, z=500.0))
    return out


class _SlowClient:
    """A mission client whose download takes a while (a radio link) and is read in a thread."""

    def __init__(self, items, wall_s: float) -> None:
        self.items, self.wall_s = items, wall_s
        self.calls = 0
        self.release = threading.Event()

    def download(self):
        self.calls += 1
        self.release.wait(self.wall_s)
        return list(self.items)


def test_paced_follower_reads_in_a_thread_and_takes_the_new_plan_on_a_later_tick():
    frame = LocalFrame(GeoPoint(47.0, 8.0, 500.0))
    old = _items(frame, [(0, 1000), (0, 3000), (2000, 5000)])
    new = _items(frame, [(0, 1500), (0, 6000), (-2000, 9000)])
    f = Follower(FollowerConfig("udpout://127.0.0.1:9", "udpout://127.0.0.1:9", np.zeros(3), lockstep=False),
                 out=io.StringIO(), progress=None)
    from mission_planner.follower import plan_from_items
    f.frame = frame
    f._plan_items, f.plan = old, plan_from_items(old, frame)
    client = _SlowClient(new, wall_s=5.0)
    f._plan_client = client
    f.leader = SimpleNamespace(tm=SimpleNamespace(mission_current=1, mission_total=4))
    assert f._plan_current(10.0)
    f.leader.tm.mission_total = 4
    f.leader.tm.mission_current = 0                  # a new upload, started from its first item
    assert not f._plan_current(10.1)
    assert not f._plan_current(10.1 + PLAN_SETTLE_S)        # the read starts: the tick does not wait
    assert client.calls == 1 and f._plan_read is not None
    assert not f._plan_current(11.5)                 # still reading: no preview meanwhile
    client.release.set()
    end = time.monotonic() + 5.0
    while f._plan_read is not None and f._plan_read.is_alive() and time.monotonic() < end:
        time.sleep(0.01)
    assert f._plan_current(11.6)                     # taken up by the next tick
    assert [q for q, _, _ in f.plan.runs[0]] == [0, 1, 2] and abs(f.plan.runs[0][1][2] - 6000) < 1.0
    assert client.calls == 1
    assert any("read from its autopilot" in e for _, e in f.events)
