"""Start and stop the real ArduPlane and PX4 SITL builds for the ``peer`` tests.

Where they come from, first found wins:
  * ``ARDUPLANE_SITL`` / ``PX4_SITL``: the folder holding ``run`` (or the ``run`` script itself);
  * ``PEERS_DIR``: a folder with ``arduplane/`` and ``px4/``;
  * ``shared/peers`` beside the checkout (where this project's machines and CI lay the builds).
Absent: the tests are skipped and the reason names the variables above.

The distribution may arrive copied without its symbolic links and execute bits (PX4's
``bin/px4-<module>`` aliases become 3-byte text files holding ``px4``): ``stage`` makes a
runnable copy under the temp folder once per distribution (links restored, bits set) and
reuses it.

Ports (see docs/real-autopilots/missions.md): ArduPlane instance N serves MAVLink on TCP 5760+10N and
boots only once a client connects there; PX4 instance N (system id N+1) sends its API link to
UDP 14540+N, its GCS link to ``PX4_GCS_PORT`` (we point it at an unused port).
"""
from __future__ import annotations

import fcntl
import hashlib
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[2]


def _candidates(kind: str) -> list[Path]:
    env = os.environ.get("ARDUPLANE_SITL" if kind == "arduplane" else "PX4_SITL")
    out = []
    if env:
        p = Path(env)
        out.append(p.parent if p.is_file() else p)
    if os.environ.get("PEERS_DIR"):
        out.append(Path(os.environ["PEERS_DIR"]) / kind)
    out.append(REPO.parent / "shared" / "peers" / kind)
    return out


def find(kind: str) -> Path | None:
    """The folder of the ``kind`` ('arduplane' | 'px4') distribution holding ``run``, or None."""
    for c in _candidates(kind):
        if (c / "run").is_file():
            return c
    return None


def missing_reason(kind: str) -> str:
    return (f"real {kind} SITL not found (set {'ARDUPLANE_SITL' if kind == 'arduplane' else 'PX4_SITL'}"
            f" or PEERS_DIR; looked in {', '.join(str(c) for c in _candidates(kind))})")


def stage(src: Path) -> Path:
    """A runnable copy of the distribution folder ``src`` (links and exec bits restored)."""
    st = src.stat()
    key = hashlib.sha1(f"{src.resolve()}:{st.st_mtime_ns}".encode()).hexdigest()[:10]
    dst = Path(tempfile.gettempdir()) / f"formation-peers-{key}" / src.name
    if (dst / ".staged").exists():
        return dst
    tmp = dst.with_name(dst.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp, symlinks=True)
    for p in tmp.rglob("*"):
        if p.is_symlink() or not p.is_file():
            continue
        mode = p.stat().st_mode | 0o600
        if p.stat().st_size < 64 and p.parent.name == "bin":
            target = p.read_text(errors="replace").strip()
            if target and "/" not in target and (p.parent / target).is_file() and target != p.name:
                p.unlink()
                p.symlink_to(target)
                continue
        if p.name in ("run", "arduplane", "px4") or p.suffix == ".sh" or p.parent.name == "bin" \
                or "init.d" in p.parts:
            mode |= 0o700
        p.chmod(mode)
    tmp.chmod(0o755)
    (tmp / ".staged").write_text("ok\n")
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        tmp.rename(dst)
    except OSError:            # another process staged it first
        shutil.rmtree(tmp, ignore_errors=True)
    return dst


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
            return True
        except OSError:
            return False


@dataclass
class PeerSITL:
    """One running real SITL process (use as a context manager; stops on exit)."""

    kind: str
    instance: int
    url: str                      # pymavlink URL of its API link
    mavsdk_url: str               # the same link in MAVSDK's spelling
    sysid: int
    speedup: float
    proc: subprocess.Popen
    workdir: Path
    log_path: Path
    extra: dict = field(default_factory=dict)

    def __enter__(self) -> "PeerSITL":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, n: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            # PX4 removes its instance lock on SIGINT; ArduPlane ignores SIGINT (5 s lost per
            # stop) and ends at once on SIGTERM, with nothing of its run worth keeping
            try:
                os.killpg(self.proc.pid, signal.SIGINT if self.kind == "px4" else signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        if self.kind == "px4":
            sock, lock = Path(f"/tmp/px4-sock-{self.instance}"), Path(f"/tmp/px4_lock-{self.instance}")
            if sock.exists() and not lock.exists():
                sock.unlink(missing_ok=True)
        shutil.rmtree(self.workdir, ignore_errors=True)
        release(self.kind, self.instance)


#: instance reservations this process holds: (kind, n) -> the open lock file (flock'd)
_reserved: dict[tuple[str, int], int] = {}


def _reserve(kind: str, n: int) -> bool:
    """Take instance ``n`` of ``kind`` for this process (an exclusive ``flock`` on a file in the
    temp folder, held until ``release``): two test processes (``pytest -n``, or two suites on one
    machine) never pick the same instance between the port check and the simulator's bind. The
    kernel drops the lock when the process dies, so a crash leaves nothing stale."""
    if (kind, n) in _reserved:
        return True
    path = Path(tempfile.gettempdir()) / f"formation-peer-{kind}-{n}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    _reserved[(kind, n)] = fd
    return True


def release(kind: str, n: int) -> None:
    """Give instance ``n`` of ``kind`` back (a no-op when this process does not hold it)."""
    fd = _reserved.pop((kind, n), None)
    if fd is not None:
        os.close(fd)         # closing the descriptor drops the flock


def _pick_instance(kind: str, first: int, last: int) -> int:
    """The first instance in ``first..last`` that this process could reserve and whose ports
    are free; it stays reserved for this process until ``release`` (``PeerSITL.stop`` does it)."""
    for n in range(first, last + 1):
        if (kind, n) in _reserved or not _reserve(kind, n):    # ours already, or another process's
            continue
        if kind == "arduplane":
            ok = all(_tcp_free(5760 + 10 * n + k) for k in (0, 2, 3))
        else:
            ok = _udp_free(14540 + n) and _udp_free(14580 + n) and _udp_free(18570 + n) \
                and not Path(f"/tmp/px4_lock-{n}").exists()
        if ok:
            return n
        release(kind, n)
    raise RuntimeError(f"no free {kind} SITL instance in {first}..{last}")


def _prepare(kind: str, instance: int | None, first: int, last: int) -> tuple[Path, int, Path, Path]:
    """(staged distribution, instance, work folder, log file) for a new ``kind`` process."""
    src = find(kind)
    if src is None:
        raise FileNotFoundError(missing_reason(kind))
    dist = stage(src)
    n = instance if instance is not None else _pick_instance(kind, first, last)
    if instance is not None:
        _reserve(kind, n)         # held already when it came from _pick_instance
    work = Path(tempfile.mkdtemp(prefix=f"{kind}-{n}-"))
    return dist, n, work, work / f"{kind}.log"


def _spawn(argv: list[str], env: dict, log: Path) -> subprocess.Popen:
    """The simulator in its own session (so ``stop`` ends its whole group), output to ``log``."""
    with open(log, "wb") as f:
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, start_new_session=True)


def start_arduplane(*, speedup: float = 10.0, home: tuple[float, float, float, float],
                    instance: int | None = None, extra_args: tuple[str, ...] = ()) -> PeerSITL:
    """Start ArduPlane SITL (``plane`` model); connect to ``url`` to make it boot.

    ``home`` is (lat, lon, alt AMSL, heading deg). Instances 10..29 are tried unless given.
    """
    dist, n, work, log = _prepare("arduplane", instance, 10, 29)
    env = dict(os.environ, PEERS_WORK=str(work))
    h = ",".join(f"{v:.7f}" if i < 2 else f"{v:g}" for i, v in enumerate(home))
    proc = _spawn([str(dist / "run"), "-I", str(n), "--speedup", f"{speedup:g}", "--home", h,
                   "--wipe", *extra_args], env, log)
    port = 5760 + 10 * n
    return PeerSITL("arduplane", n, f"tcp:127.0.0.1:{port}", f"tcp://127.0.0.1:{port}", 1,
                    speedup, proc, work, log)


def start_px4(*, speedup: float = 10.0, home: tuple[float, float, float],
              instance: int | None = None, params: dict[str, float] | None = None) -> PeerSITL:
    """Start PX4 SITL (SIH airplane); its API link arrives on UDP 14540+instance.

    ``home`` is (lat, lon, alt AMSL). ``params`` are set after its start script (by default
    MIS_TKO_LAND_REQ=0: missions need not end with a landing). Instances 1..9 are tried: PX4's
    start script sends the API link to 14540+N only up to N = 9.
    """
    dist, n, work, log = _prepare("px4", instance, 1, 9)
    post = {"MIS_TKO_LAND_REQ": 0}
    post.update(params or {})
    gcs = 24550 + n            # keep its GCS link away from a real ground station on 14550
    env = dict(os.environ, PEERS_WORK=str(work), PX4_SIM_SPEED_FACTOR=f"{speedup:g}",
               PX4_HOME_LAT=f"{home[0]:.7f}", PX4_HOME_LON=f"{home[1]:.7f}",
               PX4_HOME_ALT=f"{home[2]:g}", PX4_GCS_PORT=str(gcs),
               SIH_POST_PARAMS=" ".join(f"{k}={v:g}" for k, v in post.items()))
    proc = _spawn([str(dist / "run"), str(n), "--fresh"], env, log)
    port = 14540 + n
    return PeerSITL("px4", n, f"udpin:0.0.0.0:{port}", f"udpin://0.0.0.0:{port}", n + 1,
                    speedup, proc, work, log, extra={"gcs_port": gcs})


def wait_heartbeat(conn, sysid: int, timeout_s: float = 60.0, proc: PeerSITL | None = None):
    """The first HEARTBEAT of ``sysid`` component 1 on a pymavlink ``conn`` (TimeoutError)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and not proc.alive():
            raise RuntimeError(f"{proc.kind} SITL exited:\n{proc.log_tail()}")
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if m is not None and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            return m
    raise TimeoutError(f"no HEARTBEAT from system {sysid} in {timeout_s:g} s")


def connect(peer: PeerSITL, *, source_system: int = 245, timeout_s: float = 60.0):
    """A pymavlink connection to ``peer``'s API link, after its first HEARTBEAT."""
    from pymavlink import mavutil
    deadline = time.monotonic() + timeout_s
    conn = None
    while conn is None:
        try:
            conn = mavutil.mavlink_connection(peer.url, source_system=source_system,
                                              autoreconnect=False)
        except OSError:
            if time.monotonic() > deadline or not peer.alive():
                raise
            time.sleep(0.2)
    wait_heartbeat(conn, peer.sysid, max(1.0, deadline - time.monotonic()), peer)
    return conn


#: the real aircraft's airspeeds (cruise, min, max): ArduPlane plane.parm: AIRSPEED_MIN 10,
#: CRUISE 22, MAX 30; PX4 SIH airplane: FW_AIRSPD_MIN 10, TRIM 15, MAX 20; with margin to the stall
AIRCRAFT = {"arduplane": (20.0, 14.0, 28.0), "px4": (15.0, 11.0, 19.0)}

#: A layout sized for these small aircraft (the bundled scenarios are for 60 m/s aircraft that
#: take off to 800 m: the SIH airplane climbs at ~2.6 m/s, so that takeoff alone is 275 sim-s).
SMALL_SCENARIO = """
name = "peer-{kind}"
[world]
size_m = [4000, 9000, 1500]
home = {{ lat = {lat}, lon = {lon}, alt_amsl_m = {alt} }}
[mission]
start_m = [0, 300, 150]
goal_m = [300, 7000, 150]
planning_buffer_m = 100
[aircraft]
cruise_mps = {cruise}
min_speed_mps = {vmin}
max_speed_mps = {vmax}
max_bank_deg = 40
max_climb_mps = 4
max_sink_mps = 4
[formation]
offsets_m = [[{ox}, {oy}, {oz}]]
[[threats]]
kind = "radar"
name = "R1"
center_m = [-700, 3500, 0]
radius_m = 350
"""


def small_scenario(kind: str, folder: Path, *, home: tuple[float, float, float] = (-35.363261, 149.165230, 584.0),
                   offset: tuple[float, float, float] = (80.0, -80.0, 0.0)) -> Path:
    """A scenario file for ``kind``'s aircraft (one radar, start 300 m north at 150 m), written
    to ``folder``; the peer tests plan their flown missions on it."""
    cruise, vmin, vmax = AIRCRAFT[kind]
    p = folder / f"peer-{kind}.toml"
    p.write_text(SMALL_SCENARIO.format(kind=kind, lat=home[0], lon=home[1], alt=home[2], cruise=cruise,
                                       vmin=vmin, vmax=vmax, ox=offset[0], oy=offset[1], oz=offset[2]))
    return p


def start_mission(v, *, within_sim_s: float = 60.0, what: Callable[[], str] = lambda: "",
                  climb_limits: tuple[float, float] | None = None) -> float:
    """Put the ``mission_planner`` ``Vehicle`` ``v`` in AUTO / MISSION, armed, its mission started;
    returns the vehicle's clock (s) when the HEARTBEAT showed both.

    Every request is fire-and-forget and confirmed from the HEARTBEAT: under load a COMMAND_ACK
    is what gets lost on a flooded link, and a wait for it would fail a vehicle that did arm.
    Repeated every sim second (every 2 nominal sim-s of wall time on a silent link). AssertionError
    after ``within_sim_s`` of the vehicle's clock (a wall-clock hang guard of 4x nominal + 60 s),
    with the vehicle's last STATUSTEXTs and ``what()``. ``climb_limits`` (climb, sink m/s): the
    aircraft the mission was planned for, set first (``Autopilot.set_climb_limits``).
    """
    from mission_planner.mavlink.vehicle import mavlink as C
    ap, conn, sysid = v.autopilot, v.conn, v.sysid
    if climb_limits is not None:
        ap.set_climb_limits(v, *climb_limits)
    ap.before_takeoff(v)        # PX4: its altitude controller's reset (a no-op for ArduPilot / when armed)
    wall0 = time.monotonic()
    guard = within_sim_s / v.speedup * 4 + 60.0
    t0 = None
    next_sim, next_wall = -math.inf, 0.0
    while True:
        v.pump(0.05)
        now, wall = v.clock(), time.monotonic()
        if v.tm.armed and v.in_mode("mission") and (not ap.home_at_seq0 or v.tm.mission_current > 0):
            return now
        if t0 is None and v.tm.time_boot_ms:
            t0 = now
        if (t0 is not None and now - t0 > within_sim_s) or wall - wall0 > guard:
            raise AssertionError(
                f"vehicle {sysid} not armed in mission mode within {within_sim_s:g} sim-s: mode "
                f"{ap.mode_name(v.tm.custom_mode)}, armed {v.tm.armed}, MISSION_CURRENT {v.tm.mission_current}, "
                f"sim {now:.1f} s, wall {wall - wall0:.0f} s {what()}\nSTATUSTEXT:\n" + "\n".join(v.tm.statustext[-20:]))
        if now < next_sim and wall < next_wall:
            continue
        next_sim, next_wall = now + 1.0, wall + 2.0 / v.speedup
        if not v.in_mode("mission"):
            v.request_mode("mission")
        elif not v.tm.armed:
            conn.mav.command_long_send(sysid, 1, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        else:
            # ArduPlane in AUTO waits on the ground for MISSION_START (PX4 starts by itself)
            conn.mav.command_long_send(sysid, 1, C.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)


#: What PX4's start script streams on its GCS link at 50 Hz of *sim* time (measured at a nominal
#: 5x: ~1650 messages a wall second on that link, 7 types at ~220/s each). A ground station on
#: a real aircraft sees 350 a second; at a speed-up it is a flood that a Python client spends its
#: time parsing (a pymavlink mission upload on it took 171 s wall on a loaded machine).
PX4_GCS_FLOODS = {31: -1, 32: -1, 30: -1, 83: -1, 85: -1, 36: -1, 33: 2e5}
#               (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_TARGET,
#                POSITION_TARGET_LOCAL_NED, SERVO_OUTPUT_RAW off; GLOBAL_POSITION_INT 5 Hz)


def quiet_px4_gcs_link(peer: PeerSITL) -> None:
    """Bring ``peer``'s GCS link down to real-aircraft rates (SET_MESSAGE_INTERVAL is per link
    and stays set): the sim-time 50 Hz streams of ``PX4_GCS_FLOODS`` off or slowed."""
    from pymavlink import mavutil
    g = mavutil.mavlink_connection(f"udpin:0.0.0.0:{peer.extra['gcs_port']}", source_system=246)
    try:
        wait_heartbeat(g, peer.sysid, 60.0, peer)
        for _ in range(2):                   # UDP on one host; twice against a full socket buffer
            for mid, us in PX4_GCS_FLOODS.items():
                g.mav.command_long_send(peer.sysid, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        mid, us, 0, 0, 0, 0, 0)
    finally:
        g.close()


def stop_process(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM a child (a ``follow`` process), SIGKILL it if it outlives ``grace_s``."""
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()


class LineReader(threading.Thread):
    """Collects a child process's stdout lines (a follower's events) as they come."""

    def __init__(self, proc: subprocess.Popen) -> None:
        super().__init__(daemon=True)
        self.proc, self.lines = proc, []

    def run(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def has(self, text: str) -> bool:
        return any(text in ln for ln in list(self.lines))

    def count(self, text: str) -> int:
        return sum(text in ln for ln in list(self.lines))

    def last_t(self, text: str) -> float:
        """The t= (the follower's own sim clock) of the last event line holding ``text``."""
        for ln in reversed(list(self.lines)):
            if text in ln and ln.startswith("event t="):
                return float(ln.split()[1][2:])
        raise AssertionError(f"no event {text!r}")
