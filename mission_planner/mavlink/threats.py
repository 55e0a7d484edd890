"""The threat announcement: one pop-up threat in one MAVLink ``TUNNEL`` message (docs/threat-announce.md).

The one place that encodes and decodes it. ``TUNNEL`` (id 385, common dialect) carries an
opaque payload of up to 128 bytes tagged by ``payload_type``; types above 32767 are for local
use, so ours is ``PAYLOAD_TYPE``. It is sent broadcast (target system 0, component 0), which
MAVLink routers and the autopilots' own routing forward to every other link, so any companion
process on the network hears it. Loss is survived by repetition: the announcer sends every
announcement ``REPEATS`` times; listeners keep the first copy of each ``threat_id`` and ignore
the rest (an announcement is idempotent).

Payload (little-endian, ``PAYLOAD_SIZE`` bytes)::

    u8  version (1)          u8  kind (1 radar, 2 aaa)      u32 threat_id
    i32 lat  (1e-7 deg)      i32 lon (1e-7 deg)             f32 base altitude AMSL (m)
    f32 radius (m)           f32 height (m, 0 for a radar)  char[16] name (UTF-8, NUL padded)

The centre is geodetic, so each listener converts it into its own local frame.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..frames import LocalFrame
from ..world import AAA, Radar, Threat

__all__ = ["PAYLOAD_TYPE", "PAYLOAD_SIZE", "REPEATS", "ThreatAnnouncement", "encode", "decode",
           "announcement_for", "send_announcement", "ThreatListener", "tap", "threat_id_of",
           "PopupAnnouncer"]

#: TUNNEL payload_type of a threat announcement (local-use range: > 32767)
PAYLOAD_TYPE = 33100
VERSION = 1
REPEATS = 5
_KINDS = {"radar": 1, "aaa": 2}
_KIND_NAMES = {v: k for k, v in _KINDS.items()}
_FMT = struct.Struct("<BBIiifff16s")
PAYLOAD_SIZE = _FMT.size


def threat_id_of(name: str) -> int:
    """The default id of a threat: CRC-32 of its name (every announcer of it agrees)."""
    return zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF


@dataclass(frozen=True)
class ThreatAnnouncement:
    """One announced threat, geodetic: ground centre (lat, lon deg; base alt AMSL m), size (m)."""

    threat_id: int
    kind: str
    lat: float
    lon: float
    alt_amsl: float
    radius: float
    height: float
    name: str

    def to_threat(self, frame: LocalFrame) -> Threat:
        """The threat in ``frame``'s local ENU metres."""
        c = np.asarray(frame.to_enu(np.array([self.lat, self.lon, self.alt_amsl])), float).reshape(3)
        center = (float(c[0]), float(c[1]), float(c[2]))
        if self.kind == "radar":
            return Radar(self.name, center, float(self.radius))
        return AAA(self.name, center, float(self.radius), float(self.height))


def announcement_for(threat: Threat, frame: LocalFrame, threat_id: int | None = None) -> ThreatAnnouncement:
    """The announcement of a local-ENU ``threat`` (its centre converted by ``frame``)."""
    lat, lon, alt = np.asarray(frame.to_geodetic(np.asarray(threat.center, float)), float).reshape(3)
    height = float(threat.height) if isinstance(threat, AAA) else 0.0
    tid = threat_id_of(threat.name) if threat_id is None else int(threat_id)
    return ThreatAnnouncement(tid, threat.kind, float(lat), float(lon), float(alt), float(threat.radius),
                              height, threat.name)


def encode(a: ThreatAnnouncement) -> bytes:
    """The TUNNEL payload of ``a`` (``PAYLOAD_SIZE`` bytes)."""
    if a.kind not in _KINDS:
        raise ValueError(f"unknown threat kind {a.kind!r}")
    if not (a.radius > 0 and a.height >= 0):
        raise ValueError("radius must be > 0 and height >= 0")
    name = a.name.encode("utf-8")[:16]
    return _FMT.pack(VERSION, _KINDS[a.kind], a.threat_id & 0xFFFFFFFF, int(round(a.lat * 1e7)),
                     int(round(a.lon * 1e7)), a.alt_amsl, a.radius, a.height, name)


def decode(payload: bytes | list[int], length: int | None = None) -> ThreatAnnouncement:
    """Inverse of ``encode``; ``ValueError`` on a payload that is not a version-1 announcement."""
    data = bytes(payload)[: (PAYLOAD_SIZE if length is None else length)]
    if len(data) < PAYLOAD_SIZE:
        raise ValueError(f"threat announcement too short: {len(data)} < {PAYLOAD_SIZE} bytes")
    ver, kind, tid, lat, lon, alt, radius, height, name = _FMT.unpack(data[:PAYLOAD_SIZE])
    if ver != VERSION:
        raise ValueError(f"threat announcement version {ver} (known: {VERSION})")
    if kind not in _KIND_NAMES:
        raise ValueError(f"threat announcement kind {kind} (known: 1 radar, 2 aaa)")
    if not (radius > 0 and height >= 0 and np.isfinite([alt, radius, height]).all()):
        raise ValueError("threat announcement with a bad size")
    if _KIND_NAMES[kind] == "aaa" and not height > 0:
        raise ValueError("AAA announcement with no height")
    text = name.rstrip(b"\0").decode("utf-8", errors="replace")
    return ThreatAnnouncement(tid, _KIND_NAMES[kind], lat * 1e-7, lon * 1e-7, float(alt), float(radius),
                              float(height), text or f"threat-{tid:08x}")


def send_announcement(mav, a: ThreatAnnouncement) -> None:
    """Send one copy of ``a`` broadcast on a pymavlink ``MAVLink`` object (``conn.mav``)."""
    body = encode(a)
    mav.tunnel_send(0, 0, PAYLOAD_TYPE, len(body), list(body) + [0] * (128 - len(body)))


class ThreatListener:
    """Keeps the first copy of every announced threat; ``offer`` each received message.

    ``on_threat(announcement)`` is called once per new ``threat_id``. Malformed payloads of our
    type are counted in ``bad`` and otherwise ignored (a listener never fails on input).
    """

    def __init__(self, on_threat: Callable[[ThreatAnnouncement], None] | None = None) -> None:
        self.known: dict[int, ThreatAnnouncement] = {}
        self.on_threat = on_threat
        self.copies = 0
        self.bad = 0

    def offer(self, msg) -> ThreatAnnouncement | None:
        """The new announcement in ``msg``, or None (other message, a repeat, or malformed)."""
        if msg.get_type() != "TUNNEL" or msg.payload_type != PAYLOAD_TYPE:
            return None
        try:
            a = decode(msg.payload, msg.payload_length)
        except ValueError:
            self.bad += 1
            return None
        self.copies += 1
        if a.threat_id in self.known:
            return None
        self.known[a.threat_id] = a
        if self.on_threat is not None:
            self.on_threat(a)
        return a


def tap(vehicle, listener: ThreatListener) -> None:
    """Let ``listener`` see every message read on ``vehicle``'s link, whichever system sent it
    (``Vehicle.handle`` keeps only the vehicle's own messages; announcements come from others)."""
    inner = vehicle.handle

    def handle(msg) -> None:
        if msg.get_type() == "TUNNEL":
            listener.offer(msg)
        inner(msg)

    vehicle.handle = handle


class PopupAnnouncer:
    """Announce threats on a schedule: each ``(announcement, at_s)`` is sent first when
    ``tick(elapsed_s)`` reaches ``at_s``, then once per ``interval_s`` until ``repeats`` copies
    are out. The caller's clock decides (sim seconds since the mission started, in the demo)."""

    def __init__(self, mav, schedule: list[tuple[ThreatAnnouncement, float]], repeats: int = REPEATS,
                 interval_s: float = 1.0) -> None:
        self.mav = mav
        self.schedule = sorted(schedule, key=lambda x: x[1])
        self.repeats, self.interval_s = int(repeats), float(interval_s)
        self.sent: dict[int, tuple[int, float]] = {}      # threat_id -> (copies, last time)
        self.first_sent_s: dict[str, float] = {}

    def tick(self, elapsed_s: float) -> list[ThreatAnnouncement]:
        """Send what is due at ``elapsed_s``; the announcements sent for the first time."""
        new = []
        for a, at in self.schedule:
            if elapsed_s < at:
                break
            copies, last = self.sent.get(a.threat_id, (0, -1e18))
            if copies >= self.repeats or (copies and elapsed_s - last < self.interval_s - 1e-9):
                continue
            send_announcement(self.mav, a)
            self.sent[a.threat_id] = (copies + 1, elapsed_s)
            if copies == 0:
                self.first_sent_s[a.name] = elapsed_s
                new.append(a)
        return new
