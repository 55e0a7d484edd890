# ruff: noqa: E701, E702
"""PX4 SITL in lock-step against a storm of parameter changes: does its clock stop?

Usage: PEERS_DIR=... python tests/peer/measure/px4_autosave_storm.py [SECONDS [SPEEDUP [select]]]
(docs/real-autopilots/guidance.md, "PX4 in lock-step: a parameter change in its autosave").
Boots one PX4 (SIH airplane), then sends PARAM_SET FW_AIRSPD_TRIM with a new value every ~5 ms
wall and watches the vehicle's clock (time_boot_ms of its telemetry); "stalled" when it has not
moved for 5 wall-s. ``select``: runs ``param select`` (no file: no autosave) first."""
import subprocess
import sys
import time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import peers  # noqa: E402
from pymavlink import mavutil  # noqa: E402
DUR = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
SPEED = float(sys.argv[2]) if len(sys.argv) > 2 else 8.0
SELECT = len(sys.argv) > 3 and sys.argv[3] == "select"
p = peers.start_px4(speedup=SPEED, home=(-35.363261, 149.165230, 584.0))
try:
    conn = peers.connect(p)
    if SELECT:
        dist = peers.stage(peers.find("px4"))
        r = subprocess.run([str(dist / "bin" / "px4-param"), "--instance", str(p.instance), "select"],
                           capture_output=True, text=True, timeout=30, cwd=str(p.workdir))
        print("param select:", r.returncode, r.stdout.strip()[-200:], flush=True)
    t_end = time.monotonic() + DUR
    last_boot, last_adv, i, stalled = 0, time.monotonic(), 0, False
    while time.monotonic() < t_end:
        conn.mav.param_set_send(p.sysid, 1, b"FW_AIRSPD_TRIM", 12.0 + (i % 50) * 0.05, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        i += 1
        end = time.monotonic() + 0.005
        while time.monotonic() < end:
            m = conn.recv_match(blocking=True, timeout=0.002)
            if m is not None and hasattr(m, "time_boot_ms") and m.get_srcSystem() == p.sysid and m.time_boot_ms > last_boot:
                last_boot, last_adv = m.time_boot_ms, time.monotonic()
        if time.monotonic() - last_adv > 5.0:
            stalled = True; break
    print(f"PARAM_SETs {i}, stalled {stalled}, PX4 clock {last_boot / 1000:.1f} s, wall {DUR - (t_end - time.monotonic()):.1f} s,"
          f" PX4 alive {p.alive()} (exit {p.proc.poll()})")
    print("\n".join(ln for ln in p.log_tail(60).splitlines() if "verify" in ln or "export" in ln))
finally:
    p.stop()
