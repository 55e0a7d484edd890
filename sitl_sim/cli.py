"""``sitl-sim``: run simulated vehicles, ``sitl-sim bench`` to measure the real-time factor, or
``sitl-sim fuzz`` to fuzz the receive path."""
from __future__ import annotations

import argparse
import math
import os
import resource
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Callable, TypeVar

from .flavours import FLAVOURS
from .model import AircraftParams
from .simulator import DEFAULT_BASE_PORT, PORT_STRIDE, Simulator
from .vehicle import DEFAULT_HOME, VehicleConfig, spaced_home

T = TypeVar("T")
#: environment variable: a directory where ``sitl-sim`` writes a cProfile of its clock loop
PROFILE_ENV = "SITL_SIM_PROFILE"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:   # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def parse_home(text: str) -> tuple[float, ...]:
    """'lat,lon,alt[,heading]' -> tuple."""
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--home {text!r}: expected lat,lon,alt[,heading] numbers") from None
    if len(vals) not in (3, 4) or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"--home {text!r}: expected lat,lon,alt[,heading]")
    if not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180):
        raise argparse.ArgumentTypeError(f"--home {text!r}: lat/lon out of range")
    return vals


def load_aircraft(path: str) -> AircraftParams:
    """AircraftParams from a TOML file with an [aircraft] table or the keys at top level."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as e:
        raise ValueError(f"--aircraft {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"--aircraft {path}: invalid TOML: {e}") from None
    table = data.get("aircraft", data)
    if not isinstance(table, dict):
        raise ValueError(f"--aircraft {path}: [aircraft] must be a table")
    try:
        return AircraftParams.from_mapping(table)
    except (ValueError, TypeError) as e:
        raise ValueError(f"--aircraft {path}: {e}") from None


def _positive(kind):
    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not v > 0 or (isinstance(v, float) and not math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
        return v
    return conv


def _nonneg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def _read_key(path: str) -> bytes:
    raw = Path(path).read_bytes()
    if len(raw) == 32:
        return raw
    text = raw.decode("ascii", "replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"--signing-key {path}: expected 32 raw bytes or 64 hex digits")
    return key


def _per_vehicle(option: str, values: list[str], n_vehicles: int, load: Callable[[str], T]
                 ) -> tuple[T | None, dict[int, T]]:
    """``option`` values ``[SYSID=]VALUE`` -> (the every-vehicle value, {sysid: value}); each
    VALUE is ``load``ed once. ValueError names the option and the value as given, never what
    was loaded (a key)."""
    common: T | None = None
    per: dict[int, T] = {}
    for v in values:
        head, sep, rest = v.partition("=")
        if sep and head.strip().isdigit():
            sysid = int(head)
            if not 1 <= sysid <= n_vehicles:
                raise ValueError(f"{option} {v}: no vehicle with system id {sysid} "
                                 f"(--vehicles {n_vehicles})")
            if sysid in per:
                raise ValueError(f"{option} {v}: system {sysid} given twice")
            per[sysid] = load(rest)
        else:
            if common is not None:
                raise ValueError(f"{option} {v}: a value for every vehicle given twice")
            common = load(v)
    return common, per


def parse_signing_keys(values: list[str], n_vehicles: int) -> dict[int, bytes | None]:
    """``--signing-key`` values -> key per system id 1..n: ``FILE`` for all, ``N=FILE`` for
    system N (which wins over the all-vehicles key). ValueError naming the option, never the key."""
    common, per = _per_vehicle("--signing-key", values, n_vehicles, _read_key)
    return {i: per.get(i, common) for i in range(1, n_vehicles + 1)}


def parse_aircraft(values: list[str], n_vehicles: int) -> dict[int, AircraftParams]:
    """--aircraft [SYSID=]FILE values -> {sysid: AircraftParams}: a bare file is every vehicle's,
    SYSID= overrides it for one vehicle (a formation mixes airframes)."""
    common, per = _per_vehicle("--aircraft", values, n_vehicles, load_aircraft)
    base = common if common is not None else AircraftParams()
    return {i: per.get(i, base) for i in range(1, n_vehicles + 1)}


def build_run_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sitl-sim", description="Lightweight fixed-wing SITL speaking MAVLink 2 over UDP. "
                "Vehicle i (0-based) has system id i+1 and listens on 127.0.0.1:BASE_PORT+10*i. "
                "Run 'sitl-sim bench' for the benchmark, 'sitl-sim fuzz' to fuzz the receive path.")
    p.add_argument("--vehicles", type=_positive(int), default=1, help="number of vehicles (default 1)")
    p.add_argument("--speedup", type=_positive(float), default=None, help="sim seconds per wall second (default 1)")
    p.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT, help=f"UDP port of vehicle 1 (default {DEFAULT_BASE_PORT})")
    p.add_argument("--flavour", choices=sorted(FLAVOURS), default="px4", help="autopilot flavour (default px4)")
    p.add_argument("--home", type=parse_home, default=DEFAULT_HOME, help="lat,lon,alt_amsl[,heading_deg] of vehicle 1")
    p.add_argument("--aircraft", action="append", default=[], metavar="[SYSID=]FILE",
                   help="TOML with an [aircraft] table (cruise_mps, ...) for every vehicle, or with "
                        "SYSID= for that vehicle only (repeatable)")
    p.add_argument("--out", action="append", default=[], metavar="udp:HOST:PORT", help="extra push endpoint (repeatable)")
    p.add_argument("--spacing-m", type=_finite, default=100.0,
                   help="extra vehicles' homes this far apart to the right of the home heading, "
                        "negative: to the left (default 100)")
    p.add_argument("--airborne", type=_nonneg, metavar="ALT_M", help="start airborne at this height above home, loitering")
    p.add_argument("--signing-key", action="append", default=[], metavar="[SYSID=]FILE",
                   help="MAVLink 2 signing key (32 bytes raw or 64 hex digits) for every vehicle, "
                        "or with SYSID= for that vehicle only (repeatable; never printed)")
    p.add_argument("--fs-timeout", type=_positive(float), default=3.0, help="setpoint-loss failsafe, sim s (default 3)")
    p.add_argument("--lockstep", nargs="?", const="", type=parse_participants, metavar="SYSID[:PERIOD],...",
                   help="lock-step: run as fast as the participants allow; each listed vehicle's companion "
                        "(or a ground station on that vehicle's link) gates the clock every PERIOD sim s "
                        "(default --lockstep-period) with tick-done markers; unlisted ones join by sending one")
    p.add_argument("--no-tecs-model", action="store_true",
                   help="px4 flavour: fly the altitude setpoint directly instead of modelling PX4's TECS "
                        "altitude reference (from 0 m AMSL at boot, rate-limited by FW_T_CLMB_R_SP/"
                        "FW_T_SINK_R_SP; a client resets it before takeoff)")
    p.add_argument("--boot-ready", action="store_true",
                   help="vehicles boot with a GPS fix and their mission storage ready (default: as the "
                        "flavour's real autopilot was measured: ArduPlane ~9 sim-s without a fix, uploads "
                        "refused with MAV_MISSION_NO_SPACE for ~3 sim-s)")
    p.add_argument("--lockstep-period", type=_positive(float), default=0.1, metavar="S",
                   help="default control period of a participant, sim s, a multiple of 0.02 (default 0.1)")
    p.add_argument("--lockstep-timeout", type=_positive(float), default=10.0, metavar="WALL_S",
                   help="drop a participant silent this many wall seconds at a boundary (default 10)")
    p.add_argument("--lockstep-join-timeout", type=_positive(float), default=60.0, metavar="WALL_S",
                   help="... or this many before its first marker (default 60)")
    return p


def parse_participants(text: str) -> dict[int, float | None]:
    """'2,3,4' or '1:1.0,2' -> {sysid: period_s or None}; '' -> {} (participants join by message)."""
    out: dict[int, float | None] = {}
    for part in filter(None, (x.strip() for x in text.split(","))):
        sysid, _, period = part.partition(":")
        try:
            sid = int(sysid)
            per = float(period) if period else None
        except ValueError:
            raise argparse.ArgumentTypeError(f"--lockstep {text!r}: expected SYSID[:PERIOD_S],...") from None
        if not 1 <= sid <= 255 or (per is not None and not (per > 0 and math.isfinite(per))):
            raise argparse.ArgumentTypeError(f"--lockstep {text!r}: sysid 1..255, period > 0")
        out[sid] = per
    return out


def _attach_negative_values(argv: list[str], options: tuple[str, ...]) -> list[str]:
    """``--home -35.3,149.1,584`` -> ``--home=-35.3,...``: argparse would take a southern
    latitude for an option, and most of the world's users would trip on it."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in options and i + 1 < len(argv) and argv[i + 1][:1] == "-" and argv[i + 1][1:2].isdigit():
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def main(argv: list[str] | None = None) -> int:
    """Console entry point."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "bench":
        from .bench import main as bench_main
        return bench_main(argv[1:])
    if argv and argv[0] == "fuzz":
        from .fuzz import main as fuzz_main
        return fuzz_main(argv[1:])
    parser = build_run_parser()
    a = parser.parse_args(_attach_negative_values(argv, ("--home", "--spacing-m")))
    last = a.base_port + PORT_STRIDE * (a.vehicles - 1)
    if not 1024 <= a.base_port or last > 65535:
        parser.error(f"--base-port {a.base_port}: ports {a.base_port}..{last} must lie in 1024..65535")
    try:
        aircraft = parse_aircraft(a.aircraft, a.vehicles)
        keys = parse_signing_keys(a.signing_key, a.vehicles)
        from .endpoint import parse_udp_url
        for u in a.out:
            parse_udp_url(u)
    except (ValueError, OSError) as e:
        parser.error(str(e))
    configs = []
    for i in range(a.vehicles):
        home = spaced_home(a.home, i, a.spacing_m)
        hdg = home[3] if len(home) > 3 else 0.0
        configs.append(VehicleConfig(flavour=a.flavour, home=home, aircraft=aircraft[i + 1], outs=tuple(a.out),
                                     airborne=None if a.airborne is None else (a.airborne, hdg),
                                     signing_key=keys[i + 1], fs_timeout_s=a.fs_timeout,
                                     tecs_model=not a.no_tecs_model,
                                     **({"gps_ready_s": 0.0, "mission_ready_s": 0.0} if a.boot_ready else {})))
    gate = None
    if a.lockstep is None:
        a.speedup = 1.0 if a.speedup is None else a.speedup
    else:
        from .simulator import LockstepGate

        if a.speedup is not None:
            parser.error("--speedup and --lockstep exclude each other: lock-step runs as fast as its participants")
        a.speedup = math.inf
        gate = LockstepGate(a.lockstep, period_s=a.lockstep_period, timeout_s=a.lockstep_timeout,
                            join_timeout_s=a.lockstep_join_timeout)
    try:
        sim = Simulator(configs, speedup=a.speedup, base_port=a.base_port, gate=gate)
    except ValueError as e:
        parser.error(str(e))
    except OSError as e:
        sys.stderr.write(f"sitl-sim: error: {e}\n")
        return 1
    for v in sim.vehicles:
        print(f"vehicle {v.sysid} sysid {v.sysid} udp 127.0.0.1:{v.port} flavour {v.flavour.name}", flush=True)
    done = threading.Event()

    def on_signal(signum, frame):
        done.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    prof_dir = os.environ.get(PROFILE_ENV)
    if prof_dir:
        # a deterministic profile of the clock loop's thread (process time: a loaded machine's
        # waits are not counted), read with `python -m pstats DIR/sitl-sim.prof`
        import cProfile
        sim.profiler = cProfile.Profile(time.process_time)
    sim.start()
    print("ready", flush=True)
    w0, s0 = time.monotonic(), sim.sim_time
    while not done.wait(2.0):
        w1, s1 = time.monotonic(), sim.sim_time
        target = f"lock-step, {len(gate.members)} participant(s)" if gate is not None else f"target {a.speedup:g}x"
        sys.stderr.write(f"sim t={s1:9.1f} s  speed-up {(s1 - s0) / max(w1 - w0, 1e-9):7.1f}x ({target})\n")
        sys.stderr.flush()
        w0, s0 = w1, s1
    sim.close()
    if sim.profiler is not None:
        sim.profiler.dump_stats(str(Path(prof_dir) / "sitl-sim.prof"))
    if gate is not None and gate.dropped:
        sys.stderr.write(f"sitl-sim: lock-step dropped silent participant(s) {sorted(set(gate.dropped))}\n")
    ru = resource.getrusage(resource.RUSAGE_SELF)
    sys.stderr.write(f"sitl-sim: stopped at sim t={sim.sim_time:.1f} s (CPU user {ru.ru_utime:.2f} s, "
                     f"system {ru.ru_stime:.2f} s; {ru.ru_nvcsw} waits)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
