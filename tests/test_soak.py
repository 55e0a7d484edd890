"""Soak, CI variant (<= ~60 s wall): 1 leader + 8 followers with 8 follower loops for 400 sim s
at 10x; RSS stays flat and no rate decays. The full run: ``python -m tests.soak --sim-hours 2``."""
from __future__ import annotations

import pytest

from soak import FOLLOWERS, run_soak


@pytest.mark.sitl
@pytest.mark.slow
def test_soak_short():
    r = run_soak(400.0, speedup=10.0, windows=4)
    print("\n" + r.table())
    first, last = r.windows[1], r.windows[-1]       # window 0 includes the joins
    assert last.rss_mb - first.rss_mb < 8.0, r.table()
    assert min(last.ticks_hz) >= 0.7 * min(first.ticks_hz) > 0, r.table()
    followers = range(1, FOLLOWERS + 1)
    assert all(last.rx_hz[i] >= 0.7 * first.rx_hz[i] > 0 for i in followers), r.table()   # setpoints
    assert all(last.tx_hz[i] >= 0.95 * first.tx_hz[i] for i in range(FOLLOWERS + 1)), r.table()
