"""Mission upload/download over mavsdk 4.x (the native binding): ``MissionRawAsync``.

The same model items as the pymavlink client (``mission.MissionItem`` <-> mavsdk's raw
``MissionItem`` are field-for-field MISSION_ITEM_INT), the same ``upload_and_verify`` on top.
The protocol itself (per-message timeouts and retries) is MAVSDK's own and the binding exposes
no setting for it, so what this side can do on a bad link is retry the whole transfer: a
transfer that fails for a link reason (TIMEOUT, NO_SYSTEM, TRANSFER_CANCELLED, BUSY) is tried
again up to ``transfer_tries`` times in all, after 0.5 s, 1 s, 2 s ... (``backoff_s``, doubling),
and ``upload_and_verify`` verifies by download whatever the upload said.
``MavsdkMissionClient`` is synchronous: it runs MAVSDK's asyncio API on a private event loop, so
the CLI and tests need no asyncio.
"""
from __future__ import annotations

import asyncio
import time
from typing import Callable, Sequence

from ..autopilots import Autopilot, for_autopilot_id
from ..errors import LinkError
from ..mission import MissionItem
from .link import parse_url
from .mission_transfer import MissionRejected

__all__ = ["MavsdkMissionClient", "to_mavsdk_items", "from_mavsdk_items"]

Progress = Callable[[str], None]

# MissionRawResult names that mean the link, not the vehicle, failed (retried like a timeout).
_LINK_RESULTS = {"TIMEOUT", "NO_SYSTEM", "TRANSFER_CANCELLED", "BUSY"}
# MissionRawResult names -> the MAV_MISSION_RESULT MAVSDK mapped them from (where one is meant)
_MISSION_RESULTS = {"TOO_MANY_MISSION_ITEMS": 4, "UNSUPPORTED": 3, "INVALID_ARGUMENT": 5,
                    "DENIED": 14}
# mavsdk's Autopilot enum names -> MAV_AUTOPILOT numbers (ARDUPILOTMEGA, PX4)
_MAV_AUTOPILOT = {"ARDUPILOT": 3, "PX4": 12}


_logs_quiet = False


def _quiet_mavsdk_logs() -> None:
    """MAVSDK logs every discovery at debug/info level to stdout: keep only warnings and errors,
    on stderr where our progress goes (stdout is for results)."""
    global _logs_quiet
    if _logs_quiet:
        return
    import sys
    from mavsdk.logging import LogLevel, log_subscribe

    def handler(level, message, file, line) -> bool:
        if level >= LogLevel.WARN:
            print(f"mavsdk: {level.name.lower()}: {message}", file=sys.stderr, flush=True)
        return True       # never the default (stdout) output

    log_subscribe(handler)
    _logs_quiet = True


def to_mavsdk_items(items: Sequence[MissionItem]) -> list:
    """Model items -> ``mavsdk.plugins.mission_raw.MissionItem`` (mission_type 0)."""
    from mavsdk.plugins.mission_raw import MissionItem as RawItem
    return [RawItem(it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1,
                    it.param2, it.param3, it.param4, it.x, it.y, it.z, 0) for it in items]


def from_mavsdk_items(raw: Sequence) -> list[MissionItem]:
    """mavsdk raw items -> model items."""
    return [MissionItem(r.seq, r.frame, r.command, r.current, r.autocontinue, r.param1,
                        r.param2, r.param3, r.param4, x=r.x, y=r.y, z=r.z) for r in raw]


class MavsdkMissionClient:
    """One vehicle over MAVSDK; use as a context manager.

    ``sysid`` picks a system when several share the link (default: the first autopilot).
    ``LinkError`` (exit 4) when no autopilot appears within ``timeout`` seconds.
    """

    def __init__(self, url: str, sysid: int | None = None, timeout: float = 10.0,
                 progress: Progress | None = None, *, transfer_tries: int = 3,
                 backoff_s: float = 0.5) -> None:
        self.endpoint = parse_url(url)
        self.transfer_tries = max(1, transfer_tries)
        self.backoff_s = backoff_s
        self.sysid = sysid
        self.timeout = timeout
        self.progress = progress or (lambda s: None)
        self.autopilot: Autopilot | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sdk = None
        self._mission = None

    # -- lifecycle
    def __enter__(self) -> "MavsdkMissionClient":
        self._loop = asyncio.new_event_loop()
        try:
            self._run(self._connect())
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._mission is not None:
            self._mission.destroy()
            self._mission = None
        if self._sdk is not None:
            self._sdk.destroy()
            self._sdk = None
        if self._loop is not None:
            self._loop.close()
            self._loop = None

    def _run(self, coro):
        assert self._loop is not None, "use MavsdkMissionClient as a context manager"
        return self._loop.run_until_complete(coro)

    async def _connect(self) -> None:
        from mavsdk.asyncio.mavsdk import Configuration, Mavsdk
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.component_type import ComponentType

        _quiet_mavsdk_logs()
        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        url = self.endpoint.mavsdk()
        try:
            await self._sdk.add_any_connection(url)
        except Exception as e:       # MavsdkConnectionError: bad port, address in use
            raise LinkError(f"mavsdk cannot open {url}: {e}") from None
        system = await self._find_system()
        self._mission = MissionRawAsync(system)
        ap = await system.autopilot_type()
        # an autopilot MAVSDK does not name: generic, which uses the PX4 layout (as MAVSDK does)
        self.autopilot = for_autopilot_id(_MAV_AUTOPILOT.get(ap.name, 0))
        self.sysid = await system.get_system_id()
        self.progress(f"mavsdk: connected to system {self.sysid} ({ap.name}) at {url}")

    async def _find_system(self):
        who = f"system {self.sysid}" if self.sysid is not None else "any autopilot"
        fail = LinkError(f"no HEARTBEAT from {who} at {self.endpoint} within {self.timeout:g} s "
                         f"(mavsdk)")
        if self.sysid is None:
            system = await self._sdk.first_autopilot(timeout_s=self.timeout)
            if system is None:
                raise fail
            return system
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            for s in await self._sdk.get_systems():
                if await s.get_system_id() == self.sysid and await s.has_autopilot():
                    return s
            await asyncio.sleep(0.02)
        raise fail

    # -- transfer
    def _error(self, e, what: str) -> Exception:
        name = getattr(getattr(e, "result", None), "name", str(e))
        if name in _LINK_RESULTS:
            return LinkError(f"mavsdk {what} from system {self.sysid} at {self.endpoint} failed: {name}")
        return MissionRejected(f"mavsdk {what}: vehicle rejected the mission: {name}",
                               _MISSION_RESULTS.get(name))

    def _retrying(self, what: str, call):
        """``call()`` until it succeeds, raises a ``VehicleError``, or the tries run out."""
        wait = self.backoff_s
        for k in range(1, self.transfer_tries + 1):
            try:
                return call()
            except LinkError as e:
                if k == self.transfer_tries:
                    raise LinkError(f"{e} ({k} tries of the whole {what})") from None
                self.progress(f"{what} try {k} failed: {e}; again in {wait:g} s")
                self._run(asyncio.sleep(wait))      # a pause between transfers, not a loop tick
                wait *= 2

    def upload(self, items: Sequence[MissionItem]) -> None:
        """Upload items (laid out for the vehicle's family, seq 0..n-1, one current)."""
        from mavsdk.plugins.mission_raw import MissionRawError
        raw = to_mavsdk_items(items)
        self.progress(f"upload: {len(items)} items via mavsdk")

        def once() -> None:
            try:
                self._run(self._mission.upload_mission(raw))
            except MissionRawError as e:
                raise self._error(e, "upload") from None
        self._retrying("upload", once)
        self.progress(f"upload: {len(items)} items accepted")

    def download(self) -> list[MissionItem]:
        """Download the vehicle's items (ArduPilot: home at seq 0)."""
        from mavsdk.plugins.mission_raw import MissionRawError

        def once() -> list:
            try:
                return self._run(self._mission.download_mission())
            except MissionRawError as e:
                if getattr(getattr(e, "result", None), "name", "") == "NO_MISSION_AVAILABLE":
                    return []
                raise self._error(e, "download") from None
        items = from_mavsdk_items(self._retrying("download", once))
        self.progress(f"download: {len(items)} items via mavsdk")
        return items
