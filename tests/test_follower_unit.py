"""Follower logic that needs no link: the hold circle's centre keeps clear of threats."""
import numpy as np

from mission_planner.follower import HOLD_MARGIN_M, LOITER_RADIUS_FACTOR, Follower, FollowerConfig
from mission_planner.scenario import load_scenario


def test_hold_circle_is_moved_clear_of_threats():
    sc = load_scenario("missions/scenario3.toml")
    cfg = FollowerConfig("udpout://127.0.0.1:1", "udpout://127.0.0.1:2", np.zeros(3), world=sc.world,
                         limits=sc.aircraft)
    f = Follower(cfg)
    need = LOITER_RADIUS_FACTOR / sc.aircraft.kappa_max + HOLD_MARGIN_M
    bare = sc.world.inflated(0.0)
    rng = np.random.default_rng(2)
    moved = cleared = 0
    for p in rng.uniform([0, 0, 300], [15000, 20000, 2500], (300, 3)):
        if bare.clearance(p)[0] <= 0:
            continue
        c = f.safe_loiter_center(p)
        if c is None:
            assert bare.clearance(p)[0] >= need - 1.0
        else:
            moved += 1
            # clear where a clear centre exists; never worse than staying
            assert bare.clearance(c)[0] >= min(need - 1.0, bare.clearance(p)[0])
            cleared += bare.clearance(c)[0] >= need - 1.0
            assert np.linalg.norm(c - p) <= 2 * need        # near by, not anywhere
    assert moved > 10 and cleared >= 0.8 * moved


def test_no_threats_means_plain_loiter():
    cfg = FollowerConfig("udpout://127.0.0.1:1", "udpout://127.0.0.1:2", np.zeros(3))
    assert Follower(cfg).safe_loiter_center(np.array([1.0, 2.0, 3.0])) is None
