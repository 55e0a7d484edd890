"""One vehicle's MAVLink 2 UDP endpoint: socket, peers, framing and the accept filter.

Incoming bytes are a stream per peer, as an autopilot's serial-style parser sees them: a frame
split over several datagrams is reassembled, several frames in one datagram are all read, and
bytes that are not a CRC-valid frame are skipped one at a time until the next frame start
(``StreamParser``). pymavlink decodes the frames that pass.

Every byte in and out goes through this class, so MAVLink 2 signing lives here too: with a key,
outgoing frames are signed and incoming frames must carry a valid, fresh signature (pymavlink's
checks: signature, per-stream timestamp, replay).
"""
from __future__ import annotations

import collections
import errno
import operator
import socket
import struct
import time
from collections import OrderedDict

from pymavlink.dialects.v20 import common as mavlink

try:   # pymavlink itself uses fastcrc when present; the fast path below needs it
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:   # pragma: no cover
    _mcrf4xx = None
from pymavlink.generator.mavcrc import x25crc as _x25crc

MAX_PEERS = 16
# MAVLink signing timestamps count 10 us units since 2015-01-01.
_SIGNING_EPOCH = 1420070400


def parse_udp_url(url: str) -> tuple[str, int]:
    """'udp:HOST:PORT' (also 'udpout:'/'udp://') -> (host, port); ValueError with the reason."""
    u = url.strip()
    for prefix in ("udp://", "udpout://", "udpout:", "udp:"):
        if u.startswith(prefix):
            u = u[len(prefix):]
            break
    else:
        raise ValueError(f"bad --out {url!r}: expected udp:HOST:PORT")
    host, sep, port = u.rpartition(":")
    if not sep or not host:
        raise ValueError(f"bad --out {url!r}: expected udp:HOST:PORT")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"bad --out {url!r}: port {port!r} is not a number") from None
    if not 0 < p < 65536:
        raise ValueError(f"bad --out {url!r}: port {p} out of range")
    return host, p


_HDR = struct.Struct("<BBBBBBBHB")
_FAST_SPECS: dict[type, tuple] = {}


def _fast_spec(cls) -> tuple | None:
    """(struct pack, wire-order field picker, crc_extra, msgid low, high) for array-free
    messages, else None."""
    spec = _FAST_SPECS.get(cls)
    if spec is None:
        if any(cls.array_lengths) or _mcrf4xx is None:
            spec = ()
        else:
            # the builder tuple is (cls, fields in constructor order...): pick them in wire order
            idx = [cls.fieldnames.index(n) + 1 for n in cls.ordered_fieldnames]
            pick = operator.itemgetter(*idx) if len(idx) > 1 else (lambda t, i=idx[0]: (t[i],))
            spec = (cls.unpacker.pack, pick, bytes((cls.crc_extra,)), cls.id & 0xFFFF, cls.id >> 16)
        _FAST_SPECS[cls] = spec
    return spec or None


_DEC_SPECS: dict[type, tuple] = {}


def _dec_spec(cls) -> tuple | None:
    """(unpacker, field order, payload size) for messages without arrays or strings, else None."""
    spec = _DEC_SPECS.get(cls)
    if spec is None:
        plain = sum(cls.lengths) == len(cls.lengths) and "char" not in cls.fieldtypes
        spec = (cls.unpacker, tuple(cls.orders), cls.unpacker.size) if plain else ()
        _DEC_SPECS[cls] = spec
    return spec or None


def fast_decode(f: bytes):
    """pymavlink's ``decode`` of one unsigned frame whose CRC has been checked (``StreamParser``),
    for messages without arrays or strings: the same message object (fields, header, buffers)
    without the second CRC pass and the generic per-field loops; None for anything else (signed
    frames, arrays, strings, unknown ids), which then goes through pymavlink."""
    if f[0] == _STX2:
        if f[2]:
            return None
        hl, mid, seq, src, comp, compat = 10, f[7] | f[8] << 8 | f[9] << 16, f[4], f[5], f[6], f[3]
    else:
        hl, mid, seq, src, comp, compat = 6, f[5], f[2], f[3], f[4], 0
    cls = mavlink.mavlink_map.get(mid)
    spec = _dec_spec(cls) if cls is not None else None
    if spec is None:
        return None
    unpacker, orders, size = spec
    mlen = f[1]
    payload = f[hl:hl + mlen]
    if mlen < size:
        payload += bytes(size - mlen)
    t = unpacker.unpack(payload[:size])
    m = cls(*[t[o] for o in orders])
    buf = bytearray(f)
    m._signed = False
    m._msgbuf = buf
    m._payload = buf[6:-2]
    m._crc = f[-2] | f[-1] << 8
    m._header = mavlink.MAVLink_header(mid, 0, compat, mlen, seq, src, comp)
    return m


class LiteMessage(tuple):
    """A hot incoming message as a tuple: its fields in wire order under pymavlink's names, then
    the sender's system and component ids, with the few methods the handlers call (``get_type``,
    ``get_srcSystem``, ``get_srcComponent``). Subclassed per message by ``_lite_class``."""

    __slots__ = ()
    _type = ""

    def get_type(self) -> str:
        return self._type

    def get_srcSystem(self) -> int:
        return self[-2]

    def get_srcComponent(self) -> int:
        return self[-1]


def _lite_class(cls) -> type:
    names = [*cls.ordered_fieldnames, "src_system", "src_component"]
    base = collections.namedtuple("Lite" + cls.msgname.title().replace("_", ""), names)
    return type(base.__name__, (LiteMessage, base), {"__slots__": (), "_type": cls.msgname})


# What every follower sends every control period: its setpoint and its tick-done marker. Each is
# handled at every boundary, so it is unpacked straight into a tuple (``lite_decode``) rather
# than a pymavlink object: no header, buffer or per-field attribute to build.
_LITE: dict[int, tuple] = {}
for _cls in (mavlink.MAVLink_set_position_target_global_int_message, mavlink.MAVLink_system_time_message):
    _LITE[_cls.id] = (_cls.unpacker.unpack, _cls.unpacker.size, _lite_class(_cls))


def lite_decode(f: bytes):
    """The fields of one unsigned MAVLink 2 frame whose CRC has been checked, for the hot
    messages of ``_LITE`` (the same values as pymavlink's ``decode``, zero-truncated payloads
    included, tested); None for any other frame."""
    if f[0] != _STX2 or f[2]:
        return None
    spec = _LITE.get(f[7] | f[8] << 8 | f[9] << 16)
    if spec is None:
        return None
    unpack, size, lc = spec
    mlen = f[1]
    payload = f[10:10 + mlen]
    if mlen < size:
        payload += bytes(size - mlen)
    elif mlen > size:
        payload = payload[:size]
    return tuple.__new__(lc, unpack(payload) + (f[5], f[6]))


def _crc16(data: bytes) -> int:
    return _mcrf4xx(data, 0xFFFF) if _mcrf4xx is not None else _x25crc(data).crc


_STX1, _STX2 = 0xFE, 0xFD
_ALL = ("every target",)    # a held datagram's destination: every peer and --out endpoint
_MAX_FRAME = 10 + 255 + 2 + 13


class StreamParser:
    """MAVLink v1/v2 framing over a byte stream that arrives in arbitrary pieces.

    ``feed`` returns the CRC-valid frames (bytes) completed by the new data and keeps a partial
    frame for the next call. A candidate frame that fails its CRC (or has an unknown message id,
    whose CRC cannot be checked) costs one byte: the scan restarts after its start byte, so
    garbage that happens to contain a start byte never swallows the real frames behind it. A
    partial candidate is dropped early when a complete valid frame starts inside it, so a stray
    start byte with a large length does not delay what follows.
    """

    def __init__(self, max_buffer: int = 4 * _MAX_FRAME) -> None:
        self.buf = bytearray()
        self.max_buffer = max_buffer
        self.skipped = 0         # bytes discarded outside valid frames
        self.bad_frames = 0      # candidate frames that failed their CRC

    @staticmethod
    def _length(buf: bytearray, i: int) -> int | None:
        """Frame length at ``buf[i]`` (a start byte), None if the header is not complete, 0 if invalid."""
        n = len(buf) - i
        if buf[i] == _STX2:
            if n < 3:
                return None
            flags = buf[i + 2]
            if flags & ~mavlink.MAVLINK_IFLAG_SIGNED & 0xFF:
                return 0
            return 12 + buf[i + 1] + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags & mavlink.MAVLINK_IFLAG_SIGNED
                                      else 0)
        if n < 2:
            return None
        return 8 + buf[i + 1]

    @staticmethod
    def _valid(buf: bytearray, i: int, length: int) -> bool:
        """CRC check of the complete candidate frame buf[i:i+length]."""
        if buf[i] == _STX2:
            if length < 12:
                return False
            msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
            end = i + 10 + buf[i + 1]
        else:
            msgid = buf[i + 5]
            end = i + 6 + buf[i + 1]
        cls = mavlink.mavlink_map.get(msgid)
        if cls is None:
            return False
        crc = _crc16(bytes(buf[i + 1:end]) + bytes((cls.crc_extra,)))
        return crc == buf[end] | buf[end + 1] << 8

    def _next_start(self, buf: bytearray, i: int) -> int:
        a, b = buf.find(_STX2, i), buf.find(_STX1, i)
        return a if b < 0 else b if a < 0 else min(a, b)

    def _complete_frame_after(self, buf: bytearray, i: int) -> int:
        """Start of the first complete valid frame at or after ``i``, or -1."""
        while True:
            j = self._next_start(buf, i)
            if j < 0:
                return -1
            ln = self._length(buf, j)
            if ln and j + ln <= len(buf) and self._valid(buf, j, ln):
                return j
            i = j + 1

    def feed(self, data: bytes) -> list[bytes]:
        """Append ``data``; return the frames it completes, in stream order."""
        buf = self.buf
        buf += data
        out: list[bytes] = []
        i = 0
        while True:
            j = self._next_start(buf, i)
            if j < 0:
                self.skipped += len(buf) - i
                i = len(buf)
                break
            self.skipped += j - i
            i = j
            ln = self._length(buf, i)
            if ln is None:
                break
            if ln == 0:
                self.bad_frames += 1
                self.skipped += 1
                i += 1
                continue
            if i + ln > len(buf):
                k = self._complete_frame_after(buf, i + 1)
                if k < 0:
                    break                     # wait for the rest of this frame
                self.bad_frames += 1
                self.skipped += k - i
                i = k
                continue
            if self._valid(buf, i, ln):
                out.append(bytes(buf[i:i + ln]))
                i += ln
            else:
                self.bad_frames += 1
                self.skipped += 1
                i += 1
        del buf[:i]
        if len(buf) > self.max_buffer:      # never hold more than a few frames of a stalled partial
            self.skipped += len(buf) - self.max_buffer
            del buf[:len(buf) - self.max_buffer]
        return out


def cut_frames(data: bytes) -> list[bytes] | None:
    """The frames of a datagram that is nothing but whole, unsigned, CRC-valid frames of known
    messages (what every client sends), cut by their headers; None for anything else, which then
    goes through ``StreamParser`` (the same frames in that case, tested: the parser's scan and
    bookkeeping cost ~3x this)."""
    if _mcrf4xx is None:
        return None
    frames = []
    i, n = 0, len(data)
    get = mavlink.mavlink_map.get
    while i < n:
        if data[i] == _STX2:
            if n - i < 12 or data[i + 2]:
                return None       # cut short, signed or an incompat flag: the parser decides
            end = i + 12 + data[i + 1]
            cls = get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
        elif data[i] == _STX1:
            if n - i < 8:
                return None
            end = i + 8 + data[i + 1]
            cls = get(data[i + 5])
        else:
            return None
        if end > n or cls is None:
            return None
        if _mcrf4xx(cls.crc_extra.to_bytes(1, "little"), _mcrf4xx(data[i + 1:end - 2], 0xFFFF)) \
                != data[end - 2] | data[end - 1] << 8:
            return None
        frames.append(data[i:end])
        i = end
    return frames


def _pack(frames: list[bytes]) -> list[bytes]:
    """Frames packed into datagrams of <= ~1400 bytes (a frame is never split)."""
    if len(frames) == 1:
        return frames
    size = 0
    for f in frames:
        size += len(f)
    if size <= 1400:               # what a boundary sends: one datagram (the loop below's result)
        return [b"".join(frames)]
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = 0
    for f in frames:
        if size + len(f) > 1400 and chunk:
            out.append(b"".join(chunk))
            chunk, size = [], 0
        chunk.append(f)
        size += len(f)
    out.append(b"".join(chunk))
    return out


class _Peer:
    __slots__ = ("parser", "stream", "sysid", "compid")

    def __init__(self, parser: mavlink.MAVLink) -> None:
        self.parser = parser
        self.stream = StreamParser()
        self.sysid = 255
        self.compid = 190


class Endpoint:
    """UDP endpoint of one vehicle; answers every peer that sends to it and pushes to ``outs``."""

    def __init__(self, sysid: int, compid: int, host: str, port: int, outs: list[tuple[str, int]] = (),
                 signing_key: bytes | None = None) -> None:
        self.sysid, self.compid = sysid, compid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise OSError(e.errno, f"cannot bind UDP {host}:{port}: {e.strerror}") from None
        self.sock.setblocking(False)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
            except OSError:
                pass
        self.address = self.sock.getsockname()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.signing_key = signing_key
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = int((time.time() - _SIGNING_EPOCH) * 1e5)
        self.outs = [(socket.gethostbyname(h), p) for h, p in outs]
        self.peers: OrderedDict[tuple, _Peer] = OrderedDict()
        self._targets: list[tuple] = list(self.outs)
        self._own_streams: set[tuple] = set()       # peers with their own stream table
        self._default_targets: list[tuple] = list(self.outs)
        self._batch: list[bytes] | None = None
        # lock-step boundary output: ``hold`` keeps flushed datagrams until ``release``, which
        # serves ``last_peer`` (the participant gating on this vehicle) after everyone else
        self.hold = False
        self.last_peer: tuple | None = None
        self._held: list[tuple] = []       # (destination: _ALL, None or an address; datagram)
        self.rx_msgs = self.rx_bad = self.rx_foreign = self.tx_msgs = 0
        self.rejected_unsigned = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    # -- output ----------------------------------------------------------------------------------
    def encode(self, msg) -> bytes:
        """Frame one message (next sequence number; signed when a key is set).

        ``msg`` is a pymavlink message, or ``(cls, fields...)`` in the class's constructor order:
        the telemetry hot path, framed here with pymavlink's own layout, CRC extra and
        zero-truncation (byte-identical to ``cls(*fields).pack()``, tested) without building
        the message object.
        """
        if type(msg) is tuple:
            cls = msg[0]
            spec = _fast_spec(cls) if self.signing_key is None else None
            if spec is None:
                msg = cls(*msg[1:])
            else:
                pack, pick, extra, id_lo, id_hi = spec
                payload = pack(*pick(msg)).rstrip(b"\0") or b"\0"
                seq = self.mav.seq
                self.mav.seq = (seq + 1) & 0xFF
                hdr = _HDR.pack(0xFD, len(payload), 0, 0, seq, self.sysid, self.compid, id_lo, id_hi)
                body = hdr + payload
                return body + _mcrf4xx(body[1:] + extra, 0xFFFF).to_bytes(2, "little")
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def broadcast(self, msg) -> None:
        """Send to every peer and every --out endpoint (queued while a batch is open)."""
        buf = self.encode(msg)
        self.tx_msgs += 1
        if self._batch is not None:
            self._batch.append(buf)
            return
        self._send_all(buf)

    def _send_all(self, buf: bytes) -> None:
        send = self.sock.sendto
        for addr in self._targets:
            try:
                send(buf, addr)
            except OSError:
                pass   # a vanished peer (ICMP refused) or a full buffer: telemetry is best effort

    def set_own_streams(self, addr: tuple, own: bool) -> None:
        """Mark a peer as having its own stream table (it no longer gets the default streams)."""
        if own:
            self._own_streams.add(addr)
        else:
            self._own_streams.discard(addr)
        self._update_targets()

    @property
    def has_default_targets(self) -> bool:
        """Does anyone (a peer without its own stream table, an --out endpoint) take the defaults?"""
        return bool(self._default_targets)

    def _update_targets(self) -> None:
        self._targets = list(self.outs) + [a for a in self.peers if a not in self.outs]
        self._default_targets = [a for a in self._targets if a not in self._own_streams]

    def begin_batch(self) -> None:
        """Queue broadcasts until flush(): several frames per datagram, as ArduPilot's UDP link does.

        The syscall per datagram dominates the telemetry cost; every MAVLink client parses all
        frames of a datagram.
        """
        self._batch = []

    def flush(self) -> None:
        """Send the queued broadcasts to every target, packed into datagrams of <= ~1400 bytes."""
        frames, self._batch = self._batch, None
        if frames and self._targets:
            self._pack_send(frames, _ALL)

    def take_batch(self) -> list[bytes]:
        """Close the batch without sending it; its frames, for the caller to send."""
        frames, self._batch = self._batch, None
        return frames or []

    def send_all_but(self, frames: list[bytes], addr: tuple) -> None:
        """Send framed messages to every target but ``addr`` (packed into datagrams)."""
        send = self.sock.sendto
        for buf in _pack(frames):
            for a in self._targets:
                if a != addr:
                    try:
                        send(buf, a)
                    except OSError:
                        pass

    def send_stream(self, frames: list[bytes], addr: tuple | None) -> None:
        """Send already framed telemetry, packed into datagrams of <= ~1400 bytes, to ``addr``
        (None: every target without its own stream table). Held for ``release`` while ``hold``."""
        if frames and (addr is not None or self._default_targets):
            self._pack_send(frames, addr)

    def send_stream_to(self, frames: list[bytes], addrs: list[tuple]) -> None:
        """``send_stream`` of the same frames to each of ``addrs``, packed once."""
        if frames:
            bufs = _pack(frames)
            if self.hold:              # a boundary: held for ``release`` (``_out``, written out)
                held = self._held
                for a in addrs:
                    for buf in bufs:
                        held.append((a, buf))
                return
            for a in addrs:
                for buf in bufs:
                    self._out(buf, a)

    def _pack_send(self, frames: list[bytes], addr) -> None:
        for buf in _pack(frames):
            self._out(buf, addr)

    def _out(self, buf: bytes, addr) -> None:
        if self.hold:
            self._held.append((addr, buf))
            return
        send = self.sock.sendto
        for a in self._dests(addr):
            try:
                send(buf, a)
            except OSError:
                pass

    def _dests(self, addr) -> list[tuple]:
        if addr is _ALL:
            return self._targets
        if addr is None:
            return self._default_targets
        return [addr] if addr in self.peers else []

    def release(self, last: bool) -> None:
        """Send the held datagrams: ``last=False`` to every destination but ``last_peer``,
        ``last=True`` to ``last_peer`` (then the hold is over). A participant's own vehicle's
        datagram then reaches it after every other vehicle's of the same instant, so one
        wake-up on its own link finds the whole instant waiting (loopback delivers a datagram
        into the receiver's buffer before ``sendto`` returns)."""
        held, lp = self._held, self.last_peer
        if not held:
            self.hold = False
            return
        send = self.sock.sendto
        peers = self.peers
        if not last:
            for addr, buf in held:
                if addr is _ALL or addr is None:
                    for a in (self._targets if addr is _ALL else self._default_targets):
                        if a != lp:
                            try:
                                send(buf, a)
                            except OSError:
                                pass
                elif addr != lp and addr in peers:      # ``_dests`` of one address, written out
                    try:
                        send(buf, addr)
                    except OSError:
                        pass
            return
        if lp is not None:
            for addr, buf in held:
                if addr is _ALL or addr is None:
                    if lp not in (self._targets if addr is _ALL else self._default_targets):
                        continue
                elif addr != lp or lp not in peers:
                    continue
                try:
                    send(buf, lp)
                except OSError:
                    pass
        self._held = []
        self.hold = False

    def send_to(self, msg, addr) -> None:
        """Send to one address (None: broadcast)."""
        if addr is None:
            self.broadcast(msg)
            return
        try:
            self.sock.sendto(self.encode(msg), addr)
        except OSError:
            pass
        self.tx_msgs += 1

    # -- input -----------------------------------------------------------------------------------
    def _new_parser(self) -> mavlink.MAVLink:
        p = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        p.robust_parsing = True
        if self.signing_key is not None:
            p.signing.secret_key = self.signing_key
            p.signing.timestamp = self.mav.signing.timestamp
            p.signing.allow_unsigned_callback = lambda _mav, _msgid: False
        return p

    def receive(self) -> list[tuple[tuple, list, bool]]:
        """Drain the socket: [(peer address, accepted messages, is_new_peer)]."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    continue
                break
            peer = self.peers.get(addr)
            new = peer is None
            if new:
                peer = _Peer(self._new_parser())
                self.peers[addr] = peer
                if len(self.peers) > MAX_PEERS:
                    self._own_streams.discard(self.peers.popitem(last=False)[0])
                self._update_targets()
            else:
                self.peers.move_to_end(addr)
            out.append((addr, self._parse(peer, data), new))
        return out

    def _parse(self, peer: _Peer, data: bytes) -> list:
        p = peer.parser
        st = peer.stream
        frames = cut_frames(data) if not st.buf and self.signing_key is None else None
        if frames is None:
            bad_before = st.bad_frames
            frames = st.feed(data)
            self.rx_bad += st.bad_frames - bad_before
        # every refused frame counts once in reject_count (a bad signature also in badsig_count)
        before = p.signing.reject_count
        msgs = []
        fast = self.signing_key is None
        for f in frames:
            try:
                m = (lite_decode(f) or fast_decode(f)) if fast else None
                msgs.append(m if m is not None else p.decode(bytearray(f)))
            except Exception:   # signature refused, or a payload pymavlink cannot unpack
                self.rx_bad += 1
        self.rejected_unsigned += p.signing.reject_count - before
        good = []
        for m in msgs:
            if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                self.rx_bad += 1
                continue
            if not self.accept(m):
                self.rx_foreign += 1
                continue
            peer.sysid, peer.compid = m.get_srcSystem(), m.get_srcComponent()
            good.append(m)
        self.rx_msgs += len(good)
        return good

    def accept(self, m) -> bool:
        """The single accept filter: addressed to us (system 0 or ours, component 0 or ours)."""
        ts = getattr(m, "target_system", 0)
        if ts not in (0, self.sysid):
            return False
        tc = getattr(m, "target_component", 0)
        return tc in (0, self.compid)
