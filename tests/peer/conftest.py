"""Fixtures for the ``peer`` tests: the real ArduPlane and PX4 SITL builds, skipped when absent."""
from __future__ import annotations

import pytest

import peers

HOME = (-35.363261, 149.165230, 584.0, 353.0)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "tests/peer/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.peer)


@pytest.fixture
def arduplane_sitl():
    """Factory: arduplane_sitl(speedup=10, home=HOME) -> running PeerSITL, stopped at teardown."""
    if peers.find("arduplane") is None:
        pytest.skip(peers.missing_reason("arduplane"))
    started = []

    def factory(**kw):
        kw.setdefault("home", HOME)
        p = peers.start_arduplane(**kw)
        started.append(p)
        return p
    yield factory
    for p in started:
        p.stop()


@pytest.fixture
def px4_sitl():
    """Factory: px4_sitl(speedup=10, home=HOME[:3]) -> running PeerSITL, stopped at teardown."""
    if peers.find("px4") is None:
        pytest.skip(peers.missing_reason("px4"))
    started = []

    def factory(**kw):
        kw.setdefault("home", HOME[:3])
        p = peers.start_px4(**kw)
        started.append(p)
        return p
    yield factory
    for p in started:
        p.stop()
