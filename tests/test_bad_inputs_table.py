"""Bad files and arguments across every command, one table: each row gets a one-line error (no
traceback), the documented exit code (2 bad input, 3 planning failed, 4 no vehicle; README,
mission_planner/errors.py) and leaves nothing half written (no output file, no temp file).

Commands run in-process through their real entry points (``mission_planner.cli.main``,
``sitl_sim.cli.main``): argparse errors are the same ``SystemExit(2)`` a shell would see.
"""
from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from mission_planner.cli import main as mp_main
from sitl_sim.cli import main as sitl_main

GOOD = """name = "t"
description = "one radar"
[world]
size_m = [15000, 20000, 5000]
home = { lat = 47.397742, lon = 8.545594, alt_amsl_m = 488.0 }
[mission]
start_m = [1500, 2000, 800]
goal_m = [9000, 16000, 1500]
planning_buffer_m = 200
[aircraft]
cruise_mps = 60
min_speed_mps = 45
max_speed_mps = 80
max_bank_deg = 45
max_climb_mps = 10
max_sink_mps = 10
[formation]
offsets_m = [[150, -150, -150]]
[[threats]]
kind = "radar"
name = "R1"
center_m = [5000, 8000, 0]
radius_m = 2000
"""

WPL_GOOD = ("QGC WPL 110\n"
            "0\t1\t3\t22\t10\t0\t0\t0\t47.4\t8.54\t100\t1\n"
            "1\t0\t3\t16\t0\t0\t0\t0\t47.41\t8.55\t120\t1\n")


def _sc(**subs: str) -> str:
    text = GOOD
    for old, new in subs.items():
        old = old.replace("__", " = ").replace("_EQ_", " = ")
        assert old in text or old.startswith("+"), old
        text = text + new if old.startswith("+") else text.replace(old, new)
    return text


def _replace(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


NOBODY = f"udpout://127.0.0.1:{_free_port()}"

# (id, files {name: text|bytes}, argv (with {d} = the directory), exit code, output that must not exist)
SCENARIOS = {
    "garbage.toml": b"\x00\xff\xfe not toml [[[",
    "notoml.toml": "name = \n[world",
    "start_in.toml": _replace("start_m = [1500, 2000, 800]", "start_m = [5000, 8000, 100]"),
    "negrad.toml": _replace("radius_m = 2000", "radius_m = -5"),
    "goal_out.toml": _replace("goal_m = [9000, 16000, 1500]", "goal_m = [9000, 26000, 1500]"),
    "noworld.toml": GOOD.replace("[world]\nsize_m = [15000, 20000, 5000]\n", ""),
    "size2.toml": _replace("size_m = [15000, 20000, 5000]", "size_m = [15000, 20000]"),
    "kind.toml": _replace('kind = "radar"', 'kind = "laser"'),
    "aaa_noh.toml": _replace('kind = "radar"', 'kind = "aaa"'),
    "lat.toml": _replace("lat = 47.397742", "lat = 95.0"),
    "speeds.toml": _replace("min_speed_mps = 45", "min_speed_mps = 90"),
    "offsets.toml": _replace("offsets_m = [[150, -150, -150]]", "offsets_m = [[150, -150]]"),
    "strnum.toml": _replace("radius_m = 2000", 'radius_m = "big"'),
    "nan.toml": _replace("max_bank_deg = 45", "max_bank_deg = nan"),
    # a goal walled in by a radar dome it sits just outside of: feasible input, no path within 1 iteration
    "walled.toml": _replace("goal_m = [9000, 16000, 1500]", "goal_m = [5000, 8000, 2300]"),
}
MISSIONS = {
    "hdr.waypoints": "QGC WPL 999\n0\t1\t3\t16\t0\t0\t0\t0\t47\t8\t100\t1\n",
    "cols.waypoints": "QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\n",
    "num.waypoints": WPL_GOOD.replace("47.41", "north"),
    "empty.waypoints": "",
    "json.plan": "{ not json",
    "plantype.plan": json.dumps({"fileType": "Fence", "version": 1}),
    "items.plan": json.dumps({"fileType": "Plan", "version": 1, "mission": {"items": "x"}}),
    "binary.plan": b"\x89PNG\r\n\x1a\n\x00\x00",
}
KEYS = {"short.key": b"\x01" * 31, "hex.key": "zz" * 32}

ROWS = [
    # scenario check / show
    ("check-missing", ["scenario", "check", "{d}/nope.toml"], 2, None),
    *[(f"check-{n}", ["scenario", "check", f"{{d}}/{n}"], 2, None)
      for n in SCENARIOS if n != "walled.toml"],
    ("show-bad", ["scenario", "show", "{d}/negrad.toml", "-o", "{d}/out.png"], 2, "out.png"),
    ("show-nodir", ["scenario", "show", "{d}/good.toml", "-o", "{d}/no/dir/out.png"], 2, "no"),
    # plan
    ("plan-format", ["plan", "{d}/good.toml", "-o", "{d}/out.txt"], 2, "out.txt"),
    ("plan-iter0", ["plan", "{d}/good.toml", "--iterations", "0", "-o", "{d}/out.json"], 2, "out.json"),
    ("plan-badsc", ["plan", "{d}/start_in.toml", "-o", "{d}/out.json"], 2, "out.json"),
    ("plan-nodir", ["plan", "{d}/good.toml", "-o", "{d}/no/out.json"], 2, "no"),
    ("plan-fails", ["plan", "{d}/walled.toml", "--iterations", "1", "-o", "{d}/out.json",
                    "-o", "{d}/out.plan"], 3, "out.json"),
    ("plan-planner", ["plan", "{d}/good.toml", "--planner", "astar", "-o", "{d}/o.json"], 2, "o.json"),
    # bench
    ("bench-runs0", ["bench", "{d}/good.toml", "--runs", "0"], 2, None),
    ("bench-planner", ["bench", "{d}/good.toml", "--planners", "rrt,foo"], 2, None),
    ("bench-badsc", ["bench", "{d}/kind.toml", "--runs", "1", "--json", "{d}/b.json"], 2, "b.json"),
    # formation
    ("formation-badsc", ["formation", "{d}/negrad.toml", "--json", "{d}/f.json"], 2, "f.json"),
    ("formation-runs0", ["formation", "{d}/good.toml", "--runs", "0"], 2, None),
    ("formation-planner", ["formation", "{d}/good.toml", "--planners", "nope"], 2, None),
    # upload
    ("upload-missing", ["upload", "{d}/nope.plan", "--connect", NOBODY], 2, None),
    *[(f"upload-{n}", ["upload", f"{{d}}/{n}", "--connect", NOBODY], 2, None) for n in MISSIONS],
    ("upload-url", ["upload", "{d}/good.waypoints", "--connect", "bogus://x"], 2, None),
    ("upload-url-port", ["upload", "{d}/good.waypoints", "--connect", "udpout://127.0.0.1:99999"], 2, None),
    ("upload-key-missing", ["upload", "{d}/good.waypoints", "--connect", NOBODY, "--signing-key",
                            "{d}/none.key"], 2, None),
    *[(f"upload-key-{n}", ["upload", "{d}/good.waypoints", "--connect", NOBODY, "--signing-key",
                           f"{{d}}/{n}"], 2, None) for n in KEYS],
    ("upload-key-mavsdk", ["upload", "{d}/good.waypoints", "--connect", NOBODY, "--via", "mavsdk",
                           "--signing-key", "{d}/good.key"], 2, None),
    ("upload-novehicle", ["upload", "{d}/good.waypoints", "--connect", NOBODY, "--timeout", "0.5"], 4, None),
    ("upload-noarg", ["upload", "{d}/good.waypoints"], 2, None),
    # download
    ("download-suffix", ["download", "--connect", NOBODY, "-o", "{d}/m.txt"], 2, "m.txt"),
    ("download-novehicle", ["download", "--connect", NOBODY, "--timeout", "0.5", "-o", "{d}/m.plan"],
     4, "m.plan"),
    ("download-key", ["download", "--connect", NOBODY, "--signing-key", "{d}/short.key", "-o",
                      "{d}/m.plan"], 2, "m.plan"),
    # follow
    ("follow-offset", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--offset", "1,2"], 2, None),
    ("follow-speedup", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--speedup", "0"], 2, None),
    ("follow-rate", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--rate", "0"], 2, None),
    ("follow-badsc", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--scenario",
                      "{d}/aaa_noh.toml"], 2, None),
    ("follow-index", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--scenario",
                      "{d}/good.toml", "--index", "3"], 2, None),
    ("follow-key", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--signing-key",
                    "{d}/hex.key"], 2, None),
    ("follow-url", ["follow", "--leader", "udpout://0.0.0.0:5", "--follower", NOBODY], 2, None),
    ("follow-novehicle", ["follow", "--leader", NOBODY, "--follower", NOBODY, "--connect-timeout",
                          "0.5", "--log", "{d}/log.csv"], 4, "log.csv"),
]
SITL_ROWS = [
    ("sitl-vehicles0", ["--vehicles", "0"]),
    ("sitl-speedup", ["--speedup", "-1"]),
    ("sitl-home", ["--home", "95,0,0"]),
    ("sitl-home-text", ["--home", "north"]),
    ("sitl-key", ["--signing-key", "{d}/short.key"]),
    ("sitl-key-missing", ["--signing-key", "{d}/none.key"]),
    ("sitl-aircraft", ["--aircraft", "{d}/notoml.toml"]),
    ("sitl-out", ["--out", "tcp:1.2.3.4"]),
    ("sitl-port", ["--base-port", "80"]),
    ("sitl-flavour", ["--flavour", "inav"]),
]


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    files = {**SCENARIOS, **MISSIONS, **KEYS, "good.toml": GOOD, "good.waypoints": WPL_GOOD,
             "good.key": bytes(range(32))}
    for name, content in files.items():
        p = tmp_path / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
    return tmp_path


def _run(fn, argv, capsys) -> tuple[int, str]:
    try:
        code = fn(argv)
    except SystemExit as e:          # argparse
        code = e.code
    return int(code), capsys.readouterr().err


def _assert_clean(d: Path, before: set[str], err: str, code: int, expected: int, missing) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert lines, "no error message"
    last = lines[-1]
    assert "error" in last, err
    assert code == expected, (code, expected, err)
    if missing is not None:
        assert not (d / missing).exists(), f"{missing} was written"
    after = {p.name for p in d.iterdir()}
    assert after - before == set(), f"left behind: {after - before}"
    assert not [p for p in d.rglob("*") if p.name.endswith(".tmp")]


@pytest.mark.parametrize("row", ROWS, ids=[r[0] for r in ROWS])
def test_mission_planner_bad_input(row, workdir, capsys):
    _, argv, expected, missing = row
    before = {p.name for p in workdir.iterdir()}
    argv = [a.format(d=workdir) for a in argv]
    code, err = _run(mp_main, argv, capsys)
    _assert_clean(workdir, before, err, code, expected, missing)
    # the one line names the file or the option at fault
    last = err.strip().splitlines()[-1]
    named = [a for a in argv if a.startswith(str(workdir)) or a.startswith("--")]
    if expected == 2:
        assert any(Path(a).name in last or a in last for a in named) or "usage" in err or \
            "URL" in last or "must be" in last, last


@pytest.mark.parametrize("row", SITL_ROWS, ids=[r[0] for r in SITL_ROWS])
def test_sitl_sim_bad_arguments(row, workdir, capsys):
    _, argv = row
    before = {p.name for p in workdir.iterdir()}
    code, err = _run(sitl_main, [a.format(d=workdir) for a in argv], capsys)
    _assert_clean(workdir, before, err, code, 2, None)


def test_table_is_big_enough():
    assert len(ROWS) + len(SITL_ROWS) >= 30
