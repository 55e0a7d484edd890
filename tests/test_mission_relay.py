"""The lossy UDP relay itself (tests/udp_relay.py): rates, determinism, reorder, cut."""
from __future__ import annotations

import socket
import time

import pytest

from udp_relay import LinkProfile, UdpRelay


class _Echo:
    """A UDP server that echoes every datagram."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            self.got.append(data)
            self.sock.sendto(data, addr)

    def close(self) -> None:
        self.sock.close()


def _client(relay: UdpRelay) -> socket.socket:
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.bind(("127.0.0.1", 0))
    c.connect(("127.0.0.1", relay.port))
    c.settimeout(0.05)
    return c


def _run(profile_up: LinkProfile, profile_down: LinkProfile, n: int, seed: int):
    echo = _Echo()
    try:
        with UdpRelay(("127.0.0.1", echo.port), up=profile_up, down=profile_down, seed=seed) as r:
            c = _client(r)
            for i in range(n):
                c.send(i.to_bytes(4, "big"))
                echo.pump(0.0005)
            echo.pump(0.1)
            back = []
            while True:
                try:
                    back.append(int.from_bytes(c.recv(64), "big"))
                except socket.timeout:
                    break
            c.close()
            return [int.from_bytes(b, "big") for b in echo.got], back, r.stats
    finally:
        echo.close()


def test_rates_are_near_the_profile_and_seeded():
    p = LinkProfile(drop=0.2, duplicate=0.05)
    got, back, st = _run(p, p, 1000, seed=3)
    assert st["up"].received == 1000
    assert 0.15 < st["up"].dropped / 1000 < 0.25
    assert 0.02 < st["up"].duplicated / st["up"].received < 0.08
    assert st["down"].received == len(got)
    # the fate of the n-th datagram depends only on the seed: same up-link drops again
    got2, _, st2 = _run(p, p, 1000, seed=3)
    assert st2["up"].dropped == st["up"].dropped and sorted(set(got2)) == sorted(set(got))
    got3, _, _ = _run(p, p, 1000, seed=4)
    assert sorted(set(got3)) != sorted(set(got))


def test_reorder_lets_later_datagrams_overtake():
    got, back, st = _run(LinkProfile(reorder=0.3, reorder_delay_s=0.01), LinkProfile(), 300, seed=1)
    assert st["up"].reordered > 50
    assert sorted(got) == list(range(300))            # nothing lost
    assert got != sorted(got)                          # but not in order


def test_cut_drops_everything_for_the_interval():
    echo = _Echo()
    try:
        with UdpRelay(("127.0.0.1", echo.port)) as r:
            c = _client(r)
            c.send(b"a")
            echo.pump(0.05)
            assert c.recv(16) == b"a"
            r.cut(0.3)
            assert r.is_cut
            c.send(b"b")
            echo.pump(0.05)
            with pytest.raises(socket.timeout):
                c.recv(16)
            time.sleep(0.3)
            assert not r.is_cut
            c.send(b"c")
            echo.pump(0.05)
            assert c.recv(16) == b"c"
            r.cut()
            c.send(b"d")
            echo.pump(0.05)
            r.restore()
            c.send(b"e")
            echo.pump(0.05)
            assert c.recv(16) == b"e"
            assert r.stats["up"].cut == 2
            c.close()
    finally:
        echo.close()


def test_profile_validation():
    with pytest.raises(ValueError):
        LinkProfile(drop=1.5)
    with pytest.raises(ValueError):
        LinkProfile(delay_s=-1)
