"""Signing keys on the command line: ``sitl-sim --signing-key FILE`` (every vehicle) and
``--signing-key N=FILE`` (system N), the clients' ``--signing-key FILE``; keys never printed."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import pytest

from mission_planner.errors import LinkError
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from sitl_sim.cli import parse_signing_keys

KEY_A = bytes(range(32))
KEY_B = bytes(range(100, 132))


def _files(tmp_path):
    a, b = tmp_path / "a.key", tmp_path / "b=2.key"     # '=' in a file name is still a file
    a.write_bytes(KEY_A)
    b.write_text(KEY_B.hex() + "\n")
    return a, b


def _assert_no_key(text: str) -> None:
    for k in (KEY_A, KEY_B):
        assert k.hex() not in text.lower()
        assert k.hex()[:16] not in text.lower()
        assert repr(k)[2:30] not in text


def test_parse_keys_all_and_per_vehicle(tmp_path):
    a, b = _files(tmp_path)
    assert parse_signing_keys([], 2) == {1: None, 2: None}
    assert parse_signing_keys([str(a)], 3) == {1: KEY_A, 2: KEY_A, 3: KEY_A}
    assert parse_signing_keys([str(a), f"2={b}"], 3) == {1: KEY_A, 2: KEY_B, 3: KEY_A}
    assert parse_signing_keys([f"2={b}"], 2) == {1: None, 2: KEY_B}
    assert parse_signing_keys([str(b)], 1) == {1: KEY_B}           # b=2.key is a path
    for bad, what in [([f"3={a}"], "no vehicle with system id 3"),
                      ([f"0={a}"], "no vehicle with system id 0"),
                      ([f"1={a}", f"1={b}"], "given twice"),
                      ([str(a), str(b)], "given twice"),
                      ([f"1={tmp_path / 'missing'}"], "No such file")]:
        with pytest.raises((ValueError, OSError), match=what) as e:
            parse_signing_keys(bad, 2)
        _assert_no_key(str(e.value))
    junk = tmp_path / "junk"
    junk.write_bytes(b"x" * 10)
    with pytest.raises(ValueError, match="expected 32 raw bytes"):
        parse_signing_keys([f"2={junk}"], 2)


def _free_base_port() -> int:
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        if p + 10 > 65535 or p < 1024:
            continue
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s2:
                s2.bind(("127.0.0.1", p + 10))
            return p
        except OSError:
            continue
    raise RuntimeError("no free port pair")


def _heard(port: int, sysid: int, key: bytes | None, timeout: float = 3.0) -> bool:
    conn = connect_pymavlink(f"udpout://127.0.0.1:{port}", signing_key=key)
    try:
        wait_heartbeat(conn, sysid, timeout=timeout)
        return True
    except LinkError:
        return False
    finally:
        conn.close()


def _cli(*args: str) -> tuple[int, str]:
    """``mission-planner ARGS`` in this process: (exit code, stdout + stderr)."""
    import contextlib
    import io

    from mission_planner.cli import main
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        code = main(list(args))
    return code, buf.getvalue()


@pytest.mark.sitl
@pytest.mark.slow
def test_sitl_sim_per_vehicle_keys_and_clients_never_print_them(tmp_path):
    a, b = _files(tmp_path)
    base = _free_base_port()
    # lock-step, both vehicles gated by participants that never answer: the clock stands at 0
    # and every exchange is served at once, so nothing here depends on pacing or load
    sim = subprocess.Popen([sys.executable, "-m", "sitl_sim.cli", "--vehicles", "2", "--base-port",
                            str(base), "--lockstep", "1,2", "--lockstep-join-timeout", "600",
                            "--boot-ready", "--signing-key", str(a), "--signing-key", f"2={b}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None
        deadline = time.monotonic() + 600           # hang guard only (interpreter start-up)
        for line in sim.stdout:
            if line.strip() == "ready" or time.monotonic() > deadline:
                break
        assert _heard(base, 1, KEY_A) and _heard(base + 10, 2, KEY_B)
        assert not _heard(base + 10, 2, KEY_A, timeout=1.5)      # vehicle 2 has its own key
        out = tmp_path / "m.plan"
        # the clients' CLI in this process (its main: same options, output and exit codes)
        code, text = _cli("download", "--connect", f"udpout://127.0.0.1:{base + 10}", "--signing-key",
                          str(b), "-o", str(out))
        assert code == 0, text
        _assert_no_key(text)
        code, text = _cli("upload", str(out), "--connect", f"udpout://127.0.0.1:{base + 10}",
                          "--signing-key", str(a), "--timeout", "2")
        assert code == 4, text                                   # wrong key: no vehicle heard
        _assert_no_key(text)
    finally:
        sim.send_signal(signal.SIGINT)
        so, se = sim.communicate(timeout=30)
    _assert_no_key(so + se)


def test_sitl_sim_bad_key_argument_exit_2_without_the_key(tmp_path):
    a, _ = _files(tmp_path)
    r = subprocess.run([sys.executable, "-m", "sitl_sim.cli", "--vehicles", "2",
                        "--signing-key", f"3={a}"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--signing-key" in r.stderr and "system id 3" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    _assert_no_key(r.stdout + r.stderr)
