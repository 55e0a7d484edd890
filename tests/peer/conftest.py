"""Fixtures for the ``peer`` tests: the real ArduPlane and PX4 SITL builds, skipped when absent."""
from __future__ import annotations

import pytest

import peers

HOME = (-35.363261, 149.165230, 584.0, 353.0)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "tests/peer/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.peer)


def _factory(kind: str, start, home):
    """A fixture body: skip when ``kind`` is absent, else yield a starter; stop what it started."""
    if peers.find(kind) is None:
        pytest.skip(peers.missing_reason(kind))
    started = []

    def factory(**kw):
        kw.setdefault("home", home)
        p = start(**kw)
        started.append(p)
        return p
    yield factory
    for p in started:
        p.stop()


@pytest.fixture
def arduplane_sitl():
    """Factory: arduplane_sitl(speedup=10, home=HOME) -> running PeerSITL, stopped at teardown."""
    yield from _factory("arduplane", peers.start_arduplane, HOME)


@pytest.fixture
def px4_sitl():
    """Factory: px4_sitl(speedup=10, home=HOME[:3]) -> running PeerSITL, stopped at teardown."""
    yield from _factory("px4", peers.start_px4, HOME[:3])


@pytest.fixture(scope="class")
def arduplane_sitl_shared():
    """As ``arduplane_sitl``, stopped after the last test of its class (of its module, outside a
    class): for tests that share one booted simulator (each uploads its own mission)."""
    yield from _factory("arduplane", peers.start_arduplane, HOME)


@pytest.fixture(scope="class")
def px4_sitl_shared():
    """As ``px4_sitl``, shared by a class's tests (see ``arduplane_sitl_shared``)."""
    yield from _factory("px4", peers.start_px4, HOME[:3])
