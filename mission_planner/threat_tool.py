"""``mission-planner threat announce``: inject one pop-up threat, and the geofence backstop.

The announcement itself is ``mavlink.threats``; this module opens the link, sends the copies and,
when asked, adds the threat's ground footprint (radius, plus nothing: the fence marks the threat
itself) to a vehicle's geofence as an exclusion circle (``MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION``),
keeping whatever fence it already holds. A fence is a backstop only: the autopilot acts on a
breach (ArduPlane by ``FENCE_ACTION``, PX4 by ``GF_ACTION``) when its fence is enabled.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from .errors import VehicleError
from .mission import MissionItem
from .world import AAA, Radar

__all__ = ["announce", "add_fence_exclusion", "MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION", "MAV_MISSION_TYPE_FENCE"]

MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION = 5004
MAV_MISSION_TYPE_FENCE = 1
MAV_FRAME_GLOBAL_INT = 5


def add_fence_exclusion(conn, sysid: int, compid: int, lat: float, lon: float, radius_m: float,
                        autopilot=None) -> list[MissionItem]:
    """Download the vehicle's fence, append an exclusion circle, upload, verify; the fence held."""
    from .mavlink.mission_transfer import PymavlinkMissionClient

    client = PymavlinkMissionClient(conn, sysid, compid, mission_type=MAV_MISSION_TYPE_FENCE)
    old = client.download()
    circle = MissionItem(len(old), MAV_FRAME_GLOBAL_INT, MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, current=0,
                         autocontinue=0, param1=float(radius_m), x=int(round(lat * 1e7)),
                         y=int(round(lon * 1e7)), z=0.0)
    items = [MissionItem(i, it.frame, it.command, 0, it.autocontinue, it.param1, it.param2, it.param3,
                         it.param4, x=it.x, y=it.y, z=it.z) for i, it in enumerate(old)] + [circle]
    from .mavlink.mission_transfer import UploadUnconfirmed

    try:
        client.upload(items)
    except UploadUnconfirmed:
        pass                  # the final ACK lost: the download below decides
    got = client.download()
    if len(got) != len(items) or got[-1].command != MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION \
            or (got[-1].x, got[-1].y) != (circle.x, circle.y) \
            or abs(got[-1].param1 - circle.param1) > 0.5:
        raise VehicleError(f"vehicle {sysid}: the fence read back does not hold the exclusion circle "
                           f"({len(got)} items)")
    return got


def announce(url: str, sc, kind: str, center: np.ndarray, radius_m: float, height_m: float | None, *,
             name: str | None = None, repeat: int = 5, interval_s: float = 0.2,
             fence_sysid: int | None = None, signing_key: bytes | None = None) -> int:
    """Send the announcement ``repeat`` times on ``url`` (the centre in ``sc``'s ENU metres);
    with ``fence_sysid`` also add the exclusion circle to that vehicle's fence. Exit code 0."""
    from .mavlink.link import connect_pymavlink, wait_heartbeat
    from .mavlink.threats import announcement_for, send_announcement

    c = tuple(float(x) for x in center)
    label = name or f"POP-{kind}-{c[0]:.0f}-{c[1]:.0f}"
    threat = Radar(label, c, float(radius_m)) if kind == "radar" else AAA(label, c, float(radius_m), float(height_m))
    a = announcement_for(threat, sc.world.frame)
    conn = connect_pymavlink(url, signing_key=signing_key)
    try:
        # a UDP vehicle learns of us from our first datagram; a heartbeat first makes sure the
        # link is up (and, with --fence, tells the vehicle's component id)
        hb = wait_heartbeat(conn, fence_sysid, timeout=30.0)
        for k in range(repeat):
            send_announcement(conn.mav, a)
            if k + 1 < repeat:
                time.sleep(interval_s)
        print(f"announced {kind} {label} (id {a.threat_id:08x}) at {a.lat:.7f}, {a.lon:.7f}, "
              f"radius {radius_m:g} m, {repeat} copies", file=sys.stderr)
        if fence_sysid is not None:
            got = add_fence_exclusion(conn, hb.get_srcSystem(), hb.get_srcComponent(), a.lat, a.lon, radius_m)
            print(f"fence of system {fence_sysid}: {len(got)} items, exclusion circle added", file=sys.stderr)
        return 0
    finally:
        conn.close()
