"""The live measurements as UDP datagrams beside the ZeroMQ link, for a camera on a lossy radio
link (site file: `datagrams = true`; docs/protocol.md, "dgram.CAMERA and dkey.CAMERA").

Over TCP a lost segment holds every message after it until it is sent again: at 5 % loss that is
a stall of a round trip or a retransmission timeout, 300-900 ms, several times a second. A
datagram is not held behind another. Each one carries the newest `meas` bodies, exactly as
published on the link, newest first, as many as fit in MAX_DATAGRAM_BYTES: one lost is covered
by the next. The link still carries every message, in order, and the spool still answers for
what neither brought; the hub takes each seq from whichever comes first.

A hub asks with `dgram.CAMERA` up the link (its UDP port and a nonce of its run); the worker
sends to that port at the address the link's peer has, and answers with `dkey.CAMERA` down the
link: this run's key (32 random bytes). Every datagram to that hub is signed (HMAC-SHA256, its
first 16 bytes) under HMAC-SHA256(run key, the hub's nonce). The nonce goes up the link to the
worker alone, the run key down it to its subscribers: a datagram that checks is of that camera's
worker, this run, for this hub. With CURVE only a hub holding the site's hub key hears either.
The hub takes each datagram counter once (a window, as DTLS and IPsec keep): a datagram sent
again is refused. Datagrams are signed, not encrypted: they carry what the measurement messages
carry, and where that must stay secret the link (CURVE) is the way, not datagrams.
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

from worker.protocol import DGRAM_NONCE_BYTES, DKEY_BYTES, ProtocolError

MAGIC = b"TSD2"
MAC_BYTES = 16
MAX_CAMERA_BYTES = 64  # a site's camera id (db.site.id_problem keeps them shorter)
NONCE_BYTES = DGRAM_NONCE_BYTES
KEY_BYTES = DKEY_BYTES
MAX_DATAGRAM_BYTES = 1200  # one IP packet on any link (IPv6's and QUIC's floor is 1280)
MAX_BODIES = 4  # meas bodies in one datagram: the newest and up to three before it
MAX_HUBS = 8  # hubs a worker sends to at once; more asking are refused, not let evict
HUB_FORGET_S = 10.0  # a hub that has not asked for this long is sent nothing more
ASK_EVERY_S = 2.0  # how often a hub asks (the worker forgets it after five missed asks)


class DatagramError(ProtocolError):
    pass


def hub_key(run_key: bytes, nonce: bytes) -> bytes:
    """The key a worker's datagrams to one hub are signed under."""
    return hmac.new(run_key, nonce, hashlib.sha256).digest()


def seal(key: bytes, camera: str, n: int, bodies: list[bytes]) -> bytes:
    """One datagram: MAGIC, the camera id (a length byte, ASCII), a msgpack map (its datagram
    counter n, the bodies), and the first MAC_BYTES of HMAC-SHA256 under key of all before."""
    name = camera.encode("ascii")
    packed = msgpack.packb({"n": n, "bodies": bodies}, use_bin_type=True)
    head = MAGIC + bytes([len(name)]) + name + packed
    return head + hmac.new(key, head, hashlib.sha256).digest()[:MAC_BYTES]


@dataclass(frozen=True)
class Datagram:
    camera: str
    n: int
    bodies: list[bytes]


class UnkeyedError(DatagramError):
    """A datagram of a camera whose key this hub does not hold (yet: a worker's datagrams may
    come before its key does, at a start)."""

    def __init__(self, camera: str):
        super().__init__(f"datagram of camera {camera!r}, which has given no key")
        self.camera = camera


class SignatureError(DatagramError):
    """A datagram of a camera whose key this hub holds that does not check under it."""

    def __init__(self, camera: str):
        super().__init__(f"datagram of camera {camera!r}: signature does not check")
        self.camera = camera


def unseal(data: bytes, key_of) -> Datagram:
    """A datagram checked: its size and header, its signature under key_of(camera) (None: a
    camera that has given this hub no key: UnkeyedError), then its map: nothing of it is parsed
    before its signature checks. Raises DatagramError with one line."""
    if len(data) > MAX_DATAGRAM_BYTES:
        raise DatagramError(f"datagram of {len(data)} bytes (at most {MAX_DATAGRAM_BYTES})")
    start = len(MAGIC) + 1
    size = data[len(MAGIC)] if len(data) > len(MAGIC) else 0
    if not data.startswith(MAGIC) or not 0 < size <= MAX_CAMERA_BYTES:
        raise DatagramError(f"not a topside datagram (no {MAGIC.decode()} and camera at its start)")
    if len(data) < start + size + 1 + MAC_BYTES:
        raise DatagramError(f"datagram of {len(data)} bytes: too short")
    try:
        camera = data[start : start + size].decode("ascii")
    except UnicodeDecodeError:
        raise DatagramError("datagram's camera is not ASCII") from None
    key = key_of(camera)
    if key is None:
        raise UnkeyedError(camera)
    head, mac = data[:-MAC_BYTES], data[-MAC_BYTES:]
    if not hmac.compare_digest(hmac.new(key, head, hashlib.sha256).digest()[:MAC_BYTES], mac):
        raise SignatureError(camera)
    try:
        body = msgpack.unpackb(
            head[start + size :], raw=False, strict_map_key=True, max_array_len=MAX_BODIES
        )
    except Exception:  # msgpack raises several types for malformed input
        raise DatagramError(f"datagram of camera {camera!r} is not msgpack") from None
    if not isinstance(body, dict):
        raise DatagramError(f"datagram of camera {camera!r}: not a map")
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
        # (address, port) -> (when last asked, the key of that hub's nonce)
        self.hubs: dict[tuple[str, int], tuple[float, bytes]] = {}
        self.recent: deque[bytes] = deque(maxlen=MAX_BODIES)
        self.n = 0
        self.sent = self.errors = 0
        self._sockets: dict[int, socket.socket] = {}

    def asked(self, address: str, port: object, nonce: object, now: float) -> str | None:
        """A hub's ask, from a link whose peer is at `address`: None when taken, else why
        not (one line). A hub already taken is never pushed out by new ones."""
        if type(port) is not int or not 0 < port < 65536:
            return f"a datagram port of {str(port)[:20]!r}"
        if not isinstance(nonce, bytes) or len(nonce) != NONCE_BYTES:
            return f"a nonce that is not {NONCE_BYTES} bytes"
        try:
            ip = ipaddress.ip_address(address or "127.0.0.1")  # ipc://: the hub is this box
        except ValueError:
            return f"a hub at {address[:60]!r}, not an IP address"
        hub = (str(ip), port)
        self._forget(now)
        if hub not in self.hubs and len(self.hubs) >= MAX_HUBS:
            return f"{MAX_HUBS} hubs already take datagrams; {hub[0]} port {port} refused"
        self.hubs[hub] = (now, hub_key(self.key, nonce))
        return None

    def _forget(self, now: float) -> None:
        for hub, (t, _) in list(self.hubs.items()):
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
        n = self.n
        self.n += 2
        for (address, port), (_, key) in self.hubs.items():
            family = socket.AF_INET6 if ":" in address else socket.AF_INET
            # the bodies, and at once the newest alone again: two chances of the same moment
            for data in (
                seal(key, self.camera, n, bodies),
                seal(key, self.camera, n + 1, bodies[:1]),
            ):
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
