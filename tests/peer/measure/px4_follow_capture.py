# ruff: noqa: E701, E702
"""One flight of tests/peer/test_peer_px4.py with every datagram of the PX4's links recorded.

Usage (root: a raw socket on loopback): PEERS_DIR=... python tests/peer/measure/px4_follow_capture.py OUTDIR
(docs/real-autopilots/guidance.md, "PX4 in lock-step: a parameter change in its autosave").
A capture thread reads loopback (AF_PACKET) and keeps the UDP datagrams to and from the PX4
instance's four ports; the PX4 console and work folder are kept in OUTDIR. It prints PASS/FAIL,
the last PX4 clock reading the follower and the observer got, every PARAM_SET the follower sent
(on PX4's clock), the shortest time between two changed trim values, the capture's losses
(gaps in the follower's sequence numbers) and PX4's parameter-save errors."""
import json
import shutil
import socket
import struct
import sys
import threading
import time
import traceback
from pathlib import Path
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent)); sys.path.insert(0, str(HERE.parents[1]))
import peers  # noqa: E402
import test_peer_px4 as T  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402
out = Path(sys.argv[1]); out.mkdir(parents=True, exist_ok=True)
recs, ports, stop = [], set(), threading.Event()


def capture() -> None:
    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(0x0003))
    s.bind(("lo", 0)); s.settimeout(0.2)
    try:       # root may pass the system's cap on socket buffers (a loaded machine reads late)
        s.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 1 << 26)
    except OSError:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 26)
    while not stop.is_set():
        try: pkt, addr = s.recvfrom(70000)
        except (socket.timeout, InterruptedError): continue
        if addr[2] == socket.PACKET_OUTGOING or pkt[12:14] != b"\x08\x00" or pkt[23] != 17: continue
        u = 14 + (pkt[14] & 0x0F) * 4
        sp, dp = struct.unpack("!HH", pkt[u:u + 4])
        if sp in ports or dp in ports: recs.append((time.monotonic(), sp, dp, pkt[u + 8:]))


started = []
orig_stop = peers.PeerSITL.stop


def keep_stop(self):
    shutil.copytree(self.workdir, out / "px4work", dirs_exist_ok=True)
    orig_stop(self)


peers.PeerSITL.stop = keep_stop


def start(**kw):
    p = peers.start_px4(**kw)
    n = p.instance
    ports.update((14540 + n, 14580 + n, 18570 + n, 24550 + n))
    started.append(p)
    return p


th = threading.Thread(target=capture, daemon=True); th.start()
ok = False
try:
    res = T.fly(out, start)
    print({k: v for k, v in res.items() if k != "events"})
    T.check(res); ok = True
except BaseException:
    traceback.print_exc()
finally:
    for p in started:
        if p.log_path.exists(): shutil.copy(p.log_path, out / "px4.log")
        p.stop()
    stop.set(); th.join(2)
n = started[0].instance if started else 0
api, gcs, px4_api = 14540 + n, 24550 + n, 14580 + n
last = {api: 0, gcs: 0}; sets, seqs = [], []
for t, sp, dp, data in recs:
    mav = M.MAVLink(None); mav.robust_parsing = True
    try: msgs = mav.parse_buffer(data) or []
    except Exception: msgs = []
    for m in msgs:
        if dp in last and hasattr(m, "time_boot_ms"): last[dp] = max(last[dp], m.time_boot_ms)
        if dp == px4_api:
            seqs.append(m.get_seq())
            if m.get_type() == "PARAM_SET": sets.append((last[api] / 1000, m.param_id, round(m.param_value, 3)))
trim, changes = [s for s in sets if s[1] == "FW_AIRSPD_TRIM"], []
for s in trim:
    if not changes or abs(s[2] - changes[-1][2]) > 1e-4: changes.append(s)
gaps = [b[0] - a[0] for a, b in zip(changes, changes[1:])]
lost = sum((b - a) % 256 - 1 for a, b in zip(seqs, seqs[1:]))
save_errors = [ln for ln in (out / "px4.log").read_text(errors="replace").splitlines() if "verify" in ln or "export" in ln] \
    if (out / "px4.log").exists() else []
summary = {"result": "PASS" if ok else "FAIL", "px4_clock_last_api_s": last[api] / 1000, "px4_clock_last_gcs_s": last[gcs] / 1000,
           "param_sets": len(sets), "trim_sends": len(trim), "trim_changes": len(changes),
           "min_s_between_trim_changes": round(min(gaps), 2) if gaps else None,
           "capture_lost_follower_msgs": lost, "px4_save_errors": save_errors, "last_sets": sets[-6:]}
(out / "summary.json").write_text(json.dumps(summary, indent=1))
print(json.dumps(summary))
