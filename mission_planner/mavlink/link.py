"""The one place that turns a connection URL into a MAVLink connection.

Accepted URLs (MAVSDK style first, pymavlink/MAVProxy style second)::

    udpout://HOST:PORT     udpout:HOST:PORT      we send to a vehicle listening on HOST:PORT
    udpin://IP:PORT        udpin:IP:PORT         we listen; the vehicle sends to us
                           udp:IP:PORT           (pymavlink legacy spelling of udpin)
    tcp://HOST:PORT        tcp:HOST:PORT         we connect to a TCP server (MAVSDK: tcpout://)
    tcpout://HOST:PORT
    tcpin://IP:PORT        tcpin:IP:PORT         we accept one TCP client
    serial:///dev/ttyX:BAUD   /dev/ttyX,BAUD     serial port (BAUD default 57600)

``to_pymavlink`` gives the pymavlink/MAVProxy ``--master`` string, ``to_mavsdk`` the MAVSDK 4.x
URL (which rejects ``udpin://:PORT``, ``udpout://0.0.0.0:PORT`` and deprecates ``udp://``/``tcp://``,
so those are normalised here). A malformed URL is an ``InputError`` (exit 2); no heartbeat within
the timeout is a ``LinkError`` (exit 4).
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass
from typing import Any

from ..errors import InputError, LinkError

__all__ = [
    "Endpoint", "parse_url", "to_pymavlink", "to_mavsdk", "connect_pymavlink", "wait_heartbeat",
    "GCS_SYSTEM_ID", "GCS_COMPONENT_ID", "DEFAULT_BAUD",
]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190          # MAV_COMP_ID_MISSIONPLANNER
DEFAULT_BAUD = 57600
_FIELD = "--connect"

_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection: ``kind`` is udpin, udpout, tcpout, tcpin or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD
    url: str = ""

    def pymavlink(self) -> str:
        """pymavlink ``mavlink_connection`` / MAVProxy ``--master`` string."""
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        prefix = {"udpin": "udpin", "udpout": "udpout", "tcpout": "tcp", "tcpin": "tcpin"}[self.kind]
        return f"{prefix}:{self.host}:{self.port}"

    def mavsdk(self) -> str:
        """MAVSDK 4.x ``add_any_connection`` URL."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"

    def __str__(self) -> str:
        return self.url or self.mavsdk()


_HOSTPORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[^:/\s]*):(?P<port>\d{1,5})$")


def _hostport(rest: str, url: str) -> tuple[str, int]:
    m = _HOSTPORT.match(rest)
    if not m:
        raise InputError(f"bad connection URL {url!r}: expected HOST:PORT after the scheme",
                         field=_FIELD)
    port = int(m.group("port"))
    if not 0 < port < 65536:
        raise InputError(f"bad connection URL {url!r}: port {port} out of range 1-65535",
                         field=_FIELD)
    return m.group("host").strip("[]"), port


def _serial(rest: str, url: str, sep: str) -> Endpoint:
    device, baud_s = rest, ""
    if sep in rest:
        device, baud_s = rest.rsplit(sep, 1)
    if not device.startswith("/") and not re.match(r"^COM\d+$", device, re.I):
        raise InputError(f"bad connection URL {url!r}: a serial device starts with / or COM",
                         field=_FIELD)
    baud = DEFAULT_BAUD
    if baud_s:
        if not baud_s.isdigit() or int(baud_s) <= 0:
            raise InputError(f"bad connection URL {url!r}: baud rate {baud_s!r} is not a "
                             f"positive integer", field=_FIELD)
        baud = int(baud_s)
    return Endpoint("serial", device=device, baud=baud, url=url)


def parse_url(url: str) -> Endpoint:
    """Parse a MAVSDK-style or pymavlink-style URL (see the module doc); ``InputError`` if bad."""
    u = url.strip()
    m = re.match(r"^(?P<scheme>[a-z]+)(?P<sep>://|:)(?P<rest>.*)$", u)
    if m is None:
        if u.startswith("/") or re.match(r"^COM\d+", u, re.I):
            return _serial(u, url, ",")
        raise InputError(f"bad connection URL {url!r} (expected e.g. udpout://127.0.0.1:14560, "
                         f"udpin://0.0.0.0:14540, tcp://HOST:PORT, serial:///dev/ttyUSB0:57600)",
                         field=_FIELD)
    scheme, rest = m.group("scheme"), m.group("rest")
    if scheme == "serial":
        return _serial(rest, url, ":" if m.group("sep") == "://" else ",")
    kinds = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcpout",
             "tcpout": "tcpout", "tcpin": "tcpin"}
    if scheme not in kinds:
        raise InputError(f"bad connection URL {url!r}: unknown scheme {scheme!r} (use udpin, "
                         f"udpout, tcp, tcpin or serial)", field=_FIELD)
    kind = kinds[scheme]
    host, port = _hostport(rest, url)
    if kind in ("udpin", "tcpin"):
        host = host or "0.0.0.0"         # MAVSDK rejects an empty listen address
    elif not host or host == "0.0.0.0":
        raise InputError(f"bad connection URL {url!r}: {scheme} needs the vehicle's address "
                         f"(e.g. 127.0.0.1), not {host or 'an empty host'}", field=_FIELD)
    return Endpoint(kind, host=host, port=port, url=url)


def to_pymavlink(url: str) -> str:
    """The pymavlink / MAVProxy ``--master`` string for ``url``."""
    return parse_url(url).pymavlink()


def to_mavsdk(url: str) -> str:
    """The MAVSDK 4.x connection URL for ``url``."""
    return parse_url(url).mavsdk()


def connect_pymavlink(url: str, source_system: int = GCS_SYSTEM_ID,
                      source_component: int = GCS_COMPONENT_ID, *, signing_key: bytes | None = None,
                      **kwargs: Any):
    """Open a pymavlink connection (MAVLink 2, ardupilotmega dialect which includes common).

    With ``signing_key`` (32 bytes, see ``signing.read_signing_key``) every frame sent is signed
    and every frame received must carry a valid, fresh signature: unsigned or forged frames from
    the network come out as BAD_DATA, which every reader here skips.
    """
    import os
    os.environ.setdefault("MAVLINK20", "1")     # read by pymavlink when it loads the dialect
    from pymavlink import mavutil

    ep = parse_url(url)
    mavutil.set_dialect("ardupilotmega")
    try:
        if ep.kind == "serial":
            conn = mavutil.mavlink_connection(ep.device, baud=ep.baud, source_system=source_system,
                                              source_component=source_component, **kwargs)
        else:
            if ep.kind == "tcpout":
                kwargs.setdefault("retries", 0)      # one attempt: a refused port is a LinkError now
            conn = mavutil.mavlink_connection(ep.pymavlink(), source_system=source_system,
                                              source_component=source_component, **kwargs)
    except OSError as e:
        raise LinkError(f"cannot open {ep}: {e.strerror or e}") from None
    conn.endpoint = ep            # for error messages further up
    if signing_key is not None:
        from .signing import enable_signing
        try:
            enable_signing(conn, signing_key)
        except ValueError:
            conn.close()
            raise
    return conn


def _send_gcs_heartbeat(conn) -> None:
    from pymavlink import mavutil
    try:
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, mavutil.mavlink.MAV_STATE_ACTIVE)
    except OSError:
        pass      # udpin before any peer: nowhere to send yet


def wait_heartbeat(conn, sysid: int | None = None, timeout: float = 5.0,
                   clock=time.monotonic):
    """Wait for an autopilot HEARTBEAT (from ``sysid`` if given); return the message.

    Sends our own GCS heartbeat every 0.5 s meanwhile, so that a vehicle behind ``udpout``
    learns where to send. ``LinkError`` (exit 4) when nothing arrives within ``timeout`` s.
    """
    start = clock()
    next_hb = start
    while True:
        now = clock()
        if now >= next_hb:
            _send_gcs_heartbeat(conn)
            next_hb = now + 0.5
        remaining = start + timeout - now
        if remaining <= 0:
            where = getattr(conn, "endpoint", None) or getattr(conn, "address", "the link")
            who = f"system {sysid}" if sysid is not None else "any vehicle"
            raise LinkError(f"no HEARTBEAT from {who} at {where} within {timeout:g} s")
        msg = conn.recv_match(type="HEARTBEAT", blocking=True,
                              timeout=min(remaining, max(next_hb - now, 0.01)))
        if msg is None:
            continue
        if msg.type == _MAV_TYPE_GCS or msg.autopilot == _MAV_AUTOPILOT_INVALID:
            continue
        if sysid is not None and msg.get_srcSystem() != sysid:
            continue
        return msg
