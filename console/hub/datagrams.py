"""The hub's end of the datagrams (worker/datagram.py): a UDP socket on each address that faces
a camera sending them, this hub run's nonce, each camera's key (its worker's run key, from `dkey`
on the camera's own link, with the nonce), the asks, and what came, per camera."""

from __future__ import annotations

import contextlib
import secrets
import socket
import time
from collections import deque
from dataclasses import dataclass, field

from worker import protocol
from worker.datagram import (
    ASK_EVERY_S,
    MAX_DATAGRAM_BYTES,
    NONCE_BYTES,
    Datagram,
    DatagramError,
    SignatureError,
    UnkeyedError,
    hub_key,
    unseal,
)

# One turn of the hub's loop reads at most this many datagrams, or for at most this long, so
# that a flood on the UDP port cannot hold the link's messages and the tracking up.
MAX_PER_DRAIN = 64
DRAIN_BUDGET_S = 0.005
COUNTERS = 300  # a camera's newest datagram counters: the radio's loss is judged over them
REPLAY_WINDOW = 1024  # a counter this far behind the newest is refused: too old to be news
RECEIVE_BUFFER_BYTES = 1 << 20


@dataclass
class Lane:
    """One camera's datagrams as the hub saw them: the key they must check under, the
    counters taken (each once), the figures."""

    key: bytes | None = None
    run_key: bytes | None = None
    run: tuple | None = None  # the worker run (pid, started_s) the key is of
    received: int = 0  # datagrams that checked and were new
    first: int = 0  # measurements taken from a datagram before the link brought them
    replayed: int = 0  # datagrams that checked but whose counter was taken before or too old
    early: int = 0  # datagrams that came before the camera's key (a start, a new run)
    unsigned: int = 0  # datagrams in a row that did not check under its key
    newest_n: int | None = None
    seen: set = field(default_factory=set)  # counters taken within REPLAY_WINDOW of the newest
    counters: deque = field(default_factory=lambda: deque(maxlen=COUNTERS))

    def fresh(self, n: int) -> bool:
        """Whether counter n is new under this key (and now taken): ahead of the newest, or
        within the window behind it and not seen (a datagram the network held back)."""
        if self.newest_n is not None and (n <= self.newest_n - REPLAY_WINDOW or n in self.seen):
            return False
        self.seen.add(n)
        if self.newest_n is None or n > self.newest_n:
            self.newest_n = n
            if len(self.seen) > 2 * REPLAY_WINDOW:
                self.seen = {k for k in self.seen if k > n - REPLAY_WINDOW}
        return True

    def body(self) -> dict:
        """The figures in the camera's `link`: datagrams received, the measurements they
        brought first, and the radio's own loss as their counters show it (the ones never
        seen among the newest COUNTERS)."""
        span = (max(self.counters) - min(self.counters) + 1) if self.counters else 0
        return {
            "datagrams": self.received,
            "datagram_first": self.first,
            "datagram_loss": 1.0 - len(self.counters) / span if span else None,
            "datagrams_replayed": self.replayed,
            "datagrams_early": self.early,
        }


class DatagramPort:
    """The cameras that send datagrams, their keys, and a UDP socket for each address of the
    hub that faces one of them (bound to that address alone, not to every address of the box;
    port 0: one the system picks), read without blocking."""

    def __init__(self, facing: dict[str, str], port: int = 0):
        self.lanes = {c: Lane() for c in facing}
        self.nonce = secrets.token_bytes(NONCE_BYTES)  # this hub run's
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

    def keyed(self, camera: str, run_key: bytes, run: tuple) -> bool:
        """The run key of the camera's worker run (pid, started_s), from its link; True when
        it is a new one (a new run: its counters start again)."""
        lane = self.lanes.get(camera)
        if lane is None or lane.run_key == run_key:
            return False
        lane.run_key, lane.key, lane.run = run_key, hub_key(run_key, self.nonce), run
        lane.newest_n, lane.seen = None, set()
        lane.counters.clear()
        return True

    def run(self, camera: str, run: tuple) -> None:
        """The worker run (pid, started_s) a heartbeat of the camera is of: a run other than
        the key's has started since, and nothing is taken under the old run's key."""
        lane = self.lanes.get(camera)
        if lane is not None and lane.key is not None and lane.run != run:
            lane.run_key = lane.key = lane.run = None

    def asks(self, now: float) -> list[list[bytes]]:
        """The `dgram` requests due (one per camera, every ASK_EVERY_S)."""
        if now < self._next_ask_s:
            return []
        self._next_ask_s = now + ASK_EVERY_S
        return [
            protocol.encode("dgram", c, {"camera": c, "port": self.port_of[c], "nonce": self.nonce})
            for c in self.lanes
        ]

    def drain(self, refused) -> list[Datagram]:
        """What came, within one turn's budget: each datagram that checks and is new;
        refused(text, sender) for each one that does not check (counted in `bad`)."""
        out: list[Datagram] = []
        deadline = time.perf_counter() + DRAIN_BUDGET_S
        for sock in self.socks.values():
            self._drain(sock, refused, out, deadline)
        return out

    def _drain(self, sock: socket.socket, refused, out: list, deadline: float) -> None:
        for _ in range(MAX_PER_DRAIN):
            if time.perf_counter() > deadline:
                return
            try:
                data, sender = sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # an ICMP error queued on the socket: nothing to read
                refused(f"datagram socket: {exc.strerror}", None)
                continue
            try:
                d = unseal(data, self._key)
            except UnkeyedError as exc:
                lane = self.lanes.get(exc.camera)
                if lane is not None:
                    lane.early += 1  # its key is on its way (a start, a new run): not an attack
                    continue
                self.bad += 1
                refused(str(exc), f"{sender[0]}:{sender[1]}")
                continue
            except SignatureError as exc:
                # A worker started again signs under its new key before the key has come up
                # the link (or its old one's last ones come after): a few in a row are that,
                # not an attack; told of at the 20th in a row, the 200th, ...
                self.bad += 1
                lane = self.lanes.get(exc.camera)
                if lane is not None:
                    lane.unsigned += 1
                if lane is None or lane.unsigned in (20, 200, 2000) or lane.unsigned % 20000 == 0:
                    refused(f"{exc} ({lane.unsigned if lane else 1} in a row)",
                            f"{sender[0]}:{sender[1]}")  # fmt: skip
                continue
            except DatagramError as exc:
                self.bad += 1
                refused(str(exc), f"{sender[0]}:{sender[1]}")
                continue
            lane = self.lanes[d.camera]
            lane.unsigned = 0
            if not lane.fresh(d.n):
                lane.replayed += 1
                continue
            lane.received += 1
            lane.counters.append(d.n)
            out.append(d)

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
