"""Suite-wide checks.

A SITL vehicle turns an exception in one of its message handlers into a STATUSTEXT and flies
on, which no client-side assertion would notice; ``sitl_sim.faults`` records each one. The
autouse fixture below fails every test during which a handler raised -- in this process or in a
``sitl-sim`` child (through the ``SITL_SIM_HANDLER_ERRORS`` file) -- with the tracebacks in the
message. A test that provokes a handler error on purpose opts out with
``@pytest.mark.sitl_handler_errors_expected``.
"""
from __future__ import annotations

import itertools

import pytest

from sitl_sim.faults import ENV_FILE, clear_handler_errors, handler_errors

_count = itertools.count()


@pytest.fixture(scope="session")
def _handler_error_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("sitl-handler-errors")


@pytest.fixture(autouse=True)
def no_sitl_handler_errors(request, monkeypatch, _handler_error_dir):
    """Fail the test if any SITL message handler raised while it ran (set up first, checked last)."""
    path = _handler_error_dir / f"{next(_count)}.log"
    monkeypatch.setenv(ENV_FILE, str(path))
    clear_handler_errors()
    yield
    found = [str(e) for e in handler_errors()]
    if path.exists():
        found.append(f"from a sitl-sim child process:\n{path.read_text(encoding='utf-8')}")
    clear_handler_errors()
    if found and request.node.get_closest_marker("sitl_handler_errors_expected") is None:
        pytest.fail(f"{len(found)} SITL message handler exception(s) (the vehicle only sent a "
                    "STATUSTEXT):\n" + "\n".join(found[:5]), pytrace=False)
