"""The worker process: one camera's frames -> `meas.CAMERA`, `snap.CAMERA` and `health.CAMERA`
over ZeroMQ.

`topside worker --camera ID --site FILE`. A grabbing thread opens the camera's source and hands
frames over one slot (a live source overwrites it, so latency does not build up; a file read
fast waits for it, so every frame is measured); the main loop measures each frame with
CameraMeasurer.measure, publishes it, once a second publishes it annotated (worker/snapshot.py),
and sends a heartbeat at least every second whatever the source does. Sources fail, workers
don't: a lost source is reopened with back-off, a bad frame is counted and skipped, and only
SIGTERM/SIGINT end the process (exit 0).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zmq

from db import software_version
from db.calibration import Calibration, CalibrationError, camera_calibration
from db.errors import TopsideError
from db.site import SITE_ENV, Camera, Site, camera_endpoint
from db.sitefile import SiteError, parse_site
from worker.datagram import DatagramSender
from worker.detect import to_gray
from worker.health import STALL_S, Health, image_stats, marker_side_px, one_line, source_state
from worker.measure import CORNERS, METHODS, CameraMeasurer, warm_up
from worker.notify import Notifier, watchdog_interval_s
from worker.protocol import HEARTBEAT_S, ProtocolError, decode, encode, pair_body, replay_body
from worker.security import KeysError, secure_worker
from worker.snapshot import SNAPSHOT_S, annotate, fitted, snapshot_body
from worker.sources import (
    RATES,
    EndOfSource,
    Frame,
    LiveSource,
    SourceError,
    check_image,
    live_source,
    parse_source,
)
from worker.spool import Spool

BACKOFF_START_S = 0.5
BIND_WAIT_S = 5.0  # a port in use is tried again this long before the worker gives up
BACKOFF_MAX_S = 2.0  # a lost camera is tried this often: back within seconds of its return
POLL_S = 0.1  # the main loop looks at the stop flag at least this often
LINGER_MS = 200  # on exit, queued messages get this long to leave: SIGTERM to exit < 1 s
JOIN_S = 0.3
MAX_SUBSCRIPTION_BYTES = 1024  # a subscription is a topic prefix (at most 128 bytes) and a flag
# Messages queued for one subscriber before the newest are dropped (30 s of frames at 30 fps):
# a subscriber that stops reading costs a bounded amount of memory, never all of it.
SEND_HWM = 1000
RECV_HWM = 100  # subscriptions queued unread; a peer sending more is not read faster
SNAPSHOT_LINK_SHARE = 0.5  # on a slow link a snapshot takes at most this share of a frame's time
# A link that carries nothing (a radio link down) is dropped after this and connected anew
# when it is back, rather than left to TCP's back-off; what it missed is in the spool.
LINK_PING_MS, LINK_TIMEOUT_MS = 1000, 5000


class WorkerError(TopsideError):
    """A configuration the worker cannot start with; printed as one line, exit code 2."""


@dataclass(frozen=True)
class WorkerConfig:
    site: Site
    camera: Camera
    calibration: Calibration
    source_uri: str
    endpoint: str
    connect: bool  # True: connect to a hub's bound SUB; False: bind our PUB
    rate: str | None = None  # real or fast: overrides the URI's ?rate=
    loop: bool = False
    method: str = "joint"
    corners: str = "edges"
    track: bool = False
    keys: Path | None = None  # CURVE: this camera's secret key and the hub's public key


def load_config(args: argparse.Namespace) -> WorkerConfig:
    """The worker's configuration from its command line; raises WorkerError (one line)."""
    path = args.site or os.environ.get(SITE_ENV)
    if not path:
        raise WorkerError(f"name the site file with --site FILE or ${SITE_ENV}")
    try:
        site = parse_site(path)
    except SiteError as exc:
        first = str(exc.problems[0]) if exc.problems else str(exc)
        more = f" (and {len(exc.problems) - 1} more)" if len(exc.problems) > 1 else ""
        raise WorkerError(f"{first}{more}: run `topside site check {path}`") from None
    try:
        camera = site.camera(args.camera)
    except KeyError as exc:
        raise WorkerError(str(exc).strip("'\"")) from None
    try:
        calibration = camera_calibration(site, camera)
    except CalibrationError as exc:
        raise WorkerError(one_line(exc)) from None
    if args.connect:
        endpoint, connect = args.connect, True
    else:
        endpoint, connect = args.endpoint or camera_endpoint(site, camera), False
    return WorkerConfig(
        site=site,
        camera=camera,
        calibration=calibration,
        source_uri=args.source or camera.source,
        endpoint=endpoint,
        connect=connect,
        rate=args.rate,
        loop=args.loop,
        method=args.method,
        corners=args.corners,
        track=args.track,
        keys=args.keys,
    )


# ---------------------------------------------------------------- grabbing


class FrameSlot:
    """One frame between the grabbing thread and the main loop.

    keep_newest: a new frame replaces one not yet taken (counted in dropped), as a camera's
    frames would be lost; otherwise put() waits until the frame is taken (a file read fast)."""

    def __init__(self, keep_newest: bool):
        self.keep_newest = keep_newest
        self.dropped = 0
        self._frame: Frame | None = None
        self._cond = threading.Condition()

    def put(self, frame: Frame, stop: threading.Event) -> bool:
        with self._cond:
            if self.keep_newest:
                if self._frame is not None:
                    self.dropped += 1
            else:
                while self._frame is not None and not stop.is_set():
                    self._cond.wait(POLL_S)
                if stop.is_set():
                    return False
            self._frame = frame
            self._cond.notify_all()
            return True

    def take(self, timeout_s: float) -> Frame | None:
        with self._cond:
            if self._frame is None and timeout_s > 0:
                self._cond.wait(timeout_s)
            frame, self._frame = self._frame, None
            if frame is not None:
                self._cond.notify_all()
            return frame


class Grabber(threading.Thread):
    """Opens the source, reads it into the slot, reopens it with back-off when it is lost.

    state: opening, live, reconnecting, failed (retrying cannot help), ended (a file, no --loop).
    The main loop reads state, last_error and the counters; only this thread writes them."""

    def __init__(
        self, source: LiveSource, slot: FrameSlot, stop: threading.Event, loop: bool
    ) -> None:
        super().__init__(name="grabber", daemon=True)
        self.source = source
        self.slot = slot
        self.stop = stop
        self.loop = loop
        self.gate = threading.Event()  # frames are read once it is set
        self.attempted = threading.Event()  # the first opening has been tried
        self.state = "opening"
        self.last_error: str | None = None
        self.errors = 0  # how many errors so far: the main loop sees a new one by this
        self.reconnects = 0  # openings that followed a lost source
        self.count = 0  # frames read
        self.last_read_s: float | None = None  # time.monotonic() of the last frame read

    def _error(self, text: str) -> None:
        self.last_error = one_line(text)
        self.errors += 1

    def run(self) -> None:
        delay = BACKOFF_START_S
        segment = 0
        lost = False
        while not self.stop.is_set():
            error, permanent = self._open()
            self.attempted.set()
            if error is None and lost:
                self.reconnects += 1
            lost = error is not None
            if error is None:
                while not self.gate.wait(POLL_S):  # a file read fast waits for a subscriber
                    if self.stop.is_set():
                        break
                error, read = self._read(segment)
                self._close()
                segment += 1  # a new measurer for each opening: old pose priors mean nothing
                if self.stop.is_set():
                    return
                if read:
                    delay = BACKOFF_START_S
                if error is None:  # the file ended
                    if self.loop:
                        continue
                    self.state = "ended"
                    return
                lost = True
            self._error(error)
            if permanent:
                self.state = "failed"
                return
            self.state = "reconnecting"
            self.stop.wait(delay)
            delay = min(2 * delay, BACKOFF_MAX_S)

    def _open(self) -> tuple[str | None, bool]:
        """(error or None, whether retrying cannot help)."""
        try:
            self.source.open()
        except SourceError as exc:
            return str(exc), exc.permanent
        except Exception as exc:  # a source must never take the worker down
            return f"opening the source: {type(exc).__name__}: {exc}", False
        return None, False

    def _read(self, segment: int) -> tuple[str | None, bool]:
        """Reads until stopped, lost (error) or ended (None); and whether any frame came."""
        read = False
        try:
            while not self.stop.is_set():
                t_s, image = self.source.read()
                self.last_read_s = time.monotonic()
                self.state = "live"
                read = True
                self.slot.put(Frame(self.count, t_s, image, segment), self.stop)
                self.count += 1
        except EndOfSource:
            return None, read
        except SourceError as exc:
            return str(exc), read
        except Exception as exc:
            return f"reading the source: {type(exc).__name__}: {exc}", read
        return None, read

    def _close(self) -> None:
        try:
            self.source.close()
        except Exception as exc:
            self._error(f"closing the source: {type(exc).__name__}: {exc}")

    @property
    def dropped(self) -> int:
        return self.slot.dropped + int(getattr(self.source, "skipped", 0))


# ---------------------------------------------------------------- the worker


class Worker:
    def __init__(self, config: WorkerConfig, stop: threading.Event, log=None):
        self.config = config
        self.stop = stop
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))
        self.epoch_s = time.monotonic()
        cam, calib = config.camera, config.calibration
        self.calib_size = (calib.width_px, calib.height_px)
        self.measurer = self._new_measurer()
        self.health = Health(
            camera=cam.id,
            source=config.source_uri,
            markers_expected=sorted(self.measurer.expected_ids),
            calib_size=self.calib_size,
            host=socket.gethostname(),
            pid=os.getpid(),
            started_s=time.time(),
            version=software_version(),
        )
        self.meas_seq = 0
        self.spool = Spool()  # the meas bodies published, for a hub that missed them
        self.snap_seq = 0  # snapshots count apart from measurements (the hub counts per kind)
        self.snap_due_s: float | None = None  # capture time from which the next is taken
        self.site_pairs = {p.id: p for p in config.site.pairs}
        self.segment = 0
        self.notifier = Notifier()
        self.fast = False
        self.subscribed = False
        # the measurements also as datagrams, to the hubs that ask (site: datagrams = true)
        self.datagrams = DatagramSender(cam.id) if cam.datagrams else None

    def _new_measurer(self) -> CameraMeasurer:
        c = self.config
        return CameraMeasurer(
            c.site, c.camera, c.calibration, c.method, c.corners, tracking=c.track
        )

    def _open_socket(self, ctx: zmq.Context) -> zmq.Socket:
        c = self.config
        # XPUB is a PUB that also hears subscriptions: a file read fast waits for the first.
        sock = ctx.socket(zmq.XPUB)
        sock.setsockopt(zmq.LINGER, LINGER_MS)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_SUBSCRIPTION_BYTES)  # all a subscriber sends
        sock.setsockopt(zmq.SNDHWM, SEND_HWM)
        sock.setsockopt(zmq.RCVHWM, RECV_HWM)
        sock.setsockopt(zmq.HEARTBEAT_IVL, LINK_PING_MS)
        sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, LINK_TIMEOUT_MS)
        if c.keys is not None:
            try:
                secure_worker(sock, c.keys, c.camera.id)
            except KeysError as exc:
                sock.close(0)
                raise WorkerError(f"{exc}; --keys DIR") from None
        try:
            if c.connect:
                sock.connect(c.endpoint)
            else:
                self._bind(sock, c.endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            how = "connect to" if c.connect else "bind"
            hint = (
                "is another worker for this camera running? free the port or pass --endpoint"
                if exc.errno == zmq.EADDRINUSE
                else "check the endpoint (tcp://HOST:PORT) and that the address is this host's"
            )
            raise WorkerError(f"cannot {how} {c.endpoint} ({exc.strerror}): {hint}") from None
        return sock

    def _bind(self, sock: zmq.Socket, endpoint: str) -> None:
        """Binds, waiting out a port held for a moment (the old process of a restart not yet
        gone, another program's passing connection); still taken after BIND_WAIT_S: raises."""
        deadline = time.monotonic() + BIND_WAIT_S
        while True:
            try:
                sock.bind(endpoint)
                return
            except zmq.ZMQError as exc:
                if exc.errno != zmq.EADDRINUSE or time.monotonic() > deadline:
                    raise
                self.log(f"worker {self.config.camera.id}: {endpoint} is taken, waiting")
                time.sleep(0.5)

    def run(self) -> int:
        c = self.config
        warm_up()  # before ready: a compile would stall the first markers' frames
        try:
            spec = parse_source(c.source_uri)
            source = live_source(
                spec,
                c.site.path.parent,
                camera_id=c.camera.id,
                calib_size_px=self.calib_size,
                rate=c.rate,
                epoch_s=self.epoch_s,
            )
        except SourceError as exc:
            spec, source = None, None
            self.health.record_error(str(exc))
        ctx = zmq.Context()
        try:
            sock = self._open_socket(ctx)
        except WorkerError:
            ctx.term()
            raise
        how = "connected to" if c.connect else "bound to"
        self.log(f"worker {c.camera.id}: publishing {how} {c.endpoint}, source {c.source_uri}")
        grabber = None
        if source is not None:
            slot = FrameSlot(keep_newest=source.keep_newest)
            loop = c.loop or spec.options.get("loop") in ("1", "true", "yes")
            grabber = Grabber(source, slot, self.stop, loop=loop)
            self.fast = not source.keep_newest
            if not self.fast:
                grabber.gate.set()
            grabber.start()
        try:
            self._loop(sock, grabber)
        finally:
            self.stop.set()
            self.notifier.stopping()
            if grabber is not None:
                grabber.join(JOIN_S)
            sock.close(LINGER_MS)
            ctx.term()
            if self.datagrams is not None:
                self.datagrams.close()
            self.notifier.close()
        self.log(f"worker {c.camera.id}: stopped after {self.health.frames} frames")
        return 0

    def _status(self, now: float, state: str) -> str:
        text = self.health.status_line(now, state)
        if self.fast and not self.subscribed:
            text += "; --rate fast: waiting for a subscriber"
        return text

    def _state(self, grabber: Grabber | None, now: float) -> str:
        if grabber is None:
            return "failed"
        return source_state(grabber.state, grabber.last_read_s, now)

    def _loop(self, sock: zmq.Socket, grabber: Grabber | None) -> None:
        watchdog_s = watchdog_interval_s(1.0)
        next_beat = next_dog = time.monotonic()
        ready = False
        errors_seen = 0
        last_state = None
        while not self.stop.is_set():
            now = time.monotonic()
            wait = min(next_beat, next_dog) - now
            frame = None
            if grabber is not None:
                frame = grabber.slot.take(max(0.0, min(wait, POLL_S)))
            else:
                self.stop.wait(max(0.0, min(wait, POLL_S)))
            self._subscriptions(sock, grabber)
            if frame is not None:
                self._process(sock, frame)
            now = time.monotonic()
            state = self._state(grabber, now)
            if grabber is not None:
                self.health.dropped = grabber.dropped
                self.health.reconnects = grabber.reconnects
                if grabber.errors != errors_seen:
                    errors_seen = grabber.errors
                    if grabber.last_error != self.health.last_error and state == last_state:
                        self.log(f"worker {self.config.camera.id}: {state}: {grabber.last_error}")
                    self.health.record_error(grabber.last_error or "")
            if state != last_state:
                if state == "stalled":
                    self.health.record_error(f"no frame from the source for over {STALL_S:g} s")
                error = self.health.last_error if state != "live" else None
                error = f": {error}" if error else ""
                self.log(f"worker {self.config.camera.id}: {state}{error}")
                if ready:
                    self.notifier.status(self._status(now, state))
                last_state = state
            if not ready and (grabber is None or grabber.attempted.is_set()):
                self.notifier.ready(self._status(now, state))
                ready = True
            if now >= next_beat:
                self.health.spool = self.spool.health()
                if self.datagrams is not None:
                    self.health.spool |= self.datagrams.health()
                body = self.health.body(now, time.time(), state)
                self._send(sock, encode("health", self.config.camera.id, body))
                next_beat = max(next_beat + HEARTBEAT_S, now + HEARTBEAT_S / 2)
            if now >= next_dog:
                self.notifier.watchdog(self._status(now, state))
                next_dog = now + watchdog_s

    def _subscriptions(self, sock: zmq.Socket, grabber: Grabber | None) -> None:
        """Drains XPUB's subscription messages (the first opens a fast file's gate) and the
        hubs' requests: resend (answered from the spool), dgram (datagrams asked for)."""
        while True:
            try:
                parts = sock.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            frames = [p.bytes for p in parts]
            if len(frames) == 1 and frames[0][:1] == b"\x01":
                self.subscribed = True
                if grabber is not None:
                    grabber.gate.set()
            elif len(frames) == 2:
                self._request(sock, frames, parts[0])

    def _request(self, sock: zmq.Socket, frames: list[bytes], first: zmq.Frame) -> None:
        """A hub's request (for this camera; other cameras' are not ours). resend: what the
        spool has of the range, one batch (the hub asks for the rest). dgram: datagrams to
        the asking link's peer at the port it names, and this run's key in answer."""
        try:
            msg = decode(frames)
        except ProtocolError as exc:
            self.health.record_error(f"a request from a hub: {exc}")
            return
        cam = self.config.camera.id
        if msg.name != cam:
            return
        if msg.kind == "resend":
            answer = self.spool.answer(msg.body["from_seq"], msg.body["to_seq"])
            self._send(sock, encode("replay", msg.name, replay_body(msg.name, answer)))
        elif msg.kind == "dgram":
            if self.datagrams is None:
                self.health.record_error(
                    "a hub asked for datagrams; this camera has none in the site file "
                    "(datagrams = true under its [[camera]])"
                )
                return
            try:
                peer = first.get("Peer-Address")
            except zmq.ZMQError:
                peer = ""
            why = self.datagrams.asked(peer, msg.body["port"], msg.body["nonce"], time.monotonic())
            if why is not None:
                self.health.record_error(f"datagrams: {why}")
                return
            key = {"camera": cam, "key": self.datagrams.key, "pid": self.health.pid,
                   "started_s": self.health.started_s}  # fmt: skip
            self._send(sock, encode("dkey", cam, key))

    def _send(self, sock: zmq.Socket, frames: list[bytes]) -> None:
        # zmq.Again: no peer can take it now; a subscriber that is behind loses messages
        with contextlib.suppress(zmq.Again):
            sock.send_multipart(frames, zmq.NOBLOCK)

    def _process(self, sock: zmq.Socket, frame: Frame) -> None:
        now = time.monotonic()
        image = frame.image
        size = None
        if hasattr(image, "shape") and len(image.shape) >= 2:
            size = (int(image.shape[1]), int(image.shape[0]))
        problem = check_image(image, self.calib_size)
        if problem is not None:
            self.health.record_bad_frame(now, f"frame {frame.index}: {problem}", size)
            return
        if frame.segment != self.segment:
            self.measurer = self._new_measurer()  # old pose priors mean nothing after a reopen
            self.segment = frame.segment
        t0 = time.perf_counter()
        try:
            result = self.measurer.measure(image, frame.t_s, frame.index)
            body = meas_body(self.config.camera.id, self.meas_seq, frame, result)
            frames = encode("meas", self.config.camera.id, body)
        except Exception as exc:  # a frame that breaks the measurement must not stop the rest
            text = f"frame {frame.index}: measure failed: {type(exc).__name__}: {exc}"
            self.health.record_bad_frame(now, text, size)
            return
        self._send(sock, frames)
        if self.datagrams is not None:
            self.datagrams.send(frames[1], time.monotonic())
        self.spool.add(self.meas_seq, frame.t_s, frames[1])
        self.meas_seq += 1
        proc_ms = 1000.0 * (time.perf_counter() - t0)
        record_measured(self.health, time.monotonic(), proc_ms, size, frame, result)
        if self.snap_due_s is None or frame.t_s >= self.snap_due_s:
            self._snapshot(sock, frame, result)

    def _snapshot(self, sock: zmq.Socket, frame: Frame, result) -> None:
        """The frame, annotated, as `snap.CAMERA`: the first frame of every second of capture
        time (after a gap, the next second starts at the frame that ended it)."""
        due = self.snap_due_s
        late = due is None or frame.t_s >= due + SNAPSHOT_S
        self.snap_due_s = frame.t_s + SNAPSHOT_S if late else due + SNAPSHOT_S
        t0 = time.perf_counter()
        try:
            image, jpeg = fitted(
                lambda width_px: annotate(
                    frame.image,
                    result.detections,
                    result.pairs,
                    self.site_pairs,
                    self.measurer.expected_ids,
                    max_width_px=width_px,  # MAX_WIDTH_PX: a full-width camera view's
                ),
                self._snapshot_budget_bytes(),
            )
            body = snapshot_body(
                self.config.camera.id, self.snap_seq, frame.t_s, frame.index, image, jpeg
            )
            frames = encode("snap", self.config.camera.id, body)
        except Exception as exc:  # a snapshot that fails must not stop the measurements
            self.health.record_error(
                f"frame {frame.index}: snapshot failed: {type(exc).__name__}: {exc}"
            )
            return
        self._send(sock, frames)
        self.snap_seq += 1
        self.health.record_snapshot(1000.0 * (time.perf_counter() - t0))

    def _snapshot_budget_bytes(self) -> float | None:
        """On a slow link (the site's link_kbps): what passes it in half the time between
        two frames, so the next measurement does not wait behind the snapshot."""
        kbps = self.config.camera.link_kbps
        if kbps is None:
            return None
        fps = max(self.health.fps(time.monotonic()), 1.0)
        return kbps * 1000.0 / 8.0 * SNAPSHOT_LINK_SHARE / fps


def meas_body(camera: str, seq: int, frame: Frame, result) -> dict:
    """The `meas.CAMERA` body of one frame's worker.measure.FrameResult."""
    return {
        "camera": camera,
        "seq": seq,
        "frame": frame.index,
        "t_s": frame.t_s,
        "pairs": [pair_body(m) for m in result.pairs],
        "unknown_ids": [int(i) for i in result.unknown_ids],
        "foreign_ids": [int(i) for i in result.foreign_ids],
        "duplicate_ids": [int(i) for i in result.duplicate_ids],
    }


def record_measured(
    health: Health, now_s: float, proc_ms: float, size, frame: Frame, result
) -> None:
    """What a measured frame tells the heartbeat: its markers, pairs and reprojection, and
    (once a second) the image statistics of its grey frame."""
    marker_px = {int(d.marker_id): marker_side_px(d.corners_px) for d in result.detections}
    reproj = [float(m.reproj_px) for m in result.pairs]
    pairs = tuple(m.pair for m in result.pairs)
    health.record_frame(now_s, proc_ms, size, frame.t_s, marker_px, reproj, pairs)
    if health.image_due(now_s):
        health.record_image(now_s, image_stats(to_gray(frame.image)))


# ---------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera", required=True, metavar="ID", help="camera id of the site")
    parser.add_argument(
        "--site", type=Path, metavar="FILE", help=f"the site TOML file (default ${SITE_ENV})"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--endpoint",
        metavar="ENDPOINT",
        help="bind the PUB socket here (default: the camera's endpoint in the site, else "
        "tcp://127.0.0.1:5601 + the camera's index)",
    )
    where.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="connect the PUB socket to a hub's bound SUB at ENDPOINT instead of binding",
    )
    parser.add_argument(
        "--source",
        metavar="URI",
        help="read this source instead of the site's: /dev/videoN, usb:N, file:PATH "
        "(relative to the site file), rtsp://..., sim://SCENARIO?model=thesis&fps=30&seed=0",
    )
    parser.add_argument(
        "--rate",
        choices=RATES,
        help="a video file at its real rate (default) or as fast as it can be measured; "
        "fast waits for the first subscriber, so none of the recording is lost",
    )
    parser.add_argument("--loop", action="store_true", help="start a video file over at its end")
    parser.add_argument(
        "--keys",
        type=Path,
        metavar="DIR",
        help="CURVE: authenticate to the hub with DIR/CAMERA.key_secret and DIR/hub.key, "
        "encrypted (from topside keys; for a worker on another host)",
    )
    parser.add_argument("--method", choices=METHODS, default="joint", help="pose method")
    parser.add_argument("--corners", choices=CORNERS, default="edges", help="corner method")
    detection = parser.add_mutually_exclusive_group()
    detection.add_argument(
        "--track",
        dest="track",
        action="store_true",
        default=True,
        help="the default: find each marker in a crop round its last place and new ones in "
        "cheap scans spread over frames (worker/track.py; an id the site does not expect is "
        "seen up to 51 frames later)",
    )
    detection.add_argument(
        "--full-frame",
        dest="track",
        action="store_false",
        help="detect on every whole frame, as `topside replay` does by default (1.8x the CPU "
        "of tracking on the simulator's 960x540 scenes)",
    )


def main(args: argparse.Namespace) -> int:
    """Runs until SIGTERM or SIGINT (exit 0); 2 with one line on stderr if it cannot start."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        code = Worker(load_config(args), stop).run()
    except WorkerError as exc:
        print(f"topside worker: {exc}", file=sys.stderr)
        return 2
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    # Everything that needs closing is closed (sockets lingered, the last heartbeat sent). Leave
    # now, without the interpreter's teardown: on a loaded box unloading numba's LLVM and
    # OpenCV took seconds after "stopped", past systemd's and the demo's grace; and a grabber
    # stuck inside OpenCV (a stream read) is not waited for.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="topside worker",
        description="Measure one camera's marker pairs and publish them over ZeroMQ.",
    )
    add_arguments(parser)
    return parser


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
