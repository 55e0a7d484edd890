"""A SITL message handler that raises is recorded (with its traceback), and the suite-wide
fixture in tests/conftest.py fails the test during which it happened."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as C

sys.path.insert(0, str(Path(__file__).resolve().parent / "sitl"))
from sitl_helpers import HOME, Link  # noqa: E402

from sitl_sim import Simulator, VehicleConfig  # noqa: E402
from sitl_sim.faults import handler_errors  # noqa: E402

TESTS = Path(__file__).resolve().parent


def _broken_timesync(m, addr) -> None:
    raise ZeroDivisionError("deliberately broken handler")


@pytest.mark.sitl
@pytest.mark.sitl_handler_errors_expected
def test_a_raising_handler_is_recorded_and_the_vehicle_flies_on():
    sim = Simulator([VehicleConfig(home=HOME)], lockstep=True, base_port=0)
    link = Link(sim)
    try:
        v = sim.vehicles[0]
        v._handlers["TIMESYNC"] = _broken_timesync
        link.wait("HEARTBEAT")
        link.mav.timesync_send(0, 123)
        text = link.wait("STATUSTEXT", lambda m: "TIMESYNC" in m.text)
        assert text.severity == C.MAV_SEVERITY_ERROR
        errs = handler_errors()
        assert len(errs) == 1, errs
        e = errs[0]
        assert (e.sysid, e.msg_type) == (1, "TIMESYNC")
        assert e.exception == "ZeroDivisionError: deliberately broken handler"
        assert "_broken_timesync" in e.traceback and "Traceback" in e.traceback
        link.mav.param_request_read_send(1, 1, b"", 0)        # the vehicle still answers
        assert link.wait("PARAM_VALUE").param_index == 0
    finally:
        link.close()
        sim.close()


INNER = '''
import subprocess, sys
import pytest
sys.path.insert(0, {sitl!r})
from sitl_helpers import HOME, Link
from sitl_sim import Simulator, VehicleConfig


def _broken(m, addr):
    raise ZeroDivisionError("inner boom")


def _provoke():
    sim = Simulator([VehicleConfig(home=HOME)], lockstep=True, base_port=0)
    link = Link(sim)
    try:
        sim.vehicles[0]._handlers["TIMESYNC"] = _broken
        link.wait("HEARTBEAT")
        link.mav.timesync_send(0, 1)
        link.wait("STATUSTEXT")
    finally:
        link.close()
        sim.close()


def test_in_process():
    _provoke()                          # passes by itself: only the fixture can catch it


@pytest.mark.sitl_handler_errors_expected
def test_opted_out():
    _provoke()


def test_in_a_child_process():
    subprocess.run([sys.executable, "-c", "from sitl_sim.faults import record_handler_error; "
                    "record_handler_error(3, 'COMMAND_LONG', 1.5, KeyError('child boom'))"], check=True)


def test_clean():
    pass
'''


@pytest.mark.sitl
def test_conftest_fails_the_test_in_which_a_handler_raised(tmp_path):
    (tmp_path / "conftest.py").write_text((TESTS / "conftest.py").read_text())
    (tmp_path / "test_inner.py").write_text(textwrap.dedent(INNER.format(sitl=str(TESTS / "sitl"))))
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    sitl_handler_errors_expected: x\n")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", "test_inner.py"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)
    out = r.stdout
    assert r.returncode == 1, out[-3000:]
    assert "ERROR test_inner.py::test_in_process" in out, out[-3000:]
    assert "ERROR test_inner.py::test_in_a_child_process" in out, out[-3000:]
    assert "PASSED test_inner.py::test_opted_out" in out and "PASSED test_inner.py::test_clean" in out, out
    assert "ZeroDivisionError: inner boom" in out and "in _broken" in out       # with the traceback
    assert "KeyError: 'child boom'" in out and "sitl-sim child process" in out
    assert "1 error" not in out and "2 errors" in out, out[-500:]
