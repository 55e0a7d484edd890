"""Fixtures for the SITL tests: a Simulator on ephemeral ports and pymavlink links to it."""
from __future__ import annotations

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
        sim = Simulator(configs if configs is not None else [VehicleConfig(home=HOME)], **kw)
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
