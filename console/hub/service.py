"""The hub: subscribes to every worker of the site, tracks the cones, records everything and
republishes the state for any number of consoles (workers --PUB/SUB--> hub --XPUB--> consoles,
and the hub --> SQLite). Recording never depends on a console: the hub runs headless
(systemd/topside-hub.service). This module holds the sockets, the poll loop and the order of the
steps; the pieces are beside it: the last-value cache (lvcache), the control socket (control),
the capture-time epochs (epochs), the cameras' bookkeeping (cameras), the catch-up of what a
worker measured while no hub listened (catchup), the alarm rules (rules, alarms, drones).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import shutil
import signal
import socket
import sqlite3
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zmq
from zmq.utils.monitor import recv_monitor_message

from console.hub import rules
from console.hub.alarms import Alarm, AlarmBook, Transition
from console.hub.bodies import cone_body, site_summary, stored_calibrations
from console.hub.cameras import LIVE_S, CameraView, awaited, implausible, stream_change
from console.hub.catchup import CatchUp, stored_frontiers
from console.hub.control import (
    MAX_REQUEST_BYTES,
    Control,
    control_for,
    local_endpoint,
    local_operator,
)
from console.hub.datagrams import DatagramPort, facing_address
from console.hub.drones import DroneTimer, HandoverWatch, drone_conditions
from console.hub.epochs import EpochBuffer, closed_epochs
from console.hub.lock import StoreLock, StoreLockedError
from console.hub.lvcache import LastValueCache
from console.hub.setdown import SetDown
from console.tracking.cones import ConeState, ConeTracker
from db import software_version
from db.errors import TopsideError
from db.record import Recorder, end_session, last_recorded, open_session, site_id_for
from db.site import Site, camera_endpoint
from db.store import db_path, open_store
from worker import notify, protocol
from worker.protocol import ProtocolError

__all__ = ["Hub", "HubStats", "closed_epochs", "control_for", "run_hub"]  # the old names too

log = logging.getLogger("topside.hub")

ALARMS_EVERY_S = 0.25
DISK_EVERY_S = 5.0
CALIBRATIONS_EVERY_S = 2.0
DESCENT_S = 1.0  # a cone's descent: over this long
DESCENT_SIGMAS = 3.0
HANDSHAKE_FAILED = (
    zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)  # a peer the CURVE subscriber turned away
LATENCY_S = 0.05  # wait at most this long past a capture time for the cameras of its epoch
FUTURE_S = 10.0  # a capture time this far ahead of the hub's clock is refused (a wrong clock)
SESSION_EVERY_S = 1.0
# A worker's link that carries nothing for this long (a radio link down) is dropped and
# connected anew, a connection attempt at most CONNECT_TIMEOUT_MS: not TCP's minutes of back-off.
LINK_PING_MS, LINK_TIMEOUT_MS, CONNECT_TIMEOUT_MS = 1000, 5000, 3000
EVENTS_PER_S = 1.0  # a camera's events of one kind, on average
EVENT_BURST = 3.0
ERROR_LOG_EVERY_S = 5.0
# A closed link that ZeroMQ does not retry within this long (it does not after a protocol error)
# is connected anew by the hub. One it retries is left to it: disconnecting a link whose next
# CURVE handshake is under way aborts the process in libzmq 4.3.5 (zap_client.cpp:50, a ZAP
# request on the session's pipe being terminated), so a stranger's key refused again and again
# on a camera's endpoint could have crashed the hub.
RELINK_AFTER_S = 1.0


class HubError(TopsideError):
    """The hub cannot start: an endpoint it cannot bind or connect (the one line says which and
    what to do)."""


def _bind(sock: zmq.Socket, endpoint: str, option: str) -> None:
    """Binds, or a HubError that names the endpoint and what to do."""
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise HubError(
                f"cannot bind {option} {endpoint}: port in use: is another hub running? stop it "
                f"or pass {option} tcp://127.0.0.1:PORT"
            ) from None
        raise HubError(
            f"cannot bind {option} {endpoint!r} ({exc}): pass {option} tcp://HOST:PORT, "
            f"e.g. {protocol.DEFAULT_HUB}"
        ) from None


@dataclass
class HubStats:
    """The hub's counts, in the session message (a console's status line, `topside status`)."""

    received: int = 0
    decode_errors: int = 0
    late: int = 0
    cone_states: int = 0
    tracking_errors: int = 0
    relinks: int = 0  # links to workers connected again after they closed
    handshakes_refused: int = 0  # CURVE handshakes the subscriber turned away
    control_refused: int = 0  # control requests (or handshakes) from peers not known
    impostors: int = 0  # messages of one camera from another's link, refused
    implausible: int = 0  # measurements of pairs not the site's or values out of range
    events_held: int = 0  # camera events over the rate, not recorded
    last_error: str | None = None


class Hub:
    """One site's hub: its sockets and the pieces it composes (the cameras' views, the epochs,
    the tracker, the alarm book, the recorder, the last-value cache, the control requests).
    handle() takes a worker's message, tick() lets time pass; run() is the loop of both."""

    def __init__(
        self,
        site: Site,
        store: str | os.PathLike | None = None,
        *,
        publish: str = protocol.DEFAULT_HUB,
        control: str | None = "",
        connect: list[str] | None = None,
        bind: list[str] | None = None,
        new_session: bool = False,
        latency_s: float = LATENCY_S,
        window_s: float = 1.0 / 30.0,
        keys: str | os.PathLike | None = None,
        datagram_port: int = 0,
    ):
        self.site = site
        self.store_path = db_path(store)
        if control == "":
            control = control_for(publish)
        self.publish_endpoint = publish
        self.control_endpoint = control
        self.endpoint_camera = {camera_endpoint(site, c): c.id for c in site.cameras}
        self.connect = connect if connect is not None else [
            camera_endpoint(site, c) for c in site.cameras
        ]  # fmt: skip
        self.bind = bind or []
        # First the store's lock (one writer), then the sockets, then the session: a hub that
        # cannot start leaves no session behind.
        self.lock = StoreLock.acquire(self.store_path, publish=publish, control=control)
        self.sub = self.links = self.pub = self.control = self.auth = None
        self.operators = self.control_links = None
        self.db = None
        self.dgram: DatagramPort | None = None  # the cameras that send datagrams too
        try:
            self._open_sockets(keys)
            self._open_datagrams(datagram_port, keys is not None)
            self.db = open_store(self.store_path)
            self.site_id = site_id_for(self.db, site)
            self.session_id, self.resumed = open_session(self.db, self.site_id, new=new_session)
        except BaseException:
            self._close_sockets()
            if self.db is not None:
                self.db.conn.close()
            self.lock.release()
            raise
        self.started_s = float(self.db["sessions"].get(self.session_id)["started_s"])
        self.monitored = {p.cone for p in site.pairs}
        self.cone_of = {p.id: p.cone for p in site.pairs}
        self.site_info = site_summary(site, self.db)
        self.recorder = Recorder(self.db, self.session_id)
        self.tracker = ConeTracker(site)
        self.setdown = SetDown(site)
        self.epochs = EpochBuffer(window_s, latency_s)
        lanes = self.dgram.lanes if self.dgram is not None else {}
        self.cameras = {c.id: CameraView(datagrams=c.id in lanes) for c in site.cameras}
        self.catchup = CatchUp(
            self.cameras,
            lambda m, seq, received_s: self.recorder.pair(m, seq, received_s, late=True),
            self._resend,
            self.recorder.event,
            stored_frontiers(self.db, self.session_id, self.cameras) if self.resumed else None,
            check=lambda body: implausible(body, self.cone_of),
            taken=lambda camera: self.cameras[camera].taken.keys(),
            took=self._took,
        )
        self.stats = HubStats()
        self._last_session_s = 0.0
        self._last_error_log_s = 0.0
        self.refused: dict[str, tuple[float, str]] = {}  # who -> (when last, why)
        self._event_budget: dict[tuple[str, str], tuple[float, float, int]] = {}
        self.control_refused: dict[str, tuple[float, str]] = {}  # control peers refused
        self.alarms = AlarmBook(record=self._alarm_transition, changed=self._alarm_changed)
        self.latest: dict[str, tuple[ConeState, float]] = {}  # cone -> (state, hub clock)
        self.store_error: str | None = None
        self._store_failed_s = 0.0
        self.drones: dict[str, DroneTimer] = {}  # drone cameras on station
        self.flight_min = {c.id: c.flight_min for c in site.cameras if c.flight_min}
        self.requests = Control(self.alarms, self.drones, self.flight_min, self.recorder.event)
        watchers = [p for c in site.cameras for p in c.pairs]
        self.handovers = HandoverWatch(shared={p for p in watchers if watchers.count(p) > 1})
        self.recent_handovers: deque = deque(maxlen=20)
        self._last_disk_s = -math.inf
        self._sizes: deque = deque(maxlen=120)  # (hub clock, store bytes), once a second
        self._disk: tuple[int | None, int | None] = (None, None)
        cx = sum(c.x_m for c in site.cones) / len(site.cones)
        cy = sum(c.y_m for c in site.cones) / len(site.cones)
        self.reach_m = max(math.hypot(c.x_m - cx, c.y_m - cy) for c in site.cones)
        self.min_tolerance_m = min(c.tolerance_m for c in site.cones)
        self.watched = {  # camera -> its pairs with their jacket and topside marker ids
            c.id: [(p.id, p.jacket_ids, p.topside_ids) for p in map(site.pair, c.pairs)]
            for c in site.cameras
        }
        self.rejections: dict[str, deque] = {c: deque() for c in self.monitored}
        self.heights: dict[str, deque] = {c: deque() for c in self.monitored}  # (now, dz_m)
        self.opened_s = time.time()
        self._last_calibrations_s = self.opened_s
        self._last_alarms_s = 0.0
        self._last_alarm_publish_s = 0.0
        now = time.time()
        data = {"pid": os.getpid(), "store": str(self.store_path)}
        if self.resumed:
            last_s, clean = last_recorded(self.db, self.session_id)
            if last_s is not None:
                data |= {"last_row_s": last_s, "gap_s": now - last_s, "clean_stop": clean}
                if not clean:
                    self.recorder.event(
                        now, "hub", "hub",
                        f"hub had stopped without saying so (killed or crashed): nothing "
                        f"recorded for {now - last_s:.1f} s, since its last row",
                        data,
                    )  # fmt: skip
        text = "hub resumed the session" if self.resumed else "hub started a new session"
        self.recorder.event(now, "hub", "hub", text, data)
        if self.datagrams_off:
            self.recorder.event(now, "datagrams", "hub", self.datagrams_off)
        if self.resumed:
            self._taken_stored()
        log.info(
            "%s hub: site %r (%s), session %d %s, publish %s, control %s, store %s, pid %d",
            software_version(), site.name, site.path, self.session_id,
            "resumed" if self.resumed else "new", publish, control or "none",
            self.store_path, os.getpid(),
        )  # fmt: skip
        if self.dgram is not None:
            log.info("datagrams of cameras %s: UDP %s", ", ".join(self.dgram.lanes),
                     ", ".join(self.dgram.bound))  # fmt: skip

    @property
    def buffer(self) -> list:
        """The measurements waiting for their epoch to close (the EpochBuffer's)."""
        return self.epochs.buffer

    def _open_sockets(self, keys) -> None:
        """The subscriber, the publisher and the control socket, bound (HubError for an
        endpoint that cannot be), then the subscriber's connections to the workers."""
        self.ctx = zmq.Context.instance()
        # XSUB: a SUB that can also ask the workers for what it missed (console/hub/catchup.py)
        self.sub = self.ctx.socket(zmq.XSUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, 100_000)
        self.sub.setsockopt(zmq.MAXMSGSIZE, protocol.MAX_MESSAGE_BYTES + 1024)
        self.link_camera: dict[int, str | None] = {}  # a link's fd -> its endpoint's camera
        self._unlinked: dict[str, float] = {}  # endpoint -> when its link closed, not yet retried
        self._aliases: dict[str, str] = {}  # a resolved address -> the endpoint as named
        if keys is not None:  # CURVE: only the listed worker keys get in (worker/security.py)
            from worker.security import HubAuth

            self.auth = HubAuth(self.ctx, Path(keys))
            self.auth.secure(self.sub)
        self.sub.setsockopt(zmq.HEARTBEAT_IVL, LINK_PING_MS)
        self.sub.setsockopt(zmq.HEARTBEAT_TIMEOUT, LINK_TIMEOUT_MS)
        self.sub.setsockopt(zmq.CONNECT_TIMEOUT, CONNECT_TIMEOUT_MS)
        for kind in (b"meas.", b"health.", b"snap.", b"replay.", b"dkey."):
            self.sub.send(b"\x01" + kind)
        # One monitor (a socket has one): links made (each one's file descriptor tells which
        # endpoint, so which camera, a message came from), links that close, and with CURVE
        # the peers refused.
        watched = zmq.EVENT_CONNECTED | zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED
        watched |= zmq.EVENT_CONNECT_RETRIED
        watched |= HANDSHAKE_FAILED if self.auth is not None else 0
        self.links = self.sub.get_monitor_socket(watched)
        self.pub = self.ctx.socket(zmq.XPUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.setsockopt(zmq.SNDHWM, 10_000)
        LastValueCache.harden(self.pub)  # subscriptions bounded in size and number
        _bind(self.pub, self.publish_endpoint, "--publish")
        self.lvc = LastValueCache(self.pub)
        if self.control_endpoint:
            if keys is not None:  # CURVE: only the operator keys listed get a request in
                from worker.security import OperatorAuth

                self.operators = OperatorAuth(Path(keys))
                self.control = self.operators.socket(zmq.REP)
                self.control_links = self.control.get_monitor_socket(HANDSHAKE_FAILED)
            elif not local_endpoint(self.control_endpoint):
                raise HubError(
                    f"--control {self.control_endpoint}: without --keys the control socket "
                    "stays on this box (tcp://127.0.0.1:PORT or ipc://PATH); for consoles "
                    "elsewhere give the hub --keys and each operator a key "
                    "(topside keys --operator NAME)"
                )
            else:
                self.control = self.ctx.socket(zmq.REP)
            self.control.setsockopt(zmq.LINGER, 0)
            self.control.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
            self.control.setsockopt(zmq.RCVHWM, 100)
            _bind(self.control, self.control_endpoint, "--control")
        for ep in self.bind:
            _bind(self.sub, ep, "--bind")
        # The subscriber connects last: its connections take ephemeral local ports, and the
        # port beside the publisher's (the control socket's) must not be one of them.
        for ep in self.connect:
            try:
                self.sub.connect(ep)
            except zmq.ZMQError as exc:
                raise HubError(
                    f"cannot connect to worker endpoint {ep!r} ({exc}): fix the camera's "
                    "endpoint in the site file or pass --connect tcp://HOST:PORT"
                ) from None

    def _open_datagrams(self, port: int, curve: bool) -> None:
        """A UDP socket on each address of this host that faces a camera sending datagrams
        (a camera whose host does not resolve sends over its link alone, and is told of).
        Only with CURVE (--keys): without it the key and the nonce cross the plain link, and a
        process on the box that holds another camera's endpoint could forge them."""
        facing = {}
        wanted = [c.id for c in self.site.cameras if c.datagrams]
        self.datagrams_off = None
        if wanted and not curve:
            self.datagrams_off = (
                f"cameras {', '.join(wanted)} have datagrams = true, but the hub runs without "
                "--keys: their links alone carry their measurements (datagrams need CURVE keys)"
            )
            log.warning(self.datagrams_off)
            return
        for c in self.site.cameras:
            if c.datagrams:
                endpoint = camera_endpoint(self.site, c)
                address = facing_address(endpoint)
                if address is None:
                    log.warning("camera %s: no route to %s: its datagrams are not asked for, "
                                "its link carries everything", c.id, endpoint)  # fmt: skip
                else:
                    facing[c.id] = address
        if not facing:
            return
        try:
            self.dgram = DatagramPort(facing, port)
        except OSError as exc:
            raise HubError(
                f"cannot bind UDP port {port} for the datagrams of cameras "
                f"{', '.join(facing)} ({exc.strerror}): free it or pass --datagram-port 0 "
                "(any free port)"
            ) from None

    def _close_sockets(self) -> None:
        if self.dgram is not None:
            self.dgram.close()
        if self.sub is not None and self.links is not None:
            self.sub.disable_monitor()
            self.links.close(0)
        if self.control is not None and self.control_links is not None:
            self.control.disable_monitor()
            self.control_links.close(0)
        for sock in (self.sub, self.pub, self.control):
            if sock is not None:
                sock.close(0)
        if self.auth is not None:
            self.auth.stop()
        if self.operators is not None:
            self.operators.stop()

    # ------------------------------------------------------------ the loop

    def run(
        self,
        stop: threading.Event | None = None,
        seconds: float | None = None,
        close_sockets: bool = True,
    ) -> None:
        """The poll loop: every worker's messages, the consoles' subscriptions and requests, the
        ticks (epochs, alarms, catch-up, the store), until `stop` or `seconds`; then close().
        close_sockets=False leaves the sockets to the process's exit (run_hub)."""
        stop = stop or threading.Event()
        poller = zmq.Poller()
        poller.register(self.sub, zmq.POLLIN)
        poller.register(self.pub, zmq.POLLIN)
        poller.register(self.links, zmq.POLLIN)
        if self.control is not None:
            poller.register(self.control, zmq.POLLIN)
        if self.control_links is not None:
            poller.register(self.control_links, zmq.POLLIN)
        for fd in self.dgram.filenos() if self.dgram is not None else []:
            poller.register(fd, zmq.POLLIN)
        self.recorder.start_writer(lambda: open_store(self.store_path).conn)
        notifier = notify.Notifier()
        notifier.ready(f"recording session {self.session_id}")
        every_s = notify.watchdog_interval_s()
        end = None if seconds is None else time.monotonic() + seconds
        ended = False
        last_watchdog = 0.0
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                events = dict(poller.poll(20))
                if self.sub in events:
                    self._drain_sub()
                if self.dgram is not None and any(fd in events for fd in self.dgram.filenos()):
                    self._drain_datagrams()
                if self.pub in events:
                    self.lvc.subscriptions()
                if self.links in events:
                    self._relink(time.time())
                if self.control is not None and self.control in events:
                    self._control()
                if self.control_links is not None and self.control_links in events:
                    self._control_refused(time.time())
                self.tick(time.time())
                if time.monotonic() - last_watchdog > every_s:
                    last_watchdog = time.monotonic()
                    notifier.watchdog(self.status_line())
            ended = True  # stopped as asked (a signal, --seconds): the session is over
        finally:
            notifier.stopping()
            self.close(end=ended, sockets=close_sockets)
            notifier.close()

    def _drain_sub(self, limit: int = 5000) -> None:
        for _ in range(limit):
            try:
                parts = self.sub.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            now = time.time()
            try:
                source = self._source(parts[0], now)
                self.handle([p.bytes for p in parts], now, source)
            except Exception as exc:  # a message the decoder let through must not stop the hub
                self._decode_error(f"handling a message failed: {exc!r}"[:500], now)
                log.exception("handling a message failed")

    def _drain_datagrams(self) -> None:
        """The datagrams come: each checked one's measurements handled as if from its camera's
        link (a seq the link brought first is not taken twice)."""
        now = time.time()
        for d in self.dgram.drain(lambda text, sender: self._datagram_refused(text, sender, now)):
            for body in reversed(d.bodies):  # oldest first, as the link would bring them
                try:
                    self.handle([protocol.topic("meas", d.camera), body], now, d.camera, True)
                except Exception as exc:  # as on the link: a message must not stop the hub
                    self._decode_error(f"handling a datagram failed: {exc!r}"[:500], now)
                    log.exception("handling a datagram failed")

    def _datagram_refused(self, text: str, sender: str | None, now: float) -> None:
        self._say(
            now, "security", "hub", f"refused a datagram{f' from {sender}' if sender else ''}: "
            f"{text}", {"count": self.dgram.bad},
        )  # fmt: skip

    def _relink(self, now: float) -> None:
        """The subscriber's links: made (the fd's camera), closed, retried. ZeroMQ connects again
        by itself after a network error or a refused handshake, but not after a protocol error
        (a message over MAXMSGSIZE): that camera would be gone until the hub restarted. So a
        link that closes and is not retried is connected anew (_relink_dropped). With CURVE, a
        peer refused at the handshake is told to _refused."""
        while True:
            try:
                event = recv_monitor_message(self.links, zmq.NOBLOCK)
            except zmq.Again:
                return
            endpoint = self._site_endpoint(event["endpoint"].decode("utf-8", "replace"))
            if event["event"] == zmq.EVENT_CONNECTED:  # value: the link's fd
                self.link_camera[event["value"]] = self.endpoint_camera.get(endpoint)
            elif event["event"] == zmq.EVENT_ACCEPTED:  # a worker that connects: keys tell
                self.link_camera[event["value"]] = None
            elif event["event"] & HANDSHAKE_FAILED:
                self._refused(event, endpoint, now)
            # A closed link's fd stays mapped until a new link takes the number: what it sent
            # before it closed is still its camera's.
            if event["event"] == zmq.EVENT_DISCONNECTED and endpoint in self.connect:
                self._unlinked[endpoint] = now
            elif event["event"] in (zmq.EVENT_CONNECT_RETRIED, zmq.EVENT_CONNECTED):
                self._unlinked.pop(endpoint, None)  # ZeroMQ connects again by itself

    def _site_endpoint(self, endpoint: str) -> str:
        """A monitor event's endpoint as the site (or --connect) names it. ZeroMQ names a
        link's first connection by the endpoint as given (tcp://drone-gs:5555) but its retries
        by the address it resolved (tcp://10.0.0.5:5555): read as given, a camera reconnected
        by a host name was bound to no camera, and its retries never seen as retries."""
        if endpoint in self.endpoint_camera or endpoint in self.connect:
            return endpoint
        known = self._aliases.get(endpoint)
        if known is None:
            known = _named_as(endpoint, self.connect)
            if len(self._aliases) < 1024:  # the site's endpoints' addresses: a few
                self._aliases[endpoint] = known
        return known

    def _relink_dropped(self, now: float) -> None:
        """Connects anew the links that closed RELINK_AFTER_S ago and that ZeroMQ gave up."""
        for endpoint, t_s in list(self._unlinked.items()):
            if now - t_s >= RELINK_AFTER_S:
                del self._unlinked[endpoint]
                self.sub.disconnect(endpoint)
                self.sub.connect(endpoint)
                self.stats.relinks += 1
                log.info("the link to %s closed and was not retried: connecting again", endpoint)

    def _source(self, frame: zmq.Frame, now: float) -> str | None:
        """The camera a message's link speaks for: its endpoint's (the link's fd, from the
        monitor) and with CURVE its key's (the ZAP User-Id), which must agree (else a name no
        camera has: everything from it is refused); None for a link bound to no camera (a
        --bind or --connect endpoint not in the site, without keys)."""
        fd = frame.get(zmq.SRCFD)
        if fd not in self.link_camera:
            self._relink(now)  # the monitor says CONNECTED before the link's first message
        by_endpoint = self.link_camera.get(fd)
        if self.auth is None:
            return by_endpoint
        try:
            user = frame.get("User-Id")
        except zmq.ZMQError:
            user = None
        by_key = self.auth.names.get(user.encode("ascii")) if user else None
        if by_key is None or by_endpoint is None or by_key == by_endpoint:
            return by_key or by_endpoint
        return f"{by_key} (its key) on {by_endpoint}"

    # ------------------------------------------------------------ messages

    def handle(
        self,
        frames: list[bytes],
        received_s: float,
        source: str | None = None,
        datagram: bool = False,
    ) -> None:
        """One worker's message, from a link that speaks for camera `source` (None: any), or
        from a datagram signed by that camera's worker (only `meas`)."""
        if not datagram:  # the link's messages (the datagrams are counted by their lanes)
            self.stats.received += 1
        try:
            msg = protocol.decode(frames)
        except ProtocolError as exc:
            self._decode_error(str(exc), received_s)
            return
        if msg.kind not in ("meas", "health", "snap", "replay", "dkey"):
            return
        if datagram and msg.kind != "meas":
            return
        view = self.cameras.get(msg.name)
        if view is None:
            self._decode_error(f"{msg.kind}.{msg.name}: camera not in the site", received_s)
            return
        body = msg.body
        if body["camera"] != msg.name:
            text = f"{msg.kind}.{msg.name}: field camera is {body['camera'][:40]!r}"
            self._decode_error(text, received_s)
            return
        if source is not None and msg.name != source:
            self.stats.impostors += 1
            self._say(
                received_s, "security", source,
                f"refused {msg.kind}.{msg.name} from camera {source}'s link: a camera speaks "
                "only for itself",
                {"count": self.stats.impostors},
            )  # fmt: skip
            return
        if msg.kind == "meas":
            why = implausible(body, self.cone_of)
            if why is not None:
                self.stats.implausible += 1
                self._decode_error(f"meas.{msg.name}: {why}", received_s)
                return
        if msg.kind in ("meas", "snap") and body["t_s"] > received_s + FUTURE_S:
            ahead = body["t_s"] - received_s
            self._decode_error(
                f"{msg.kind}.{msg.name}: capture time {ahead:.3g} s ahead", received_s
            )
            return
        if msg.kind == "replay":
            self.catchup.replayed(msg, received_s)  # recorded late: not tracked, no alarm
            return
        if msg.kind == "dkey":
            run = (body["pid"], body["started_s"])
            if self.dgram is not None and self.dgram.keyed(msg.name, body["key"], run):
                self._say(
                    received_s, "datagrams", msg.name,
                    f"camera {msg.name}: its worker's datagrams taken (the key of its run)",
                )  # fmt: skip
            return
        seq = body["seq"]
        t_s = float(body["t_s"])
        if msg.kind == "health" and view.new_run(body, received_s):  # its meas say so
            log.info("camera %s: a later run of its worker (pid %s)", msg.name, body.get("pid"))
        if datagram and t_s < view.run_first_t_s:
            return  # of a worker run before this one: a straggler, not news
        two_ways = msg.kind == "meas" and view.datagrams  # the link and datagrams
        way = "datagram" if datagram else "link"
        first = view.taken_by(seq, t_s) if two_ways else None
        if first is not None and (datagram or first[0] != way):
            if datagram:  # the link brought it, or a datagram did: each is in two or more
                return
            if self.catchup.in_order(msg.name, seq, t_s):  # the link's next: followed
                self.catchup.live(msg.name, seq, t_s, first[1])
                return
            # a repeat on the link of one a datagram brought: as any repeat, stale
        verdict = view.accept(msg.kind, seq, t_s, received_s, fill=two_ways and first is None)
        if first is not None and verdict != "stale":  # the same way brought it again
            view.stale += 1
            verdict = "stale"
        if verdict == "stale" and datagram:
            view.stale -= 1  # datagrams repeat by design: dropped unseen
            return
        if verdict == "stale":
            self._say(
                received_s, "stale", msg.name,
                f"camera {msg.name}: {msg.kind} seq {seq} not after "
                f"{view.last_seq.get(msg.kind, 'its run began')}: "
                f"a replay or a repeat, dropped ({view.stale} so far)",
                {"stale": view.stale},
            )  # fmt: skip
            return
        if verdict == "restarted":
            self._say(received_s, "worker", msg.name, "worker restarted")
            log.info("camera %s: its worker restarted", msg.name)
            if two_ways:
                view.taken.clear()  # the old run's seqs are not the new one's
        if two_ways:
            view.take(seq, t_s, way, received_s)
            if datagram:
                self.dgram.lanes[msg.name].first += 1
                self.catchup.brought(msg.name, seq)
        if view.lost and not datagram:  # back when its link speaks, not by datagrams alone
            view.lost = False
            self._say(received_s, "camera", msg.name, f"camera {msg.name} is back")
            log.info("camera %s is back", msg.name)
        if msg.kind == "meas":
            if verdict != "filled":
                view.measured(body, received_s)
            if not datagram:
                restarted = verdict == "restarted"
                self.catchup.live(msg.name, seq, body["t_s"], received_s, restarted)
            for m in protocol.measurements(msg):
                view.pair_seen(m, received_s)
                self.recorder.pair(m, seq, received_s)
                handover = self.handovers.seen(m.pair, m.camera, m.t_s)
                if handover is not None:
                    self._handover(handover, received_s)
                if self.epochs.late(m):
                    self.stats.late += 1  # recorded raw; too late for its epoch
                    view.late += 1
                    if received_s - view.last_late_event_s > ERROR_LOG_EVERY_S:
                        view.last_late_event_s = received_s
                        age_s = received_s - m.t_s
                        latency_s = self.epochs.latency_s
                        why = (
                            f"later than the {latency_s * 1000:.0f} ms the hub waits: "
                            "recorded, not tracked (raise hub --latency-ms, or check the link "
                            "and clocks)"
                            if age_s > latency_s
                            else "after its epoch was tracked without it (the camera was not "
                            "known to be live then, so it was not waited for): recorded, not "
                            "tracked"
                        )
                        self._say(
                            received_s,
                            "late",
                            msg.name,
                            f"camera {msg.name}: {view.late} measurements arrived "
                            f"{age_s:.3f} s after capture, {why}",
                        )
                else:
                    self.epochs.add(m, seq, received_s)
        elif msg.kind == "health":
            if self.dgram is not None:  # a new worker run: its old key is no longer its own
                self.dgram.run(msg.name, (body.get("pid"), body.get("started_s")))
            change = stream_change(msg.name, view.heartbeat(body, received_s), body)
            if change is not None:
                self._say(received_s, "camera", msg.name, *change)
                log.info(change[0])
            link = self._link(msg.name)  # the link's latency and loss, as the hub sees
            self.recorder.health({**body, "link": link}, received_s)
            self._publish(
                "health", msg.name, {**body, **view.seen_by_hub(), "lost": False, "link": link}
            )
        else:
            self.recorder.snapshot(body, received_s)
            self.lvc.send(frames)

    def _taken_stored(self) -> None:
        """A resumed session: each datagram camera's newest stored measurements taken, so that
        the first datagrams to this hub, which carry the ones before them, add nothing twice."""
        now = time.time()
        for camera, view in self.cameras.items():
            if not view.datagrams:
                continue
            rows = self.db.execute(
                "select seq, t_s from pair_measurements where session_id = ? and camera = ? "
                "order by t_s desc limit 64",
                [self.session_id, camera],
            ).fetchall()
            for seq, t_s in reversed(rows):
                view.take(int(seq), float(t_s), "store", now)

    def _took(self, camera: str, seq: int, t_s: float) -> None:
        """A measurement the catch-up recorded late: taken, so no datagram records it again."""
        view = self.cameras[camera]
        if view.datagrams:
            view.take(seq, t_s, "spool", time.time())

    def _link(self, camera: str) -> dict:
        link = self.catchup.link(camera)
        return link if self.dgram is None else {**link, **self.dgram.link(camera)}

    def _resend(self, frames: list[bytes]) -> None:
        """A catch-up request up the subscriber link to every worker (each answers only its
        own camera's); one that cannot go now is asked again later."""
        with contextlib.suppress(zmq.ZMQError):
            self.sub.send_multipart(frames, zmq.NOBLOCK)

    def _say(self, now: float, kind: str, camera: str, text: str, data=None) -> None:
        """A camera's event, at most EVENTS_PER_S of one kind a camera on average (a burst of
        EVENT_BURST): a hostile or broken peer cannot fill the store with events. The next one
        said tells how many were kept back."""
        tokens, last_s, held = self._event_budget.get((kind, camera), (EVENT_BURST, now, 0))
        tokens = min(EVENT_BURST, tokens + (now - last_s) * EVENTS_PER_S)
        if tokens < 1.0:
            self._event_budget[(kind, camera)] = (tokens, now, held + 1)
            self.stats.events_held += 1
            return
        if held:
            text = f"{text} ({held} more like it not recorded)"
            data = {**(data or {}), "suppressed": held}
        self._event_budget[(kind, camera)] = (tokens - 1.0, now, 0)
        self.recorder.event(now, kind, camera, text, data)

    def _decode_error(self, text: str, now: float) -> None:
        self.stats.decode_errors += 1
        self.stats.last_error = text
        if now - self._last_error_log_s > ERROR_LOG_EVERY_S:
            self._last_error_log_s = now
            self.recorder.event(
                now, "bad-message", "hub", text, {"count": self.stats.decode_errors}
            )
            log.warning("bad message (%d so far): %s", self.stats.decode_errors, text)

    def _publish(self, kind: str, name: str, body: dict) -> None:
        self.lvc.send(protocol.encode(kind, name, body))

    # ------------------------------------------------------------ time passing

    def tick(self, now: float) -> list[ConeState]:
        """Tracks the epochs no camera can add to any more (or past the deadline), watches the
        heartbeats, flushes the recorder when due."""
        states = self._track(now)
        if self._unlinked:
            self._relink_dropped(now)
        self.catchup.tick(now)
        if self.dgram is not None:
            for frames in self.dgram.asks(now):
                self._resend(frames)
        if any(view.lost for view in self.cameras.values()):
            self.recorder.hold_snapshots(now)  # what the other cameras see meanwhile
        for name, view in self.cameras.items():
            if view.goes_lost(now):
                text = f"camera {name}: no heartbeat for {now - view.last_heartbeat_s:.1f} s"
                self._say(now, "camera", name, text)
                log.warning(text)
                self._publish("health", name, view.lost_body(name, now))
        if self.recorder.writing:
            results = self.recorder.results()
        else:
            results = [self.recorder.flush()] if self.recorder.due() else []
        for result in results:
            self._stored(result, now)
        if self.setdown.due(now):
            self._window(now)
        if now - self._last_alarms_s >= ALARMS_EVERY_S:
            self._last_alarms_s = now
            try:
                self.alarms.evaluate(self.conditions(now), now)
            except Exception as exc:  # as a tracking error: counted, said, and the hub goes on
                self.stats.tracking_errors += 1
                self.stats.last_error = f"alarm rules failed: {exc!r}"[:500]
                if now - self._last_error_log_s > ERROR_LOG_EVERY_S:
                    self._last_error_log_s = now
                    self.recorder.event(now, "hub", "hub", self.stats.last_error)
                    log.exception("the alarm rules failed")
            if now - self._last_alarm_publish_s >= SESSION_EVERY_S:
                self._last_alarm_publish_s = now
                for alarm in self.alarms.alarms.values():
                    self._publish("alarm", alarm.id, alarm.body())
        if now - self._last_session_s >= SESSION_EVERY_S:
            self._last_session_s = now
            self._publish("session", "current", self.session_body(now))
        return states

    def _track(self, now: float) -> list[ConeState]:
        """The epochs no camera can add to any more, tracked: the cones' states, recorded and
        published."""
        groups = self.epochs.take(now, awaited(self.cameras, now))
        if not groups:
            return []
        out: list[ConeState] = []
        for group in groups:
            try:
                states = self.tracker.step(group)
            except Exception as exc:  # a bug or a value nobody foresaw must not stop the hub
                self.stats.tracking_errors += 1
                self.stats.last_error = f"tracking failed: {exc!r}"[:500]
                if now - self._last_error_log_s > ERROR_LOG_EVERY_S:
                    self._last_error_log_s = now
                    self.recorder.event(now, "hub", "hub", self.stats.last_error)
                    log.exception(
                        "tracking an epoch failed (%d so far)", self.stats.tracking_errors
                    )
                states = []
            for state in states:
                self.latest[state.cone] = (state, now)
                if state.cone in self.monitored:
                    self.heights[state.cone].append((now, state.travel_m))
                    if state.rejected:
                        self.rejections[state.cone].append((now, state.rejected))
                out.append(state)
                self.recorder.cone(state)
                self._publish("cone", state.cone, cone_body(state))
                self.setdown.track(state, now)
        self.stats.cone_states += len(out)
        return out

    def _window(self, now: float) -> None:
        """The set-down window and each cone's predictions: published and recorded; the
        predictor failing is a tracking error, counted and said, and the hub goes on."""
        try:
            body, rows = self.setdown.step(now)
        except Exception as exc:
            self.stats.tracking_errors += 1
            self.stats.last_error = f"prediction failed: {exc!r}"[:500]
            if now - self._last_error_log_s > ERROR_LOG_EVERY_S:
                self._last_error_log_s = now
                self.recorder.event(now, "hub", "hub", self.stats.last_error)
                log.exception("the set-down prediction failed")
            return
        self._publish("window", "topside", body)
        for t_s, cone, values, cells in rows:
            self.recorder.prediction(t_s, cone, values, cells)

    def _stored(self, result, now: float) -> None:
        """A flush's outcome: the store-write alarm's condition, and an event when writing
        fails and when it works again (landing once the store takes rows again), so the time
        the store could not be written shows in the data."""
        if result.error:
            self.stats.last_error = result.error
            if self.store_error is None:
                self._store_failed_s = now
                self.recorder.event(
                    now, "store", "hub", f"{result.error}: rows kept in memory",
                    {"pending": result.pending, "dropped": self.recorder.dropped},
                )  # fmt: skip
            if now - self._last_error_log_s > ERROR_LOG_EVERY_S:
                self._last_error_log_s = now
                log.error("%s (%d rows kept in memory)", result.error, result.pending)
        elif self.store_error is not None:
            failed_s = now - self._store_failed_s
            self.recorder.event(
                now, "store", "hub",
                f"store written again after {failed_s:.1f} s: the rows kept meanwhile are "
                f"recorded, {self.recorder.dropped} dropped in all",
                {"failed_s": failed_s, "written": result.written, "dropped": self.recorder.dropped},
            )  # fmt: skip
            log.info("store written again after %.1f s", failed_s)
        self.store_error = result.error

    # ------------------------------------------------------------ alarms

    def _near_bucket(self, cone: str) -> bool:
        """Whether a cone is within rules.LOWER_NEAR_M of its bucket (less 2σ), or not known:
        where a set-down's tolerance applies."""
        state = self.latest.get(cone, (None, None))[0]
        if state is None:
            return True
        (dx, dy), (sx, sy) = state.offset_m[:2], state.sigma_m[:2]
        return math.hypot(dx, dy) - 2.0 * math.hypot(sx, sy) <= rules.LOWER_NEAR_M

    def conditions(self, now: float) -> list[rules.Condition]:
        """Every alarm rule over what the hub knows now."""
        uptime = now - self.opened_s
        tolerance = {c.name: c.tolerance_m for c in self.site.cones}
        if now - self._last_calibrations_s > CALIBRATIONS_EVERY_S:  # one stored clears it
            self._last_calibrations_s = now
            self.site_info["calibrations"] = stored_calibrations(self.site, self.db)
        reporting = {
            name
            for name, view in self.cameras.items()
            if not view.lost and (view.health or {}).get("calib_size")
        }
        out = rules.calibration_conditions(self.site_info["calibrations"], reporting)
        for name, view in self.cameras.items():
            silent = None if view.last_heartbeat_s is None else now - view.last_heartbeat_s
            out += rules.camera_conditions(name, view.health, view.lost, silent, uptime)
            out += rules.id_conditions(name, *view.ids_in_view(now))
            out += rules.image_conditions(name, view.health)
            if not view.lost:
                ages = {pair: now - seen_s for pair, (*_, seen_s) in view.pairs.items()}
                out += rules.pair_conditions(name, view.health, self.watched.get(name, []), ages)
            for pair, (side_px, sigma_m, roll_deg, seen_s) in sorted(view.pairs.items()):
                if now - seen_s > LIVE_S or view.lost:
                    continue
                cone = self.cone_of.get(pair, "")
                tol = tolerance.get(cone, 0.15)
                if self._near_bucket(cone):  # the tolerance is the set-down's, not the approach's
                    out += rules.marker_size_conditions(name, pair, side_px, sigma_m, tol)
                out += rules.rotation_conditions(name, pair, roll_deg)
        for name, view in self.cameras.items():
            skew = min(view.skews) if len(view.skews) >= 5 else None  # the least delayed
            out += rules.host_conditions(name, skew, view.restarted_s, now)
        for cone in sorted(self.monitored):
            state, seen = self.latest.get(cone, (None, None))
            age = None if seen is None else now - seen
            tol = tolerance.get(cone, 0.15)
            out += rules.cone_conditions(
                cone, state, age, tol, uptime, self.descent_mps(cone, now),
                self.setdown.next_window_words(now),
            )  # fmt: skip
            recent = self.rejections[cone]
            while recent and now - recent[0][0] > rules.JUMP_WINDOW_S:
                recent.popleft()
            counts: dict[str, tuple[int, float, float]] = {}  # camera -> (n, first, last)
            for t, cams in recent:
                for cam in cams:
                    n, first, _ = counts.get(cam, (0, t, t))
                    counts[cam] = (n + 1, first, t)
            spans = {cam: (n, last - first) for cam, (n, first, last) in counts.items()}
            out += rules.jump_conditions(cone, spans)
        out += rules.system_conditions(self.store_error, self.recorder.dropped)
        out += rules.security_conditions(self.refused, now)
        out += rules.control_conditions(self.control_refused, now)
        out += rules.handover_conditions(self.recent_handovers, now)
        out += drone_conditions(self.drones, now)
        if now - self._last_disk_s > DISK_EVERY_S:
            self._last_disk_s = now
            try:
                usage = shutil.disk_usage(self.store_path.parent)
                self._disk = (usage.free, usage.total)
            except OSError:
                self._disk = (None, None)
        out += rules.disk_conditions(*self._disk, self.store_rate_bps())
        fresh = [s for s, seen in self.latest.values() if now - seen <= rules.CONE_LOST_S]
        if fresh:
            newest = max(fresh, key=lambda s: s.t_s)
            heading = newest.heading_deg if math.isfinite(newest.heading_deg) else None
            lowest = min(s.clearance_m for s in fresh)
            out += rules.heading_conditions(heading, self.reach_m, self.min_tolerance_m, lowest)
        return out

    def _refused(self, msg: dict, endpoint: str, now: float) -> None:
        """A failed CURVE handshake on the subscriber: an unlisted key, or a worker without
        --keys. An event when a peer first fails (again after a minute of quiet: a refused
        peer is retried every moment), and the key-refused alarm while it goes on."""
        self.stats.handshakes_refused += 1
        keys = []
        while self.auth is not None and self.auth.refused:
            keys.append(self.auth.refused.popleft()[1])  # the keys ZAP turned away
        camera = self.endpoint_camera.get(endpoint)
        who = f"camera {camera}" if camera else endpoint
        if msg["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            why = "its key is not listed" + (f" ({keys[-1]})" if keys else "")
        elif msg["event"] == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL or (
            msg.get("value") == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH
        ):  # a plain peer hangs up on the CURVE greeting
            why = "it broke off the handshake (a worker without --keys, or another hub's key)"
        else:
            why = f"the handshake failed (ZMTP error {msg.get('value', 0):#x})"
        last = self.refused.get(who, (-math.inf, ""))[0]
        if now - last > rules.REFUSED_SHOWN_S:
            self.recorder.event(
                now, "security", "hub", f"refused {who} ({endpoint}): {why}",
                {"endpoint": endpoint, "event": msg["event"], "value": msg.get("value")},
            )  # fmt: skip
            log.warning("refused %s (%s): %s", who, endpoint, why)
        self.refused[who] = (now, why)

    def descent_mps(self, cone: str, now: float) -> float | None:
        """How fast a monitored cone surely came down over the last DESCENT_S: the slope of a
        line through its heights less three of its standard errors, so a noisy cone (one
        camera on small markers, values held and reset) does not make a descent; None with
        less than half of that tracked."""
        heights = self.heights[cone]
        while heights and now - heights[0][0] > DESCENT_S:
            heights.popleft()
        if len(heights) < 3 or heights[-1][0] - heights[0][0] < DESCENT_S / 2:
            return None
        t, z = np.array(heights).T
        t = t - t[-1]
        (slope, intercept), cov = np.polyfit(t, z, 1, cov="unscaled")
        scatter = float(np.sum((z - slope * t - intercept) ** 2)) / max(len(t) - 2, 1)
        sigma = math.sqrt(max(float(cov[0, 0]) * scatter, 0.0))
        return -float(slope) - DESCENT_SIGMAS * sigma  # surely coming down at least this fast

    def _handover(self, h, now: float) -> None:
        item = {"pair": h.pair, "from": h.from_camera, "to": h.to_camera, "t_s": h.first_s,
                "gap_s": h.gap_s, "received_s": now}  # fmt: skip
        self.recent_handovers.append(item)
        text = (
            f"pair {h.pair} handed over from {h.from_camera} to {h.to_camera}: gap {h.gap_s:.2f} s"
        )
        self._say(now, "handover", h.to_camera, text, item)
        log.info(text)

    def _alarm_transition(self, t: Transition, alarm: Alarm) -> None:
        self.recorder.alarm(t)
        body = alarm.body()
        if t.what == "normal":
            body = {**body, "state": "cleared", "acked": True}
        self._publish("alarm", alarm.id, body)
        if t.what == "raised":
            log.warning("alarm %s: %s", alarm.id, alarm.text)

    def _alarm_changed(self, alarm: Alarm) -> None:
        """Held (clearing in N s) or back within its off delay: published at once, no row."""
        self._publish("alarm", alarm.id, alarm.body())

    def _control(self) -> None:
        """A console's request on the control socket: acknowledge or shelve an alarm, from the
        operator its key names (--keys) or the OS user of its process; one the hub cannot
        name is refused, counted, and a security event."""
        try:
            frames = self.control.recv_multipart(zmq.NOBLOCK, copy=False)
        except zmq.Again:
            return
        now = time.time()
        if self.operators is not None:
            operator = self.operators.operator(frames[-1])
        else:
            operator = local_operator(frames[-1])
        if operator is None:
            peer = frames[-1].get("Peer-Address") or "a peer"
            self._control_refusal(now, peer, "the hub cannot tell who sent it")
        self.control.send(self.requests.answer([f.bytes for f in frames], now, operator))

    def _control_refused(self, now: float) -> None:
        """A failed CURVE handshake on the control socket: a key that is not an operator's."""
        while True:
            try:
                event = recv_monitor_message(self.control_links, zmq.NOBLOCK)
            except zmq.Again:
                return
            keys = []
            while self.operators is not None and self.operators.refused:
                keys.append(self.operators.refused.popleft()[1])
            why = "its key is not an operator's" + (f" ({keys[-1]})" if keys else "")
            if event["event"] != zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                why = "it broke off the CURVE handshake (a console without an operator key?)"
            self._control_refusal(now, "a console", why)

    def _control_refusal(self, now: float, who: str, why: str) -> None:
        self.stats.control_refused += 1
        last = self.control_refused.get(who, (-math.inf, ""))[0]
        self.control_refused[who] = (now, why)
        if now - last > rules.REFUSED_SHOWN_S:
            self.recorder.event(
                now, "security", "hub", f"refused a control request from {who}: {why}",
                {"count": self.stats.control_refused},
            )  # fmt: skip
            log.warning("refused a control request from %s: %s", who, why)

    def session_body(self, now: float) -> dict:
        """The session message consoles get once a second: the store, the counts, the links."""
        try:
            size = sum(
                Path(f"{self.store_path}{s}").stat().st_size
                for s in ("", "-wal")
                if Path(f"{self.store_path}{s}").exists()
            )
        except OSError:
            size = -1
        if size >= 0:
            self._sizes.append((now, size))
        return {
            "session": self.session_id,
            "resumed": self.resumed,
            "recording": True,
            "t_s": now,
            "started_s": self.started_s,
            **self.site_info,
            "control": self.control_endpoint,
            "curve": None
            if self.auth is None
            else {
                "workers": self.auth.listed(),
                "operators": [] if self.operators is None else self.operators.listed(),
            },
            "drone_flight_min": self.flight_min,
            "drones": {c: t.body(now) for c, t in self.drones.items()},
            "handovers": list(self.recent_handovers),
            "rows_written": self.recorder.written,
            "rows_pending": self.recorder.pending_rows,
            "rows_dropped": self.recorder.dropped,
            "store_bytes": size,
            "store_bytes_per_h": self.store_rate_bps() * 3600.0,
            "disk_free_bytes": self._disk[0],
            "store": str(self.store_path),
            "received": self.stats.received,
            "decode_errors": self.stats.decode_errors,
            "late": self.stats.late,
            "tracking_errors": self.stats.tracking_errors,
            "relinks": self.stats.relinks,
            "handshakes_refused": self.stats.handshakes_refused,
            "control_refused": self.stats.control_refused,
            "subscriptions_refused": self.lvc.refused,
            "last_error": self.stats.last_error,
            "lost_messages": {k: v.lost_messages for k, v in self.cameras.items()},
            "links": {c: self._link(c) for c in self.cameras},
            "datagrams": None if self.dgram is None else self.dgram.bound,
            "datagrams_refused": 0 if self.dgram is None else self.dgram.bad,
            "stale_messages": {k: v.stale for k, v in self.cameras.items()},
            "impostors": self.stats.impostors,
            "implausible": self.stats.implausible,
            "events_held": self.stats.events_held,
        }

    def store_rate_bps(self) -> float:
        """How fast the store grows, over the last two minutes."""
        if len(self._sizes) < 2:
            return 0.0
        (t0, s0), (t1, s1) = self._sizes[0], self._sizes[-1]
        return max(0.0, (s1 - s0) / (t1 - t0)) if t1 > t0 else 0.0

    def status_line(self) -> str:
        """One line of where the hub stands, for its log."""
        return (
            f"session {self.session_id}: {self.recorder.written} rows, "
            f"{self.stats.decode_errors} bad messages"
        )

    def close(self, end: bool = False, sockets: bool = True) -> None:
        """Writes what the recorder holds and the hub's last word, and lets the store, the
        sockets (unless told not to) and the lock go. end: the session ends too (its ended_s
        set, "hub stopped: session ended"), so the next hub starts a new one; else it resumes
        this one."""
        self.recorder.stop_writer()
        for _ in range(3):
            if not self.recorder.flush().error:
                break
            time.sleep(0.2)
        text = "hub stopped: session ended" if end else "hub stopped"
        self.recorder.event(time.time(), "hub", "hub", text)
        result = self.recorder.flush()
        if end:
            try:
                end_session(self.db, self.session_id)
            except sqlite3.Error as exc:
                log.error("session %d could not be ended (%s): the next hub resumes it",
                          self.session_id, exc)  # fmt: skip
            else:
                log.info(
                    "session %d ended: %d rows recorded, %d dropped%s", self.session_id,
                    self.recorder.written, self.recorder.dropped,
                    f", {result.pending} not written ({result.error})" if result.error else "",
                )  # fmt: skip
        else:
            log.info("hub stopped: session %d stays open", self.session_id)
        self.db.conn.close()  # the record first: nothing a socket's close does can cost it
        if sockets:
            self._close_sockets()
        self.lock.release()


def log_to_stderr(level: str = "INFO") -> None:
    """The hub's log on stderr (journald keeps it under systemd, with its own time stamps)."""
    handler = logging.StreamHandler(sys.stderr)
    stamp = "" if os.environ.get("JOURNAL_STREAM") else "%(asctime)s "
    handler.setFormatter(logging.Formatter(stamp + "%(levelname)s %(name)s: %(message)s"))
    top = logging.getLogger("topside")
    top.handlers[:] = [handler]
    top.setLevel(level.upper())


def _named_as(address: str, named: list[str]) -> str:
    """The endpoint of `named` (tcp://HOST:PORT) whose host resolves to address's (tcp://IP:PORT),
    else address itself."""
    try:
        host, port = address.removeprefix("tcp://").rsplit(":", 1)
    except ValueError:
        return address
    host = host.strip("[]")
    for endpoint in named:
        if not endpoint.startswith("tcp://") or not endpoint.endswith(f":{port}"):
            continue
        name = endpoint.removeprefix("tcp://").rsplit(":", 1)[0].strip("[]")
        try:
            infos = socket.getaddrinfo(name, int(port), type=socket.SOCK_STREAM)
        except (OSError, ValueError, UnicodeError):
            continue
        if any(info[4][0] == host for info in infos):
            return endpoint
    return address


def run_hub(site: Site, store, log_level: str = "INFO", **kw) -> int:
    """`topside hub`: runs until SIGTERM or SIGINT (or --seconds), then flushes, ends the
    session and exits 0; one that cannot start says why in one line and exits 2."""
    log_to_stderr(log_level)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # A file-size limit (ulimit -f, systemd LimitFSIZE=) must fail the store's writes with
    # EFBIG, which the recorder keeps rows through and the store-write alarm tells of, rather
    # than kill the hub with SIGXFSZ.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    seconds = kw.pop("seconds", None)
    try:
        hub = Hub(site, store, **kw)
    except (HubError, StoreLockedError) as exc:
        print(f"topside hub: {exc}", file=sys.stderr)
        return 2
    # The process exits without closing its sockets: closing a CURVE server socket while a
    # peer's handshake is under way (a refused key is retried some 7 times a second) aborts in
    # libzmq 4.3.5 (zap_client.cpp:50). 2 of 40 hubs stopped beside a stranger's key did so,
    # after the session had ended and the store was closed; the exit status said SIGABRT.
    code = 0
    try:
        hub.run(stop, seconds=seconds, close_sockets=False)
    except BaseException:  # run() has closed the record; say what failed, exit non-zero
        log.exception("the hub failed")
        code = 1
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
