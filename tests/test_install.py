"""Installed from a wheel (not editable), run from another folder: the bundled scenarios are
package data found by name, and the commands work without the source tree.

The wheel is built from a copy of the sources (a stale ``build/`` in the checkout could add
files the tree no longer has), installed with ``pip --target`` into a folder that ``PYTHONPATH``
puts ahead of the editable install, and every command runs with that folder's console script
from an empty temporary folder.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: what a wheel is built from (pyproject.toml + setup.py + the packages and the README it reads)
SOURCES = ("pyproject.toml", "setup.py", "README.md", "mission_planner", "sitl_sim", "missions")


def _run(argv: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{argv}: exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict[str, str], Path]:
    """(target folder, environment that imports from it, an empty folder to run in)."""
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        p = ROOT / name
        (shutil.copytree(p, src / name, ignore=ignore) if p.is_dir() else shutil.copy2(p, src / name))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(base / "dist")],
         base, env, 600)
    wheels = list((base / "dist").glob("*.whl"))
    assert len(wheels) == 1, wheels
    target = base / "site"
    _run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
          str(wheels[0])], base, env, 300)
    env["PYTHONPATH"] = str(target)
    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    return target, env, elsewhere


@pytest.mark.slow
def test_wheel_ships_the_scenarios_and_shadows_the_source(installed):
    target, env, cwd = installed
    r = _run([sys.executable, "-c", "import mission_planner, sitl_sim; from mission_planner.scenario "
              "import bundled_scenarios; print(mission_planner.__file__); print(sitl_sim.__file__); "
              "print(*bundled_scenarios().values(), sep='\\n')"], cwd, env, 60)
    lines = r.stdout.split()
    assert all(Path(p).resolve().is_relative_to(target.resolve()) for p in lines), lines
    names = sorted(Path(p).name for p in lines[2:])
    assert names == sorted(p.name for p in (ROOT / "missions").glob("*.toml")), names
    for stem in (Path(n).stem for n in names):                  # the bundle files beside them
        for suffix in (".plan", ".waypoints"):
            assert (target / "mission_planner" / "missions" / f"{stem}{suffix}").is_file()


@pytest.mark.slow
def test_wheel_commands_from_another_folder(installed):
    target, env, cwd = installed
    mp = str(target / "bin" / "mission-planner")
    listing = _run([mp, "scenario", "list"], cwd, env, 60).stdout
    for path in (ROOT / "missions").glob("*.toml"):
        assert path.stem in listing
    assert "scenario scenario1:" in _run([mp, "scenario", "check", "scenario1"], cwd, env, 60).stdout
    bad = subprocess.run([mp, "scenario", "check", "nosuch"], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "scenario1" in bad.stderr, bad.stderr
    # a short demo: no follower, no figures, fast clock; the SITL child comes from the wheel too
    out = cwd / "demo-out"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:    # the leader's port, free now
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = _run([mp, "demo", "--followers", "0", "--iterations", "200", "--no-plots",
              "--base-port", str(port), "--out", str(out)], cwd, env, 240)
    report = json.loads((out / "report.json").read_text())       # exit 0: completed, no threat entry
    assert report["scenario"] == "scenario1" and report["mission_completed"], r.stdout
    assert (out / "mission.plan").is_file()
    assert sorted(p.name for p in cwd.iterdir()) == ["demo-out"]     # nothing written elsewhere
