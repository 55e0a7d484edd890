"""Soak, CI variant: 1 leader + 8 followers with 8 follower loops for 90 sim s in lock-step (the
clock waits for every follower, so a loaded machine makes it slower, never different). Nothing
lost, every follower ticks at its 10 Hz of sim time in every window, telemetry does not decay, RSS
stays flat. The full run: ``python -m tests.soak --sim-hours 2``."""
from __future__ import annotations

import pytest

from soak import FOLLOWERS, run_soak


@pytest.mark.sitl
@pytest.mark.slow
def test_soak_short():
    r = run_soak(90.0, windows=3, progress=None)
    print("\n" + r.table())
    assert r.clock == "lockstep" and r.nothing_lost, r.table()
    assert len(r.windows) == 3 and r.sim_s >= 90.0 - 0.2, r.table()
    first, last = r.windows[1], r.windows[-1]       # window 0 includes the joins
    assert last.rss_mb - first.rss_mb < 8.0, r.table()
    for w in r.windows:            # lock-step: exactly one tick per 0.1 sim-s, whatever the load
        assert all(9.5 <= hz <= 10.5 for hz in w.ticks_hz), r.table()
    followers = range(1, FOLLOWERS + 1)
    assert all(last.rx_hz[i] >= 0.7 * first.rx_hz[i] > 0 for i in followers), r.table()   # setpoints
    assert all(last.tx_hz[i] >= 0.95 * first.tx_hz[i] for i in range(FOLLOWERS + 1)), r.table()
