"""The pymavlink mission client against a faked connection: a scripted vehicle-side mission
server on a virtual clock, with seeded loss. Real UDP and the real SITL are in test_mission_sitl.py."""
from __future__ import annotations

import random
from collections import deque

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mission_planner.errors import LinkError, VehicleError
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.mission_transfer import (GUIDE_FIXED, MissionMismatch, PymavlinkMissionClient,
                                                      TransferConfig, differences,
                                                      upload_and_verify)
from mission_planner.mission import MissionItem, mission_from_waypoints

FRAME = LocalFrame(GeoPoint(-35.363261, 149.165230, 584.0))


class _Sink:
    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, b: bytes) -> None:
        self.buf += b


class FakeVehicle:
    """The vehicle side of the mission protocol, as the MAVLink guide describes it.

    Faults: ``reject`` = (seq, MAV_MISSION_RESULT) answered to that item; ``legacy`` sends
    MISSION_REQUEST; ``mangle`` alters stored items; ``silent`` never answers.
    """

    def __init__(self, sysid: int = 1, *, reject: tuple[int, int] | None = None,
                 legacy: bool = False, mangle=None, silent: bool = False,
                 rerequest_s: float = 0.5, repeat_ack: bool = True,
                 ignore_duplicates: bool = False) -> None:
        self.ignore_duplicates = ignore_duplicates
        self.sysid, self.reject, self.legacy, self.repeat_ack = sysid, reject, legacy, repeat_ack
        self.mangle, self.silent, self.rerequest_s = mangle, silent, rerequest_s
        self.mav = mavlink.MAVLink(_Sink(), srcSystem=sysid, srcComponent=1)
        self.stored: list[MissionItem] = []
        self.receiving: list[MissionItem] | None = None
        self.count = 0
        self.last_rx = 0.0
        self.rerequests = 0
        self.log: list[str] = []

    def _request(self, seq: int):
        if self.legacy:
            return self.mav.mission_request_encode(255, 190, seq)
        return self.mav.mission_request_int_encode(255, 190, seq)

    def handle(self, m, now: float) -> list:
        t = m.get_type()
        self.log.append(f"{t}:{getattr(m, 'seq', getattr(m, 'count', ''))}")
        if self.silent or getattr(m, "target_system", self.sysid) not in (0, self.sysid):
            return []
        if t == "MISSION_COUNT":
            if m.count == 0:
                self.stored, self.receiving = [], None
                return [self.mav.mission_ack_encode(255, 190, 0)]
            self.receiving, self.count, self.last_rx, self.rerequests = [], m.count, now, 0
            return [self._request(0)]
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            if self.receiving is None:
                # A duplicate of the last item after completion: the ACK was lost, repeat it.
                if self.repeat_ack and self.stored and m.seq == len(self.stored) - 1:
                    return [self.mav.mission_ack_encode(255, 190, 0)]
                return []
            expected = len(self.receiving)
            if m.seq < expected and self.ignore_duplicates:
                return []                      # like sitl_sim: only its own timer re-requests
            self.last_rx, self.rerequests = now, 0
            if m.seq != expected:
                return [self._request(expected)]
            if self.reject is not None and m.seq == self.reject[0]:
                self.receiving = None          # an error ACK leaves the old mission intact
                return [self.mav.mission_ack_encode(255, 190, self.reject[1])]
            it = MissionItem(m.seq, m.frame, m.command, m.current, m.autocontinue, m.param1,
                             m.param2, m.param3, m.param4, x=m.x, y=m.y, z=m.z)
            self.receiving.append(self.mangle(it) if self.mangle else it)
            if len(self.receiving) == self.count:
                self.stored, self.receiving = self.receiving, None
                return [self.mav.mission_ack_encode(255, 190, 0)]
            return [self._request(len(self.receiving))]
        if t == "MISSION_REQUEST_LIST":
            return [self.mav.mission_count_encode(255, 190, len(self.stored))]
        if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if 0 <= m.seq < len(self.stored):
                it = self.stored[m.seq]
                return [self.mav.mission_item_int_encode(
                    255, 190, it.seq, it.frame, it.command, it.current, it.autocontinue,
                    it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)]
        return []

    def tick(self, now: float) -> list:
        """Re-request after silence, as vehicles do; give up after 5."""
        if self.receiving is None or self.silent or now - self.last_rx < self.rerequest_s:
            return []
        self.last_rx = now
        self.rerequests += 1
        if self.rerequests > 5:
            self.receiving = None
            return [self.mav.mission_ack_encode(255, 190, 15)]   # OPERATION_CANCELLED
        return [self._request(len(self.receiving))]


class FakeConn:
    """Enough of a pymavlink ``mavfile`` for the client: ``mav`` and ``recv_match``, on a
    virtual clock, with seeded drop/duplicate each way and a one-way latency."""

    def __init__(self, vehicle: FakeVehicle, *, drop: float = 0.0, dup: float = 0.0,
                 seed: int = 0, latency: float = 0.002) -> None:
        self.vehicle, self.drop, self.dup, self.latency = vehicle, drop, dup, latency
        self.rng = random.Random(seed)
        self.t = 0.0
        self.mav = mavlink.MAVLink(self, srcSystem=255, srcComponent=190)
        self._vparse = mavlink.MAVLink(None)
        self._gparse = mavlink.MAVLink(None)
        self.inbox: deque = deque()       # (arrival time, msg) for the GCS
        self.sent: list[str] = []

    def clock(self) -> float:
        return self.t

    def _lossy(self) -> int:
        if self.rng.random() < self.drop:
            return 0
        return 2 if self.rng.random() < self.dup else 1

    def _deliver(self, replies: list) -> None:
        for r in replies:
            for _ in range(self._lossy()):
                buf = r.pack(self.vehicle.mav)
                for msg in self._gparse.parse_buffer(buf) or []:
                    self.inbox.append((self.t + self.latency, msg))

    def write(self, buf: bytes) -> None:
        for msg in self._vparse.parse_buffer(bytes(buf)) or []:
            self.sent.append(msg.get_type())
            for _ in range(self._lossy()):
                self._deliver(self.vehicle.handle(msg, self.t + self.latency))

    def recv_match(self, type=None, blocking=False, timeout=None):
        types = [type] if isinstance(type, str) else type
        end = self.t + (timeout or 0.0)
        while True:
            while self.inbox and self.inbox[0][0] <= self.t:
                _, msg = self.inbox.popleft()
                if types is None or msg.get_type() in types:
                    return msg
            if not blocking or self.t >= end:
                return None
            nxt = self.inbox[0][0] if self.inbox else end
            self.t = min(max(nxt, self.t), end, self.t + 0.05)
            self._deliver(self.vehicle.tick(self.t))


def _mission(n_waypoints: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    wp = np.column_stack([np.linspace(1000, 9000, n_waypoints),
                          np.linspace(2000, 16000, n_waypoints),
                          rng.uniform(300, 2000, n_waypoints)])
    return mission_from_waypoints(wp, FRAME, cruise_mps=60.0)


def _client(conn: FakeConn, **cfg) -> PymavlinkMissionClient:
    return PymavlinkMissionClient(conn, 1, 1, TransferConfig(**cfg), clock=conn.clock)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_clean_upload_then_download_is_identical(flavour):
    items = _mission(20).for_flavour(flavour)
    conn = FakeConn(FakeVehicle())
    c = _client(conn)
    c.upload(items)
    assert conn.vehicle.stored == items
    got = c.download()
    assert differences(items, got) == []
    assert conn.sent.count("MISSION_COUNT") == 1
    assert conn.sent[-1] == "MISSION_ACK"


def test_count_is_resent_until_the_first_request_and_never_after():
    items = _mission(5).for_flavour("px4")
    conn = FakeConn(FakeVehicle(), drop=0.0)
    # Lose the first two COUNTs on the way out only.
    real_write, lost = conn.write, [0]

    def write(buf):
        if lost[0] < 2:
            lost[0] += 1
            return
        real_write(buf)
    conn.write = write
    _client(conn).upload(items)
    assert conn.sent.count("MISSION_COUNT") == 1      # the third COUNT got through
    assert lost[0] == 2
    assert conn.vehicle.stored == items


def test_legacy_requests_are_answered_with_int_items():
    items = _mission(6).for_flavour("ardupilot")
    conn = FakeConn(FakeVehicle(legacy=True))
    _client(conn).upload(items)
    assert "MISSION_ITEM" not in conn.sent
    assert conn.vehicle.stored == items                # exact 1e-7 lat/lon


def test_error_ack_names_the_item_and_code():
    items = _mission(15).for_flavour("px4")
    conn = FakeConn(FakeVehicle(reject=(12, mavlink.MAV_MISSION_UNSUPPORTED_FRAME)))
    with pytest.raises(VehicleError, match=r"vehicle rejected item 12: MAV_MISSION_UNSUPPORTED_FRAME"):
        _client(conn).upload(items)
    assert conn.vehicle.stored == []                   # old (empty) mission intact


def test_no_vehicle_times_out_within_the_bound():
    conn = FakeConn(FakeVehicle(silent=True))
    c = _client(conn)
    tries = c.link.tries                 # the prior's budget: nothing measured yet
    assert 6 <= tries <= 8
    with pytest.raises(LinkError, match="timed out waiting for the first MISSION_REQUEST"):
        c.upload(_mission(3).for_flavour("px4"))
    # the try budget, and at least the patience (a fade, a stalled machine), then no longer
    cfg = TransferConfig()
    bound = max(tries * cfg.item_timeout_s, cfg.upload_patience_s)
    assert bound - 0.3 <= conn.t <= bound + 0.3
    assert conn.sent.count("MISSION_COUNT") >= tries
    # the guide's fixed timing: 6 sends within 1.5 s
    conn = FakeConn(FakeVehicle(silent=True))
    with pytest.raises(LinkError, match="timed out waiting for the first MISSION_REQUEST"):
        PymavlinkMissionClient(conn, 1, 1, GUIDE_FIXED, clock=conn.clock).upload(
            _mission(3).for_flavour("px4"))
    assert conn.t <= 1.5 + 0.06 and conn.sent.count("MISSION_COUNT") == 6


def test_out_of_sequence_and_duplicate_requests_are_answered():
    items = _mission(8).for_flavour("px4")
    v = FakeVehicle()
    conn = FakeConn(v)
    c = _client(conn)
    orig = v.handle

    def handle(m, now):
        out = orig(m, now)
        if m.get_type() == "MISSION_ITEM_INT" and m.seq == 3 and v.receiving is not None:
            # ask again for an old item, then the right one: both must be answered
            out = [v._request(1)] + out + out
        return out
    v.handle = handle
    c.upload(items)
    assert v.stored == items


def test_stale_accepted_ack_is_not_success():
    """An ACCEPTED ACK before the last item was requested must not end the upload."""
    items = _mission(6).for_flavour("px4")
    v = FakeVehicle(silent=False)
    conn = FakeConn(v)
    orig = v.handle

    def handle(m, now):
        if m.get_type() == "MISSION_COUNT":
            orig(m, now)
            v.silent = True                            # then the vehicle dies
            return [v.mav.mission_ack_encode(255, 190, 0)]
        return orig(m, now)
    v.handle = handle
    with pytest.raises(LinkError, match="incomplete"):
        _client(conn).upload(items)


class _DropFinalAck(FakeConn):
    """Loses every ACCEPTED MISSION_ACK on the way back (the vehicle never repeats it)."""

    def _deliver(self, replies):
        super()._deliver([r for r in replies if not (r.get_type() == "MISSION_ACK" and r.type == 0)])


def test_lost_final_ack_is_settled_by_the_download():
    items = _mission(10).for_flavour("px4")
    conn = _DropFinalAck(FakeVehicle(repeat_ack=False))
    c = _client(conn)
    with pytest.raises(LinkError, match="no MISSION_ACK"):
        c.upload(items)                            # alone, an upload without its ACK is not success
    conn2 = _DropFinalAck(FakeVehicle(repeat_ack=False))
    got = upload_and_verify(_client(conn2), items)
    assert got == items and conn2.vehicle.stored == items


def test_lost_final_ack_and_no_commit_is_not_success():
    """All items sent, no ACK, and the vehicle did not keep them: the download shows it."""
    items = _mission(10).for_flavour("px4")
    v = FakeVehicle(repeat_ack=False)
    conn = _DropFinalAck(v)
    orig = v.handle

    def handle(m, now):
        out = orig(m, now)
        if m.get_type() == "MISSION_ITEM_INT" and m.seq == len(items) - 1:
            v.stored = []                          # the vehicle "forgot" the mission
        return out
    v.handle = handle
    with pytest.raises(MissionMismatch, match=f"vehicle holds 0 items, {len(items)} were sent"):
        upload_and_verify(_client(conn), items, attempts=2)


def test_upload_waits_out_the_vehicles_retry_window():
    """The vehicle's next request is lost three times (1.5 s of silence at its 0.5 s re-request):
    the client keeps waiting because the vehicle is still driving, and the upload completes."""
    items = _mission(8).for_flavour("px4")

    class LoseRequests(FakeConn):
        lost = 0

        def _deliver(self, replies):
            keep = []
            for r in replies:
                if r.get_type() == "MISSION_REQUEST_INT" and r.seq == 5 and self.lost < 3:
                    self.lost += 1
                    continue
                keep.append(r)
            super()._deliver(keep)
    conn = LoseRequests(FakeVehicle(rerequest_s=0.5, ignore_duplicates=True))
    _client(conn).upload(items)
    assert conn.lost == 3 and conn.vehicle.stored == items
    assert conn.t > 1.5
    # but not beyond the patience: a vehicle that falls silent for good is given up on
    conn = LoseRequests(FakeVehicle(rerequest_s=0.5, ignore_duplicates=True))
    conn.lost = -100
    with pytest.raises(LinkError, match="timed out waiting for the request for item 5"):
        _client(conn).upload(items)


def test_upload_patience_matters_on_a_lossy_link():
    """Against a vehicle that re-requests only on its own 0.5 s timer (as sitl_sim does), at
    20 % loss each way: waiting out its retry window (3 s) completes nearly every single 100-item
    upload attempt; giving up after the guide's 1.5 s of silence loses a large share."""
    items = _mission(97).for_flavour("px4")

    def share(patience: float, n: int = 100) -> float:
        ok = 0
        for seed in range(n):
            conn = FakeConn(FakeVehicle(ignore_duplicates=True), drop=0.2, dup=0.05, seed=seed)
            try:
                _client(conn, upload_patience_s=patience).upload(items)
                ok += 1
            except LinkError:
                pass
        return ok / n
    # 50 seeds suffice for the default (all 50 complete); the contrast needs the 100
    assert share(TransferConfig().upload_patience_s, n=50) >= 0.95
    assert share(1.5) <= 0.7


def test_mismatch_is_reported_never_success():
    def mangle(it):
        return MissionItem(it.seq, 3 if it.seq == 4 else it.frame, it.command, it.current,
                           it.autocontinue, *it.params, x=it.x + (1 if it.seq == 5 else 0),
                           y=it.y, z=it.z)
    items = _mission(8).for_flavour("px4")
    conn = FakeConn(FakeVehicle(mangle=mangle))
    with pytest.raises(MissionMismatch) as ei:
        upload_and_verify(_client(conn), items, attempts=2)
    text = str(ei.value)
    assert "item 4: frame sent MAV_FRAME_GLOBAL_RELATIVE_ALT_INT" in text
    assert "item 5: lat sent" in text
    assert ei.value.exit_code == 5


def test_differences_float32_and_nan():
    a = MissionItem(0, 6, 16, param4=float("nan"), x=1, y=2, z=100.000001)
    b = MissionItem(0, 6, 16, param4=float("nan"), x=1, y=2, z=100.0)
    assert differences([a], [b]) == []                 # same float32, NaN == NaN
    c = MissionItem(0, 6, 16, x=1, y=2, z=100.01)
    assert any("alt" in d for d in differences([a], [c]))
    assert differences([a], []) == ["vehicle holds 0 items, 1 were sent"]


def test_home_at_seq0_position_is_not_compared():
    m = _mission(3)
    sent = m.for_flavour("ardupilot")
    vehicle_home = MissionItem(0, 0, 16, x=sent[0].x + 500, y=sent[0].y, z=600.0)
    got = [vehicle_home] + sent[1:]
    assert differences(sent, got, home_at_seq0=True) == []
    assert differences(sent, got) != []


def test_lossy_fake_link_uploads_and_verifies_or_fails_cleanly():
    """20 % drop each way, 5 % duplicates, 100 items, 20 seeded trials: at least 19 verified,
    and every failure a LinkError naming what it waited for -- never a false success. The
    real-UDP version through the relay against the SITL is in test_mission_sitl.py."""
    items = _mission(97).for_flavour("px4")
    assert len(items) == 100
    ok, failures = 0, []
    for seed in range(20):
        conn = FakeConn(FakeVehicle(), drop=0.2, dup=0.05, seed=seed)
        try:
            got = upload_and_verify(_client(conn), items, attempts=3)
        except LinkError as e:
            failures.append(str(e))
            continue
        assert differences(items, got) == [] and conn.vehicle.stored == items
        ok += 1
    assert ok >= 19, failures
    assert all("timed out" in f or "cancelled" in f for f in failures)
