"""A mission session with one vehicle over either client stack, and the jobs built on it.

``MissionSession`` opens pymavlink or mavsdk, finds the vehicle and its autopilot family (from
the HEARTBEAT, or as the caller says), and exposes a client with ``upload``/``download``.
``upload_file`` reads a mission file (a bad file fails before any connection), lays it out for
the family, refuses client-side what the family would refuse, uploads and verifies it against
the family's storage model. ``download_mission`` reads the vehicle's mission back into a
family-independent ``Mission``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..autopilots import Autopilot, by_name, for_heartbeat
from ..errors import InputError
from ..mission import Mission, MissionItem
from ..mission_files import read_mission

__all__ = ["MissionSession", "upload_file", "download_mission", "VIAS"]

VIAS = ("pymavlink", "mavsdk")
Progress = Callable[[str], None]


class MissionSession:
    """An open client of either stack with the vehicle's autopilot family and system id resolved.

    ``autopilot`` None (or "auto") takes the family from the vehicle; a name or ``Autopilot``
    overrides it (with a note when it differs from what the vehicle says).
    """

    def __init__(self, url: str, via: str = "pymavlink", sysid: int | None = None,
                 autopilot: "Autopilot | str | None" = None, timeout: float = 10.0,
                 progress: Progress | None = None, signing_key: bytes | None = None) -> None:
        if via not in VIAS:
            raise InputError(f"unknown client stack {via!r} (known: {', '.join(VIAS)})", field="--via")
        self.url, self.via, self.sysid = url, via, sysid
        self.requested = None if autopilot in (None, "auto") else by_name(autopilot)
        self.autopilot: Autopilot | None = None
        self.timeout = timeout
        self.progress = progress or (lambda s: None)
        self.signing_key = signing_key
        if signing_key is not None and via != "pymavlink":
            raise InputError("MAVLink 2 signing is done by the pymavlink client: use --via pymavlink",
                             field="--signing-key")
        self._conn = None
        self._sdk = None
        self.client = None

    def __enter__(self) -> "MissionSession":
        try:
            self._open()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _open(self) -> None:
        if self.via == "mavsdk":
            from .mavsdk_transfer import MavsdkMissionClient
            self._sdk = MavsdkMissionClient(self.url, self.sysid, self.timeout, self.progress)
            self._sdk.__enter__()
            self.client, self.sysid = self._sdk, self._sdk.sysid
            detected = self._sdk.autopilot
        else:
            from .link import connect_pymavlink, wait_heartbeat
            from .mission_transfer import PymavlinkMissionClient
            self._conn = connect_pymavlink(self.url, signing_key=self.signing_key)
            hb = wait_heartbeat(self._conn, self.sysid, self.timeout)
            self.sysid = hb.get_srcSystem()
            detected = for_heartbeat(hb)
            self.client = PymavlinkMissionClient(self._conn, self.sysid, hb.get_srcComponent(),
                                                 progress=self.progress)
            self.progress(f"pymavlink: system {self.sysid} at {self.url} "
                          f"(autopilot {hb.autopilot}: {detected.name} layout)")
        if self.requested is None:
            self.autopilot = detected
        else:
            self.autopilot = self.requested
            if self.requested != detected:
                self.progress(f"note: --flavour {self.requested.name} overrides the detected "
                              f"{detected.name}")

    def __exit__(self, *exc) -> None:
        if self._sdk is not None:
            self._sdk.close()
            self._sdk = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def upload_file(path: str | Path, url: str, *, via: str = "pymavlink", sysid: int | None = None,
                flavour: "Autopilot | str | None" = None, timeout: float = 10.0, attempts: int = 3,
                progress: Progress | None = None,
                signing_key: bytes | None = None) -> tuple[Mission, list[MissionItem], Autopilot]:
    """Read ``path``, upload it, verify it. Returns (mission, downloaded items, autopilot used).

    ``flavour`` None/"auto" takes the family from the vehicle. Raises InputError (bad file,
    before any connection), LinkError (no vehicle / timeouts), VehicleError (refused -- by the
    storage model before anything is sent, or by the vehicle -- or not what the model predicts).
    """
    from .mission_transfer import upload_and_verify
    mission = read_mission(path)
    say = progress or (lambda s: None)
    with MissionSession(url, via, sysid, flavour, timeout, say, signing_key) as s:
        ap = s.autopilot
        items = ap.layout(mission)
        got = upload_and_verify(s.client, items, autopilot=ap, attempts=attempts, progress=say)
        return mission, got, ap


def download_mission(url: str, *, via: str = "pymavlink", sysid: int | None = None,
                     flavour: "Autopilot | str | None" = None, timeout: float = 10.0,
                     progress: Progress | None = None,
                     signing_key: bytes | None = None) -> Mission:
    """The vehicle's mission as a family-independent ``Mission`` (what the vehicle stores)."""
    say = progress or (lambda s: None)
    with MissionSession(url, via, sysid, flavour, timeout, say, signing_key) as s:
        return s.autopilot.unlayout(s.client.download())
