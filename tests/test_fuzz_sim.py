"""Hostile input to the SITL's parse and dispatch, then a health check.

The structured inputs come from ``sitl_sim.fuzz`` (one generator: random bytes, truncated or
bit-flipped frames, valid-CRC frames with random fields for every handled message type, frames
split across datagrams); ``sitl-sim fuzz --datagrams 1000000 --seed 1`` is the long run.

Drivers of the same generator here:
* real time over UDP against the running simulator thread (time-bounded, seeded);
* lock-step through the real receive path (``run_fuzz``, the CI size of the long run): no
  handler exception, no crash, every handled type reached its handler, every split frame
  reassembled, the vehicle answers HEARTBEAT / PARAM_REQUEST_READ / COMMAND_LONG afterwards;
* atheris (the optional ``fuzz`` extra), coverage-guided, drawing the same structured inputs
  from its byte stream (``python tests/test_fuzz_sim.py -runs=N``).

A handler exception also fails any test through ``tests/conftest.py``.
"""
from __future__ import annotations

import json
import os
import random
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as C

if __name__ == "__main__":      # the atheris run: coverage-instrument the SITL as it is imported
    import atheris
    with atheris.instrument_imports(include=["sitl_sim"]):
        import sitl_sim  # noqa: F401

sys.path.insert(0, str(Path(__file__).resolve().parent / "sitl"))
from sitl_helpers import HOME, Link, zigzag_mission  # noqa: E402

from sitl_sim import Simulator, VehicleConfig  # noqa: E402
from sitl_sim.faults import handler_errors  # noqa: E402
from sitl_sim.fuzz import FuzzReport, FuzzTarget, datagram, handled_classes, run_fuzz  # noqa: E402
from sitl_sim.fuzz import main as fuzz_cli  # noqa: E402

FUZZ_SECONDS = float(os.environ.get("FUZZ_SECONDS", "5"))
SEED = int(os.environ.get("FUZZ_SEED", "20240611"))


def _drained(vehicle, quiet_s: float = 0.3, limit_s: float = 30.0) -> bool:
    """True once the vehicle's receive counters stop moving (the flood's backlog is handled): a
    new client's first datagram queues behind it, so its answers wait for that."""
    import select
    ep = vehicle.endpoint
    last, end = -1, time.monotonic() + limit_s
    while time.monotonic() < end:
        n = ep.rx_msgs + ep.rx_bad + ep.rx_foreign
        # counters that stood still while datagrams still wait in the socket mean the simulator
        # thread was starved (a loaded machine), not that it caught up
        if n == last and not select.select([ep.sock], [], [], 0)[0]:
            return True
        last = n
        time.sleep(quiet_s)
    return False


@pytest.mark.sitl
@pytest.mark.slow
def test_fuzz_then_the_vehicle_still_answers():
    rng = random.Random(SEED)
    sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], speedup=20.0, base_port=0)
    sim.start()
    link = None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        v = sim.vehicles[0]
        classes = handled_classes(v)
        assert {"COMMAND_LONG", "MISSION_ITEM_INT", "SET_POSITION_TARGET_GLOBAL_INT", "PARAM_SET"} <= \
            {c.msgname for c in classes}
        addr = ("127.0.0.1", v.port)
        counts = {"garbage (random, truncated, flipped)": 0, "valid CRC, random fields": 0}
        per_msg = {c.msgname: 0 for c in classes}
        seq = 0
        end = time.monotonic() + FUZZ_SECONDS
        while time.monotonic() < end:
            seq += 1
            data, kinds = datagram(rng, classes, seq)
            for k in kinds:
                counts["garbage (random, truncated, flipped)" if k is None else "valid CRC, random fields"] += 1
                if k is not None:
                    per_msg[k] += 1
            try:
                sock.sendto(data, addr)
            except OSError:
                pass
            if seq % 200 == 0:
                time.sleep(0.002)          # let the vehicle drain its socket now and then
        total = sum(counts.values())
        assert _drained(v), "the vehicle never caught up with its socket backlog"
        assert sim._thread is not None and sim._thread.is_alive(), "the simulator thread died"
        print(f"\nfuzz: {total} inputs in {FUZZ_SECONDS:g} s (seed {SEED}): {counts}; "
              f"rx_bad {v.endpoint.rx_bad}, rx_foreign {v.endpoint.rx_foreign}, handled "
              f"{v.endpoint.rx_msgs}")
        assert total > 1000 and min(per_msg.values()) > 0, per_msg
        assert v.endpoint.rx_msgs > 1000                     # garbage did not stop the parser
        assert handler_errors() == [], handler_errors()[0]
        assert not [t for _, t in v.statustexts if t.startswith("error handling")]
        # a fresh client: heartbeat at rate, params, mission upload + download, command ack
        link = Link(sim)
        # its first datagram may still queue behind the flood's tail on a loaded machine; the
        # rate is what is checked below
        link.wait("HEARTBEAT", sim_timeout=60.0)
        t0 = sim.sim_time
        hbs = [m for m in link.run_for(10.0) if m.get_type() == "HEARTBEAT"]
        rate = len(hbs) / (sim.sim_time - t0)
        assert rate >= 0.8, (rate, v._interval.get(0), sim.speedup)   # never slowed (faster is allowed)
        assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0) == C.MAV_RESULT_ACCEPTED  # default
        link.drain()
        t0 = sim.sim_time
        rate = sum(m.get_type() == "HEARTBEAT" for m in link.run_for(10.0)) / (sim.sim_time - t0)
        assert 0.8 <= rate <= 1.2, rate
        link.mav.param_request_read_send(1, 1, b"", 0)
        assert link.wait("PARAM_VALUE", sim_timeout=5.0).param_index == 0
        items, _ = zigzag_mission("px4", n_waypoints=5)
        link.mav.mission_clear_all_send(1, 1, 0)
        link.wait("MISSION_ACK", sim_timeout=5.0)
        assert link.upload(items).type == C.MAV_MISSION_ACCEPTED
        assert [(m.seq, m.x, m.y) for m in link.download()] == [(i.seq, i.x, i.y) for i in items]
        assert link.command(31999) == C.MAV_RESULT_UNSUPPORTED
        assert link.command(C.MAV_CMD_REQUEST_MESSAGE, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
            C.MAV_RESULT_ACCEPTED
        assert sim._thread.is_alive()
    finally:
        sock.close()
        if link is not None:
            link.close()
        sim.close()


class ProviderRng:
    """The few ``random.Random`` methods the generators use, drawn from atheris'
    ``FuzzedDataProvider``: the coverage-guided fuzzer then steers the same structured inputs."""

    def __init__(self, fdp) -> None:
        self.fdp = fdp

    def random(self) -> float:
        return self.fdp.ConsumeProbability()

    def randint(self, a: int, b: int) -> int:
        return self.fdp.ConsumeIntInRange(a, b)

    def randrange(self, a: int, b: int | None = None) -> int:
        lo, hi = (0, a) if b is None else (a, b)
        return self.fdp.ConsumeIntInRange(lo, max(lo, hi - 1))

    def choice(self, seq):
        return seq[self.fdp.ConsumeIntInRange(0, len(seq) - 1)]

    def getrandbits(self, k: int) -> int:
        return self.fdp.ConsumeIntInRange(0, (1 << k) - 1)

    def randbytes(self, n: int) -> bytes:
        return self.fdp.ConsumeBytes(n).ljust(n, b"\0")

    def sample(self, population, k: int) -> list:
        pool = list(population)
        return [pool.pop(self.fdp.ConsumeIntInRange(0, len(pool) - 1)) for _ in range(k)]


SEEDED_INPUTS = int(os.environ.get("FUZZ_INPUTS", "6000"))


@pytest.mark.sitl
def test_structured_fuzz_of_parse_and_dispatch():
    """The CI size of ``sitl-sim fuzz``: seeded structured inputs through the real receive
    path; every handler stays quiet, every handled message type reaches its handler, every
    split frame is reassembled, and the vehicle answers afterwards."""
    r = run_fuzz(SEEDED_INPUTS, SEED, health_every=SEEDED_INPUTS // 2)
    print("\n" + r.summary())
    assert {"COMMAND_LONG", "MISSION_ITEM_INT", "PARAM_SET", "SET_POSITION_TARGET_GLOBAL_INT"} <= set(r.handled)
    assert r.datagrams == SEEDED_INPUTS and r.crashes == 0, r.crash
    assert r.handler_errors == 0, r.first_handler_error
    assert min(r.handled.values()) > 0, r.handled            # the fuzz reached every handler
    assert r.split_frames > 50 and r.split_datagrams >= 2 * r.split_frames
    assert r.split_bytes_skipped == 0                         # split frames came out whole
    assert r.health_checks == 2 and r.health_failures == 0
    assert r.rx_bad > 0 and r.rx_msgs > SEEDED_INPUTS // 2    # garbage seen, valid frames kept flowing
    assert r.ok


def test_fuzz_report_is_not_ok_when_something_went_wrong():
    """The verdict can fail: each failure kind alone flips it."""
    good = dict(seed=1, datagrams=10, health_checks=1, handled={"HEARTBEAT": 1})
    assert FuzzReport(**good).ok
    for bad in ({"handler_errors": 1}, {"crashes": 1}, {"health_failures": 1}, {"health_checks": 0},
                {"handled": {"HEARTBEAT": 1, "PARAM_SET": 0}}, {"split_bytes_skipped": 3}):
        assert not FuzzReport(**{**good, **bad}).ok, bad


def test_fuzz_command(tmp_path, capsys):
    """``sitl-sim fuzz``: a short run writes its JSON report; bad arguments exit 2, naming the
    option, and write nothing."""
    out = tmp_path / "fuzz.json"
    assert fuzz_cli(["--datagrams", "400", "--seed", "3", "--health-every", "400", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["ok"] and rep["datagrams"] == 400 and rep["seed"] == 3 and rep["health_checks"] == 1
    assert "inputs/s" in capsys.readouterr().out
    for argv, word in ((["--datagrams", "0"], "--datagrams"), (["--datagrams", "x"], "--datagrams"),
                       (["--json", str(tmp_path / "no" / "r.json")], "--json")):
        with pytest.raises(SystemExit) as e:
            fuzz_cli(argv)
        assert e.value.code == 2
        assert word in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


@pytest.mark.sitl
def test_atheris_coverage_guided_fuzz(tmp_path):
    """With the ``fuzz`` extra installed: atheris drives the same structured inputs (its own
    process, as libFuzzer exits when done); a handler exception or a failed health check is a
    crash, a non-zero exit. libFuzzer writes any crash input into ``tmp_path``."""
    pytest.importorskip("atheris")
    runs, every = 20000, 2000
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), f"-runs={runs}", "-seed=1"],
                       capture_output=True, text=True, timeout=240, cwd=tmp_path,
                       env={**os.environ, "FUZZ_HEALTH_EVERY": str(every)})
    assert r.returncode == 0, r.stderr[-4000:]
    assert f"Done {runs} runs" in r.stderr, r.stderr[-2000:]
    assert r.stderr.count("fuzz: healthy after") >= runs // every - 1, r.stderr[-2000:]
    cov = re.search(r"DONE +cov: (\d+)", r.stderr)
    assert cov and int(cov.group(1)) > 100, r.stderr[-2000:]     # the SITL was instrumented


def fuzz_main() -> None:  # pragma: no cover - run by the test above, or by hand with libFuzzer flags
    """Coverage-guided fuzzing (atheris) of parse + dispatch: ``python tests/test_fuzz_sim.py
    [-runs=N] [-max_total_time=S]``; a handler exception or a failed health check is a crash."""
    import atheris
    target = FuzzTarget()
    report = FuzzReport(seed=0)
    every = int(os.environ.get("FUZZ_HEALTH_EVERY", "1000"))

    def one(data: bytes) -> None:
        target.feed(ProviderRng(atheris.FuzzedDataProvider(data)), report)
        errors = handler_errors()
        if errors:
            raise AssertionError(f"a handler raised on fuzz input {target.inputs}:\n{errors[0]}")
        if target.inputs % every == 0:
            if not target.healthy():
                raise AssertionError(f"the vehicle stopped answering after {target.inputs} inputs")
            print(f"fuzz: healthy after {target.inputs} inputs", file=sys.stderr, flush=True)

    atheris.Setup(sys.argv, one)
    atheris.Fuzz()


@pytest.mark.sitl
def test_heartbeat_cannot_be_silenced_by_message_interval():
    """Found by the fuzz: one SET_MESSAGE_INTERVAL(HEARTBEAT, huge) from any peer silenced the
    vehicle for every ground station. Faster is fine; slower than 1 Hz or off is DENIED."""
    sim = Simulator([VehicleConfig(home=HOME)], lockstep=True, base_port=0)
    link = Link(sim)
    try:
        for us in (-1, 5e6, 1e14):
            assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, us) == C.MAV_RESULT_DENIED
        assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 5e5) == C.MAV_RESULT_ACCEPTED
        hbs = [m for m in link.run_for(10.0) if m.get_type() == "HEARTBEAT"]
        assert 19 <= len(hbs) <= 22
    finally:
        link.close()
        sim.close()


if __name__ == "__main__":  # pragma: no cover
    fuzz_main()
