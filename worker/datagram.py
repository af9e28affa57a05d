"""The live measurements as UDP datagrams beside the ZeroMQ link, for a camera on a lossy radio
link (site file: `datagrams = true`; docs/protocol.md, "Datagrams").

Over TCP a lost segment holds every message after it until it is sent again: at 5 % loss that is
a stall of a round trip or a retransmission timeout, 300-900 ms, several times a second. A
datagram is not held behind another. Each one carries the newest `meas` bodies, exactly as
published on the link, newest first, as many as fit in MAX_DATAGRAM_BYTES: one lost is covered
by the next. The link still carries every message, in order, and the spool still answers for
what neither brought; the hub takes each seq from whichever comes first.

A hub asks with `dgram.CAMERA` up the link (its UDP port); the worker sends to that port at the
address the link's peer has, and answers with `dkey.CAMERA` down the link: this run's key (32
random bytes), under which every datagram is signed (HMAC-SHA256, its first 16 bytes). The key
travels only over the ZeroMQ link, so with CURVE only a hub that holds the site's hub key learns
it, and a datagram that checks under it is this camera's, of this run. Datagrams are signed, not
encrypted: what they carry is what the measurement messages carry, and where that must stay
secret the link (CURVE) is the way, not datagrams.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import ipaddress
import secrets
import socket
from collections import deque
from dataclasses import dataclass

import msgpack

from worker.protocol import DKEY_BYTES, ProtocolError

MAGIC = b"TSD1"
MAC_BYTES = 16
KEY_BYTES = DKEY_BYTES
MAX_DATAGRAM_BYTES = 1200  # one IP packet on any link (IPv6's and QUIC's floor is 1280)
MAX_BODIES = 4  # meas bodies in one datagram: the newest and up to three before it
MAX_HUBS = 8  # hubs a worker sends to at once; more asking are refused, not let evict
HUB_FORGET_S = 10.0  # a hub that has not asked for this long is sent nothing more
ASK_EVERY_S = 2.0  # how often a hub asks (the worker forgets it after five missed asks)


class DatagramError(ProtocolError):
    pass


def seal(key: bytes, camera: str, n: int, bodies: list[bytes]) -> bytes:
    """One datagram: MAGIC, a msgpack map (camera, its datagram counter n, the bodies), and
    the first MAC_BYTES of HMAC-SHA256 under key of all before it."""
    packed = msgpack.packb({"camera": camera, "n": n, "bodies": bodies}, use_bin_type=True)
    head = MAGIC + packed
    return head + hmac.new(key, head, hashlib.sha256).digest()[:MAC_BYTES]


@dataclass(frozen=True)
class Datagram:
    camera: str
    n: int
    bodies: list[bytes]


def unseal(data: bytes, key_of) -> Datagram:
    """A datagram checked: its size, its map, and its signature under key_of(camera) (None: a
    camera that has given this hub no key). Raises DatagramError with one line."""
    if len(data) > MAX_DATAGRAM_BYTES:
        raise DatagramError(f"datagram of {len(data)} bytes (at most {MAX_DATAGRAM_BYTES})")
    if len(data) < len(MAGIC) + MAC_BYTES + 1 or not data.startswith(MAGIC):
        raise DatagramError("not a topside datagram (no TSD1 at its start)")
    head, mac = data[:-MAC_BYTES], data[-MAC_BYTES:]
    try:
        body = msgpack.unpackb(
            head[len(MAGIC) :], raw=False, strict_map_key=True, max_array_len=MAX_BODIES
        )
    except Exception as exc:  # msgpack raises several types for malformed input
        raise DatagramError(f"datagram is not msgpack ({type(exc).__name__})") from None
    camera = body.get("camera") if isinstance(body, dict) else None
    if not isinstance(camera, str) or len(camera) > 64:
        raise DatagramError("datagram names no camera")
    key = key_of(camera)
    if key is None:
        raise DatagramError(f"datagram of camera {camera[:40]!r}, which has given no key")
    if not hmac.compare_digest(hmac.new(key, head, hashlib.sha256).digest()[:MAC_BYTES], mac):
        raise DatagramError(f"datagram of camera {camera[:40]!r}: signature does not check")
    n, bodies = body.get("n"), body.get("bodies")
    if type(n) is not int or n < 0 or not isinstance(bodies, list):
        raise DatagramError(f"datagram of camera {camera[:40]!r}: fields n, bodies")
    if not all(isinstance(b, bytes) for b in bodies):
        raise DatagramError(f"datagram of camera {camera[:40]!r}: bodies must be bytes")
    return Datagram(camera, n, bodies)


class DatagramSender:
    """A worker's datagrams: the key of this run, the hubs that asked, the newest bodies."""

    def __init__(self, camera: str):
        self.camera = camera
        self.key = secrets.token_bytes(KEY_BYTES)
        self.hubs: dict[tuple[str, int], float] = {}  # (address, port) -> when last asked
        self.recent: deque[bytes] = deque(maxlen=MAX_BODIES)
        self.n = 0
        self.sent = self.errors = 0
        self._sockets: dict[int, socket.socket] = {}

    def asked(self, address: str, port: object, now: float) -> str | None:
        """A hub's ask, from a link whose peer is at `address`: None when taken, else why
        not (one line)."""
        if type(port) is not int or not 0 < port < 65536:
            return f"a datagram port of {str(port)[:20]!r}"
        try:
            ip = ipaddress.ip_address(address or "127.0.0.1")  # ipc://: the hub is this box
        except ValueError:
            return f"a hub at {address[:60]!r}, not an IP address"
        hub = (str(ip), port)
        self._forget(now)
        if hub not in self.hubs and len(self.hubs) >= MAX_HUBS:
            return f"{MAX_HUBS} hubs already take datagrams; {hub[0]} port {port} refused"
        self.hubs[hub] = now
        return None

    def _forget(self, now: float) -> None:
        for hub, t in list(self.hubs.items()):
            if now - t > HUB_FORGET_S:
                del self.hubs[hub]

    def send(self, body: bytes, now: float) -> None:
        """A meas body just published, to each hub: a datagram of it and the ones before it,
        and one of it alone (two chances at once: at 5 % loss, 0.25 % lose both)."""
        self.recent.appendleft(body)
        self._forget(now)
        if not self.hubs:
            return
        bodies: list[bytes] = []
        for b in self.recent:
            if len(seal(self.key, self.camera, self.n, [*bodies, b])) > MAX_DATAGRAM_BYTES:
                break
            bodies.append(b)
        if not bodies:
            return  # a body too large for one: the link alone carries it
        datagrams = [seal(self.key, self.camera, self.n, bodies)]
        datagrams.append(seal(self.key, self.camera, self.n + 1, bodies[:1]))  # at once, again
        self.n += 2
        for address, port in self.hubs:
            family = socket.AF_INET6 if ":" in address else socket.AF_INET
            for data in datagrams:
                try:
                    self._socket(family).sendto(data, (address, port))
                    self.sent += 1
                except OSError:  # a full buffer, no route: the link still carries it
                    self.errors += 1

    def _socket(self, family: int) -> socket.socket:
        sock = self._sockets.get(family)
        if sock is None:
            sock = socket.socket(family, socket.SOCK_DGRAM)
            sock.setblocking(False)
            self._sockets[family] = sock
        return sock

    def health(self) -> dict:
        return {"datagram_hubs": len(self.hubs), "datagrams_sent": self.sent}

    def close(self) -> None:
        for sock in self._sockets.values():
            with contextlib.suppress(OSError):
                sock.close()
        self._sockets.clear()
