"""The MAVLink mission protocol, client side, over a pymavlink connection; and verification.

Upload (https://mavlink.io/en/services/mission.html)::

    GCS MISSION_COUNT(n)  ->  vehicle MISSION_REQUEST_INT(0)  ->  GCS MISSION_ITEM_INT(0)  -> ...
    ... -> vehicle MISSION_REQUEST_INT(n-1) -> GCS MISSION_ITEM_INT(n-1) -> vehicle MISSION_ACK

* Timing adapts to the link (``TransferConfig``, ``LinkEstimate``): every message is resent
  after ``srtt + 4 rttvar`` of the measured round trip (250 ms until measured, 0.1..2 s), and
  one message is tried as often as the loss measured on this link requires for all tries to be
  lost with a chance below 1e-4 (6 tries at low loss, 14 at 50 % per round trip, at most 40),
  and for at least ``upload_patience_s`` (3 s) of silence. ``GUIDE_FIXED`` is the MAVLink
  guide's fixed 250 ms, 5 resends, 1.5 s.
* MISSION_COUNT is resent until the first request arrives; never after, because a new COUNT
  restarts the vehicle's transfer.
* Every request is answered with the item it names, whether new, repeated (the vehicle lost our
  item) or out of sequence: the vehicle drives the transfer.
* After an item, when neither the next request nor the ACK comes within the timeout, the
  item is resent (it, or the vehicle's next request, was lost). The vehicle drives the item
  retries (it re-requests on its own timeout, and leaves after its own bound), so every
  request from it resets our clock; past the try budget we resend once a second (an item
  keeps PX4's upload open). We give up after ``upload_patience_s`` (or the budget's time, if
  longer) when nothing at all came from the vehicle for that long, or after the stage floor
  when it still talks but does not answer (it may be closing a transfer on its own clock)
  (``LinkError``) -- or after ``MAX_REREQUESTS`` requests for one item. The floor
  (``stage_floor_s``) and ``ABORT_GRACE_S`` are times of the vehicle's clock: where the client
  sees that clock run (``time_boot_ms`` of what the vehicle sends anyway, ``VehicleClock``)
  they are scaled by its rate, clamped (never below ``upload_patience_s`` / ``ABORT_GRACE_S``).
* Only an ACCEPTED ACK after the last item has been requested ends an upload successfully; an
  earlier ACCEPTED (a stale ACK from an older transfer) is ignored. A lost final ACK (vehicles
  do not repeat it), or an error ACK to a repeat of the last item, is ``UploadUnconfirmed``:
  ``upload_and_verify`` then lets the download decide, never the upload alone. An error ACK to
  the last item's first copy starts the upload again (below).
* MAV_MISSION_ERROR mid-upload is not a verdict (PX4 answers it to a late copy of our COUNT
  and goes on; both stacks answer it to items once they left the upload): a request that
  follows clears it; silence for ``ABORT_GRACE_S`` means the vehicle left, and the upload starts
  again from MISSION_COUNT, as after OPERATION_CANCELLED (at most ``MAX_UPLOAD_RESTARTS``
  times). An error after the same item on two transfers in a row, or any other error code, is a
  ``MissionRejected`` (a ``VehicleError``) naming the item. ``MAV_MISSION_INVALID_SEQUENCE``
  only says an item crossed a request and the transfer goes on.
* The same loop (``PymavlinkMissionClient._serve``) serves a partial write
  (``write_partial``): only the opening message (MISSION_WRITE_PARTIAL_LIST instead of
  MISSION_COUNT) and the seq range differ.
* Requests are answered with MISSION_ITEM_INT even when the vehicle uses the legacy
  MISSION_REQUEST: the float item would round lat/lon to float32 (~1 m).

Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> for each seq MISSION_REQUEST_INT(seq) ->
MISSION_ITEM_INT(seq) (resent on timeout, same bounds) -> our MISSION_ACK(ACCEPTED), sent twice
(PX4 holds a download open until it). A download that fails part way keeps what it read; the same client's next download, when the vehicle
reports the same count and nothing was uploaded in between, requests only the missing items.

``upload_and_verify`` wraps either client (this one or ``mavsdk_transfer``'s): refuse
client-side what the autopilot family would refuse (nothing sent), upload, download, compare
item by item with what the family stores of the items (its storage model,
``autopilots/storage.py``; float32 comparisons); a step that times out is tried again up to
``attempts`` times, a rejection is not -- except MAV_MISSION_NO_SPACE right after boot, which
ArduPlane answers while its mission storage is not ready yet (retried for ``boot_patience_s``).
It returns only when the vehicle holds what the model predicts.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from ..errors import LinkError, VehicleError
from ..mission import (MAV_CMD_NAV_WAYPOINT, MissionItem, command_name, frame_name,
                       has_position)

__all__ = [
    "TransferConfig", "GUIDE_FIXED", "LinkEstimate", "PymavlinkMissionClient", "MissionClient",
    "MissionMismatch", "UploadUnconfirmed", "MissionRejected", "MissionRefused",
    "upload", "download", "differences", "verify", "upload_and_verify", "mission_result_name",
    "write_partial",
]

Progress = Callable[[str], None]

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_NO_SPACE = 4
MAV_MISSION_DENIED = 14
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_DENIED = 14
MAV_MISSION_OPERATION_CANCELLED = 15
MAV_MISSION_TYPE_MISSION = 0
#: Bound on repeated requests for one item (a vehicle that never moves on).
MAX_REREQUESTS = 20
#: Bound on starting a dropped download again from MISSION_REQUEST_LIST, per download.
MAX_RESTARTS = 5
#: Bound on starting an upload the vehicle left again from MISSION_COUNT, per upload.
MAX_UPLOAD_RESTARTS = 4
#: After an error answer mid-upload, this long without a request means the vehicle left the
#: transfer (PX4 re-requests every 0.25 s and ArduPilot every 1 s while a transfer is open).
ABORT_GRACE_S = 2.0
#: Resend pace once the try budget of a message is spent but the stage is not given up yet: keeps
#: the vehicle's own transfer timer from running out (PX4 resets it on every item it receives).
KEEPALIVE_S = 1.0


@dataclass(frozen=True)
class TransferConfig:
    """Protocol timing and retry bounds.

    With ``adaptive`` (the default) the per-message timeout follows the measured round trip
    (``srtt + 4 rttvar``, as TCP does, clamped to ``min_timeout_s``..``max_timeout_s``; until a
    round trip has been measured it is ``item_timeout_s``), and the number of tries of one message
    is sized to the loss measured on this link: enough that the chance of every try being lost
    stays below ``target_loss`` (at least ``max_retries`` + 1 tries, at most ``max_tries``).
    Without it: the MAVLink guide's fixed 250 ms, 5 resends and 1.5 s per message.
    """

    item_timeout_s: float = 0.25      # resend after this long without a reply (first guess)
    overall_timeout_s: float | None = None   # extra bound on one exchange (None: the budget's)
    max_retries: int = 5              # fewest resends of one message without an answer
    # The least silence before giving up on any exchange, whatever the try budget says: loss on
    # a radio comes in fades, and a loaded machine can stall a process for a second. In uploads
    # the vehicle drives the retries (sitl_sim re-requests every 0.5 s and cancels after 5, PX4
    # and ArduPilot retry for longer), so we wait at least this long after its last request
    # (see tests/test_mission_transfer.py::test_upload_patience_matters_on_a_lossy_link).
    upload_patience_s: float = 3.0
    # The longest we wait on a vehicle that still talks (any message from it within
    # ``upload_patience_s``) but does not answer the transfer: twice PX4's own 5 s transfer
    # timeout, so that a vehicle still closing an earlier transfer on its clock (PX4 ignores a
    # MISSION_REQUEST_LIST and answers MISSION_COUNT with an error until then) is waited out.
    # A vehicle that says nothing at all is given up after ``upload_patience_s`` as before.
    stage_floor_s: float = 10.0
    # The floor and ABORT_GRACE_S are times of the vehicle's clock (its transfer timeout, its
    # re-request pace): where its clock rate is seen (``VehicleClock``) they are scaled by it, so
    # a starved autopilot is waited out longer and a sped-up one shorter -- never below
    # ``upload_patience_s`` (resp. ABORT_GRACE_S), never above ``floor_max_scale`` times the value.
    clock_scaled: bool = True
    floor_max_scale: float = 10.0
    attempts: int = 3                 # upload_and_verify: tries of a step that timed out
    adaptive: bool = True             # timeouts from the measured round trip, budget from the loss
    resume: bool = True               # a failed download keeps its items; the next asks only the rest
    min_timeout_s: float = 0.1
    max_timeout_s: float = 2.0
    target_loss: float = 1e-4         # chance that every try of one message is lost
    max_tries: int = 40


#: The MAVLink guide's fixed timing (no adaptation, no resume): for comparisons.
GUIDE_FIXED = TransferConfig(overall_timeout_s=1.5, adaptive=False, resume=False)


class LinkEstimate:
    """Round-trip time and per-round-trip loss measured on one link, across transfers.

    ``rto`` is the timeout for the next try; ``tries`` the retry budget for one message:
    the smallest k with loss**k <= target_loss. The loss starts from a prior of one lost round
    trip in four (weight 4), so that the first exchange of a session already has a sane budget.
    Round trips are sampled only from messages sent once (Karn's rule: a reply to a resent
    message cannot be matched to one send). A link slower than the timeout never yields such a
    sample (every message is resent before its reply comes), so after ``AMBIGUOUS_RUN``
    messages in a row that all needed resends the round-trip estimate is doubled; the next
    clean samples pull it back. There is no exponential backoff: at 50 % loss per round trip
    (30 % each way) it made the mean wait per message several times longer, and the vehicle,
    which paces an upload and cancels after a few re-requests of its own, lost uploads to it.
    """

    PRIOR_TRIES, PRIOR_LOST = 4.0, 1.0
    AMBIGUOUS_RUN = 8

    def __init__(self, config: TransferConfig) -> None:
        self.config = config
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.sent = 0                 # tries whose fate is known
        self.lost = 0                 # of which no reply came before the timeout
        self.ambiguous = 0            # messages in a row answered only after a resend

    def rtt_sample(self, r: float) -> None:
        r = max(r, 0.0)
        self.ambiguous = 0
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - r)
            self.srtt = 0.875 * self.srtt + 0.125 * r

    def answered(self, tries: int) -> None:
        """One message needed ``tries`` sends: ``tries - 1`` of them timed out."""
        self.sent += tries
        self.lost += tries - 1
        if tries > 1:
            self.ambiguous += 1
            if self.ambiguous >= self.AMBIGUOUS_RUN and self.config.adaptive:
                # Perhaps every "loss" was a reply slower than our timeout: double the timeout.
                rto = self.rto
                self.srtt, self.rttvar = rto, rto / 4
                self.ambiguous = 0

    def gave_up(self, tries: int) -> None:
        self.sent += tries
        self.lost += tries

    @property
    def loss(self) -> float:
        return (self.lost + self.PRIOR_LOST) / (self.sent + self.PRIOR_TRIES)

    @property
    def rto(self) -> float:
        """Timeout of the next try: ``srtt + 4 rttvar`` (``item_timeout_s`` until measured)."""
        cfg = self.config
        if not cfg.adaptive or self.srtt is None:
            return cfg.item_timeout_s
        rto = self.srtt + max(4 * self.rttvar, 0.02)
        return min(max(rto, cfg.min_timeout_s), cfg.max_timeout_s)

    @property
    def tries(self) -> int:
        cfg = self.config
        least = cfg.max_retries + 1
        if not cfg.adaptive:
            return least
        p = min(self.loss, 0.999)
        k = math.ceil(math.log(cfg.target_loss) / math.log(p))
        return max(least, min(k, cfg.max_tries))

    def exchange_bound(self) -> float | None:
        """``overall_timeout_s`` if set (seconds per exchange), else None."""
        return self.config.overall_timeout_s

    def __str__(self) -> str:
        rtt = "unmeasured" if self.srtt is None else f"{1000 * self.srtt:.0f} ms"
        return (f"round trip {rtt}, timeout {1000 * self.rto:.0f} ms, loss {self.loss:.0%} "
                f"of {self.sent} tries, budget {self.tries} tries")


class VehicleClock:
    """How fast the vehicle's clock runs against ours, from the ``time_boot_ms`` of the messages
    it sends anyway (SYSTEM_TIME, ATTITUDE, GLOBAL_POSITION_INT ...).

    An autopilot runs its own transfer timeouts on its own clock: a simulator at speed-up S
    runs them S times faster, one starved of CPU slower than real time. ``rate`` is vehicle
    seconds per second of our clock, measured across the samples of the last ``WINDOW_S``
    (None until they span ``MIN_SPAN_S``), each end taken as the sample of its third of the
    window that arrived with the least delay. Samples are kept at most one per ``STEP_S`` (a
    burst of queued messages read at once then counts once); a sample older than the newest
    (the link reordered it) is skipped, as is a zero (a sender that does not know its time); a
    clock that jumps back by more than ``REBOOT_S`` (a reboot) starts the measurement again.
    """

    WINDOW_S, MIN_SPAN_S, STEP_S, REBOOT_S = 20.0, 2.0, 0.25, 1.0

    def __init__(self) -> None:
        self._samples: deque[tuple[float, float]] = deque()   # (our clock, vehicle clock) s

    def sample(self, ours: float, boot_ms: float) -> None:
        """One message's ``time_boot_ms``, received at ``ours`` on our clock."""
        if boot_ms <= 0:
            return
        veh = boot_ms / 1000.0
        s = self._samples
        if s:
            last_ours, last_veh = s[-1]
            if veh < last_veh - self.REBOOT_S:
                s.clear()
            elif veh <= last_veh or ours - last_ours < self.STEP_S:
                return
        s.append((ours, veh))
        while len(s) > 2 and ours - s[1][0] >= self.WINDOW_S:
            s.popleft()

    @property
    def rate(self) -> float | None:
        s = self._samples
        if len(s) < 3 or s[-1][0] - s[0][0] < self.MIN_SPAN_S:
            return None
        # A message is never received before it was sent, only later: at each end of the window
        # the sample that arrived with the least delay (least ours - vehicle) stands for it.
        third = max(1, len(s) // 3)
        old = min(list(s)[:third], key=lambda p: p[0] - p[1])
        new = min(list(s)[-third:], key=lambda p: p[0] - p[1])
        if new[0] - old[0] < self.MIN_SPAN_S / 2:
            return None
        return (new[1] - old[1]) / (new[0] - old[0])

    def scaled(self, vehicle_s: float, least: float, most_scale: float) -> float:
        """``vehicle_s`` of the vehicle's clock in seconds of ours, clamped to ``least`` ..
        ``vehicle_s * most_scale`` (unmeasured: ``vehicle_s``, at least ``least``)."""
        r = self.rate
        ours = vehicle_s if r is None or r <= 0 else vehicle_s / r
        return max(least, min(ours, vehicle_s * most_scale))

    def __str__(self) -> str:
        r = self.rate
        return "vehicle clock unmeasured" if r is None else f"vehicle clock {r:.2f}x ours"


def mission_result_name(code: int) -> str:
    """``MAV_MISSION_UNSUPPORTED_FRAME`` for 6, ``MAV_MISSION_RESULT <n>`` if unknown."""
    from pymavlink.dialects.v20 import ardupilotmega
    e = ardupilotmega.enums["MAV_MISSION_RESULT"].get(code)
    return e.name if e is not None else f"MAV_MISSION_RESULT {code}"


class UploadUnconfirmed(LinkError):
    """Every item was sent but the final MISSION_ACK never came: only a download can tell."""


class MissionRejected(VehicleError):
    """The vehicle answered an upload with an error MISSION_ACK (``code``: MAV_MISSION_RESULT)."""

    def __init__(self, message: str, code: int | None = None) -> None:
        self.code = code
        super().__init__(message)


class MissionRefused(VehicleError):
    """The autopilot family would refuse the mission (storage model): nothing was sent."""

    def __init__(self, autopilot, refusal) -> None:
        self.refusal = refusal
        super().__init__(f"{autopilot.name} refuses this mission: {refusal}; nothing was sent, "
                         f"the vehicle's mission is unchanged")


class MissionMismatch(VehicleError):
    """The downloaded mission differs from the one sent (``differences`` holds every line)."""

    def __init__(self, lines: list[str]) -> None:
        self.lines = lines
        more = f" (and {len(lines) - 3} more)" if len(lines) > 3 else ""
        super().__init__("verify failed: " + "; ".join(lines[:3]) + more)


# ------------------------------------------------------------------ comparison
def _same_f32(a: float, b: float) -> bool:
    fa, fb = np.float32(a), np.float32(b)
    return bool(fa == fb or (np.isnan(fa) and np.isnan(fb)))


def differences(expected: Sequence[MissionItem], downloaded: Sequence[MissionItem], *,
                home_at_seq0: bool = False) -> list[str]:
    """Every difference between the items sent and the items the vehicle returned.

    Compared per item: command, frame, autocontinue, param1..4 and z as float32 (NaN equals NaN),
    x/y (lat/lon) as exact 1e-7 integers. ``current`` is not compared (the vehicle moves it).
    With ``home_at_seq0`` (ArduPilot) item 0 must be a NAV_WAYPOINT but its position is not
    compared: ArduPilot replaces it with the vehicle's own home.
    """
    out: list[str] = []
    if len(expected) != len(downloaded):
        out.append(f"vehicle holds {len(downloaded)} items, {len(expected)} were sent")
    for i, (e, d) in enumerate(zip(expected, downloaded)):
        if d.seq != i:
            out.append(f"item {i}: vehicle numbered it {d.seq}")
        if home_at_seq0 and i == 0:
            if d.command != MAV_CMD_NAV_WAYPOINT:
                out.append(f"item 0 (home): vehicle holds {command_name(d.command)}")
            continue
        if e.command != d.command:
            out.append(f"item {i}: command sent {command_name(e.command)}, vehicle holds "
                       f"{command_name(d.command)}")
            continue
        if e.frame != d.frame:
            out.append(f"item {i}: frame sent {frame_name(e.frame)}, vehicle holds "
                       f"{frame_name(d.frame)}")
        if e.autocontinue != d.autocontinue:
            out.append(f"item {i}: autocontinue sent {e.autocontinue}, vehicle holds {d.autocontinue}")
        for k, (pe, pd) in enumerate(zip(e.params, d.params), start=1):
            if not _same_f32(pe, pd):
                out.append(f"item {i}: param{k} sent {pe:g}, vehicle holds {pd:g}")
        for name in ("x", "y"):
            ve, vd = getattr(e, name), getattr(d, name)
            if ve != vd:
                what = {"x": "lat", "y": "lon"}[name] if has_position(e.frame) else name
                out.append(f"item {i}: {what} sent {ve}, vehicle holds {vd} (1e-7 deg)")
        if not _same_f32(e.z, d.z):
            out.append(f"item {i}: alt sent {e.z:g}, vehicle holds {d.z:g}")
    return out


def verify(expected: Sequence[MissionItem], downloaded: Sequence[MissionItem], *,
           home_at_seq0: bool = False) -> None:
    """Raise ``MissionMismatch`` (a ``VehicleError``, exit 5) unless the missions are identical."""
    lines = differences(expected, downloaded, home_at_seq0=home_at_seq0)
    if lines:
        raise MissionMismatch(lines)


# ------------------------------------------------------------------ pymavlink protocol client
def _item_from_msg(m) -> MissionItem:
    """A MISSION_ITEM_INT (or legacy float MISSION_ITEM) as a model item."""
    x, y = m.x, m.y
    if m.get_type() == "MISSION_ITEM":
        if has_position(m.frame):
            x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
        else:
            x, y = int(round(m.x)), int(round(m.y))
    return MissionItem(m.seq, m.frame, m.command, m.current, m.autocontinue,
                       m.param1, m.param2, m.param3, m.param4, x=x, y=y, z=m.z)


class PymavlinkMissionClient:
    """Mission upload/download on an open pymavlink connection to one vehicle.

    One client keeps one ``LinkEstimate`` (``self.link``) for its whole life, so a download
    after an upload starts with the round trip and loss the upload measured. A download that
    fails part way keeps the items it read; the next ``download`` (same item count, no upload
    in between) asks only for the missing ones.
    """

    def __init__(self, conn, target_system: int, target_component: int = 1,
                 config: TransferConfig = TransferConfig(), progress: Progress | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 mission_type: int = MAV_MISSION_TYPE_MISSION) -> None:
        self.conn = conn
        self.mission_type = mission_type     # MISSION; FENCE (1) for a geofence transfer
        self.target_system = target_system
        self.target_component = target_component
        self.config = config
        self.progress = progress or (lambda s: None)
        self.clock = clock
        self.link = LinkEstimate(config)
        self._partial: tuple[int, dict[int, MissionItem]] | None = None
        self._random_access: bool | None = None    # serves a first request past item 0?
        self._last_any = -math.inf        # clock of the vehicle's last message of any kind
        self.vehicle_clock = VehicleClock()

    # -- plumbing
    def _for_us(self, m) -> bool:
        if m.get_srcSystem() != self.target_system:
            return False
        if getattr(m, "mission_type", MAV_MISSION_TYPE_MISSION) != self.mission_type:
            return False
        ts = getattr(m, "target_system", 0)
        return ts in (0, self.conn.mav.srcSystem)

    def _recv(self, types: list[str], deadline: float):
        """Next message of ``types`` for us before ``deadline``, else None. Every message from
        the vehicle, of any type, is noted (``_alive``)."""
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                return None
            m = self.conn.recv_match(blocking=True, timeout=remaining)
            if m is None:
                continue
            try:
                if m.get_srcSystem() != self.target_system:
                    continue
            except AttributeError:         # a bad-data marker, no header
                continue
            self._last_any = self.clock()
            boot_ms = getattr(m, "time_boot_ms", None)
            if boot_ms is not None and m.get_srcComponent() == self.target_component:
                self.vehicle_clock.sample(self._last_any, boot_ms)
            if m.get_type() in types and self._for_us(m):
                return m

    def _may_give_up(self, since: float, now: float) -> bool:
        """Whether a stage silent since ``since`` may be given up: after ``upload_patience_s``
        when nothing at all came from the vehicle for that long (the link or the vehicle is
        gone), after the stage floor when it still talks (it may be closing a transfer of
        its own, or starved of CPU for a while): ``stage_floor_s`` of the vehicle's clock."""
        cfg = self.config
        if not cfg.adaptive:
            return True
        quiet = now - since
        if quiet >= max(self._floor(), cfg.upload_patience_s):
            return True
        return quiet >= cfg.upload_patience_s and now - self._last_any >= cfg.upload_patience_s

    def _vehicle_s(self, vehicle_s: float, least: float) -> float:
        """``vehicle_s`` seconds of the vehicle's clock on ours (see ``TransferConfig.clock_scaled``)."""
        cfg = self.config
        if not (cfg.adaptive and cfg.clock_scaled):
            return max(vehicle_s, least)
        return self.vehicle_clock.scaled(vehicle_s, least, cfg.floor_max_scale)

    def _floor(self) -> float:
        """The stage floor on our clock."""
        return self._vehicle_s(self.config.stage_floor_s, self.config.upload_patience_s)

    def _grace(self) -> float:
        """``ABORT_GRACE_S`` on our clock (never shorter)."""
        return self._vehicle_s(ABORT_GRACE_S, ABORT_GRACE_S)

    def _clock_note(self) -> str:
        r = self.vehicle_clock.rate
        return "" if r is None else f"; {self.vehicle_clock}, stage floor {self._floor():.1f} s"

    def _next_wake(self, now: float, pace: float, since: float) -> float:
        """``now + pace``, or earlier when ``_may_give_up(since, ...)`` may turn true sooner."""
        cfg = self.config
        marks = (since + cfg.upload_patience_s, self._last_any + cfg.upload_patience_s,
                 since + self._floor())
        return min([now + pace] + [t for t in marks if t > now])

    def _drain(self) -> None:
        """Drop what is already queued (stale replies of an earlier transfer)."""
        for _ in range(10000):
            if self.conn.recv_match(blocking=False) is None:
                return

    def _send_item(self, it: MissionItem) -> None:
        self.conn.mav.mission_item_int_send(
            self.target_system, self.target_component, it.seq, it.frame, it.command, it.current,
            it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
            mission_type=self.mission_type)

    def _where(self) -> str:
        ep = getattr(self.conn, "endpoint", None)
        return f"system {self.target_system}" + (f" at {ep}" if ep is not None else "")

    # -- upload and partial write: one item-serving loop
    def upload(self, items: Sequence[MissionItem]) -> None:
        """Upload ``items`` (seq 0..n-1, laid out for the vehicle's family). Raises on failure.

        A transfer the vehicle left part way (OPERATION_CANCELLED, or an error answer followed
        by silence: it is idle again) is started again from MISSION_COUNT, up to
        ``MAX_UPLOAD_RESTARTS`` times; an error answer to the same item twice in a row is the
        vehicle's verdict on that item (``MissionRejected``).
        """
        items = list(items)
        for i, it in enumerate(items):
            if it.seq != i:
                raise ValueError(f"item {i} has seq {it.seq}: items must be numbered 0..n-1")
        n = len(items)
        self._serve(items, lambda: self.conn.mav.mission_count_send(
            self.target_system, self.target_component, n, mission_type=self.mission_type),
            "MISSION_COUNT", "upload")

    def _serve(self, items: list[MissionItem], send_open: Callable[[], None], opening: str,
               what: str) -> None:
        """Open a transfer with ``send_open()`` (the message named ``opening``) and serve the
        vehicle's requests for ``items`` (consecutive seqs) until its ACK; start again from the
        opening when the vehicle left part way (``_Left``), up to ``MAX_UPLOAD_RESTARTS`` times.
        An error after the same item on two transfers in a row is the vehicle's verdict."""
        self._partial = None              # what a failed download read belongs to the old mission
        first = items[0].seq if items else 0
        refused_at: int | None = None     # the item an error answer followed last time
        restarts = 0
        while True:
            try:
                self._serve_once(items, first, send_open, opening, what)
                return
            except _Left as e:
                if e.code == MAV_MISSION_ERROR and e.item is not None and e.item == refused_at:
                    it = items[e.item - first]
                    raise MissionRejected(
                        f"vehicle rejected item {e.item}: {mission_result_name(e.code)} (item "
                        f"{e.item} is {command_name(it.command)} in {frame_name(it.frame)}; "
                        f"twice in a row, {e.item - first} of {len(items)} items were accepted "
                        f"before it)", e.code) from None
                refused_at = e.item if e.code == MAV_MISSION_ERROR else None
                restarts += 1
                if restarts > MAX_UPLOAD_RESTARTS:
                    raise LinkError(f"{what} to {self._where()}: {e}; gave up after "
                                    f"{MAX_UPLOAD_RESTARTS} restarts ({self.link})") from None
                self.progress(f"{what}: {e}; starting again from {opening} ({restarts})")

    def _serve_once(self, items: list[MissionItem], first: int, send_open: Callable[[], None],
                    opening: str, what: str) -> None:
        """One transfer from the opening message; ``_Left`` when the vehicle left it part way."""
        cfg, est, n = self.config, self.link, len(items)
        last = first + n - 1
        span = f"{n} items" if first == 0 else f"items {first}..{last}"
        self._drain()
        send_open()
        self.progress(f"{what}: {opening} for {span} to {self._where()}")
        last_sent: int | None = None          # seq of the last item sent; None: only the opening
        highest = first - 1                   # highest seq requested so far
        retries = 0                           # our resends since the vehicle last spoke
        asked = 0                             # requests for the current highest seq
        busy = ""                             # an error ACK to the opening, taken as "not now"
        error: tuple[float, int] | None = None   # (when, code) of an error answer mid-transfer
        now = self.clock()
        tries, sent_at = 1, now               # sends of the message awaiting its answer; first send
        start = last_heard = now
        deadline = now + est.rto
        types = ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"]
        while True:
            # Before the first request we drive (opening resends within the retry budget); after
            # it the vehicle drives, and we wait out its own retry window.
            if last_sent is None:
                bound = est.exchange_bound()
                give_up_at = start + bound if bound is not None else math.inf
            else:
                give_up_at = last_heard + max(cfg.upload_patience_s, est.tries * est.rto)
            if error is not None:
                give_up_at = min(give_up_at, error[0] + self._grace())
            # Past give_up_at but not given up (the vehicle still talks): wait at resend pace.
            m = self._recv(types, min(deadline, give_up_at) if give_up_at > now else deadline)
            now = self.clock()
            if m is None:
                silent = now - last_heard
                if error is not None and now >= error[0] + self._grace():
                    # An error answer and no request since: the vehicle is idle again (it left
                    # the transfer on its own timeout, or refused the item).
                    est.gave_up(tries)
                    raise _Left(f"the vehicle answered {mission_result_name(error[1])} after "
                                f"item {last_sent} and fell silent", error[1], last_sent)
                out_of_tries = (last_sent is None and tries >= est.tries
                                and self._may_give_up(last_heard, now))
                late = now >= give_up_at and (last_sent is None or
                                              self._may_give_up(last_heard, now))
                if late or out_of_tries:
                    est.gave_up(tries)
                    where = (f"({retries} resends, {silent:.1f} s without an answer from the "
                             f"vehicle; {est}{self._clock_note()})")
                    if last_sent is not None and highest == last:
                        raise UploadUnconfirmed(
                            f"{what} to {self._where()}: all {n} items sent but no MISSION_ACK "
                            f"came {where}")
                    waiting = (f"the first MISSION_REQUEST (after {opening})" if last_sent is None
                               else f"the request for item {highest + 1}")
                    if last_sent is None and busy:
                        waiting += f" (the vehicle answered {busy})"
                    raise LinkError(
                        f"{what} to {self._where()} timed out waiting for {waiting} {where}; "
                        f"incomplete: the vehicle requested {highest + 1 - first} of {n} items")
                # Resend within the try budget at the round trip's pace; past it, slowly, so
                # that the vehicle's own transfer timer does not run out while we wait.
                within = retries < est.tries - 1
                retries += 1
                if within:
                    tries += 1
                if last_sent is None:
                    send_open()
                else:
                    self._send_item(items[last_sent - first])
                deadline = (now + est.rto if within else
                            self._next_wake(now, max(est.rto, KEEPALIVE_S), last_heard))
                continue
            if m.get_type() == "MISSION_ACK":
                if m.type == MAV_MISSION_ACCEPTED:
                    if highest == last:
                        est.answered(tries)
                        if tries == 1:
                            est.rtt_sample(now - sent_at)
                        self.progress(f"{what}: {span} accepted ({est}; {self.vehicle_clock})")
                        return
                    continue          # stale ACK of an older transfer: not ours to believe
                if m.type == MAV_MISSION_INVALID_SEQUENCE:
                    continue          # an item crossed a request; the vehicle re-requests
                name = mission_result_name(m.type)
                if last_sent is None and m.type in (MAV_MISSION_ERROR, MAV_MISSION_DENIED):
                    # Before any request this may be a stale answer to a transfer we dropped
                    # (a download, a repeated item), or "busy" (PX4 while it still serves a
                    # download, ArduPilot while it still waits on an upload of another client):
                    # the opening again, within bounds.
                    busy = name
                    continue
                if m.type == MAV_MISSION_OPERATION_CANCELLED:
                    if last_sent is None:
                        continue      # a late cancel of a transfer we already left
                    est.gave_up(tries)
                    raise _Left(f"{what} cancelled by the vehicle ({name}) after "
                                f"{highest + 1 - first} of {n} items", m.type, None)
                if m.type == MAV_MISSION_ERROR and highest == last and tries > 1:
                    # We sent the last item again: a vehicle that already committed the items
                    # (its ACCEPTED was lost) answers the repeat with an error (ArduPilot: no
                    # transfer in progress), and so might one whose storage failed. Only a
                    # download can tell which.
                    raise UploadUnconfirmed(
                        f"{what} to {self._where()}: all {n} items sent, the vehicle answered a "
                        f"repeated last item with {name}")
                if m.type == MAV_MISSION_ERROR and highest == last:
                    # The answer to the last item's first copy: the vehicle's verdict on it (both
                    # stacks answer an item they cannot store this way), or, rarely, a vehicle that
                    # left the transfer on its own timeout just before. The vehicle is idle either
                    # way: start again, and the same answer twice in a row is the verdict.
                    raise _Left(f"the vehicle answered item {last} with {name}", m.type, last)
                if m.type == MAV_MISSION_ERROR:
                    # PX4 answers MAV_MISSION_ERROR to a late duplicate MISSION_COUNT and goes on
                    # with the transfer; both stacks answer it to an item once they are idle
                    # again (after their own timeout). Requests that follow decide which.
                    if error is None:
                        error = (now, m.type)
                    continue
                if last_sent is None:
                    raise MissionRejected(f"vehicle rejected the {what} ({span}): {name}", m.type)
                it = items[last_sent - first]
                raise MissionRejected(f"vehicle rejected item {last_sent}: {name} (item {last_sent} "
                                      f"is {command_name(it.command)} in {frame_name(it.frame)}; "
                                      f"{last_sent - first} of {n} items were accepted before it)",
                                      m.type)
            seq = m.seq
            if not first <= seq <= last:
                self.progress(f"{what}: ignoring a request for item {seq} (not in {span})")
                continue
            # A request, new or repeated, shows the vehicle is still driving the transfer (it
            # re-requests on its own timeout, within its own retry bound, then cancels).
            last_heard, retries, error = now, 0, None
            if seq > highest:
                # The message we were waiting on (the opening, or the item before) arrived: one
                # answered exchange for the estimate; a round trip if it was sent only once.
                if last_sent is None or seq == last_sent + 1:
                    est.answered(tries)
                    if tries == 1:
                        est.rtt_sample(now - sent_at)
                tries, sent_at = 0, now
                highest, asked = seq, 0
                k = seq - first + 1
                if k % 25 == 1 or seq == last:
                    self.progress(f"{what}: item {k}/{n}")
            elif seq == highest:
                asked += 1
                if asked > MAX_REREQUESTS:
                    raise LinkError(f"{what} to {self._where()}: the vehicle requested item {seq} "
                                    f"{asked} times; giving up")
            if seq == highest:
                tries += 1
            self._send_item(items[seq - first])
            last_sent = seq
            deadline = now + est.rto

    # -- download
    def _exchange(self, send: Callable[[], None], types: list[str], accept: Callable, what: str,
                  *, item: bool = False):
        """Send, wait for an accepted reply, resend on timeout within the retry budget.

        ``item`` (an item request inside a download): MAV_MISSION_ERROR or OPERATION_CANCELLED
        from the vehicle, or the try budget without an answer, raise ``_Dropped`` (the
        vehicle may have left the transfer: start again from the list). Otherwise those ACKs are
        stale ones of an earlier transfer and are ignored, and the whole budget (and at least
        ``upload_patience_s``) is spent before a ``LinkError``.
        """
        est, cfg = self.link, self.config
        send()
        start = self.clock()
        tries = 1
        bound = est.exchange_bound()
        give_up_at = start + bound if bound is not None else math.inf
        deadline = start + est.rto
        while True:
            m = self._recv(types, min(deadline, give_up_at))
            now = self.clock()
            if m is None:
                # The whole budget, not half: on PX4 a restart reads every item again from 0,
                # and at 50 % loss per round trip half the budget (7 tries) all fail on about
                # one item in a hundred.
                if item and cfg.adaptive and tries >= est.tries:
                    est.gave_up(tries)
                    raise _Dropped(f"no answer to {tries} requests for {what}", refused=False)
                if now >= give_up_at or (tries >= est.tries and self._may_give_up(start, now)):
                    est.gave_up(tries)
                    raise LinkError(f"download from {self._where()} timed out waiting for {what} "
                                    f"({tries - 1} resends, {now - start:.1f} s; {est}{self._clock_note()})")
                # Past the try budget (a vehicle that still talks, e.g. PX4 ignoring the list
                # request while it closes an upload): resend slowly until the stage floor.
                within = tries < est.tries
                tries += 1
                send()
                deadline = (now + est.rto if within else
                            self._next_wake(now, max(est.rto, KEEPALIVE_S), start))
                continue
            if m.get_type() == "MISSION_ACK" and m.type != MAV_MISSION_ACCEPTED:
                name = mission_result_name(m.type)
                if m.type in (MAV_MISSION_ERROR, MAV_MISSION_OPERATION_CANCELLED):
                    if item:
                        raise _Dropped(f"the vehicle answered {name} while we waited for {what}",
                                       refused=True)
                    continue          # a stale ACK of a transfer dropped earlier
                if m.type == MAV_MISSION_DENIED and not item:
                    continue          # ArduPilot while an upload is open on its side: busy
                if m.type != MAV_MISSION_INVALID_SEQUENCE:
                    raise VehicleError(f"vehicle refused the download while waiting for {what}: {name}")
                continue
            if accept(m):
                est.answered(tries)
                if tries == 1:
                    est.rtt_sample(now - start)
                return m

    def download(self) -> list[MissionItem]:
        """Download the vehicle's mission items (its layout: ArduPilot's include home at 0).

        The vehicle may drop a download (PX4 answers a request that is neither the next item
        nor the last one again -- e.g. a request the link delayed behind newer ones -- with
        MAV_MISSION_ERROR and then ignores requests): up to ``MAX_RESTARTS`` times the transfer
        starts again from MISSION_REQUEST_LIST, keeping what was read. A vehicle that refuses a
        first request past item 0 (PX4 again) is read in order from 0 from then on, and every
        item comes from that one pass.
        """
        ts, tc, mav = self.target_system, self.target_component, self.conn.mav
        mt = self.mission_type
        restarts = 0
        while True:
            self._drain()
            cm = self._exchange(lambda: mav.mission_request_list_send(ts, tc, mission_type=mt),
                                ["MISSION_COUNT", "MISSION_ACK"],
                                lambda m: m.get_type() == "MISSION_COUNT", "MISSION_COUNT")
            n = cm.count
            got: dict[int, MissionItem] = {}
            if self.config.resume and self._partial is not None and self._partial[0] == n:
                got = self._partial[1]
            self._partial = (n, got)
            skip = self._random_access is not False and len(got) > 0
            todo = [s for s in range(n) if not (skip and s in got)]
            self.progress(f"download: {n} items on {self._where()}"
                          + (f", {len(todo)} still to read" if len(todo) < n else ""))
            try:
                for k, seq in enumerate(todo):
                    m = self._exchange(
                        lambda s=seq: mav.mission_request_int_send(ts, tc, s, mission_type=mt),
                        ["MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"],
                        lambda m, s=seq: m.get_type() != "MISSION_ACK" and m.seq == s,
                        f"item {seq}", item=True)
                    if k == 0 and seq > 0:
                        self._random_access = True
                    got[seq] = _item_from_msg(m)
                    if seq % 25 == 0 or seq == n - 1:
                        self.progress(f"download: item {seq + 1}/{n}")
            except _Dropped as e:
                if e.refused and todo[0] > 0 and todo[0] == seq and self._random_access is None:
                    self._random_access = False       # it wants the items in order, from 0
                restarts += 1
                if restarts > MAX_RESTARTS:
                    raise LinkError(f"download from {self._where()}: {e}; gave up after "
                                    f"{MAX_RESTARTS} restarts ({self.link}{self._clock_note()})") from None
                self.progress(f"download: {e}; starting again from the list ({restarts}; "
                              f"{self.vehicle_clock})")
                continue
            # Twice: PX4 holds the download open until this ACK (or its 5 s timeout) and answers
            # a MISSION_COUNT meanwhile with an error; a repeated ACK is ignored by every stack.
            mav.mission_ack_send(ts, tc, MAV_MISSION_ACCEPTED, mission_type=mt)
            mav.mission_ack_send(ts, tc, MAV_MISSION_ACCEPTED, mission_type=mt)
            self._partial = None
            return [got[i] for i in range(n)]


class _Left(Exception):
    """The vehicle left an upload part way: start it again from MISSION_COUNT."""

    def __init__(self, message: str, code: int, item: int | None) -> None:
        super().__init__(message)
        self.code = code            # the MAV_MISSION_RESULT it answered
        self.item = item            # the item the error answer followed (None: cancelled)


class _Dropped(Exception):
    """The vehicle seems to have left the download: start it again from the list."""

    def __init__(self, message: str, *, refused: bool) -> None:
        super().__init__(message)
        self.refused = refused      # it said so (an error ACK), not merely fell silent


# ------------------------------------------------------------------ functional spellings
def upload(conn, items: Sequence[MissionItem], target_system: int, target_component: int = 1,
           config: TransferConfig = TransferConfig(), progress: Progress | None = None) -> None:
    """Upload ``items`` over a pymavlink connection (see ``PymavlinkMissionClient.upload``)."""
    PymavlinkMissionClient(conn, target_system, target_component, config, progress).upload(items)


def download(conn, target_system: int, target_component: int = 1,
             config: TransferConfig = TransferConfig(),
             progress: Progress | None = None) -> list[MissionItem]:
    """Download the mission over a pymavlink connection."""
    return PymavlinkMissionClient(conn, target_system, target_component, config,
                                  progress).download()


def write_partial(client: PymavlinkMissionClient, items: Sequence[MissionItem], onboard_count: int,
                  attempts: int = 3) -> int:
    """Overwrite part of the vehicle's mission with MISSION_WRITE_PARTIAL_LIST; the vehicle's item
    count afterwards.

    ``items`` carry consecutive seqs (the vehicle's own numbering, ArduPilot's home at 0
    included) from ``start`` = ``items[0].seq`` on; ``onboard_count`` is how many items the
    vehicle holds now. Items below ``start`` and above the last one written stay as they are.
    The exchange, per write::

        GCS MISSION_WRITE_PARTIAL_LIST(start, end) -> vehicle MISSION_REQUEST(_INT)(start) ->
        GCS MISSION_ITEM_INT(start) -> ... -> MISSION_ITEM_INT(end) -> vehicle MISSION_ACK

    ArduPilot (the family that serves it; PX4 ignores the message without an answer) refuses an
    ``end`` past its current count with MAV_MISSION_ERROR, so a write that grows the mission goes
    out as one write up to the count (one item appended) and then one more write per further
    item. Each write is served by the same loop as a full upload (``PymavlinkMissionClient``'s
    ``_serve``, the opening message aside): timing and resends follow the client's
    ``LinkEstimate``, an error ACK before the first request is "busy" (the list message again,
    within bounds), an error mid-write followed by silence or an error to the last item starts
    the write again from the list message, and the same error after the same item twice in a row
    is ``MissionRejected`` (the items before it are written: ArduPilot stores each as it
    arrives), as is any other error code at once; silence is ``LinkError``. Each write is tried
    up to ``attempts`` times after a ``LinkError`` or MAV_MISSION_DENIED; a lost final ACK is
    left to the caller's download to judge.
    """
    items = list(items)
    if not items:
        return onboard_count
    start = items[0].seq
    for i, it in enumerate(items):
        if it.seq != start + i:
            raise ValueError(f"item {i} has seq {it.seq}: a partial write needs consecutive seqs from {start}")
    if not 0 <= start <= onboard_count:
        raise ValueError(f"a partial write from seq {start} on a vehicle holding {onboard_count} items")
    count, k = onboard_count, 0
    while k < len(items):
        end = min(items[-1].seq, max(count, start + k))
        chunk = items[k:k + end - (start + k) + 1]
        first, last = chunk[0].seq, chunk[-1].seq
        open_ = lambda f=first, t=last: client.conn.mav.mission_write_partial_list_send(  # noqa: E731
            client.target_system, client.target_component, f, t, mission_type=client.mission_type)
        for attempt in range(1, attempts + 1):
            try:
                client._serve(chunk, open_, "MISSION_WRITE_PARTIAL_LIST", "partial write")
                break
            except UploadUnconfirmed as e:
                client.progress(f"{e}; the download decides")
                break
            except (LinkError, MissionRejected) as e:
                # Rewriting a chunk is idempotent (the same items at the same seqs). DENIED is
                # "busy with another transfer" (measured once on a loaded machine mid-flight,
                # where the same write went through when tried again); any other refusal is final.
                retry = not isinstance(e, MissionRejected) or e.code == MAV_MISSION_DENIED
                if not retry or attempt == attempts:
                    raise
                client.progress(f"{e}; writing items {first}..{last} again")
        count = max(count, end + 1)
        k += len(chunk)
    return count


class MissionClient(Protocol):
    """What ``upload_and_verify`` needs from a client stack."""

    def upload(self, items: Sequence[MissionItem]) -> None: ...

    def download(self) -> list[MissionItem]: ...


def upload_and_verify(client: MissionClient, items: Sequence[MissionItem], *,
                      autopilot=None, home_at_seq0: bool = False, attempts: int = 3,
                      boot_patience_s: float = 15.0, progress: Progress | None = None,
                      sleep: Callable[[float], None] = time.sleep,
                      verify_with: Callable[[Sequence[MissionItem], Sequence[MissionItem]],
                                            list[str]] | None = None) -> list[MissionItem]:
    """Upload, download, verify; return the downloaded items only when they match.

    With ``autopilot`` (an ``autopilots.Autopilot``): ``autopilot.refusal(items)`` first (a
    ``MissionRefused`` before anything is sent), and the download is compared with
    ``autopilot.normalise(items)`` -- what the family stores -- with its home rule; without it,
    with the items themselves (``home_at_seq0`` as given).

    A step that times out (``LinkError``) is tried again, up to ``attempts`` times each; an
    upload whose final ACK was lost is judged by the download; a mismatch re-runs the upload
    (within the same ``attempts``); a rejection (``VehicleError``) is final, except
    MAV_MISSION_NO_SPACE, retried once a second for ``boot_patience_s`` (a vehicle still
    booting). The last error is raised when attempts run out.
    ``verify_with(expected, downloaded)`` -> difference lines replaces ``verify`` when given.
    """
    say = progress or (lambda s: None)
    items = list(items)
    expected = items
    if autopilot is not None:
        refusal = autopilot.refusal(items)
        if refusal is not None:
            raise MissionRefused(autopilot, refusal)
        expected = autopilot.normalise(items)
        home_at_seq0 = autopilot.home_at_seq0
    uploads = downloads = 0
    uploaded = False
    no_space_since: float | None = None
    while True:
        try:
            if not uploaded:
                uploads += 1
                try:
                    client.upload(items)
                except UploadUnconfirmed as e:
                    say(f"{e}; checking by download")
                uploaded = True
            downloads += 1
            got = client.download()
            if verify_with is None:
                verify(expected, got, home_at_seq0=home_at_seq0)
            elif lines := verify_with(expected, got):
                raise MissionMismatch(lines)
            what = "exactly" if expected is items else "as its storage model predicts"
            say(f"verify: vehicle holds all {len(items)} items {what}")
            return got
        except MissionRejected as e:
            if e.code != MAV_MISSION_NO_SPACE:
                raise
            now = time.monotonic()
            no_space_since = now if no_space_since is None else no_space_since
            if now - no_space_since >= boot_patience_s:
                raise MissionRejected(f"{e} (still after {boot_patience_s:g} s: the mission may be "
                                      f"too large for the vehicle)", e.code) from None
            say(f"{e}; the vehicle may still be booting, trying again in 1 s")
            uploads -= 1          # not a failed attempt: the vehicle was not ready
            sleep(1.0)
        except LinkError as e:
            tries = downloads if uploaded else uploads
            if tries >= attempts:
                raise LinkError(f"{e} (gave up after {tries} attempts)") from None
            say(f"{'download' if uploaded else 'upload'} attempt {tries} failed: {e}; retrying")
        except MissionMismatch as e:
            if uploads >= attempts:
                raise
            say(f"{e}; uploading again")
            uploaded = False
