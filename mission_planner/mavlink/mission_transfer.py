"""The MAVLink mission protocol, client side, over a pymavlink connection; and verification.

Upload (https://mavlink.io/en/services/mission.html)::

    GCS MISSION_COUNT(n)  ->  vehicle MISSION_REQUEST_INT(0)  ->  GCS MISSION_ITEM_INT(0)  -> ...
    ... -> vehicle MISSION_REQUEST_INT(n-1) -> GCS MISSION_ITEM_INT(n-1) -> vehicle MISSION_ACK

* MISSION_COUNT is resent (every ``item_timeout_s``) until the first request arrives; never after,
  because a new COUNT restarts the vehicle's transfer.
* Every request is answered with the item it names, whether new, repeated (the vehicle lost our
  item) or out of sequence: the vehicle drives the transfer.
* After an item, when neither the next request nor the ACK comes within ``item_timeout_s``, the
  item is resent (it, or the vehicle's next request, was lost). The vehicle drives the item
  retries (it re-requests on its own timeout, and cancels after its own bound), so every
  request from it resets our clock, our resends stop after ``max_retries``, and we give up after
  ``upload_patience_s`` without a word from the vehicle -- longer than its own retry window, so
  that the vehicle, not we, ends a transfer it is still trying to complete (``LinkError``) --
  or after ``MAX_REREQUESTS`` requests for one item. Before the first request (COUNT) and in
  downloads, where we drive: ``max_retries`` resends, ``overall_timeout_s`` in all.
* Only an ACCEPTED ACK after the last item has been requested ends an upload successfully; an
  earlier ACCEPTED (a stale ACK from an older transfer) is ignored. A lost final ACK (vehicles
  do not repeat it) is ``UploadUnconfirmed``: ``upload_and_verify`` then lets the download
  decide, never the upload alone.
* An error ACK is a ``VehicleError`` naming the item; ``MAV_MISSION_INVALID_SEQUENCE`` only says
  an item crossed a request and the transfer goes on; ``MAV_MISSION_OPERATION_CANCELLED`` (the
  vehicle gave up) is a ``LinkError``, retried like a timeout.
* Requests are answered with MISSION_ITEM_INT even when the vehicle uses the legacy
  MISSION_REQUEST: the float item would round lat/lon to float32 (~1 m).

Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> for each seq MISSION_REQUEST_INT(seq) ->
MISSION_ITEM_INT(seq) (resent on timeout, same bounds) -> our MISSION_ACK(ACCEPTED).

``upload_and_verify`` wraps either client (this one or ``mavsdk_transfer``'s): refuse
client-side what the autopilot family would refuse (nothing sent), upload, download, compare
item by item with what the family stores of the items (its storage model,
``autopilots/storage.py``; float32 comparisons); a step that times out is tried again up to
``attempts`` times, a rejection is not -- except MAV_MISSION_NO_SPACE right after boot, which
ArduPlane answers while its mission storage is not ready yet (retried for ``boot_patience_s``).
It returns only when the vehicle holds what the model predicts.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from ..errors import LinkError, VehicleError
from ..mission import (MAV_CMD_NAV_WAYPOINT, MissionItem, command_name, frame_name,
                       has_position)

__all__ = [
    "TransferConfig", "PymavlinkMissionClient", "MissionClient", "MissionMismatch", "UploadUnconfirmed",
    "MissionRejected", "MissionRefused",
    "upload", "download", "differences", "verify", "upload_and_verify", "mission_result_name",
]

Progress = Callable[[str], None]

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_NO_SPACE = 4
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_OPERATION_CANCELLED = 15
MAV_MISSION_TYPE_MISSION = 0
#: Bound on repeated requests for one item (a vehicle that never moves on).
MAX_REREQUESTS = 20


@dataclass(frozen=True)
class TransferConfig:
    """Protocol timing (defaults from the MAVLink mission protocol guide) and whole-step attempts."""

    item_timeout_s: float = 0.25      # resend after this long without a reply
    overall_timeout_s: float = 1.5    # give up after this long without an answer (we drive)
    max_retries: int = 5              # resends of one message without an answer
    # Upload items: the vehicle drives the retries (re-request every ~0.5 s, cancel after ~5:
    # 2.5 s), so we wait longer than its window; with 1.5 s, at 20 % loss each way, a large
    # share of 100-item uploads gave up while the vehicle was still trying (see
    # tests/test_mission_transfer.py::test_upload_patience_matters_on_a_lossy_link).
    upload_patience_s: float = 3.0
    attempts: int = 3                 # upload_and_verify: tries of a step that timed out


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
    """Mission upload/download on an open pymavlink connection to one vehicle."""

    def __init__(self, conn, target_system: int, target_component: int = 1,
                 config: TransferConfig = TransferConfig(), progress: Progress | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.conn = conn
        self.target_system = target_system
        self.target_component = target_component
        self.config = config
        self.progress = progress or (lambda s: None)
        self.clock = clock

    # -- plumbing
    def _for_us(self, m) -> bool:
        if m.get_srcSystem() != self.target_system:
            return False
        if getattr(m, "mission_type", MAV_MISSION_TYPE_MISSION) != MAV_MISSION_TYPE_MISSION:
            return False
        ts = getattr(m, "target_system", 0)
        return ts in (0, self.conn.mav.srcSystem)

    def _recv(self, types: list[str], deadline: float):
        """Next message of ``types`` for us before ``deadline``, else None."""
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                return None
            m = self.conn.recv_match(type=types, blocking=True, timeout=remaining)
            if m is None:
                continue
            if self._for_us(m):
                return m

    def _drain(self) -> None:
        """Drop what is already queued (stale replies of an earlier transfer)."""
        for _ in range(10000):
            if self.conn.recv_match(blocking=False) is None:
                return

    def _send_item(self, it: MissionItem) -> None:
        self.conn.mav.mission_item_int_send(
            self.target_system, self.target_component, it.seq, it.frame, it.command, it.current,
            it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
            mission_type=MAV_MISSION_TYPE_MISSION)

    def _where(self) -> str:
        ep = getattr(self.conn, "endpoint", None)
        return f"system {self.target_system}" + (f" at {ep}" if ep is not None else "")

    # -- upload
    def upload(self, items: Sequence[MissionItem]) -> None:
        """Upload ``items`` (seq 0..n-1, laid out for the vehicle's family). Raises on failure."""
        items = list(items)
        for i, it in enumerate(items):
            if it.seq != i:
                raise ValueError(f"item {i} has seq {it.seq}: items must be numbered 0..n-1")
        cfg, n = self.config, len(items)
        self._drain()
        send_count = lambda: self.conn.mav.mission_count_send(  # noqa: E731
            self.target_system, self.target_component, n, mission_type=MAV_MISSION_TYPE_MISSION)
        send_count()
        self.progress(f"upload: MISSION_COUNT {n} to {self._where()}")
        last_sent: int | None = None          # seq of the last item sent; None: only COUNT so far
        highest = -1                          # highest seq requested so far
        retries = 0                           # our resends since the vehicle last spoke
        asked = 0                             # requests for the current highest seq
        now = self.clock()
        last_heard, deadline = now, now + cfg.item_timeout_s
        types = ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"]
        while True:
            # Before the first request we drive (COUNT resends, guide bounds); after it the
            # vehicle drives, and we wait out its own retry window.
            patience = cfg.overall_timeout_s if last_sent is None else cfg.upload_patience_s
            give_up_at = last_heard + patience      # compared as times: no float drift
            m = self._recv(types, min(deadline, give_up_at))
            now = self.clock()
            if m is None:
                silent = now - last_heard
                if now >= give_up_at or (last_sent is None and retries >= cfg.max_retries):
                    where = f"({retries} resends, {silent:.1f} s without a word from the vehicle)"
                    if last_sent is not None and highest == n - 1:
                        raise UploadUnconfirmed(
                            f"upload to {self._where()}: all {n} items sent but no MISSION_ACK "
                            f"came {where}")
                    waiting = ("the first MISSION_REQUEST" if last_sent is None else
                               f"the request for item {highest + 1}")
                    raise LinkError(
                        f"upload to {self._where()} timed out waiting for {waiting} {where}; "
                        f"incomplete: the vehicle requested {highest + 1} of {n} items")
                if retries < cfg.max_retries:
                    retries += 1
                    if last_sent is None:
                        send_count()
                    else:
                        self._send_item(items[last_sent])
                deadline = now + cfg.item_timeout_s
                continue
            if m.get_type() == "MISSION_ACK":
                if m.type == MAV_MISSION_ACCEPTED:
                    if highest == n - 1:
                        self.progress(f"upload: {n} items accepted")
                        return
                    continue          # stale ACK of an older transfer: not ours to believe
                if m.type == MAV_MISSION_INVALID_SEQUENCE:
                    continue          # an item crossed a request; the vehicle re-requests
                name = mission_result_name(m.type)
                if m.type == MAV_MISSION_OPERATION_CANCELLED:
                    raise LinkError(f"upload to {self._where()} cancelled by the vehicle ({name}) "
                                    f"after {highest + 1} of {n} items")
                if last_sent is None:
                    raise MissionRejected(f"vehicle rejected the mission ({n} items): {name}", m.type)
                it = items[last_sent]
                raise MissionRejected(f"vehicle rejected item {last_sent}: {name} (item {last_sent} "
                                      f"is {command_name(it.command)} in {frame_name(it.frame)}; "
                                      f"{last_sent} of {n} items were accepted before it)", m.type)
            seq = m.seq
            if not 0 <= seq < n:
                self.progress(f"upload: ignoring a request for item {seq} (mission has {n})")
                continue
            # A request, new or repeated, shows the vehicle is still driving the transfer (it
            # re-requests on its own timeout, within its own retry bound, then cancels).
            last_heard, retries = now, 0
            if seq > highest:
                highest, asked = seq, 0
                if seq % 25 == 0 or seq == n - 1:
                    self.progress(f"upload: item {seq + 1}/{n}")
            elif seq == highest:
                asked += 1
                if asked > MAX_REREQUESTS:
                    raise LinkError(f"upload to {self._where()}: the vehicle requested item {seq} "
                                    f"{asked} times; giving up")
            self._send_item(items[seq])
            last_sent = seq
            deadline = now + cfg.item_timeout_s

    # -- download
    def _exchange(self, send: Callable[[], None], types: list[str], accept: Callable, what: str):
        """Send, wait for an accepted reply, resend on timeout within the bounds; the reply."""
        cfg = self.config
        send()
        start = self.clock()
        retries = 0
        deadline, give_up_at = start + cfg.item_timeout_s, start + cfg.overall_timeout_s
        while True:
            m = self._recv(types, min(deadline, give_up_at))
            now = self.clock()
            if m is None:
                if now >= give_up_at or retries >= cfg.max_retries:
                    raise LinkError(f"download from {self._where()} timed out waiting for {what} "
                                    f"({retries} resends, {now - start:.1f} s)")
                retries += 1
                send()
                deadline = now + cfg.item_timeout_s
                continue
            if m.get_type() == "MISSION_ACK" and m.type != MAV_MISSION_ACCEPTED:
                name = mission_result_name(m.type)
                if m.type == MAV_MISSION_OPERATION_CANCELLED:
                    raise LinkError(f"download from {self._where()} cancelled by the vehicle ({name})")
                if m.type != MAV_MISSION_INVALID_SEQUENCE:
                    raise VehicleError(f"vehicle refused the download while waiting for {what}: {name}")
                continue
            if accept(m):
                return m

    def download(self) -> list[MissionItem]:
        """Download the vehicle's mission items (its layout: ArduPilot's include home at 0)."""
        ts, tc, mav = self.target_system, self.target_component, self.conn.mav
        self._drain()
        cm = self._exchange(lambda: mav.mission_request_list_send(ts, tc, mission_type=0),
                            ["MISSION_COUNT", "MISSION_ACK"],
                            lambda m: m.get_type() == "MISSION_COUNT", "MISSION_COUNT")
        n = cm.count
        self.progress(f"download: {n} items on {self._where()}")
        items: list[MissionItem] = []
        for seq in range(n):
            m = self._exchange(
                lambda s=seq: mav.mission_request_int_send(ts, tc, s, mission_type=0),
                ["MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"],
                lambda m, s=seq: m.get_type() != "MISSION_ACK" and m.seq == s, f"item {seq}")
            items.append(_item_from_msg(m))
            if seq % 25 == 0 or seq == n - 1:
                self.progress(f"download: item {seq + 1}/{n}")
        mav.mission_ack_send(ts, tc, MAV_MISSION_ACCEPTED, mission_type=0)
        return items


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


class MissionClient(Protocol):
    """What ``upload_and_verify`` needs from a client stack."""

    def upload(self, items: Sequence[MissionItem]) -> None: ...

    def download(self) -> list[MissionItem]: ...


def upload_and_verify(client: MissionClient, items: Sequence[MissionItem], *,
                      autopilot=None, home_at_seq0: bool = False, attempts: int = 3,
                      boot_patience_s: float = 15.0, progress: Progress | None = None,
                      sleep: Callable[[float], None] = time.sleep) -> list[MissionItem]:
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
            verify(expected, got, home_at_seq0=home_at_seq0)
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
