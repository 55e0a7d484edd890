"""`mission-planner upload|download|regen-missions`: argument parsing only.

upload FILE --connect URL [--via pymavlink|mavsdk] [--sysid N] [--flavour auto|px4|ardupilot]
    Reads the file first (a bad file: exit 2, nothing sent), finds the vehicle (none: exit 4),
    refuses what the autopilot would refuse (exit 5, nothing sent), uploads, downloads and
    compares with what the autopilot stores of it (its storage model); exit 0 only when they
    agree (rejected or different: exit 5, differences listed). ``auto`` takes the autopilot
    family from HEARTBEAT.autopilot.
download --connect URL -o FILE
    Writes the vehicle's mission as ``.plan`` or ``.waypoints``.
regen-missions [--check]
    Plans every ``missions/scenario*.toml`` with the fixed seed and writes ``.plan`` and
    ``.waypoints`` beside it; ``--check`` writes nothing and exits 1 when a file is stale.

The work is done by the library: ``mavlink.session`` (upload/download) and ``bundle``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..autopilots import NAMES
from ..bundle import MISSIONS_DIR, regen_missions
from ..errors import InputError
from ..mavlink.session import VIAS, download_mission, upload_file
from ..mission_files import MISSION_SUFFIXES, write_mission

__all__ = ["register"]
# ``upload_file`` stays importable from here only until demo.py imports it from mavlink.session.

FLAVOUR_CHOICES = ("auto",) + NAMES


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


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
    mission, got, autopilot = upload_file(args.file, args.connect, via=args.via, sysid=args.sysid,
                                          flavour=args.flavour, timeout=args.timeout,
                                          attempts=args.attempts, progress=_stderr,
                                          signing_key=_key(args))
    print(f"uploaded and verified {len(got)} items ({len(mission)} mission items, "
          f"{autopilot.name} layout) via {args.via} to {args.connect} "
          f"in {time.perf_counter() - t0:.2f} s")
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
