"""Generated pop-up threat scenarios: a short northbound route, one threat popping up on it.

``popup_scenario(kind, warning_m)`` writes a scenario whose pop-up threat sits across the
straight route and appears when the leader is, by the nominal timeline below, ``warning_m``
from its surface (the report measures the real figure: ``replans[].distance_m``). ``block``
puts a radar over the goal: no safe path exists once it is known, and the leader must hold.

Nominal timeline: the leader takes off, circles up to the start altitude (``CLIMB_S``), then
flies the route at cruise speed. Short on purpose: the closed loop runs in a few sim minutes.
"""
from __future__ import annotations

from pathlib import Path

START = (2000.0, 2000.0, 500.0)
GOAL = (2200.0, 11000.0, 600.0)
CRUISE = 60.0
CLIMB_S = 90.0          # mission start to leaving the climb circle (measured in a lock-step run)

BASE = """name = "{name}"
description = "generated pop-up case: {kind}, nominal warning {warning:g} m"

[world]
size_m = [9000, 14000, 3000]
home = {{ lat = -35.363261, lon = 149.165230, alt_amsl_m = 584.0 }}

[mission]
start_m = [{sx}, {sy}, {sz}]
goal_m = [{gx}, {gy}, {gz}]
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
name = "K1"
center_m = [6500, 4000, 0]
radius_m = 1200
"""


def popup_scenario(folder: Path, kind: str, warning_m: float, *, block: bool = False,
                   radius_m: float = 900.0, along_m: float = 6000.0) -> Path:
    """Write one generated case into ``folder``; its path."""
    name = f"popup-{'block' if block else kind}-{int(warning_m)}"
    text = BASE.format(name=name, kind="blocking radar" if block else kind, warning=warning_m,
                       sx=START[0], sy=START[1], sz=START[2], gx=GOAL[0], gy=GOAL[1], gz=GOAL[2])
    if block:
        cx, cy, r = GOAL[0], GOAL[1], 2000.0
        dist_to_surface = (GOAL[1] - START[1]) - r
    else:
        cx, cy, r = START[0] + 0.02 * along_m, START[1] + along_m, radius_m
        dist_to_surface = along_m - r
    at = CLIMB_S + max(dist_to_surface - warning_m, 0.0) / CRUISE
    text += (f'\n[[threats]]\nkind = "{"radar" if block else kind}"\nname = "P1"\n'
             f"center_m = [{cx:.0f}, {cy:.0f}, 0]\nradius_m = {r:.0f}\n")
    if kind == "aaa" and not block:
        text += "height_m = 2500\n"
    text += f"appears_at_s = {at:.1f}\n"
    path = Path(folder) / f"{name}.toml"
    path.write_text(text)
    return path


#: the measured set (docs/threat-announce.md): (kind, nominal warning m, blocks the goal)
CASES = [("radar", 2000.0, False), ("radar", 500.0, False), ("aaa", 3000.0, False),
         ("aaa", 1000.0, False), ("radar", 2500.0, True)]


if __name__ == "__main__":
    import sys

    folder = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    folder.mkdir(parents=True, exist_ok=True)
    for kind, warning, block in CASES:
        print(popup_scenario(folder, kind, warning, block=block))
