"""The hub's end of the datagrams (worker/datagram.py): its UDP socket, each camera's key of the
worker's run (from `dkey` on the camera's own link), the asks, and what came, per camera."""

from __future__ import annotations

import contextlib
import socket
from collections import deque
from dataclasses import dataclass, field

from worker import protocol
from worker.datagram import ASK_EVERY_S, MAX_DATAGRAM_BYTES, Datagram, DatagramError, unseal

MAX_PER_DRAIN = 2000  # datagrams read in one turn of the loop; the rest wait in the buffer
COUNTERS = 300  # a camera's newest datagram counters: the link's loss is judged over them
RECEIVE_BUFFER_BYTES = 1 << 20


@dataclass
class Lane:
    """One camera's datagrams as the hub saw them."""

    key: bytes | None = None
    received: int = 0  # datagrams that checked
    first: int = 0  # measurements taken from a datagram before the link brought them
    counters: deque = field(default_factory=lambda: deque(maxlen=COUNTERS))

    def body(self) -> dict:
        """The figures in the camera's `link`: datagrams received, the measurements they
        brought first, and the radio's own loss as their counters show it (each datagram
        counts; the ones never seen among the newest COUNTERS)."""
        span = (max(self.counters) - min(self.counters) + 1) if self.counters else 0
        return {
            "datagrams": self.received,
            "datagram_first": self.first,
            "datagram_loss": 1.0 - len(set(self.counters)) / span if span else None,
        }


class DatagramPort:
    """The cameras that send datagrams, their keys, and a UDP socket for each address of the
    hub that faces one of them (bound to that address alone, not to every address of the box;
    port 0: one the system picks), read without blocking."""

    def __init__(self, facing: dict[str, str], port: int = 0):
        self.lanes = {c: Lane() for c in facing}
        self.socks: dict[str, socket.socket] = {}  # local address -> its socket
        try:
            for address in dict.fromkeys(facing.values()):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self.socks[address] = sock
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
                sock.bind((address, port))
                sock.setblocking(False)
        except OSError:
            self.close()
            raise
        ports = {a: s.getsockname()[1] for a, s in self.socks.items()}
        self.port_of = {c: ports[a] for c, a in facing.items()}
        self.bound = sorted(f"{a}:{p}" for a, p in ports.items())
        self.bad = 0
        self._next_ask_s = 0.0

    def filenos(self) -> list[int]:
        return [s.fileno() for s in self.socks.values()]

    def keyed(self, camera: str, key: bytes) -> bool:
        """The key of the camera's worker run, from its link; True when it is a new one."""
        lane = self.lanes.get(camera)
        if lane is None or lane.key == key:
            return False
        lane.key = key
        lane.counters.clear()  # a new run counts from 0
        return True

    def asks(self, now: float) -> list[list[bytes]]:
        """The `dgram` requests due (one per camera, every ASK_EVERY_S)."""
        if now < self._next_ask_s:
            return []
        self._next_ask_s = now + ASK_EVERY_S
        return [
            protocol.encode("dgram", c, {"camera": c, "port": self.port_of[c]}) for c in self.lanes
        ]

    def drain(self, refused) -> list[Datagram]:
        """What came: each datagram that checks; refused(text, sender) for each one that does
        not (counted in `bad`)."""
        out = []
        for sock in self.socks.values():
            out += self._drain(sock, refused)
        return out

    def _drain(self, sock: socket.socket, refused) -> list[Datagram]:
        out = []
        for _ in range(MAX_PER_DRAIN):
            try:
                data, sender = sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # an ICMP error queued on the socket: nothing to read
                refused(f"datagram socket: {exc.strerror}", None)
                continue
            try:
                d = unseal(data, self._key)
            except DatagramError as exc:
                self.bad += 1
                refused(str(exc), f"{sender[0]}:{sender[1]}")
                continue
            lane = self.lanes[d.camera]
            lane.received += 1
            lane.counters.append(d.n)
            out.append(d)
        return out

    def _key(self, camera: str) -> bytes | None:
        lane = self.lanes.get(camera)
        return None if lane is None else lane.key

    def link(self, camera: str) -> dict:
        lane = self.lanes.get(camera)
        return {} if lane is None else lane.body()

    def close(self) -> None:
        for sock in self.socks.values():
            sock.close()


def facing_address(endpoint: str) -> str | None:
    """The address of this host that a worker at endpoint (tcp://HOST:PORT) is reached from,
    by the routing table (a UDP socket's connect sends nothing); ipc://: 127.0.0.1; None
    for a host that does not resolve to IPv4 or has no route."""
    if not endpoint.startswith("tcp://"):
        return "127.0.0.1"
    host, _, port = endpoint[len("tcp://") :].rpartition(":")
    try:
        infos = socket.getaddrinfo(host.strip("[]"), int(port), socket.AF_INET, socket.SOCK_DGRAM)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.connect(infos[0][4])
            return probe.getsockname()[0]
    except (OSError, ValueError, IndexError):
        return None
