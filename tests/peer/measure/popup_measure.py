# ruff: noqa: E402
"""Replan + mission replacement in flight on a real autopilot (docs/threat-announce.md).

Usage: python tests/peer/measure/popup_measure.py arduplane|px4 [SPEEDUP] [fence|full|nointerim|quiet]
(free instances picked automatically; prints one JSON line).
With ``fence``: only the geofence backstop -- ``threat announce --fence`` on the parked vehicle
(an exclusion circle added to its fence and read back). ``full``: no partial write even where
the autopilot serves one; ``nointerim``: no interim action during the upload (the behaviour
before both existed, for a side-by-side figure); ``quiet``: the streams the companion never
reads switched off on its link first (``QUIET``), to see what the telemetry flood costs.

Before the flight, on the parked vehicle holding its mission: a partial write
(MISSION_WRITE_PARTIAL_LIST) of the mission's own items 1..2 back onto themselves -- answered
or not, its latency, and the mission read back unchanged.

The leader flies a mission planned by our planner in AUTO / MISSION through ``lead.Leader``;
once it is on its route a radar pops up straight ahead and its announcement (the TUNNEL payload,
decoded by the same listener as on the network) is handed to the leader, which replans and
replaces the mission. Measured: plan ms (wall), upload ms (wall) and sim s, the sim time from
the announcement until the vehicle reports the new mission's first item current, whether it
stayed in AUTO/MISSION for 60 sim-s after that, and its closest approach to the pop-up.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
import peers
from test_peer_follow import _arduplane_defaults, _observer, _wait_claimed

from mission_planner.lead import LeadConfig, Leader
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.threats import PAYLOAD_TYPE, announcement_for, encode
from mission_planner.mavlink.vehicle import mavlink
from mission_planner.mission import mission_for_scenario
from mission_planner.planning import plan_path
from mission_planner.scenario import load_scenario
from mission_planner.world import Radar

KIND = sys.argv[1]
SPEED = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
VARIANT = sys.argv[3] if len(sys.argv) > 3 else ""
FENCE_ONLY = VARIANT == "fence"
HOME = (-35.363261, 149.165230, 584.0)


class _Tunnel:
    def __init__(self, body: bytes) -> None:
        self.payload_type, self.payload_length = PAYLOAD_TYPE, len(body)
        self.payload = list(body) + [0] * (128 - len(body))

    def get_type(self) -> str:
        return "TUNNEL"


def main() -> dict:
    work = Path(f"/tmp/popup-measure-{KIND}")
    work.mkdir(exist_ok=True)
    sc_path = peers.small_scenario(KIND, work)
    sc = load_scenario(sc_path)
    frame = sc.world.frame
    if KIND == "arduplane":
        sitl = peers.start_arduplane(speedup=SPEED, home=(*HOME, 0.0),
                                     extra_args=("--defaults", str(_arduplane_defaults(work))))
        _claimed_or_stop(sitl)
        port = 5760 + 10 * sitl.instance
        watch, transfer_url = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 2}"
    else:
        sitl = peers.start_px4(speedup=SPEED, home=HOME)
        _claimed_or_stop(sitl)
        # one link: PX4's GCS link floods a second reader with streams we cannot turn off there
        watch, transfer_url = f"udpin://0.0.0.0:{14540 + sitl.instance}", None
    out: dict = {"kind": KIND, "speedup": SPEED, "variant": VARIANT or "default", "instance": sitl.instance}
    try:
        v = _observer(watch, sitl.sysid, SPEED)
        v.wait_valid_position(120.0)
        if FENCE_ONLY:
            from mission_planner.threat_tool import announce

            url = transfer_url if transfer_url is not None else f"udpin://0.0.0.0:{sitl.extra['gcs_port']}"
            w0 = time.monotonic()
            try:
                rc = announce(url, sc, "radar", np.array([0.0, 3000.0, 0.0]), 350.0, None, name="FENCE1",
                              repeat=1, fence_sysid=sitl.sysid)
                out.update(fence_rc=rc)
            except Exception as e:          # noqa: BLE001 -- the figure is what happened
                out.update(fence_error=f"{type(e).__name__}: {e}")
            out.update(fence_wall_s=time.monotonic() - w0, statustext=v.tm.statustext[-5:])
            return out
        transfer = None
        if transfer_url is not None:
            transfer = connect_pymavlink(transfer_url, source_system=246)
            transfer.wait_heartbeat(timeout=30)
        plan = plan_path(sc, "improved", seed=1, iterations=3000)
        mission = mission_for_scenario(plan.waypoints, sc, end="loiter", launch_below_start=True)
        cfg = LeadConfig(lead_time_s=2.0, partial=VARIANT != "full",
                         interim="never" if VARIANT == "nointerim" else "auto")
        lead = Leader(v, sc, frame, mission.home, cfg, transfer_conn=transfer)
        if VARIANT == "quiet":
            _quiet(v, lead.transfer_conn)
        for attempt in range(10):            # ArduPlane: NO_SPACE right after boot
            try:
                w_up = time.monotonic()
                lead.upload(mission)
                est = lead.client.link
                out.update(initial_upload_wall_s=time.monotonic() - w_up, initial_items=len(lead.items),
                           initial_rtt_ms=None if est.srtt is None else est.srtt * 1000.0)
                break
            except Exception:
                if attempt == 9:
                    raise
                t = v.clock()
                v.wait(lambda: v.clock() - t >= 3.0, 30.0, "3 sim-s")
        out.update(_probe_partial(lead))
        for _ in range(5):                     # PX4 may lose a DO_SET_MODE ACK: the HEARTBEAT decides
            v.request_mode("mission")
            try:
                v.wait(lambda: v.in_mode("mission"), 5.0, "MISSION mode in HEARTBEAT")
                break
            except Exception:
                continue
        for attempt in range(5):               # a loaded machine loses COMMAND_ACKs: the HEARTBEAT decides
            try:
                v.arm(retry_sim_s=60.0)
                break
            except Exception:                  # noqa: BLE001
                if v.tm.armed:
                    break
                if attempt == 4:
                    raise
        try:                                   # a loaded machine loses ACKs: the mission's progress decides
            v.command(mavlink.MAV_CMD_MISSION_START, (0, 0), check=False)
        except Exception:                      # noqa: BLE001
            pass
        lead.mission_start_s = v.clock()
        # on the route: past the climb-out, flying north
        v.wait(lambda: v.tm.mission_current >= 3 and v.position_enu(frame)[1] > 1200, 600.0, "on the route")
        p, vel = v.position_enu(frame), v.velocity_enu()
        u = np.array([vel[0], vel[1], 0.0]) / max(np.hypot(vel[0], vel[1]), 1e-6)
        c = p + u * 1200.0
        threat = Radar("POPUP", (float(c[0]), float(c[1]), 0.0), 350.0)
        t_ann, w_ann = v.clock(), time.monotonic()
        lead.listener.offer(_Tunnel(encode(announcement_for(threat, frame))))
        lead.service()
        rec = lead.replans[-1]
        w_done = time.monotonic()
        dmin = float(threat.signed_distance(v.position_enu(frame)[None])[0])
        cur = rec["current_seq"]
        v.wait(lambda: cur <= v.tm.mission_current and v.in_mode("mission"), 60.0,
               "the new mission current in AUTO/MISSION")
        t_cur = v.clock()
        auto, n0, w0 = [], 0, time.monotonic()
        while v.clock() - t_cur < 60.0:
            n0 += v.pump(0.05)
            lead.service()
            auto.append(v.in_mode("mission"))
            dmin = min(dmin, float(threat.signed_distance(v.position_enu(frame)[None])[0]))
        est = lead.client.link
        out.update(rec, announce_to_current_sim_s=t_cur - t_ann,
                   auto_fraction_60s=float(np.mean(auto)), min_distance_to_popup_m=dmin,
                   distance_at_announce_m=float(threat.signed_distance(p[None])[0]),
                   replace_wall_s=w_done - w_ann, wall_since_announce_s=time.monotonic() - w_ann,
                   link_rtt_ms=None if est.srtt is None else est.srtt * 1000.0, link_loss=est.loss,
                   telemetry_msgs_per_wall_s=n0 / max(time.monotonic() - w0, 1e-6),
                   sim_per_wall=60.0 / max(time.monotonic() - w0, 1e-6))
        return out
    finally:
        sitl.stop()


#: streams the leader's companion never reads (PX4's API link sends them at up to 50 Hz sim)
QUIET = ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY", "ALTITUDE",
         "DISTANCE_SENSOR", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "SERVO_OUTPUT_RAW")


def _quiet(v, conn) -> None:
    """SET_MESSAGE_INTERVAL -1 (off) for ``QUIET`` on the link ``conn`` (fire and forget, twice)."""
    from pymavlink.dialects.v20 import common

    for _ in range(2):
        for name in QUIET:
            msg_id = getattr(common, f"MAVLINK_MSG_ID_{name}")
            conn.mav.command_long_send(v.sysid, v.compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       msg_id, -1, 0, 0, 0, 0, 0)
        v.pump(0.3)


def _claimed_or_stop(sitl) -> None:
    """``_wait_claimed``, stopping the simulator when it does not come up in time (a loaded
    machine): never leave one running."""
    try:
        _wait_claimed(sitl)
    except BaseException:
        sitl.stop()
        raise


def _probe_partial(lead: Leader) -> dict:
    """Write items 1..2 of the vehicle's mission back onto themselves with a partial write:
    answered or not (a short patience: PX4 does not answer), wall ms, the mission unchanged."""
    from dataclasses import replace as dc_replace

    from mission_planner.errors import LinkError
    from mission_planner.mavlink.mission_transfer import (PymavlinkMissionClient, TransferConfig, verify,
                                                          write_partial)

    ap = lead.v.autopilot
    cl = PymavlinkMissionClient(lead.transfer_conn, lead.v.sysid, lead.v.compid,
                                TransferConfig(upload_patience_s=3.0))
    items = [dc_replace(it, current=0) for it in lead.items[1:3]]
    w0 = time.monotonic()
    try:
        write_partial(cl, items, len(lead.items))
        res = "accepted"
    except LinkError as e:
        res = f"no answer ({e})"
    except Exception as e:                 # noqa: BLE001 -- the figure is what happened
        res = f"{type(e).__name__}: {e}"
    ms = (time.monotonic() - w0) * 1000.0
    try:
        verify(ap.normalise(lead.items), cl.download(), home_at_seq0=ap.home_at_seq0)
        same = True
    except Exception as e:                 # noqa: BLE001
        same = f"{e}"
    return {"probe_partial": res, "probe_partial_ms": ms, "probe_mission_unchanged": same,
            "probe_items_on_board": len(lead.items)}


if __name__ == "__main__":
    print(json.dumps(main()), flush=True)
