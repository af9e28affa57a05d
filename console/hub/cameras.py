"""What the hub knows of each camera's worker: its heartbeats and measurements by the hub's
clock, its message sequence (lost messages, a restart), its stream's state, and the newest
numbers the console and the alarm rules show. The hub records and publishes; this keeps count."""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from worker import protocol
from worker.protocol import WireMeasurement

LIVE_S = 1.0  # a camera with measurements this recent is waited for; a silent one is not
IDS_RECENT_S = 1.5  # an unknown or duplicate id seen this recently is still in view
STREAM_DOWN = ("stalled", "reconnecting", "failed", "ended")  # a worker's source not live
RESTART_SEQ = 1000  # a worker seen anew within its first this many messages of a kind
RESTART_MIN_S = 2.0  # a worker process takes longer than this to start again
MAX_OFFSET_M = 50.0  # a pair's offset from set-down beyond this is not a measurement
MAX_PX = 10_000.0  # a marker side, px: positive and within any sensor
MAX_REPROJ_PX = 1000.0
PAIR_SMOOTH_S = 0.5  # a pair's marker size and sigma for the rules: medians over this long
PAIR_SMOOTH_N = 64  # ... of at most this many measurements
TAKEN = 4096  # a datagram camera's newest measurements (seq, capture time): each taken once
FILL_S = 10.0  # one captured this long before the newest, never taken, fills in (one way lost it)


@dataclass
class CameraView:
    """What the hub knows of one worker."""

    last_heartbeat_s: float | None = None  # hub clock
    last_meas_s: float | None = None  # hub clock
    last_capture_s: float | None = None  # capture time of its newest frame delivered
    last_seq: dict[str, int] = field(default_factory=dict)  # per kind
    lost_messages: int = 0
    lost: bool = False
    health: dict | None = None
    late: int = 0  # measurements that came after their epoch had been tracked
    last_late_event_s: float = 0.0
    unknown_ids: dict[int, float] = field(default_factory=dict)  # id -> when last in view
    duplicate_ids: dict[int, float] = field(default_factory=dict)
    restarted_s: float | None = None  # when its worker was seen to start again
    skews: deque = field(default_factory=lambda: deque(maxlen=20))  # received - sent, s
    latency_ms: float | None = None  # capture to the hub, of the newest measurement
    sigma_mm: float | None = None  # the worst axis of its newest pair's covariance
    # pair -> (smaller marker side px, worst-axis sigma m, roll deg, hub clock) of its newest
    pairs: dict[str, tuple[float, float, float, float]] = field(default_factory=dict)
    newest_t_s: dict[str, float] = field(default_factory=dict)  # per kind, its newest t_s
    restarts_s: dict[str, float] = field(default_factory=dict)  # per kind, when seen anew
    stale: int = 0  # messages dropped: a seq gone back or repeated, not a restart
    # Its measurements come two ways (the link and datagrams): each is taken once, the first
    # to come; one the faster way lost may come after newer ones ("filled").
    datagrams: bool = False
    taken: OrderedDict = field(default_factory=OrderedDict)  # seq -> (t_s, way, when it came)
    run_started_s: float | None = None  # its worker run's start, as its heartbeats say
    fresh_run: bool = False  # a heartbeat of a later run came: its next meas starts anew
    run_first_t_s: float = -math.inf  # capture time of the first meas of its worker run
    _pair_recent: dict[str, deque] = field(default_factory=dict)  # pair -> (hub s, px, sigma)

    def accept(self, kind: str, seq: int, t_s: float, now: float, fill: bool = False) -> str:
        """Whether a message's seq is to be taken: "new" (gaps counted), "restarted" (its
        worker started again: a seq back near the start, a time past every one before, and
        not again within RESTART_MIN_S), or "stale" (a replay, a repeat, a seq going back:
        dropped, counted in `stale`); with fill (a camera sending datagrams, a measurement the
        caller has made sure was not taken before), "filled": one behind the newest by at most
        FILL_S of capture time, which one way lost and the other brought."""
        if kind == "meas" and self.fresh_run:  # whatever its seq: a later run's first
            self.fresh_run = False
            self.last_seq[kind], self.newest_t_s[kind] = seq, t_s
            self.run_first_t_s = t_s
            return "restarted"
        last = self.last_seq.get(kind)
        newest = self.newest_t_s.get(kind, -math.inf)
        if kind == "meas" and t_s < self.run_first_t_s:  # of a run before this one: a replay
            self.stale += 1
            return "stale"
        if last is not None and seq <= last:
            if fill and kind == "meas" and newest - FILL_S <= t_s <= newest:
                self.lost_messages = max(0, self.lost_messages - 1)  # counted as a gap before
                return "filled"
            again_s = now - self.restarts_s.get(kind, -math.inf)
            if t_s <= newest or seq >= RESTART_SEQ or again_s < RESTART_MIN_S:
                self.stale += 1
                return "stale"
            self.restarts_s[kind] = now
            self.restarted_s = now
            self.skews.clear()
            self.last_seq[kind] = seq
            self.newest_t_s[kind] = t_s
            if kind == "meas":
                self.run_first_t_s = t_s
            return "restarted"
        self.newest_t_s[kind] = max(newest, t_s)
        return "restarted" if self.sequence(kind, seq, now) else "new"

    def new_run(self, body: dict, now: float) -> bool:
        """A heartbeat's worker run: True when it started later than the run known (its
        worker started again, however long ago and whatever its seqs have reached: the next
        messages of every kind start anew). An earlier run's heartbeat (a replay) is not."""
        started = body.get("started_s")
        if not isinstance(started, int | float) or isinstance(started, bool):
            return False
        known, self.run_started_s = self.run_started_s, max(started, self.run_started_s or started)
        if known is None or started <= known:
            return False
        seen = self.restarted_s is not None and self.restarted_s > (self.last_heartbeat_s or 0)
        if seen:  # its measurements said so already, since the old run's last heartbeat
            return False
        self.last_seq.clear()
        self.newest_t_s.clear()
        self.restarted_s = now
        self.skews.clear()
        self.taken.clear()
        self.fresh_run = True
        return True

    def take(self, seq: int, t_s: float, way: str, now: float) -> None:
        """A measurement taken, from whichever way ("link", "datagram") brought it first."""
        self.taken.pop(seq, None)
        self.taken[seq] = (t_s, way, now)
        if len(self.taken) > TAKEN:
            self.taken.popitem(last=False)

    def taken_by(self, seq: int, t_s: float) -> tuple[str, float] | None:
        """The way that brought this measurement first and when, or None if none has."""
        got = self.taken.get(seq)
        return (got[1], got[2]) if got is not None and got[0] == t_s else None

    def sequence(self, kind: str, seq: int, now: float) -> bool:
        """A message's seq: counts the ones missed; True when it went back (the worker
        restarted: its clock skews are measured anew)."""
        last = self.last_seq.get(kind)
        restarted = False
        if last is not None and seq > last + 1:
            self.lost_messages += seq - last - 1
        elif last is not None and seq < last:
            restarted = True
            self.restarted_s = now
            self.skews.clear()
        self.last_seq[kind] = seq
        return restarted

    def measured(self, body: dict, now: float) -> None:
        """A measurement message came: when, its capture time, the ids in view, its latency and
        the worst axis of its pairs' covariances."""
        self.last_meas_s = now
        self.last_capture_s = float(body["t_s"])
        for i in body.get("unknown_ids") or []:
            self.unknown_ids[int(i)] = now
        for i in body.get("duplicate_ids") or []:
            self.duplicate_ids[int(i)] = now
        self.latency_ms = (now - body["t_s"]) * 1000.0
        sigmas = [max(p["cov_m2"][i * 4] for i in range(3)) for p in body["pairs"]]
        if sigmas:
            self.sigma_mm = math.sqrt(max(sigmas)) * 1000.0

    def pair_seen(self, m: WireMeasurement, now: float) -> None:
        """One pair of a measurement: its marker size, sigma and roll for the alarm rules, the
        size and sigma as medians over the last PAIR_SMOOTH_S (one frame's sigma spike is no
        small marker; a marker that shrinks shows within half of it). A pair with a marker the
        worker held where it was (solution `H:n`, worker.measure) says nothing of the markers'
        size: its sigma is widened for the hold, not for a small marker."""
        if " H:" in m.solution:
            return
        sigma_m = math.sqrt(max(float(np.linalg.eigvalsh(m.cov_m2).max()), 0.0))
        side_px = min(m.jacket_px, m.topside_px)
        recent = self._pair_recent.setdefault(m.pair, deque(maxlen=PAIR_SMOOTH_N))
        recent.append((now, side_px, sigma_m))
        while now - recent[0][0] > PAIR_SMOOTH_S:
            recent.popleft()
        side_med = float(np.median([r[1] for r in recent]))
        sigma_med = float(np.median([r[2] for r in recent]))
        self.pairs[m.pair] = (side_med, sigma_med, m.roll_deg, now)

    def heartbeat(self, body: dict, now: float) -> str | None:
        """A heartbeat came: its clock skew, and it becomes the health; the previous state."""
        was = (self.health or {}).get("state")
        self.last_heartbeat_s = now
        self.skews.append(now - float(body["t_s"]))
        self.health = body
        return was

    def seen_by_hub(self) -> dict:
        """What the hub adds to a heartbeat it forwards."""
        return {"hub_age_s": 0.0, "latency_ms": self.latency_ms, "sigma_mm": self.sigma_mm}

    def goes_lost(self, now: float) -> bool:
        """True once, when its heartbeats stop for CAMERA_LOST_S (it is lost then)."""
        if self.last_heartbeat_s is None or self.lost:
            return False
        if now - self.last_heartbeat_s > protocol.CAMERA_LOST_S:
            self.lost = True
            return True
        return False

    def lost_body(self, name: str, now: float) -> dict:
        """The health message the hub publishes for it lost: its last one, state lost."""
        last = self.health or {"camera": name, "seq": -1, "t_s": now, "fps": 0.0}
        age_s = now - (self.last_heartbeat_s or now)
        return {**last, "state": "lost", "lost": True, "hub_age_s": age_s}

    def ids_in_view(self, now: float) -> tuple[set[int], set[int]]:
        """The unknown ids and the ids seen twice that are still in view."""
        recent = {i for i, t in self.unknown_ids.items() if now - t <= IDS_RECENT_S}
        twice = {i for i, t in self.duplicate_ids.items() if now - t <= IDS_RECENT_S}
        return recent, twice


def implausible(body: dict, cone_of: dict[str, str]) -> str | None:
    """Why a decoded meas body is not one of this site's measurements (a pair or cone not the
    site's, a value outside physical ranges), or None."""
    for i, p in enumerate(body["pairs"]):
        pair, cone = p["pair"], p["cone"]
        if pair not in cone_of:
            return f"pairs[{i}]: pair {pair[:40]!r} is not the site's"
        if cone != cone_of[pair]:
            return f"pairs[{i}]: pair {pair} is of cone {cone_of[pair]}, not {cone[:40]!r}"
        if max(abs(float(x)) for x in p["offset_m"]) > MAX_OFFSET_M:
            return f"pairs[{i}]: field offset_m beyond {MAX_OFFSET_M:g} m"
        for key in ("jacket_px", "topside_px"):
            if not 0.0 < float(p[key]) <= MAX_PX:
                return f"pairs[{i}]: field {key} is {p[key]:.6g} (above 0, at most {MAX_PX:g})"
        if not 0.0 <= float(p["reproj_px"]) <= MAX_REPROJ_PX:
            return f"pairs[{i}]: field reproj_px is {p['reproj_px']:.6g} (0 to {MAX_REPROJ_PX:g})"
    return None


def stream_change(name: str, was: str | None, body: dict) -> tuple[str, dict] | None:
    """A camera's source stalling, lost or ended, and live again, as its worker says: the
    event's text and data each way, so a stream's outage shows in the data (the worker itself
    is up); None when nothing changed."""
    state = body["state"]
    if was == "live" and state in STREAM_DOWN:
        error = str(body.get("last_error") or "")[:200]
        text = f"camera {name}: stream {state}" + (f": {error}" if error else "")
        return text, {"from": was, "to": state}
    if state == "live" and was in STREAM_DOWN:
        return f"camera {name}: stream live again", {"from": was}
    return None


def awaited(cameras: dict[str, CameraView], now: float) -> dict[str, float]:
    """The cameras an epoch waits for, each with the capture time of its newest frame:
    those that sent measurements in the last LIVE_S, and those whose last heartbeat says
    live (a worker starting, or back). -inf for one without a fresh heartbeat or without
    a frame yet: not known to be past anything, it is waited for until the deadline."""
    out = {}
    for name, view in cameras.items():
        if view.lost:
            continue
        beat_s = view.last_heartbeat_s
        fresh = beat_s is not None and now - beat_s <= protocol.CAMERA_LOST_S
        delivering = view.last_meas_s is not None and now - view.last_meas_s <= LIVE_S
        announced = fresh and (view.health or {}).get("state") == "live"
        if not (delivering or announced):
            continue
        last_s = view.last_capture_s
        out[name] = last_s if fresh and last_s is not None else -math.inf
    return out
