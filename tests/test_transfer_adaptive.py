"""The pymavlink mission client's link adaptation: round-trip timeouts, the loss-sized retry
budget and partial-download resume, against the faked vehicle of test_mission_transfer.py."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_mission_transfer import FakeConn, FakeVehicle, _mission  # noqa: E402

from mission_planner.errors import LinkError  # noqa: E402
from mission_planner.mavlink.mission_transfer import (GUIDE_FIXED, LinkEstimate,  # noqa: E402
                                                      PymavlinkMissionClient, TransferConfig,
                                                      differences, upload_and_verify)


def _client(conn: FakeConn, cfg: TransferConfig = TransferConfig()) -> PymavlinkMissionClient:
    return PymavlinkMissionClient(conn, 1, 1, cfg, clock=conn.clock)


def test_budget_grows_with_the_measured_loss_and_is_capped():
    est = LinkEstimate(TransferConfig())
    first = est.tries                      # prior: one round trip in four lost
    assert 6 <= first <= 8
    for _ in range(200):                   # half the round trips lost
        est.answered(2)
    assert est.loss == pytest.approx(0.5, abs=0.01)
    assert 0.5 ** est.tries <= 1e-4 < 0.5 ** (est.tries - 1)
    for _ in range(2000):
        est.gave_up(1)                     # a dead link: never beyond the cap
    assert est.tries == TransferConfig().max_tries
    # the guide's fixed timing ignores the loss
    g = LinkEstimate(GUIDE_FIXED)
    for _ in range(200):
        g.answered(2)
    assert g.tries == 6 and g.rto == 0.25


def test_timeout_follows_the_round_trip_within_bounds():
    est = LinkEstimate(TransferConfig())
    assert est.rto == 0.25                 # nothing measured yet
    for _ in range(50):
        est.rtt_sample(0.6)
    assert 0.6 < est.rto < 0.7
    for _ in range(50):
        est.rtt_sample(0.001)
    assert est.rto == TransferConfig().min_timeout_s
    for _ in range(50):
        est.rtt_sample(30.0)
    assert est.rto == TransferConfig().max_timeout_s


def test_a_link_slower_than_the_first_guess_is_learnt():
    """A 0.7 s round trip, beyond the first 0.25 s timeout, so no reply is ever to a message
    sent once: the timeout doubles until it exceeds the round trip, then is measured, and most
    items go once. The guide's fixed 250 ms sends every item three times."""
    items = _mission(97).for_flavour("px4")

    def requests_sent(cfg: TransferConfig) -> tuple[int, list]:
        conn = FakeConn(FakeVehicle(), latency=0.7)
        conn.vehicle.stored = list(items)
        got = _client(conn, cfg).download()
        return conn.sent.count("MISSION_REQUEST_INT"), got

    n_adaptive, got = requests_sent(TransferConfig())
    assert differences(items, got) == []
    n_guide, _ = requests_sent(TransferConfig(overall_timeout_s=3.0, adaptive=False))
    assert n_guide >= 3 * len(items)
    assert n_adaptive <= 1.5 * len(items), n_adaptive


class _GoesSilent(FakeConn):
    """Answers download requests only while ``alive``; dies after ``die_after`` items."""

    def __init__(self, vehicle, die_after: int, **kw) -> None:
        super().__init__(vehicle, **kw)
        self.die_after, self.alive, self.items_out = die_after, True, 0

    def _deliver(self, replies):
        keep = []
        for r in replies:
            if r.get_type() == "MISSION_ITEM_INT":
                if self.items_out >= self.die_after:
                    self.alive = False
                if not self.alive:
                    continue
                self.items_out += 1
            keep.append(r)
        super()._deliver(keep)


def test_failed_download_resumes_with_only_the_missing_items():
    items = _mission(27).for_flavour("px4")
    v = FakeVehicle()
    v.stored = list(items)
    conn = _GoesSilent(v, die_after=18)
    c = _client(conn)
    with pytest.raises(LinkError, match="requests for item 18; gave up after 5 restarts"):
        c.download()
    conn.alive, conn.die_after = True, 10 ** 6
    conn.sent.clear()
    v.log.clear()
    got = c.download()
    assert differences(items, got) == []
    asked = [e for e in v.log if e.startswith("MISSION_REQUEST_INT")]
    assert asked == [f"MISSION_REQUEST_INT:{s}" for s in range(18, len(items))]


def test_resume_is_dropped_after_an_upload_or_a_new_count():
    items = _mission(17).for_flavour("px4")
    v = FakeVehicle()
    v.stored = list(items)
    conn = _GoesSilent(v, die_after=7)
    c = _client(conn)
    with pytest.raises(LinkError):
        c.download()
    conn.alive, conn.die_after = True, 10 ** 6
    other = _mission(17, seed=2).for_flavour("px4")
    c.upload(other)                        # what was read belongs to the old mission
    v.log.clear()
    got = c.download()
    assert differences(other, got) == []
    assert sum(e.startswith("MISSION_REQUEST_INT") for e in v.log) >= len(other)
    # a different item count: start afresh too
    conn2 = _GoesSilent(FakeVehicle(), die_after=5)
    conn2.vehicle.stored = list(items)
    c2 = _client(conn2)
    with pytest.raises(LinkError):
        c2.download()
    conn2.alive, conn2.die_after = True, 10 ** 6
    conn2.vehicle.stored = list(items[:-1])
    got = c2.download()
    assert len(got) == len(items) - 1 and differences(items[:-1], got) == []


def test_resume_off_reads_everything_again():
    items = _mission(17).for_flavour("px4")
    v = FakeVehicle()
    v.stored = list(items)
    conn = _GoesSilent(v, die_after=7)
    c = _client(conn, TransferConfig(resume=False))
    with pytest.raises(LinkError):
        c.download()
    conn.alive, conn.die_after = True, 10 ** 6
    v.log.clear()
    c.download()
    assert sum(e.startswith("MISSION_REQUEST_INT") for e in v.log) >= len(items)


def test_heavy_loss_fake_link_default_verifies_where_the_guide_fails():
    """30 % drop each way, 5 % duplicates, 100 items, 20 seeded trials against a vehicle that
    re-requests only on its own timer: the default client verifies at least 19, the guide's
    fixed timing clearly fewer; never a false success."""
    items = _mission(97).for_flavour("px4")

    def run(cfg: TransferConfig) -> int:
        ok = 0
        for seed in range(20):
            conn = FakeConn(FakeVehicle(ignore_duplicates=True), drop=0.3, dup=0.05, seed=seed)
            try:
                got = upload_and_verify(_client(conn, cfg), items, attempts=3)
            except LinkError:
                assert conn.vehicle.stored in ([], items)
                continue
            assert differences(items, got) == [] and conn.vehicle.stored == items
            ok += 1
        return ok
    assert run(TransferConfig()) >= 19
    assert run(GUIDE_FIXED) <= 15


class StrictVehicle(FakeVehicle):
    """Download the way PX4 serves it: after MISSION_REQUEST_LIST only the next item or the
    last one again; any other request gets MAV_MISSION_ERROR, and then requests are ignored
    until the next list request."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.next_seq: int | None = None        # None: no download in progress
        self.errors = 0

    def handle(self, m, now):
        t = m.get_type()
        if t == "MISSION_REQUEST_LIST":
            self.next_seq = 0
        elif t == "MISSION_REQUEST_INT":
            self.log.append(f"{t}:{m.seq}")
            if self.next_seq is None:
                return []
            if m.seq == self.next_seq:
                self.next_seq += 1
            elif m.seq != self.next_seq - 1:
                self.next_seq, self.errors = None, self.errors + 1
                return [self.mav.mission_ack_encode(255, 190, 1)]      # MAV_MISSION_ERROR
            self.log.pop()
        return super().handle(m, now)


def test_strict_vehicle_resume_falls_back_to_reading_in_order():
    items = _mission(27).for_flavour("px4")
    v = StrictVehicle()
    v.stored = list(items)
    conn = _GoesSilent(v, die_after=18)
    c = _client(conn)
    with pytest.raises(LinkError):
        c.download()
    conn.alive, conn.die_after = True, 10 ** 6
    got = c.download()
    assert differences(items, got) == []
    assert v.errors >= 1 and c._random_access is False
    # the next interrupted download goes straight to reading in order
    v.errors = 0
    conn.die_after, conn.items_out = 5, 0
    with pytest.raises(LinkError):
        c.download()
    conn.alive, conn.die_after = True, 10 ** 6
    assert differences(items, c.download()) == [] and v.errors == 0


def test_a_late_duplicate_request_makes_a_strict_vehicle_drop_the_download_and_we_restart():
    items = _mission(27).for_flavour("px4")
    v = StrictVehicle()
    v.stored = list(items)
    conn = FakeConn(v)
    real_write, state = conn.write, {"done": False}

    def write(buf):
        real_write(buf)
        # after the request for item 12 goes out, the link delivers a stale copy of item 10's
        if not state["done"] and "MISSION_REQUEST_INT" in conn.sent and v.next_seq == 13:
            state["done"] = True
            real_write(conn.mav.mission_request_int_encode(1, 1, 10).pack(conn.mav))
    conn.write = write
    progress: list[str] = []
    c = PymavlinkMissionClient(conn, 1, 1, TransferConfig(), progress=progress.append,
                               clock=conn.clock)
    got = c.download()
    assert differences(items, got) == []
    # dropped once by the stale request, once more by our skip-ahead to item 13; then in order
    assert v.errors == 2 and c._random_access is False
    assert sum("starting again from the list" in p for p in progress) == 2


def test_mavsdk_client_retries_whole_transfers_on_link_errors_only():
    import asyncio

    from mission_planner.errors import VehicleError
    from mission_planner.mavlink.mavsdk_transfer import MavsdkMissionClient

    said: list[str] = []
    c = MavsdkMissionClient("udpout://127.0.0.1:9", progress=said.append, transfer_tries=3,
                            backoff_s=0.01)
    c._loop = asyncio.new_event_loop()
    try:
        calls = []

        def flaky():
            calls.append(1)
            if len(calls) < 3:
                raise LinkError("mavsdk upload failed: TIMEOUT")
            return "ok"
        assert c._retrying("upload", flaky) == "ok" and len(calls) == 3
        assert sum("try" in s for s in said) == 2
        calls.clear()

        def dead():
            calls.append(1)
            raise LinkError("mavsdk download failed: TIMEOUT")
        with pytest.raises(LinkError, match=r"3 tries of the whole download"):
            c._retrying("download", dead)
        calls.clear()

        def refused():
            calls.append(1)
            raise VehicleError("vehicle rejected the mission: UNSUPPORTED")
        with pytest.raises(VehicleError):
            c._retrying("upload", refused)
        assert len(calls) == 1
    finally:
        c._loop.close()
        c._loop = None


def test_error_answer_to_a_repeated_last_item_is_settled_by_the_download():
    """ArduPilot answers our repeat of the last item with MAV_MISSION_ERROR once it has stored
    the mission (its ACCEPTED was lost): not a rejection; the download decides."""
    from mission_planner.mavlink.mission_transfer import UploadUnconfirmed
    items = _mission(7).for_flavour("ardupilot")

    class LoseAcceptAnswerRepeatWithError(FakeConn):
        def _deliver(self, replies):
            out = []
            for r in replies:
                if r.get_type() == "MISSION_ACK" and r.type == 0:
                    if self.vehicle.stored and not getattr(self, "lost", False):
                        self.lost = True
                        continue
                    r = self.vehicle.mav.mission_ack_encode(255, 190, 1)   # MAV_MISSION_ERROR
                out.append(r)
            super()._deliver(out)
    conn = LoseAcceptAnswerRepeatWithError(FakeVehicle(repeat_ack=True))
    with pytest.raises(UploadUnconfirmed, match="all 11 items sent, the vehicle answered a repeated last item with MAV_MISSION_ERROR"):
        _client(conn).upload(items)
    conn = LoseAcceptAnswerRepeatWithError(FakeVehicle(repeat_ack=True))
    got = upload_and_verify(_client(conn), items, home_at_seq0=True)
    assert differences(items, got, home_at_seq0=True) == [] and conn.vehicle.stored == items


# ------------------------------------------------------------------ the autopilots' own behaviour
class Px4LikeVehicle(FakeVehicle):
    """Upload the way PX4 runs it (docs/mission-transfer.md): a repeated MISSION_COUNT after
    item 0 arrived gets MAV_MISSION_ERROR and the upload goes on; after ``leave_s`` without a
    message it leaves the upload silently; an item while idle gets MAV_MISSION_ERROR."""

    def __init__(self, *, leave_s: float = 5.0, **kw) -> None:
        super().__init__(rerequest_s=0.25, **kw)
        self.leave_s = leave_s
        self.errors = 0
        self.last_tx = 0.0

    def handle(self, m, now):
        t = m.get_type()
        if t == "MISSION_COUNT" and self.receiving:
            self.last_rx = now
            self.errors += 1
            return [self.mav.mission_ack_encode(255, 190, 1)]           # busy: ERROR, goes on
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.receiving is None and \
                not (self.stored and m.seq == len(self.stored) - 1):
            self.errors += 1
            return [self.mav.mission_ack_encode(255, 190, 1)]           # no transfer: ERROR
        return super().handle(m, now)

    def tick(self, now):
        out = []
        if now - getattr(self, "last_hb", -1.0) >= 1.0:                # it keeps talking
            self.last_hb = now
            out.append(self.mav.heartbeat_encode(1, 12, 0, 0, 0))
        return out + self._tick(now)

    def _tick(self, now):
        # Its timeout counts from the last message received, its re-requests from the last sent.
        if self.receiving is not None and now - self.last_rx > self.leave_s:
            self.receiving = None                                       # "Operation timeout"
            return []
        if self.receiving is not None and now - max(self.last_rx, self.last_tx) >= self.rerequest_s:
            self.last_tx = now
            return [self._request(len(self.receiving))]
        return []


def test_error_answer_to_a_late_duplicate_count_does_not_end_the_upload():
    """PX4 answers a late copy of our MISSION_COUNT with MAV_MISSION_ERROR and goes on: the
    client keeps answering its requests and the upload completes, not a rejection."""
    items = _mission(20).for_flavour("px4")

    class LateCount(FakeConn):
        def write(self, buf):
            super().write(buf)
            if self.sent.count("MISSION_ITEM_INT") == 3 and not getattr(self, "done", False):
                self.done = True
                self.mav.mission_count_send(1, 1, len(items))          # the link's late copy
    conn = LateCount(Px4LikeVehicle())
    progress: list[str] = []
    c = PymavlinkMissionClient(conn, 1, 1, TransferConfig(), progress=progress.append,
                               clock=conn.clock)
    c.upload(items)
    assert conn.vehicle.errors == 1 and conn.vehicle.stored == items
    assert conn.sent.count("MISSION_COUNT") == 2                        # ours and the copy
    assert not any("starting again" in p for p in progress)


def test_a_vehicle_that_left_the_upload_is_started_again_from_count():
    """The up-link fades for 6 s part way: the vehicle (still heard: heartbeats) leaves the
    upload on its own 5 s timeout without a word and then answers our items with
    MAV_MISSION_ERROR. The client does not give up on a vehicle it still hears, and starts
    again from MISSION_COUNT when the error is followed by silence; the upload completes."""
    items = _mission(12).for_flavour("px4")

    class Fade(FakeConn):
        """Our messages lost for 6 s once the vehicle holds 5 items."""
        fade_from = None

        def _fading(self) -> bool:
            v = self.vehicle
            if self.fade_from is None and v.receiving is not None and len(v.receiving) >= 5:
                self.fade_from = self.t
            return self.fade_from is not None and self.t < self.fade_from + 6.0

        def write(self, buf):
            if self._fading():
                self.sent.extend(m.get_type() for m in self._vparse.parse_buffer(bytes(buf)) or [])
                return
            super().write(buf)
    conn = Fade(Px4LikeVehicle(leave_s=5.0), latency=0.02)
    progress: list[str] = []
    c = PymavlinkMissionClient(conn, 1, 1, TransferConfig(), progress=progress.append,
                               clock=conn.clock)
    c.upload(items)
    assert conn.vehicle.stored == items and conn.vehicle.errors >= 1
    assert any("starting again from MISSION_COUNT" in p for p in progress), progress
    assert conn.t < conn.fade_from + 6.0 + TransferConfig().stage_floor_s


def test_an_error_on_the_same_item_twice_is_the_vehicles_verdict():
    """An item the vehicle refuses with a plain MAV_MISSION_ERROR (PX4: a storage failure, a
    fence command in a mission) on two transfers in a row is a rejection naming the item."""
    from mission_planner.mavlink.mission_transfer import MissionRejected
    items = _mission(10).for_flavour("px4")
    conn = FakeConn(FakeVehicle(reject=(6, 1)))
    with pytest.raises(MissionRejected, match=r"rejected item 6: MAV_MISSION_ERROR .*twice"):
        _client(conn).upload(items)
    assert conn.sent.count("MISSION_COUNT") == 2 and conn.vehicle.stored == []


def test_a_busy_vehicle_that_still_talks_is_waited_out_a_silent_one_is_not():
    """PX4 answers MISSION_COUNT with MAV_MISSION_ERROR while it still holds a download open
    (up to its 5 s timeout): the client waits that out (stage floor) and uploads. A vehicle that
    says nothing at all is still given up within the patience."""
    items = _mission(8).for_flavour("px4")

    class BusyFor(FakeVehicle):
        def handle(self, m, now):
            if m.get_type() == "MISSION_COUNT" and now < 5.0:
                return [self.mav.mission_ack_encode(255, 190, 1)]
            return super().handle(m, now)
    conn = FakeConn(BusyFor())
    _client(conn).upload(items)
    assert conn.vehicle.stored == items and conn.t >= 5.0
    cfg = TransferConfig()
    assert cfg.stage_floor_s >= 2 * 5.0
    conn = FakeConn(FakeVehicle(silent=True))
    with pytest.raises(LinkError):
        _client(conn).upload(items)
    assert conn.t <= cfg.upload_patience_s + 0.5


def test_sitl_px4_flavour_answers_stray_messages_as_px4_does():
    """sitl_sim's mission server, PX4 flavour: a repeated COUNT mid-upload gets
    MAV_MISSION_ERROR and the upload goes on; after the commit a repeat of the last item gets
    ACCEPTED, any other item MAV_MISSION_ERROR; ArduPilot flavour: an item while idle is an ERROR,
    a repeated COUNT restarts the upload."""
    from pymavlink.dialects.v20 import common as mav
    from sitl_sim.flavours import get_flavour
    from sitl_sim.mission import MissionServer, home_mission_item

    def server(flavour: str):
        sent: list = []
        s = MissionServer(get_flavour(flavour), lambda m, peer: sent.append(m),
                          lambda t, items: None, lambda: home_mission_item(0, 0, 0), lambda: 0,
                          ready_s=0.0)
        return s, sent

    def item(seq: int):
        m = mav.MAVLink_mission_item_int_message(1, 1, seq, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                 mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                                 473977420, 85455940, 100.0)
        m._header = mav.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
        return m

    def count(n: int):
        m = mav.MAVLink_mission_count_message(1, 1, n)
        m._header = mav.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
        return m

    acks = lambda sent: [m.type for m in sent if m.get_type() == "MISSION_ACK"]  # noqa: E731
    s, sent = server("px4")
    s.handle(count(3), "gcs", 0.0)
    s.handle(item(0), "gcs", 0.1)
    s.handle(count(3), "gcs", 0.2)                     # late copy: ERROR, upload goes on
    assert acks(sent) == [mav.MAV_MISSION_ERROR] and s.uploading
    s.handle(item(1), "gcs", 0.3)
    s.handle(item(2), "gcs", 0.4)
    assert acks(sent)[-1] == mav.MAV_MISSION_ACCEPTED and len(s.stored[0]) == 3
    s.handle(item(2), "gcs", 0.5)                      # its ACK was lost: ACCEPTED again
    s.handle(item(1), "gcs", 0.6)                      # anything else: no transfer, ERROR
    assert acks(sent)[-2:] == [mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_ERROR]
    s, sent = server("ardupilot")
    s.handle(item(0), "gcs", 0.0)
    assert acks(sent) == [mav.MAV_MISSION_ERROR]
    s.handle(count(3), "gcs", 0.1)
    s.handle(item(0), "gcs", 0.2)
    s.handle(count(3), "gcs", 0.3)                     # ArduPilot: starts the upload again
    reqs = [m.seq for m in sent if m.get_type() == "MISSION_REQUEST_INT"]
    assert reqs == [0, 1, 0] and acks(sent) == [mav.MAV_MISSION_ERROR]


# ------------------------------------------------------------------ the vehicle's clock rate
class OwnClockVehicle(FakeVehicle):
    """Its clock runs ``rate`` times ours (a starved or sped-up SITL) and shows in the
    ``time_boot_ms`` of a SYSTEM_TIME it sends every 0.25 s of ours; it answers MISSION_COUNT
    with MAV_MISSION_ERROR until its own clock reaches ``busy_until_s`` (PX4 closing a download
    on its own timeout), and never at all with ``deaf``."""

    def __init__(self, rate: float, busy_until_s: float = 0.0, deaf: bool = False, **kw) -> None:
        super().__init__(**kw)
        self.rate, self.busy_until_s, self.deaf, self.last_st = rate, busy_until_s, deaf, -1.0

    def handle(self, m, now):
        if m.get_type() == "MISSION_COUNT" and (self.deaf or now * self.rate < self.busy_until_s):
            return [] if self.deaf else [self.mav.mission_ack_encode(255, 190, 1)]
        return super().handle(m, now)

    def tick(self, now):
        out = super().tick(now)
        if now - self.last_st >= 0.25:
            self.last_st = now
            out.append(self.mav.system_time_encode(0, int(now * self.rate * 1000)))
        return out


def test_stage_floor_follows_the_vehicles_clock_rate():
    """A vehicle whose clock runs at 0.2x ours stays busy for 5 s of its clock (25 s of ours):
    the floor, 10 s of its clock, becomes 50 s of ours and the upload goes through; unscaled, the
    client gave up after 10 s. A vehicle at 5x that talks but never answers is given up after
    the silent-vehicle guard (3 s), not 10 s, and never sooner; one at 0.01x after at most
    ``floor_max_scale`` times the floor."""
    from mission_planner.mavlink.mission_transfer import VehicleClock
    items = _mission(8).for_flavour("px4")
    cfg = TransferConfig()
    conn = FakeConn(OwnClockVehicle(0.2, busy_until_s=5.0))
    c = _client(conn)
    c.upload(items)
    assert conn.vehicle.stored == items and conn.t >= 25.0
    assert c.vehicle_clock.rate == pytest.approx(0.2, rel=0.05)
    conn = FakeConn(OwnClockVehicle(0.2, busy_until_s=5.0))
    with pytest.raises(LinkError, match="the vehicle answered MAV_MISSION_ERROR"):
        _client(conn, TransferConfig(clock_scaled=False)).upload(items)
    assert conn.t < 25.0
    for rate, low, high in ((5.0, cfg.upload_patience_s, cfg.upload_patience_s + 1.0),
                            (0.01, 90.0, cfg.floor_max_scale * cfg.stage_floor_s + 1.0)):
        conn = FakeConn(OwnClockVehicle(rate, deaf=True))
        conn.vehicle.tick(0.0)
        c = _client(conn)
        with pytest.raises(LinkError, match=r"vehicle clock .*x ours, stage floor"):
            c.upload(items)
        assert low <= conn.t <= high, (rate, conn.t)
    # the estimate: reordered and burst samples do not move it, a reboot starts it again
    vc = VehicleClock()
    for k in range(40):
        vc.sample(0.5 * k, 1000.0 * 0.5 * k * 0.3)
        vc.sample(0.5 * k + 0.01, 1000.0 * (0.5 * k - 0.4) * 0.3)     # an older one, reordered
    vc.sample(20.3, 1000.0 * 19.0 * 0.3)                                  # older than the last
    vc.sample(25.0, 1000.0 * 22.0 * 0.3)                 # sent at 22, read at 25 after a stall
    for k in range(8):
        vc.sample(25.3 + 0.3 * k, 1000.0 * (25.3 + 0.3 * k) * 0.3)
    assert vc.rate == pytest.approx(0.3, rel=0.02)
    vc.sample(21.0, 100.0)
    assert vc.rate is None and vc.scaled(10.0, 3.0, 10.0) == 10.0


# ------------------------------------------------------------------ partial writes, same loop
class ServerVehicle:
    """sitl_sim's own mission server (ArduPilot flavour: it serves partial writes) behind the
    faked link. ``error_once``: the first copy of that seq is answered MAV_MISSION_ERROR instead
    of reaching the server (a vehicle that left the write just before)."""

    def __init__(self, error_once: int | None = None) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink
        from sitl_sim.flavours import get_flavour
        from sitl_sim.mission import MissionServer, home_mission_item
        self.out: list = []
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.server = MissionServer(get_flavour("ardupilot"), lambda m, peer: self.out.append(m),
                                    lambda *a: None, lambda: home_mission_item(0, 0, 0),
                                    lambda: 0, ready_s=0.0)
        self.error_once = error_once

    def _take(self) -> list:
        out, self.out = self.out, []
        return out

    def handle(self, m, now):
        if m.get_type() == "MISSION_ITEM_INT" and m.seq == self.error_once:
            self.error_once = None
            return [self.mav.mission_ack_encode(255, 190, 1)]
        self.server.handle(m, "gcs", now)
        return self._take()

    def tick(self, now):
        self.server.tick(now)
        return self._take()


def test_partial_write_errors_are_served_like_an_upload():
    """The partial write runs the upload's loop: an error answer to the last item's first copy
    starts the write again from MISSION_WRITE_PARTIAL_LIST (it then goes through); the same
    answer twice in a row (here ArduPilot's refusal of a DO_JUMP past the mission's end) is the
    vehicle's verdict, naming the item."""
    from dataclasses import replace

    from mission_planner.autopilots import ArduPilot
    from mission_planner.mavlink.mission_transfer import MissionRejected, write_partial
    items = _mission(4).for_flavour("ardupilot")
    n = len(items)
    conn = FakeConn(ServerVehicle())
    progress: list[str] = []
    c = PymavlinkMissionClient(conn, 1, 1, TransferConfig(), progress=progress.append,
                               clock=conn.clock)
    c.upload(items)
    conn.vehicle.error_once = n - 1
    new = [replace(it, seq=2 + i, z=it.z + 5.0) for i, it in enumerate(items[2:])]
    assert write_partial(c, new, n) == n
    ap = ArduPilot()
    assert differences(ap.normalise(items[:2] + new), c.download(), home_at_seq0=True) == []
    assert conn.sent.count("MISSION_WRITE_PARTIAL_LIST") == 2
    assert sum("starting again from MISSION_WRITE_PARTIAL_LIST" in p for p in progress) == 1
    jump = replace(items[-1], command=177, frame=2, param1=50.0, param2=1.0, x=0, y=0, z=0.0)
    conn.sent.clear()
    with pytest.raises(MissionRejected, match=rf"rejected item {n - 1}: MAV_MISSION_ERROR .*twice"):
        write_partial(c, [jump], n)
    assert conn.sent.count("MISSION_WRITE_PARTIAL_LIST") == 2


def test_sitl_px4_flavour_serves_a_download_in_order_as_px4_does():
    """sitl_sim's PX4 flavour holds a download open after MISSION_REQUEST_LIST: the next item or
    the last one again are served, any other request gets MAV_MISSION_ERROR and ends it;
    MISSION_COUNT meanwhile gets MAV_MISSION_ERROR (busy) until the client's ACK or 5 s of
    silence close it. The ArduPilot flavour serves requests in any order."""
    from pymavlink.dialects.v20 import common as mav
    from sitl_sim.flavours import get_flavour
    from sitl_sim.mission import MissionItem as SimItem
    from sitl_sim.mission import MissionServer, home_mission_item

    def msg(m):
        m._header = mav.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
        return m

    def server(flavour: str):
        sent: list = []
        s = MissionServer(get_flavour(flavour), lambda m, peer: sent.append(m),
                          lambda t, items: None, lambda: home_mission_item(0, 0, 0), lambda: 0,
                          ready_s=0.0)
        items = _mission(3).for_flavour(flavour)
        s.stored[0] = [SimItem(it.seq, it.frame, it.command, it.current, it.autocontinue,
                               *it.params, it.x, it.y, it.z) for it in items]
        return s, sent

    def got(sent):
        return [(m.get_type(), getattr(m, "seq", getattr(m, "type", None))) for m in sent]

    req = lambda seq: msg(mav.MAVLink_mission_request_int_message(1, 1, seq))  # noqa: E731
    s, sent = server("px4")
    s.handle(msg(mav.MAVLink_mission_request_list_message(1, 1)), "gcs", 0.0)
    for seq, t in ((0, 0.1), (0, 0.2), (1, 0.3), (3, 0.4)):            # 3: skips item 2
        s.handle(req(seq), "gcs", t)
    assert got(sent)[1:] == [("MISSION_ITEM_INT", 0), ("MISSION_ITEM_INT", 0),
                             ("MISSION_ITEM_INT", 1), ("MISSION_ACK", mav.MAV_MISSION_ERROR)]
    sent.clear()
    s.handle(msg(mav.MAVLink_mission_request_list_message(1, 1)), "gcs", 1.0)
    s.handle(msg(mav.MAVLink_mission_count_message(1, 1, 3)), "gcs", 1.1)      # busy
    s.tick(5.9)
    s.handle(msg(mav.MAVLink_mission_count_message(1, 1, 3)), "gcs", 5.95)     # still busy
    s.tick(6.0)
    s.handle(msg(mav.MAVLink_mission_count_message(1, 1, 3)), "gcs", 6.05)     # 5 s: closed
    assert got(sent)[1:] == [("MISSION_ACK", mav.MAV_MISSION_ERROR)] * 2 + [("MISSION_REQUEST_INT", 0)]
    s, sent = server("px4")
    s.handle(msg(mav.MAVLink_mission_request_list_message(1, 1)), "gcs", 0.0)
    s.handle(msg(mav.MAVLink_mission_ack_message(1, 1, 0)), "gcs", 0.1)        # closed by the ACK
    s.handle(msg(mav.MAVLink_mission_count_message(1, 1, 3)), "gcs", 0.2)
    assert got(sent)[-1] == ("MISSION_REQUEST_INT", 0)
    s, sent = server("ardupilot")
    s.handle(msg(mav.MAVLink_mission_request_list_message(1, 1)), "gcs", 0.0)
    s.handle(req(4), "gcs", 0.1)
    assert got(sent)[-1] == ("MISSION_ITEM_INT", 4)
