"""Mission storage, validation and the MAVLink mission-protocol server (upload/download/clear).

Uploads are staged and committed only when the last item arrived valid, so an error ACK leaves
the old mission intact. Timeouts are in sim time.

Stray messages are answered as the real stacks answer them (docs/mission-transfer.md): an item
while no upload is open gets MAV_MISSION_ERROR (a repeat of the last item of the upload just
committed: ACCEPTED again on PX4); a repeated MISSION_COUNT once items have arrived restarts the
upload on ArduPilot, and on PX4 gets MAV_MISSION_ERROR while the upload goes on; PX4 leaves an
upload on its own timeout without a word, ArduPilot with OPERATION_CANCELLED. A PX4 download is
a transfer too: after MISSION_REQUEST_LIST it serves only the next item or the last one again,
answers any other request with MAV_MISSION_ERROR and closes the download; it closes on the
client's MISSION_ACK or after PX4_DOWNLOAD_TIMEOUT_S without a mission message, and answers a
MISSION_COUNT meanwhile with MAV_MISSION_ERROR (busy). (A request while no download is open is
served as ArduPilot serves it; PX4 ignores it.)

What is stored is what the real autopilot of the flavour stores (``Flavour.mission_storage``,
measured): rounded and dropped params, mapped frames, centimetre altitudes; the same refusals
with the same MAV_MISSION_RESULT codes. Like the real ones, any command of the MAVLink dialects
is accepted unless the flavour refuses it; the executor flies the navigation commands it knows
and skips the rest (``flyable``).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from .flavours import Flavour, MissionStorage

MAX_ITEMS = 1000
REREQUEST_S = 0.5        # sim-time silence before an item is requested again
MAX_RETRIES = 5
PX4_DOWNLOAD_TIMEOUT_S = 5.0   # PX4 holds a download open this long (sim s) without a message

GLOBAL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
AMSL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
LOCAL_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_ENU,
                          mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                          mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD})

NAV_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM,
                          mavlink.MAV_CMD_NAV_LOITER_TURNS, mavlink.MAV_CMD_NAV_LOITER_TIME,
                          mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND,
                          mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LOITER_TO_ALT})
DO_COMMANDS = frozenset({mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_DO_JUMP,
                         mavlink.MAV_CMD_DO_LAND_START})
#: What the executor can fly; any other accepted command is skipped in flight (``flyable``).
FLOWN_COMMANDS = NAV_COMMANDS | DO_COMMANDS
# Commands that carry no position: any frame is fine for them.
POSITIONLESS = DO_COMMANDS | {mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH}

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
FENCE = mavlink.MAV_MISSION_TYPE_FENCE
RALLY = mavlink.MAV_MISSION_TYPE_RALLY
ALL = mavlink.MAV_MISSION_TYPE_ALL


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One stored item, exactly as MISSION_ITEM_INT carries it (x, y are 1e7 deg for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = MISSION

    @classmethod
    def from_msg(cls, m) -> "MissionItem":
        """From a MISSION_ITEM_INT or a legacy float MISSION_ITEM."""
        if m.get_type() == "MISSION_ITEM":
            scale = 1e7 if m.frame in GLOBAL_FRAMES else 1e4 if m.frame in LOCAL_FRAMES else 1.0
            x, y = _to_int(m.x * scale), _to_int(m.y * scale)
        else:
            x, y = m.x, m.y
        return cls(m.seq, m.frame, m.command, m.current, m.autocontinue, m.param1, m.param2, m.param3,
                   m.param4, x, y, m.z, getattr(m, "mission_type", MISSION))

    @property
    def lat(self) -> float:
        return self.x * 1e-7

    @property
    def lon(self) -> float:
        return self.y * 1e-7

    def to_int_msg(self, target_system: int, target_component: int, current: int):
        """MISSION_ITEM_INT for download."""
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, current, self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z, self.mission_type)

    def to_float_msg(self, target_system: int, target_component: int, current: int):
        """Legacy float MISSION_ITEM for download."""
        scale = 1e-7 if self.frame in GLOBAL_FRAMES else 1e-4 if self.frame in LOCAL_FRAMES else 1.0
        return mavlink.MAVLink_mission_item_message(
            target_system, target_component, self.seq, self.frame, self.command, current, self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x * scale, self.y * scale, self.z,
            self.mission_type)


def _to_int(v: float) -> int:
    if not math.isfinite(v):
        return 0x7FFFFFFF
    return max(-0x80000000, min(0x7FFFFFFF, int(round(v))))


def _known_commands() -> frozenset[int]:
    from pymavlink.dialects.v20 import ardupilotmega
    return frozenset(k for k, e in ardupilotmega.enums["MAV_CMD"].items() if not e.name.endswith("ENUM_END"))


KNOWN_COMMANDS = _known_commands()


def validate_item(item: MissionItem, flavour: Flavour, count: int | None = None) -> int:
    """MAV_MISSION_RESULT for one item of a MISSION-type upload of ``count`` items."""
    if item.mission_type != MISSION:
        return mavlink.MAV_MISSION_ACCEPTED
    if flavour.mission_home_at_seq0 and item.seq == 0:
        return mavlink.MAV_MISSION_ACCEPTED   # ArduPilot: the home slot, replaced by the real home
    st = flavour.mission_storage
    if item.command not in KNOWN_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED
    if st is not None:
        if item.command in st.refused:
            return st.refused[item.command]
        if item.command not in st.accepted:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if st.nan_checked:
            ok = st.nan_ok.get(item.command, "")
            for k, p in enumerate((item.param1, item.param2, item.param3, item.param4), start=1):
                if math.isnan(p) and str(k) not in ok:
                    return mavlink.MAV_MISSION_INVALID_PARAM1 + k - 1
        if st.jump_checked and item.command == mavlink.MAV_CMD_DO_JUMP and count is not None and \
                not (math.isfinite(item.param1) and int(item.param1) < count):
            return mavlink.MAV_MISSION_ERROR
    elif item.command not in FLOWN_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED
    if item.command in NAV_COMMANDS and item.command not in POSITIONLESS:
        if item.frame not in GLOBAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if not -900_000_000 <= item.x <= 900_000_000:
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y
        if not math.isfinite(item.z):
            return mavlink.MAV_MISSION_INVALID_PARAM7
    elif item.frame not in GLOBAL_FRAMES and item.frame != mavlink.MAV_FRAME_MISSION:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if item.command == mavlink.MAV_CMD_DO_JUMP and not (math.isfinite(item.param1) and item.param1 >= 0):
        return mavlink.MAV_MISSION_INVALID_PARAM1
    return mavlink.MAV_MISSION_ACCEPTED


# ---------------------------------------------------------------- storage (what is kept)
def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0] if math.isfinite(v) else v


def _c_int(v: float) -> float:
    return float(math.trunc(v)) if math.isfinite(v) else 0.0


def _keep_param(code: str, v: float) -> float:
    if code == "k":
        return v
    if code == "0":
        return 0.0
    if code == "i":
        return _c_int(v)
    if code == "b":
        return min(max(_c_int(v), 0.0), 255.0)
    if code == "w":
        return min(max(_c_int(v), 0.0), 65535.0)
    if code == "s":
        return -1.0 if v < 0 else 1.0
    if code == "f":
        return 1.0 if v > 0 else 0.0
    if code == "t":             # one byte: metres up to 255, tens of metres above
        r = _c_int(abs(v))
        if r > 255:
            r = min(255.0, float(int(r) // 10)) * 10.0
        return -r if v < 0 else r
    if code == "y":             # degrees -> float32 radians -> degrees, in float32 as PX4 does
        if not math.isfinite(v):
            return v
        d2r, r2d = _f32(_f32(math.pi) / _f32(180.0)), _f32(_f32(180.0) / _f32(math.pi))
        return _f32(_f32(_f32(v) * d2r) * r2d)
    raise ValueError(f"unknown storage code {code!r}")


def _centimetres(z: float) -> float:
    # int32 cm = z * 100 (float32, truncated); reported cm * 0.01 in float32
    if not math.isfinite(z):
        return z
    return _f32(float(math.trunc(_f32(_f32(z) * _f32(100.0)))) * _f32(0.01))


def stored_item(item: MissionItem, st: MissionStorage | None) -> MissionItem:
    """``item`` as the flavour stores it (and reports it on download)."""
    if st is None:
        return item
    ps = (item.param1, item.param2, item.param3, item.param4)
    if item.mission_type == FENCE:
        p = [_f32(_keep_param(c, v)) for c, v in zip(st.fence_params, ps)]
        frame = item.frame if st.fence_frame is None else st.fence_frame
        return replace(item, frame=frame, param1=p[0], param2=p[1], param3=p[2], param4=p[3],
                       autocontinue=st.fence_autocontinue)
    if item.mission_type != MISSION:
        return item
    codes = st.params.get(item.command, "kkkk")
    p = [_f32(_keep_param(c, v)) for c, v in zip(codes, ps)]
    frame, x, y, z = item.frame, item.x, item.y, item.z
    if item.command in st.location_commands:
        frame = st.frames.get(frame, frame)
        if st.alt_cm:
            z = _centimetres(z)
    else:
        if st.positionless_frame is not None:
            frame = st.positionless_frame
        if st.zero_positionless:
            x, y, z = 0, 0, 0.0
    auto = 1 if st.autocontinue_always_1 else item.autocontinue
    return replace(item, frame=frame, param1=p[0], param2=p[1], param3=p[2], param4=p[3], x=x, y=y,
                   z=z, autocontinue=auto)


def flyable(items: list[MissionItem]) -> list[MissionItem]:
    """The mission as the executor flies it: each command it cannot fly (DO_SET_SERVO,
    CONDITION_DELAY, ...) becomes a no-op marker at the same seq, skipped in flight."""
    return [it if it.command in FLOWN_COMMANDS else
            replace(it, command=mavlink.MAV_CMD_DO_LAND_START, frame=mavlink.MAV_FRAME_MISSION)
            for it in items]


@dataclass
class _Upload:
    peer: object
    sysid: int
    compid: int
    mission_type: int
    count: int
    items: list
    last_rx: float
    retries: int = 0
    start: int = 0                # first seq of a partial write (MISSION_WRITE_PARTIAL_LIST)
    partial: bool = False


@dataclass
class _Download:
    peer: object
    mission_type: int
    next_seq: int                 # the request it expects next (the one before it: served again)
    last_rx: float


Send = Callable[[object, object], None]   # (message, peer address)


class MissionServer:
    """Mission protocol for one vehicle. ``send(msg, peer)`` replies; ``on_commit(type, items[,
    partial])`` applies (``partial``: a partial write changed items; the one being flown stays)."""

    def __init__(self, flavour: Flavour, send: Send, on_commit: Callable[..., None],
                 home_item: Callable[[], MissionItem], current_seq: Callable[[], int],
                 ready_s: float | None = None) -> None:
        self.flavour = flavour
        st = flavour.mission_storage
        # uploads before this sim time are answered NO_SPACE (ArduPlane right after boot)
        self.ready_s = ready_s if ready_s is not None else (st.boot_no_space_s if st else 0.0)
        self._send = send
        self._on_commit = on_commit
        self._home_item = home_item
        self._current_seq = current_seq
        self.stored: dict[int, list[MissionItem]] = {MISSION: [], FENCE: [], RALLY: []}
        self._upload: _Upload | None = None
        self.last_result: int | None = None
        self._px4 = flavour.autopilot == mavlink.MAV_AUTOPILOT_PX4
        self._committed: tuple[object, int, int] | None = None   # (peer, mission_type, count)
        self._download: _Download | None = None   # PX4: the download open, if any

    # -- helpers -------------------------------------------------------------------------------
    def _ack(self, peer, sysid: int, compid: int, result: int, mission_type: int) -> None:
        self.last_result = result
        self._send(mavlink.MAVLink_mission_ack_message(sysid, compid, result, mission_type), peer)

    def _request(self, up: _Upload) -> None:
        self._send(mavlink.MAVLink_mission_request_int_message(up.sysid, up.compid, up.start + len(up.items),
                                                               up.mission_type), up.peer)

    def download_items(self, mission_type: int) -> list[MissionItem]:
        """Items as a download reports them (ArduPilot: seq 0 is the current home)."""
        items = list(self.stored.get(mission_type, []))
        if mission_type == MISSION and self.flavour.mission_home_at_seq0:
            home = self._home_item()
            st = self.flavour.mission_storage
            if st is not None and st.alt_cm:
                home = replace(home, z=_centimetres(home.z))
            items = [home] + items[1:] if items else [home]
        return items

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # -- message handlers ----------------------------------------------------------------------
    def handle(self, m, peer, now: float) -> None:
        """Handle one mission-protocol message from ``peer``."""
        t = m.get_type()
        src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
        mtype = getattr(m, "mission_type", MISSION)
        if t == "MISSION_COUNT":
            self._on_count(m, peer, src_sys, src_comp, mtype, now)
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._on_item(m, peer, now)
        elif t == "MISSION_WRITE_PARTIAL_LIST":
            if self.flavour.mission_partial_write:      # else ignored without an answer, as PX4 does
                self._on_partial_list(m, peer, src_sys, src_comp, mtype, now)
        elif t == "MISSION_REQUEST_LIST":
            if mtype not in self.stored:
                self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
                return
            n = len(self.download_items(mtype))
            if self._px4:
                self._download = _Download(peer, mtype, 0, now)    # a new list request restarts it
            self._send(mavlink.MAVLink_mission_count_message(src_sys, src_comp, n, mtype), peer)
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            items = self.download_items(mtype) if mtype in self.stored else []
            d = self._download
            in_download = d is not None and d.peer == peer and d.mission_type == mtype
            if self.flavour.mission_request_needs_download and not in_download:
                return                          # PX4: no download open, no answer
            if in_download:
                d.last_rx = now
                if m.seq == d.next_seq and m.seq < len(items):
                    d.next_seq += 1
                elif m.seq != d.next_seq - 1:
                    # PX4: "Req. WP was unexpected", the download is over
                    self._download = None
                    self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_ERROR, mtype)
                    return
            if not 0 <= m.seq < len(items):
                self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype)
                return
            item = items[m.seq]
            cur = 1 if (mtype == MISSION and m.seq == self._current_seq()) else 0
            if t == "MISSION_REQUEST_INT":
                self._send(item.to_int_msg(src_sys, src_comp, cur), peer)
            else:
                self._send(item.to_float_msg(src_sys, src_comp, cur), peer)
        elif t == "MISSION_CLEAR_ALL":
            types = list(self.stored) if mtype == ALL else [mtype]
            if any(x not in self.stored for x in types):
                self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
                return
            if self._upload is not None and self._upload.mission_type in types:
                self._upload = None
            for x in types:
                self.stored[x] = []
                self._on_commit(x, [])
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_ACCEPTED, mtype)
        elif t == "MISSION_ACK":
            d = self._download                 # end of a download (PX4 holds it open until then)
            if d is not None and d.peer == peer and d.mission_type == mtype:
                self._download = None

    def _on_count(self, m, peer, src_sys, src_comp, mtype, now) -> None:
        up = self._upload
        if up is not None and up.peer != peer:
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_DENIED, mtype)   # busy with another peer
            return
        if up is None and self._download is not None:
            # PX4 while a download is open: "busy", an error answer; the download stays open
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_ERROR, mtype)
            return
        if up is not None and self._px4 and up.items:
            # PX4: "already receiving" -- an error answer, the upload goes on
            up.last_rx = now
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_ERROR, mtype)
            return
        self._committed = None
        if mtype not in self.stored:
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if m.count > MAX_ITEMS or now < self.ready_s:
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_NO_SPACE, mtype)
            return
        if m.count == 0:
            self._upload = None
            self.stored[mtype] = []
            self._on_commit(mtype, [])
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_ACCEPTED, mtype)
            return
        self._upload = _Upload(peer, src_sys, src_comp, mtype, m.count, [], now)
        self._request(self._upload)

    def _on_partial_list(self, m, peer, src_sys, src_comp, mtype, now) -> None:
        """ArduPilot's partial write: start and end (inclusive) at most the current item count,
        end >= start (else MAV_MISSION_ERROR); the items then replace those at their seq, or
        append one at the end, each as it arrives (not atomic: ArduPilot writes each to storage)."""
        up = self._upload
        if up is not None and up.peer != peer:
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_DENIED, mtype)
            return
        if mtype not in self.stored:
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        n = len(self.stored[mtype])
        if not (0 <= m.start_index <= n and m.end_index <= n and m.end_index >= m.start_index):
            self._ack(peer, src_sys, src_comp, mavlink.MAV_MISSION_ERROR, mtype)
            return
        self._upload = _Upload(peer, src_sys, src_comp, mtype, m.end_index + 1, [], now,
                               start=m.start_index, partial=True)
        self._request(self._upload)

    def _on_partial_item(self, up: _Upload, item: MissionItem) -> None:
        stored = list(self.stored[up.mission_type])
        if item.seq < len(stored):
            stored[item.seq] = item
        else:
            stored.append(item)
        self.stored[up.mission_type] = stored
        up.items.append(item)
        up.retries = 0
        self._on_commit(up.mission_type, stored, True)
        if up.start + len(up.items) < up.count:
            self._request(up)
            return
        self._upload = None
        self._ack(up.peer, up.sysid, up.compid, mavlink.MAV_MISSION_ACCEPTED, up.mission_type)

    def _on_item(self, m, peer, now) -> None:
        up = self._upload
        mtype = getattr(m, "mission_type", MISSION)
        if up is None:
            # No upload open: ERROR (PX4: ACCEPTED again for a repeat of the last item committed)
            c = self._committed
            again = self._px4 and c is not None and c == (peer, mtype, m.seq + 1)
            self._ack(peer, m.get_srcSystem(), m.get_srcComponent(),
                      mavlink.MAV_MISSION_ACCEPTED if again else mavlink.MAV_MISSION_ERROR, mtype)
            return
        if up.peer != peer or mtype != up.mission_type:
            return
        expected = up.start + len(up.items)
        if m.seq < expected:
            return                   # a duplicate of an item we already hold
        up.last_rx = now
        if m.seq > expected:
            self._request(up)        # out of order: ask again for the one we need
            return
        item = MissionItem.from_msg(m)
        result = validate_item(item, self.flavour, max(up.count, len(self.stored[up.mission_type])) if up.partial
                               else up.count)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None      # staged items dropped, old mission kept (a partial write: the
            self._ack(peer, up.sysid, up.compid, result, up.mission_type)   # items before it stay)
            return
        if up.partial:
            self._on_partial_item(up, stored_item(item, self.flavour.mission_storage))
            return
        up.items.append(stored_item(item, self.flavour.mission_storage))
        up.retries = 0
        if len(up.items) < up.count:
            self._request(up)
            return
        self._upload = None
        self._committed = (peer, up.mission_type, up.count)
        self.stored[up.mission_type] = up.items
        self._on_commit(up.mission_type, up.items)
        self._ack(peer, up.sysid, up.compid, mavlink.MAV_MISSION_ACCEPTED, up.mission_type)

    def tick(self, now: float) -> None:
        """Re-request a missing item after REREQUEST_S of sim-time silence; give up after MAX_RETRIES.
        PX4: close a download left without a message for PX4_DOWNLOAD_TIMEOUT_S."""
        d = self._download
        if d is not None and now - d.last_rx >= PX4_DOWNLOAD_TIMEOUT_S:
            self._download = None
        up = self._upload
        if up is None or now - up.last_rx < REREQUEST_S:
            return
        if up.retries >= MAX_RETRIES:
            self._upload = None
            if not self._px4:                # PX4 goes idle without a word ("Operation timeout")
                self._ack(up.peer, up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED,
                          up.mission_type)
            return
        up.retries += 1
        up.last_rx = now
        self._request(up)


def home_mission_item(lat: float, lon: float, alt_amsl: float) -> MissionItem:
    """The ArduPilot-style home item reported at seq 0."""
    return MissionItem(0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
                       _to_int(lat * 1e7), _to_int(lon * 1e7), float(alt_amsl), MISSION)


__all__ = ["MissionItem", "MissionServer", "validate_item", "stored_item", "flyable", "home_mission_item",
           "NAV_COMMANDS", "DO_COMMANDS", "FLOWN_COMMANDS"]
