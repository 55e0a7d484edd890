"""`mission-planner upload|download|regen-missions`: missions to and from a vehicle, and the
bundled planned missions in ``missions/``.

upload FILE --connect URL [--via pymavlink|mavsdk] [--sysid N] [--flavour auto|px4|ardupilot]
    Reads the file first (a bad file: exit 2, nothing sent), finds the vehicle (none: exit 4),
    uploads, downloads and compares every item; exit 0 only when the vehicle holds exactly that
    mission (rejected or different: exit 5). ``auto`` takes the flavour from HEARTBEAT.autopilot:
    ArduPilot -> home at seq 0, anything else -> PX4 layout.
download --connect URL -o FILE
    Writes the vehicle's mission as ``.plan`` or ``.waypoints``.
plan SCENARIO -o FILE.waypoints|FILE.plan
    This module adds the two mission formats to the ``plan`` command's writers.
regen-missions [--check]
    Plans every ``missions/scenario*.toml`` with the fixed seed and writes ``.plan`` and
    ``.waypoints`` beside it; ``--check`` writes nothing and exits 1 when a file is stale.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable

from ..errors import InputError
from ..mission import Mission, MissionItem, mission_for_scenario
from ..mission_files import MISSION_SUFFIXES, plan_text, read_mission, waypoints_text, write_mission

__all__ = ["register", "upload_file", "download_mission", "regen_missions", "bundled_mission_texts",
           "write_plan_mission",
           "BUNDLE_SEED", "BUNDLE_ITERATIONS", "BUNDLE_PLANNER", "flavour_of_autopilot"]

VIAS = ("pymavlink", "mavsdk")
FLAVOUR_CHOICES = ("auto", "px4", "ardupilot")

# The bundled missions: the hybrid planner (the default), a fixed seed and an iteration budget (deterministic;
# a wall-clock budget would not be).
BUNDLE_PLANNER = "hybrid"
BUNDLE_SEED = 1
BUNDLE_ITERATIONS = 3000
MISSIONS_DIR = Path(__file__).resolve().parents[2] / "missions"


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def flavour_of_autopilot(autopilot: int) -> str:
    """HEARTBEAT.autopilot -> mission layout: ArduPilot keeps home at seq 0, others do not."""
    from ..mavlink.vehicle import flavour_of_autopilot as of_autopilot
    return of_autopilot(autopilot)


class _Session:
    """An open client of either stack with the vehicle's flavour and system id resolved."""

    def __init__(self, url: str, via: str, sysid: int | None, flavour: str, timeout: float,
                 progress: Callable[[str], None], signing_key: bytes | None = None) -> None:
        self.url, self.via, self.sysid, self.flavour = url, via, sysid, flavour
        self.timeout, self.progress = timeout, progress
        self.signing_key = signing_key
        if signing_key is not None and via != "pymavlink":
            raise InputError("MAVLink 2 signing is done by the pymavlink client: use --via pymavlink",
                             field="--signing-key")
        self._conn = None
        self._sdk = None
        self.client = None

    def __enter__(self) -> "_Session":
        try:
            self._open()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _open(self) -> None:
        if self.via == "mavsdk":
            from ..mavlink.mavsdk_transfer import MavsdkMissionClient
            self._sdk = MavsdkMissionClient(self.url, self.sysid, self.timeout, self.progress)
            self._sdk.__enter__()
            self.client, self.sysid = self._sdk, self._sdk.sysid
            detected = self._sdk.flavour or "px4"
        else:
            from ..mavlink.link import connect_pymavlink, wait_heartbeat
            from ..mavlink.mission_transfer import PymavlinkMissionClient
            self._conn = connect_pymavlink(self.url, signing_key=self.signing_key)
            hb = wait_heartbeat(self._conn, self.sysid, self.timeout)
            self.sysid = hb.get_srcSystem()
            detected = flavour_of_autopilot(hb.autopilot)
            self.client = PymavlinkMissionClient(self._conn, self.sysid, hb.get_srcComponent(),
                                                 progress=self.progress)
            self.progress(f"pymavlink: system {self.sysid} at {self.url} "
                          f"(autopilot {hb.autopilot}: {detected} layout)")
        if self.flavour == "auto":
            self.flavour = detected
        elif self.flavour != detected:
            self.progress(f"note: --flavour {self.flavour} overrides the detected {detected}")

    def __exit__(self, *exc) -> None:
        if self._sdk is not None:
            self._sdk.close()
            self._sdk = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def upload_file(path: str | Path, url: str, *, via: str = "pymavlink", sysid: int | None = None,
                flavour: str = "auto", timeout: float = 10.0, attempts: int = 3,
                progress: Callable[[str], None] | None = None,
                signing_key: bytes | None = None) -> tuple[Mission, list[MissionItem], str]:
    """Read ``path``, upload it, verify it. Returns (mission, downloaded items, flavour used).

    Raises InputError (bad file, before any connection), LinkError (no vehicle / timeouts),
    VehicleError (rejected or not identical).
    """
    from ..mavlink.mission_transfer import upload_and_verify
    mission = read_mission(path)
    say = progress or (lambda s: None)
    with _Session(url, via, sysid, flavour, timeout, say, signing_key) as s:
        items = mission.for_flavour(s.flavour)
        got = upload_and_verify(s.client, items, home_at_seq0=s.flavour == "ardupilot",
                                attempts=attempts, progress=say)
        return mission, got, s.flavour


def download_mission(url: str, *, via: str = "pymavlink", sysid: int | None = None,
                     flavour: str = "auto", timeout: float = 10.0,
                     progress: Callable[[str], None] | None = None,
                     signing_key: bytes | None = None) -> Mission:
    """The vehicle's mission as a flavour-independent ``Mission``."""
    say = progress or (lambda s: None)
    with _Session(url, via, sysid, flavour, timeout, say, signing_key) as s:
        return Mission.from_flavour(s.client.download(), s.flavour)


# ------------------------------------------------------------------ bundled missions
def bundled_mission_texts(missions_dir: Path = MISSIONS_DIR,
                          progress: Callable[[str], None] | None = None) -> dict[Path, str]:
    """Freshly planned ``.plan``/``.waypoints`` text for every scenario TOML in ``missions_dir``."""
    from ..planning import plan_path
    from ..scenario import load_scenario
    say = progress or (lambda s: None)
    out: dict[Path, str] = {}
    tomls = sorted(missions_dir.glob("scenario*.toml"))
    if not tomls:
        raise InputError("no scenario*.toml files", file=str(missions_dir))
    for toml in tomls:
        sc = load_scenario(toml)
        plan = plan_path(sc, BUNDLE_PLANNER, seed=BUNDLE_SEED, iterations=BUNDLE_ITERATIONS)
        mission = mission_for_scenario(plan.waypoints, sc)
        say(f"{toml.name}: {len(plan.waypoints)} waypoints, {len(mission)} items, "
            f"{plan.metrics['length_m']:.0f} m")
        out[toml.with_suffix(".plan")] = plan_text(mission)
        out[toml.with_suffix(".waypoints")] = waypoints_text(mission)
    return out


def regen_missions(missions_dir: Path = MISSIONS_DIR, *, check: bool = False,
                   progress: Callable[[str], None] | None = None) -> list[Path]:
    """Write the bundled missions (or, with ``check``, only list the stale ones)."""
    from ..atomic import write_text_atomic
    stale = []
    for path, text in bundled_mission_texts(missions_dir, progress).items():
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current != text:
            stale.append(path)
            if not check:
                write_text_atomic(path, text)
    return stale


# ------------------------------------------------------------------ plan -o FILE.waypoints|.plan
def write_plan_mission(plan, scenario, path: Path) -> None:
    """``plan`` command writer: the plan's waypoints as the scenario's mission file."""
    write_mission(mission_for_scenario(plan.waypoints, scenario), path)


def _register_plan_writers() -> None:
    from .plan_cmd import register_writer
    for suffix in MISSION_SUFFIXES:
        register_writer(suffix, write_plan_mission)


_register_plan_writers()


# ------------------------------------------------------------------ CLI
def _add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", required=True, metavar="URL",
                   help="udpout://HOST:PORT, udpin://IP:PORT, tcp://HOST:PORT, serial:///dev/X:BAUD "
                        "(pymavlink's udpout:HOST:PORT style too)")
    p.add_argument("--via", choices=VIAS, default="pymavlink", help="client stack (default pymavlink)")
    p.add_argument("--sysid", type=int, default=None, help="target system id (default: the first vehicle)")
    p.add_argument("--flavour", choices=FLAVOUR_CHOICES, default="auto",
                   help="mission layout: ardupilot = home at seq 0, px4 = none (default: from HEARTBEAT)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the vehicle (default 10)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex digits, the file sitl-sim "
                        "--signing-key reads): sign everything, accept only signed frames")


def _key(args: argparse.Namespace) -> bytes | None:
    from ..mavlink.signing import read_signing_key
    return read_signing_key(args.signing_key) if args.signing_key else None


def _upload(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    mission, got, flavour = upload_file(args.file, args.connect, via=args.via, sysid=args.sysid,
                                        flavour=args.flavour, timeout=args.timeout,
                                        attempts=args.attempts, progress=_stderr,
                                        signing_key=_key(args))
    print(f"uploaded and verified {len(got)} items ({len(mission)} mission items, {flavour} layout) "
          f"via {args.via} to {args.connect} in {time.perf_counter() - t0:.2f} s")
    return 0


def _download(args: argparse.Namespace) -> int:
    if Path(args.output).suffix.lower() not in MISSION_SUFFIXES:
        raise InputError(f"unknown mission file type (use {' or '.join(MISSION_SUFFIXES)})",
                         file=args.output, field="-o")
    mission = download_mission(args.connect, via=args.via, sysid=args.sysid, flavour=args.flavour,
                               timeout=args.timeout, progress=_stderr, signing_key=_key(args))
    write_mission(mission, args.output)
    print(f"wrote {len(mission)} items to {args.output}")
    return 0


def _regen(args: argparse.Namespace) -> int:
    d = Path(args.dir)
    stale = regen_missions(d, check=args.check, progress=_stderr)
    if args.check:
        for p in stale:
            print(f"stale: {p} (run `mission-planner regen-missions`)")
        return 1 if stale else 0
    print(f"wrote {len(stale)} changed file(s) in {d}" if stale else f"all bundled missions in {d} up to date")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    u = sub.add_parser("upload", help="upload a .plan/.waypoints mission, then download and verify it")
    u.add_argument("file")
    _add_link_args(u)
    u.add_argument("--attempts", type=int, default=3,
                   help="tries of a step (upload, download) that times out (default 3)")
    u.set_defaults(func=_upload)
    d = sub.add_parser("download", help="download the vehicle's mission to a .plan/.waypoints file")
    _add_link_args(d)
    d.add_argument("-o", "--output", required=True, help="FILE.plan or FILE.waypoints")
    d.set_defaults(func=_download)
    r = sub.add_parser("regen-missions",
                       help="re-plan missions/scenario*.toml (fixed seed) into .plan and .waypoints")
    r.add_argument("--dir", default=str(MISSIONS_DIR), help="directory of scenario TOMLs")
    r.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file is stale")
    r.set_defaults(func=_regen)
