"""No gap in the record across a hub outage or a link that lost messages: each camera's seqs
are followed live; a gap (the first message after the hub's start against the store's newest
row, or a jump mid-stream) is asked of that camera's worker (a `resend` up the subscriber
link, answered from its spool by a `replay`, docs/protocol.md), one batch in flight per camera
(credit-based, zguide ch. 7), and what comes back is recorded as pair rows flagged late: not
tracked, no alarm (they are evidence of the past, not news). The same bookkeeping gives the
link's figures per camera: capture-to-hub latency and the seqs missed live.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from worker import protocol
from worker.protocol import ProtocolError

log = logging.getLogger("topside.hub")

RETRY_S = 3.0  # a request unanswered this long is sent again (the answer may have been lost)
LATENCIES = 300  # the live latencies the link's percentiles are of (10 s at 30 fps)


class Ranges:
    """Seqs as ascending, disjoint, inclusive ranges: the ones still missing."""

    def __init__(self) -> None:
        self.spans: list[list[int]] = []

    def __len__(self) -> int:
        return sum(b - a + 1 for a, b in self.spans)

    def __contains__(self, seq: int) -> bool:
        return any(a <= seq <= b for a, b in self.spans)

    def add(self, a: int, b: int) -> None:
        """a..b, after the ones held (gaps are found in seq order) or merged into them."""
        if self.spans and a <= self.spans[-1][1] + 1:
            self.spans[-1][1] = max(self.spans[-1][1], b)
            self.spans[-1][0] = min(self.spans[-1][0], a)
        else:
            self.spans.append([a, b])

    def discard(self, a: int, b: int) -> int:
        """Takes a..b out; how many of them were held."""
        out, n = [], 0
        for lo, hi in self.spans:
            if hi < a or lo > b:
                out.append([lo, hi])
                continue
            n += min(hi, b) - max(lo, a) + 1
            if lo < a:
                out.append([lo, a - 1])
            if hi > b:
                out.append([b + 1, hi])
        self.spans = out
        return n

    def clear(self) -> int:
        """Forgets every span; how many seqs they held."""
        n = len(self)
        self.spans = []
        return n


@dataclass
class CameraLink:
    """One camera's seqs as the hub saw them live, what it still misses, and the figures."""

    frontier: int | None = None  # the newest seq seen live (at start: the store's newest)
    frontier_t_s: float = float("-inf")  # its capture time (unknown at start)
    missing: Ranges = field(default_factory=Ranges)
    asked: tuple[int, int, float] | None = None  # the request in flight: from, to, sent at
    received_live: int = 0
    lost_live: int = 0  # seqs that did not come live (hub away, link down or lossy)
    recovered: int = 0  # of those, recorded from the worker's spool (late)
    gone: int = 0  # of those, no longer in the worker's spool (or of a worker since restarted)
    requests: int = 0
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=LATENCIES))
    since_s: float | None = None  # when the current catch-up began (its first gap seen)
    last_catchup_s: float | None = None  # how long the last one took, to nothing missing
    recovered_now: int = 0  # of the current catch-up

    def body(self) -> dict:
        """The link's figures, in the hub's health of the camera and its session message."""
        lat = np.array(self.latencies_ms, dtype=np.float64)
        seen = self.received_live + self.lost_live
        return {
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "received": self.received_live,
            "lost_live": self.lost_live,
            "loss": self.lost_live / seen if seen else 0.0,
            "recovered": self.recovered,
            "gone": self.gone,
            "missing": len(self.missing),
            "requests": self.requests,
            "last_catchup_s": self.last_catchup_s,
        }


class CatchUp:
    """Every camera's CameraLink; live() and replayed() from the hub's ingest, tick() from its
    loop. record(m, seq, received_s) writes a late pair row; send(frames) puts a request on
    the subscriber link (never blocking); event(t_s, kind, source, text, data) says what
    happened in the session's events."""

    def __init__(
        self,
        cameras,
        record,
        send,
        event,
        frontiers: dict[str, int] | None = None,
        check=None,
        taken=None,
        took=None,
    ):
        self.links = {c: CameraLink() for c in cameras}
        self.check = check  # a measurement's body -> why it cannot be true, or None
        self.taken = taken  # camera -> the seqs of its worker's run taken live another way
        self.took = took  # (camera, seq, t_s): one recorded late, taken now
        for c, seq in (frontiers or {}).items():
            if c in self.links:
                self.links[c].frontier = seq
        self.record = record
        self.send = send
        self.event = event

    def live(
        self, camera: str, seq: int, t_s: float, received_s: float, restarted: bool = False
    ) -> None:
        """A live meas message: a seq past the next one is a gap to ask for; one that goes
        back is a worker started again (its seqs from 0), whose first ones may be missed."""
        c = self.links[camera]
        c.received_live += 1
        c.latencies_ms.append((received_s - t_s) * 1000.0)
        last, c.frontier, c.frontier_t_s = c.frontier, seq, t_s
        if last is None or (seq == last + 1 and not restarted):
            return
        if restarted or seq <= last:  # the old run's seqs are not in the new worker's spool
            c.gone += c.missing.clear()
            c.asked = None
            first = 0
        else:
            first = last + 1
        if seq > first:
            self._gap(camera, c, first, seq - 1, received_s)

    def in_order(self, camera: str, seq: int, t_s: float) -> bool:
        """Whether a live message is the link's next (past the frontier, or of a worker
        started again: a capture time past the frontier's), not a repeat of one before."""
        c = self.links[camera]
        return c.frontier is None or seq > c.frontier or t_s > c.frontier_t_s

    def brought(self, camera: str, seq: int) -> None:
        """A seq the link had not brought came another way (a datagram): not missing."""
        c = self.links.get(camera)
        if c is not None and c.missing.discard(seq, seq):
            c.lost_live -= 1

    def _gap(self, camera: str, c: CameraLink, a: int, b: int, now: float) -> None:
        # seqs another way (datagrams) brought are not missing: at most TAKEN of them to look at
        came = sorted(s for s in self.taken(camera) if a <= s <= b) if self.taken else []
        spans, lo = [], a
        for s in came:
            if s > lo:
                spans.append((lo, s - 1))
            lo = s + 1
        if lo <= b:
            spans.append((lo, b))
        if not spans:
            return
        a, b = spans[0][0], spans[-1][1]
        c.lost_live += sum(hi - lo + 1 for lo, hi in spans)
        if c.since_s is None:
            c.since_s = now
            c.recovered_now = 0
            self.event(
                now, "catchup", camera,
                f"camera {camera}: seqs {a}..{b} not received live: asking its worker",
                {"from_seq": a, "to_seq": b},
            )  # fmt: skip
        for lo, hi in spans:
            c.missing.add(lo, hi)

    def tick(self, now: float) -> None:
        """A request for each camera missing seqs with none in flight (or one unanswered for
        RETRY_S): the first range it misses; the worker answers one batch of it."""
        for camera, c in self.links.items():
            if not c.missing.spans or (c.asked is not None and now - c.asked[2] < RETRY_S):
                continue
            a, b = c.missing.spans[0]
            c.asked = (a, b, now)
            c.requests += 1
            self.send(protocol.encode("resend", camera, protocol.resend_body(camera, a, b)))

    def replayed(self, msg: protocol.Message, received_s: float) -> None:
        """A worker's answer: its measurements still missing recorded late; the seqs of the
        range it answered for and did not send are gone (its spool no longer had them)."""
        c = self.links.get(msg.name)
        if c is None:
            raise ProtocolError(f"replay.{msg.name}: camera not in the site")
        inner = protocol.replayed(msg)
        for m in inner:
            seq = m.body["seq"]
            if seq not in c.missing:
                continue  # an answer to a request sent twice, or recorded since
            if m.name != msg.name or m.body["camera"] != msg.name:
                continue  # a camera speaks only for itself, late as live
            if self.check is not None and self.check(m.body) is not None:
                continue  # held to the live path's physical ranges
            c.missing.discard(seq, seq)
            if self.took is not None:
                self.took(msg.name, seq, float(m.body["t_s"]))
            for pm in protocol.measurements(m):
                self.record(pm, seq, received_s)
            c.recovered += 1
            c.recovered_now += 1
        first, end = msg.body["from_seq"], msg.body["next_seq"]
        if end > first:
            gone = c.missing.discard(first, end - 1)
            c.gone += gone
            if gone:
                oldest = msg.body.get("oldest_seq")
                self.event(
                    received_s, "catchup", msg.name,
                    f"camera {msg.name}: seqs {first}..{end - 1}: {gone} no longer kept by its "
                    f"worker (its spool starts at {oldest})",
                    {"from_seq": first, "to_seq": end - 1, "gone": gone, "oldest_seq": oldest},
                )  # fmt: skip
        if c.asked is not None and c.asked[0] == first:
            c.asked = None  # the credit is back: the next batch goes at the next tick
        if not c.missing.spans and c.since_s is not None:
            c.last_catchup_s = received_s - c.since_s
            self.event(
                received_s, "catchup", msg.name,
                f"camera {msg.name}: caught up: {c.recovered_now} measurements recorded late "
                f"in {c.last_catchup_s:.2f} s",
                {"recovered": c.recovered_now, "took_s": c.last_catchup_s, "gone": c.gone},
            )  # fmt: skip
            log.info("camera %s: caught up (%d late)", msg.name, c.recovered_now)
            c.since_s = None

    def link(self, camera: str) -> dict:
        """One camera's link figures (latency, loss, what was recovered), as published."""
        return self.links[camera].body()

    def bodies(self) -> dict[str, dict]:
        """Every camera's link figures, for the session message."""
        return {c: link.body() for c, link in self.links.items()}


def stored_frontiers(db, session_id: int, cameras) -> dict[str, int]:
    """Per camera, the seq of its newest live pair row in the session: where a hub that
    resumes it takes up each camera's sequence."""
    out = {}
    for camera in cameras:
        row = db.execute(
            "select seq from pair_measurements where session_id = ? and camera = ? and late = 0 "
            "order by t_s desc limit 1",
            [session_id, camera],
        ).fetchone()
        if row is not None and row[0] is not None:
            out[camera] = int(row[0])
    return out
