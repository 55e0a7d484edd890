"""The telemetry fast path frames exactly what pymavlink would."""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_helpers import HOME
from sitl_sim import VehicleConfig


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_fast_frames_are_byte_identical_to_pymavlink(make_sim, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(123.4, 57.0))], lockstep=True)
    sim.run_until(7.3)
    v = sim.vehicles[0]
    ep = v.endpoint
    ref = mavlink.MAVLink(None, srcSystem=v.sysid, srcComponent=1)
    fast = 0
    for mid, builder in v._builders.items():
        obj = builder()
        msg = obj[0](*obj[1:]) if isinstance(obj, tuple) else obj
        fast += isinstance(obj, tuple)
        ref.seq = ep.mav.seq
        expected = msg.pack(ref)
        got = ep.encode(obj)
        assert got == expected, msg.get_type()
        parsed = mavlink.MAVLink(None).parse_char(got)
        assert parsed is not None and parsed.get_msgId() == mid
    assert fast >= 8
