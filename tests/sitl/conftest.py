"""Fixtures for the SITL tests: a Simulator on ephemeral ports and pymavlink links to it."""
from __future__ import annotations

from dataclasses import replace

import pytest

from sitl_helpers import HOME, Link
from sitl_sim import Simulator, VehicleConfig


@pytest.fixture
def make_sim():
    """Factory: make_sim(configs=None, **kw) -> Simulator on ephemeral ports (lock-step unless started)."""
    sims: list[Simulator] = []
    links: list[Link] = []

    def factory(configs=None, **kw):
        kw.setdefault("base_port", 0)
        configs = configs if configs is not None else [VehicleConfig(home=HOME)]
        # These tests are not about the boot: ready at once unless a test asks for the
        # measured boot (mission NO_SPACE window, GPS fix delay; tests/sitl/test_boot.py)
        configs = [replace(c, mission_ready_s=0.0 if c.mission_ready_s is None else c.mission_ready_s,
                           gps_ready_s=0.0 if c.gps_ready_s is None else c.gps_ready_s)
                   for c in configs]
        sim = Simulator(configs, **kw)
        sims.append(sim)
        return sim

    factory.links = links
    yield factory
    for link in links:
        link.close()
    for s in sims:
        s.close()


@pytest.fixture
def link_to(make_sim):
    """link_to(sim, index=0) -> Link, closed at teardown."""
    def factory(sim, index=0, **kw):
        link = Link(sim, index, **kw)
        make_sim.links.append(link)
        return link
    return factory
