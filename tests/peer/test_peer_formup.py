"""The leader's form-up on the real autopilots: a small mission planned by the demo's planning
step (the leader's own envelope, so the path passes the radar at the planning buffer itself),
uploaded with our uploader and flown in AUTO / MISSION. Asserted: the form-up orbit
(NAV_LOITER_UNLIM) is flown at its radius and in its direction and kept until we release it;
the release (MISSION_SET_CURRENT to the next item at the orbit's exit point, as the demo sends
it) is taken; the flown track stays >= buffer - 20 m from the threat surface through the leg
that passes it closest. Judged on the vehicle's clock; wall time is a hang guard only.

The same flights over generated layouts, side by side with our SITL's flavours:
``tests/peer/measure/leader_track.py`` (docs/real-autopilots/missions.md, "The form-up flown").
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

import formup
import peers
from mission_planner.autopilots import ArduPilot, PX4

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]     # ~25 s each (the real SITLs, sim time)

#: one AAA cylinder across the straight line, too tall to overfly (so the path passes beside it
#: at the planning buffer); start and goal clear of it (ENU m about the harness home)
SCENARIO = """
name = "formup-{kind}"
[world]
size_m = [3000, 3000, 800]
home = {{ lat = -35.363261, lon = 149.165230, alt_amsl_m = 584.0 }}
[mission]
start_m = [1500, 300, 80]
goal_m = [1500, 2400, 80]
planning_buffer_m = 80
[aircraft]
cruise_mps = {cruise}
min_speed_mps = {vmin}
max_speed_mps = {vmax}
max_bank_deg = {bank}
max_climb_mps = 3
max_sink_mps = 3
[formation]
offsets_m = [[{o}, -{o}, 0]]
[[threats]]
kind = "aaa"
name = "A1"
center_m = [1500, 1200, 0]
radius_m = 250
height_m = 600
"""
HOLD_S = 5.0                 # sim-s in the orbit before the release (the orbit's figures: its second half)
SPEEDUP = {"arduplane": 10.0, "px4": 12.0}


def _planned(kind: str, folder) -> formup.Planned:
    cruise, vmin, vmax = peers.AIRCRAFT[kind]
    r = formup.turn_radius(cruise, formup.NAV_BANK_DEG)
    p = folder / f"formup-{kind}.toml"
    p.write_text(SCENARIO.format(kind=kind, cruise=cruise, vmin=vmin, vmax=vmax, bank=formup.NAV_BANK_DEG,
                                 o=round(r)))
    planned = formup.plan_formup(p, folder / "out", kind=kind, formation_aware=False)
    assert planned.form_up is not None, planned.log
    return planned


def _fly(kind: str, sitl: peers.PeerSITL, planned: formup.Planned) -> formup.Flight:
    ap = ArduPilot() if kind == "arduplane" else PX4()
    t0 = time.monotonic()
    conn = peers.connect(sitl)
    print(f"{kind}: first HEARTBEAT {time.monotonic() - t0:.1f} s wall after the start")
    try:
        fl = formup.fly_formup(kind, sitl.sysid, conn, formup.upload_link(sitl), planned,
                                 speedup=SPEEDUP[kind], hold_s=HOLD_S,
                                 until_seq=formup.closest_leg_end(planned, ap), progress=print)
        fl.planned_clearance_m = formup.planned_clearance(planned)
        if os.environ.get("PEER_FORMUP_TRACKS"):      # a folder: the flown track for a look at it
            Path(os.environ["PEER_FORMUP_TRACKS"], f"{kind}.json").write_text(json.dumps(fl.track.round(1).tolist()))
        return fl
    except AssertionError as e:
        raise AssertionError(f"{e}\n{kind} console:\n{sitl.log_tail(25)}") from None
    finally:
        conn.close()


def _check(fl: formup.Flight, planned: formup.Planned) -> None:
    fu = planned.form_up
    why = f"{formup.row(fl)}\nSTATUSTEXT: {' | '.join(fl.statustext)}"
    assert fl.orbit_reached_s is not None, "the orbit never became the current item: " + why
    assert fl.orbit_stayed, "the orbit was left before the release: " + why
    assert fl.orbit_flown_radius_m is not None, "never released: " + why
    assert abs(fl.orbit_flown_radius_m - fu.radius_m) <= max(0.25 * fu.radius_m, 25.0), why
    assert fl.orbit_flown_clockwise == fu.clockwise, why
    assert fl.release_taken_s is not None and fl.release_taken_s - fl.released_s <= 3.0, why
    assert fl.min_clearance_m >= fl.bound_m, why
    print(formup.row(fl))


def _home(planned: formup.Planned) -> tuple[float, float, float, float]:
    from mission_planner.mission import MAV_CMD_NAV_TAKEOFF
    h = planned.mission.home
    tk = next(it for it in planned.mission.items if it.command == MAV_CMD_NAV_TAKEOFF)
    return (h.lat, h.lon, h.alt, float(tk.param4))


def test_arduplane_forms_up_and_is_released(arduplane_sitl, tmp_path):
    planned = _planned("arduplane", tmp_path)
    sitl = arduplane_sitl(speedup=SPEEDUP["arduplane"], home=_home(planned))
    _check(_fly("arduplane", sitl, planned), planned)


def test_px4_forms_up_and_is_released(px4_sitl, tmp_path):
    planned = _planned("px4", tmp_path)
    sitl = px4_sitl(speedup=SPEEDUP["px4"], home=_home(planned)[:3])
    _check(_fly("px4", sitl, planned), planned)
