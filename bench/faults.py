"""The fault matrix (issue 7) with real processes on this box: a hub recording a session of
simulated workers (the half model, 960x540, at 30 fps), each fault injected at a random moment
(seeded; the seed is printed) into the running session, then removed:

  kill -9 worker        a worker killed, started again 2 s later (systemd's RestartSec)
  kill -9 hub           the hub killed, started again 1 s later: it must resume the session
  kill -9 console       `topside console` (the Textual app on a pseudo-terminal made here, as
                        an SSH session gives it one) killed; recording must not notice
  worker stalled        SIGSTOP, SIGCONT 4 s later
  stream dies           a video file source (looping) truncated under the worker, restored 4 s
                        later: the worker reopens it with its back-off
  link cut              the TCP link between a worker and the hub (a proxy made here: the
                        hub connects to the site's endpoint, the proxy forwards to the
                        worker's) passes nothing for 4 s, then all again
  link reset            the same link's connections closed, none carried for 4 s
  disk full             the store's tmpfs filled to the last byte until a write of the hub
                        fails, then 4 s more, then freed
  reader lock           a read transaction open on the store for 6 s (no checkpoint passes it)
  writer lock           BEGIN IMMEDIATE held for 7 s, past the hub's 5 s busy timeout

For each: survived (the hub up or resumed in the same session, rows recorded again, nothing
committed lost, integrity_check ok), committed rows lost (counted before the fault against
the same rows after), the measurements the workers sent that never landed (a witness
subscribes to every worker directly and compares the rows it saw with pair_measurements),
the time to recover (fault removed -> the camera's first fresh row recorded, or for the store
faults the hub's event that the store is written again), and the largest gap in the
capture times of the affected camera's rows (of every camera's, for the hub and the store)
against the fault's length. The store is on a tmpfs mounted here (root); without one the
disk-full row says why.

`.venv/bin/python bench/faults.py [--seed N]` (about 3 minutes); writes
bench/results/faults-<hash>.txt.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import heapq
import itertools
import json
import math
import os
import pty
import random
import select
import shutil
import signal
import socket
import sqlite3
import struct
import subprocess
import sys
import tempfile
import termios
import textwrap
import threading
import time
from collections.abc import Callable
from contextlib import closing
from pathlib import Path

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.pipeline import TOPSIDE, log  # noqa: E402
from console.cli.demo import Processes, free_port, write_live_site  # noqa: E402
from db.sitefile import parse_site, site_to_toml  # noqa: E402
from worker import protocol  # noqa: E402
from worker.security import make_keys  # noqa: E402

RESULTS = ROOT / "bench" / "results"
TABLES = ("pair_measurements", "cone_offsets", "health_samples", "events", "alarm_log")
HUB_RESTART_S = 1.0  # systemd/topside-hub.service RestartSec
WORKER_RESTART_S = 2.0  # systemd/topside-worker@.service RestartSec


# ---------------------------------------------------------------- the link


class LinkProxy:
    """A TCP link on 127.0.0.1 between a connecting end (the hub) and a listening one (a
    worker) that can be cut and restored. cut(): nothing passes either way (a cable pulled or
    a radio link gone: the connections stay open, what is sent waits in the buffers, new
    connections are taken but not carried); restore(): everything passes again. reset():
    every connection closed at once, as a router that restarted would."""

    def __init__(self, target_port: int, port: int = 0):
        self.target = ("127.0.0.1", target_port)
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", port))
        self.listener.listen(16)
        self.port = self.listener.getsockname()[1]
        self.endpoint = f"tcp://127.0.0.1:{self.port}"
        self.passing = threading.Event()
        self.passing.set()
        self.links: list[tuple[socket.socket, socket.socket]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="link-proxy", daemon=True)
        self._thread.start()

    def cut(self) -> None:
        self.passing.clear()

    def restore(self) -> None:
        self.passing.set()

    def reset(self) -> None:
        for a, b in list(self.links):
            for s in (a, b):
                with contextlib.suppress(OSError):
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    s.close()
        self.links.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.reset()
        self.listener.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            watched = [self.listener]
            if self.passing.is_set():
                watched += [s for pair in self.links for s in pair]
            try:
                readable, _, _ = select.select(watched, [], [], 0.05)
            except (OSError, ValueError):
                self.links = [p for p in self.links if p[0].fileno() >= 0 and p[1].fileno() >= 0]
                continue
            for s in readable:
                if s is self.listener:
                    self._accept()
                    continue
                pair = next((p for p in self.links if s in p), None)
                if pair is None:
                    continue
                other = pair[1] if s is pair[0] else pair[0]
                try:
                    data = s.recv(65536)
                    if data:
                        other.sendall(data)
                        continue
                except OSError:
                    pass
                for x in pair:
                    with contextlib.suppress(OSError):
                        x.close()
                self.links.remove(pair)

    def _accept(self) -> None:
        near, _ = self.listener.accept()
        far = socket.socket()
        try:
            far.connect(self.target)
        except OSError:
            near.close()
            far.close()
            return
        self.links.append((near, far))


# ---------------------------------------------------------------- a radio link


class RadioLink:
    """A drone's radio link on this machine: two network namespaces made here (the hub's and
    the worker's), a TUN device in each with a point-to-point /30 of their own, and between
    them this process carrying the IP packets as netem would: each way delayed 100 +- 50 ms
    (uniform), 5 % lost, at 2 Mbit/s, at most 1000 queued (this kernel has no sch_netem, so
    the emulator is here, at the same layer). Nothing of the root namespace is touched;
    processes run under `ip netns exec`. cut(): nothing passes (the radio gone, the hosts
    not told); restore(): all again. NetworkError (one line) where namespaces cannot be made."""

    HUB_ADDR, WORKER_ADDR = "10.77.0.1", "10.77.0.2"

    def __init__(self, tag: str, delay_ms=100.0, jitter_ms=50.0, loss=0.05, rate_bps=2e6):
        self.hub_ns, self.worker_ns = f"topside-{tag}-hub", f"topside-{tag}-wk"
        self.delay_s, self.jitter_s = delay_ms / 1000.0, jitter_ms / 1000.0
        self.loss, self.rate_bps = loss, rate_bps
        self.made: list[str] = []
        self.fds: list[int] = []
        self.passing = threading.Event()
        self.passing.set()
        self.carried = self.dropped = 0
        self._stop = threading.Event()
        self._rng = random.Random(7)
        try:
            for ns, addr, peer in (
                (self.hub_ns, self.HUB_ADDR, self.WORKER_ADDR),
                (self.worker_ns, self.WORKER_ADDR, self.HUB_ADDR),
            ):
                _run(["ip", "netns", "add", ns])
                self.made.append(ns)
                self.fds.append(_tun_in(ns, "radio0"))
                _run(["ip", "-n", ns, "link", "set", "lo", "up"])
                _run(["ip", "-n", ns, "addr", "add", addr, "peer", f"{peer}/30", "dev", "radio0"])
                _run(["ip", "-n", ns, "link", "set", "radio0", "up"])
        except BaseException:
            self.close()
            raise
        self._thread = threading.Thread(target=self._carry, name="radio", daemon=True)
        self._thread.start()

    def exec_in(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def cut(self) -> None:
        self.passing.clear()

    def restore(self) -> None:
        self.passing.set()

    def _carry(self) -> None:
        """Reads the packets each side sends, drops or delays them, writes them to the other
        side when due: a heap of departures, each way's sender busy at rate_bps."""
        queue: list[tuple[float, int, int, bytes]] = []
        busy_until = {fd: 0.0 for fd in self.fds}
        other = {self.fds[0]: self.fds[1], self.fds[1]: self.fds[0]}
        n = 0
        while not self._stop.is_set():
            wait = 0.05 if not queue else max(0.0, min(0.05, queue[0][0] - time.monotonic()))
            try:
                readable, _, _ = select.select(self.fds, [], [], wait)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            for fd in readable:
                for _ in range(64):
                    try:
                        packet = os.read(fd, 65536)
                    except (BlockingIOError, OSError):
                        break
                    if not self.passing.is_set() or self._rng.random() < self.loss:
                        self.dropped += 1
                        continue
                    if len(queue) >= 1000:
                        self.dropped += 1
                        continue
                    sent = max(now, busy_until[fd]) + len(packet) * 8 / self.rate_bps
                    busy_until[fd] = sent
                    due = sent + self.delay_s + self._rng.uniform(-self.jitter_s, self.jitter_s)
                    n += 1
                    heapq.heappush(queue, (due, n, other[fd], packet))
            while queue and queue[0][0] <= time.monotonic():
                _, _, fd, packet = heapq.heappop(queue)
                with contextlib.suppress(OSError):
                    os.write(fd, packet)
                    self.carried += 1

    def close(self) -> None:
        self._stop.set()
        if getattr(self, "_thread", None) is not None:
            self._thread.join(2.0)
        for fd in self.fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self.fds = []
        for ns in reversed(self.made):  # the TUN devices go with their namespaces
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        self.made = []


class NetworkError(RuntimeError):
    pass


def _run(cmd: list[str]) -> None:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise NetworkError(f"{cmd[0]}: {exc}") from None
    if r.returncode != 0:
        raise NetworkError(f"{' '.join(cmd[:4])}...: {r.stderr.strip() or r.returncode}")


def _tun_in(ns: str, name: str) -> int:
    """A TUN device `name` made inside the namespace (a thread of ours enters it with setns
    for the making; the descriptor stays the device's), non-blocking, without packet info."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    out: dict = {}

    def make() -> None:
        try:
            with open(f"/run/netns/{ns}") as fh:
                if libc.setns(fh.fileno(), 0x40000000) != 0:  # CLONE_NEWNET, this thread only
                    raise OSError(ctypes.get_errno(), "setns")
            fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
            fcntl.ioctl(fd, 0x400454CA, struct.pack("16sH", name.encode(), 0x0001 | 0x1000))
            out["fd"] = fd  # TUNSETIFF, IFF_TUN | IFF_NO_PI
        except OSError as exc:
            out["error"] = exc

    t = threading.Thread(target=make)
    t.start()
    t.join()
    if "error" in out:
        raise NetworkError(f"a TUN device in {ns}: {out['error']}")
    return out["fd"]


class RadioSession:
    """A hub (in the link's hub namespace, publishing on ipc:// so this process can listen)
    and one worker (drone-a, in the worker namespace, publishing on its end of the link),
    recording into `folder`/store.sqlite, both with CURVE keys (`folder`/keys); a subscriber
    here times capture to fused cone."""

    CAMERA = "drone-a"

    def __init__(
        self,
        link: RadioLink,
        folder: Path,
        scenario: str,
        fps: float,
        model="half",
        datagrams: bool = True,
    ):
        self.link, self.folder = link, folder
        self.store = folder / "store.sqlite"
        path = write_live_site(scenario, model, fps, folder)
        site = parse_site(path)
        port = free_port()
        cams = tuple(
            dataclasses.replace(
                c,
                endpoint=f"tcp://{link.WORKER_ADDR}:{port}",
                datagrams=datagrams,
                link_kbps=link.rate_bps / 1000.0 if datagrams else None,
            )
            if c.id == self.CAMERA else c
            for c in site.cameras
        )  # fmt: skip
        path.write_text(site_to_toml(dataclasses.replace(site, cameras=cams)))
        self.site_path = path
        self.keys = folder / "keys"  # CURVE: a drone's radio link needs it, and datagrams do
        make_keys(self.keys, [self.CAMERA])
        self.publish = f"ipc://{folder}/hub.pub"
        self.procs: dict[str, subprocess.Popen] = {}
        self.cone_latency_ms: list[float] = []
        self._stop = threading.Event()
        self.start_hub()
        self.start_worker()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _start(self, role: str, ns: str, args: list[str]) -> None:
        log_file = (self.folder / f"{role}.log").open("a")
        cmd = [*self.link.exec_in(ns), sys.executable, "-m", "console.cli", *args]
        self.procs[role] = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT)
        log_file.close()

    def start_hub(self) -> None:
        args = ["hub", "--site", str(self.site_path), "--db", str(self.store)]
        args += ["--keys", str(self.keys)]
        self._start("hub", self.link.hub_ns, [*args, "--publish", self.publish])

    def start_worker(self) -> None:
        args = ["worker", "--camera", self.CAMERA, "--site", str(self.site_path)]
        self._start("worker", self.link.worker_ns, [*args, "--keys", str(self.keys)])

    def kill(self, role: str) -> None:
        self.procs[role].kill()
        self.procs[role].wait(5)

    def _listen(self) -> None:
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.connect(self.publish)
        sub.setsockopt(zmq.SUBSCRIBE, b"cone.")
        try:
            while not self._stop.is_set():
                if sub.poll(100):
                    body = protocol.decode(sub.recv_multipart()).body
                    self.cone_latency_ms.append((time.time() - body["t_s"]) * 1000.0)
        finally:
            sub.close(0)

    def camera_rows(self, cam: str | None, after_s: float, by: str = "received_s") -> list:
        return Session.camera_rows(self, cam, after_s, by)

    def wait_for(self, test: Callable[[], object], timeout_s: float, step_s: float = 0.2):
        return Session.wait_for(self, test, timeout_s, step_s)

    def link_health(self, since_s: float = float("-inf")) -> dict:
        """The hub's newest figures of the camera's link (its health sample's `link`), of a
        heartbeat received after since_s: the newest may be older than what the store already
        shows (a heartbeat that came on the new link before the measurement that showed the
        gap: no seq missing, none lost; then the catch-up, with no heartbeat in between)."""
        rows = read_store(
            self.store,
            "select body from health_samples where camera = ? and received_s > ? "
            "order by rowid desc limit 1",
            [self.CAMERA, since_s],
        )
        return json.loads(rows[0][0]).get("link", {}) if rows else {}

    def close(self) -> dict[str, int | None]:
        self._stop.set()
        self._thread.join(2.0)
        codes = {}
        for role, p in self.procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
            codes[role] = p.returncode
        return codes


def seq_holes(store: Path, cam: str, after_seq: int = -1) -> list[int]:
    """The seqs of the camera missing between its first row (past after_seq) and its newest,
    over one worker run: what the store does not have of what the worker measured."""
    sql = "select distinct seq from pair_measurements where camera = ? and seq > ?"
    seqs = {r[0] for r in read_store(store, sql, [cam, after_seq])}
    return sorted(set(range(min(seqs), max(seqs) + 1)) - seqs) if seqs else []


def late_rows(store: Path, cam: str) -> int:
    sql = "select count(distinct seq) from pair_measurements where camera = ? and late = 1"
    return read_store(store, sql, [cam])[0][0]


# ---------------------------------------------------------------- the store, read beside the hub


def read_store(store: Path, sql: str, args=()) -> list[tuple]:
    """One query on a read-only connection closed at once (a reader left open would hold
    the WAL and be a fault of its own)."""
    with closing(sqlite3.connect(f"file:{store}?mode=ro", uri=True, timeout=10.0)) as db:
        return db.execute(sql, args).fetchall()


def committed(store: Path) -> dict[str, tuple[int, int]]:
    """Per table (its newest rowid, its rows): what is committed now."""
    return {
        t: tuple(read_store(store, f"select coalesce(max(rowid), 0), count(*) from {t}")[0])
        for t in TABLES
    }


def committed_lost(store: Path, before: dict[str, tuple[int, int]]) -> int:
    """Rows committed at `before` that are not there any more (rows are never deleted)."""
    lost = 0
    for t, (rowid, n) in before.items():
        (now,) = read_store(store, f"select count(*) from {t} where rowid <= ?", [rowid])[0]
        lost += n - now
    return lost


def integrity(store: Path) -> str:
    return ", ".join(r[0] for r in read_store(store, "pragma integrity_check"))


def max_gap_s(times: list[float]) -> tuple[float, float | None]:
    """The largest gap between successive times, and the time it starts at."""
    times = sorted(times)
    return max(((b - a, a) for a, b in itertools.pairwise(times)), default=(0.0, None))


# ---------------------------------------------------------------- the witness


class Witness:
    """Subscribes to every worker directly (beside the hub) and keeps (camera, t_s, pair) of
    every pair measurement sent: what the store should hold."""

    def __init__(self, endpoints: dict[str, str]):
        self.rows: dict[tuple[str, float, str], float] = {}  # -> arrival here
        self._stop = threading.Event()
        self._ctx = zmq.Context()
        self._sub = self._ctx.socket(zmq.SUB)
        self._sub.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.RCVHWM, 100_000)
        self._sub.setsockopt(zmq.SUBSCRIBE, b"meas.")
        for ep in endpoints.values():
            self._sub.connect(ep)
        self._thread = threading.Thread(target=self._run, name="witness", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._sub.poll(100):
                continue
            msg = protocol.decode(self._sub.recv_multipart())
            now = time.time()
            for m in protocol.measurements(msg):
                self.rows[(m.camera, m.t_s, m.pair)] = now

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sub.close(0)
        self._ctx.term()


# ---------------------------------------------------------------- the session under test


class Session:
    """A hub and a worker per camera (of `cameras`, default all the scenario's) recording into
    `store_dir`; drone-a behind a LinkProxy; with a `video`, stern-a reads it looping (a stream
    that can die); the others are sim:// cameras on one scene clock at `model`. Logs and the
    site in `log_dir`. The bench and tests/test_faults.py run their faults on it."""

    PROXIED = "drone-a"
    FILE_CAMERA = "stern-a"

    def __init__(
        self,
        store_dir: Path,
        log_dir: Path,
        scenario: str,
        fps: float,
        video: Path | None = None,
        *,
        model: str = "half",
        cameras: tuple[str, ...] | None = None,
        console: bool = False,
    ):
        self.log_dir = log_dir
        self.store = store_dir / "store.sqlite"
        path = write_live_site(scenario, model, fps, log_dir)
        site = parse_site(path)
        self.worker_endpoint: dict[str, str] = {}
        chosen = []
        for cam in site.cameras:
            self.worker_endpoint[cam.id] = cam.endpoint
            if video is not None and cam.id == self.FILE_CAMERA:
                cam = dataclasses.replace(cam, source=f"file:{video}?loop=1")
            chosen.append(cam)
        self.site_path = path
        path.write_text(site_to_toml(dataclasses.replace(site, cameras=tuple(chosen))))
        self.cameras = [c.id for c in chosen if cameras is None or c.id in cameras]
        self.worker_endpoint = {c: self.worker_endpoint[c] for c in self.cameras}
        self.proxy = None
        if self.PROXIED in self.cameras:
            proxy_port = int(self.worker_endpoint[self.PROXIED].rpartition(":")[2])
            behind = free_port()
            self.worker_endpoint[self.PROXIED] = f"tcp://127.0.0.1:{behind}"
            self.proxy = LinkProxy(behind, proxy_port)  # the hub connects to the site's endpoint
        self.publish = f"tcp://127.0.0.1:{free_port()}"
        self.procs = Processes()
        self.names: dict[str, str] = {}  # role -> its current process's name in procs
        self.starts: dict[str, int] = {}
        self.console: subprocess.Popen | None = None
        self._console_fd: int | None = None
        self.start_hub()
        for cam in self.cameras:
            self.start_worker(cam)
        self.witness = Witness(self.worker_endpoint)
        if console:
            self.start_console()

    def _start(self, role: str, args: list[str]) -> None:
        k = self.starts.get(role, 0)
        self.starts[role] = k + 1
        name = role if k == 0 else f"{role}-{k + 1}"
        self.procs.start(name, args, self.log_dir)
        self.names[role] = name

    def proc(self, role: str) -> subprocess.Popen:
        return self.procs.procs[self.names[role]]

    def start_hub(self) -> None:
        args = ["hub", "--site", str(self.site_path), "--db", str(self.store)]
        self._start("hub", [*args, "--publish", self.publish])

    def start_worker(self, cam: str) -> None:
        args = ["worker", "--camera", cam, "--site", str(self.site_path)]
        self._start(cam, [*args, "--endpoint", self.worker_endpoint[cam]])

    def start_console(self) -> None:
        """`topside console` on a pseudo-terminal of 120x40 (what it draws is read and
        thrown away, as a terminal would show it)."""
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
        env = {**os.environ, "TERM": "xterm-256color"}
        cmd = [*TOPSIDE, "console", "--hub", self.publish, "--export-dir", str(self.log_dir)]
        self.console = subprocess.Popen(
            cmd, stdin=slave, stdout=slave, stderr=slave, env=env, start_new_session=True
        )
        os.close(slave)
        self._console_fd = master

        def drain() -> None:
            with contextlib.suppress(OSError):
                while os.read(master, 65536):
                    pass

        threading.Thread(target=drain, daemon=True).start()

    def kill(self, role: str) -> None:
        p = self.proc(role)
        p.kill()
        p.wait(5)

    def hub_alive(self) -> bool:
        return self.proc("hub").poll() is None

    def camera_rows(self, cam: str | None, after_s: float, by: str = "received_s") -> list:
        where = "" if cam is None else "camera = ? and "
        args = [] if cam is None else [cam]
        sql = f"select t_s, received_s from pair_measurements where {where}{by} > ? order by {by}"
        return read_store(self.store, sql, [*args, after_s])

    def wait_for(self, test: Callable[[], object], timeout_s: float, step_s: float = 0.2):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                got = test()
            except sqlite3.Error:
                got = None
            if got:
                return got
            time.sleep(step_s)
        return None

    def close(self) -> dict:
        self.witness.close()
        if self.console is not None and self.console.poll() is None:
            self.console.kill()
            self.console.wait(5)
        if self._console_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._console_fd)
        codes = self.procs.stop()
        if self.proxy is not None:
            self.proxy.close()
        return codes


# ---------------------------------------------------------------- the faults


@dataclasses.dataclass
class Outcome:
    fault: str
    camera: str | None  # the camera it hits, None: all (the hub, the store)
    fault_s: float  # when it was injected
    removed_s: float  # when it was removed
    recovered_s: float | None = None  # when recording was back (see the module's docstring)
    committed_lost: int = 0
    hub_up: bool = True
    integrity: str = "?"
    note: str = ""
    window_end_s: float = 0.0
    not_landed: int = 0
    sent: int = 0
    gap_s: float = 0.0
    session_ids: list = dataclasses.field(default_factory=list)
    gaps: list = dataclasses.field(default_factory=list)  # per camera hit, for the report
    events: list = dataclasses.field(default_factory=list)


def first_fresh_row(s: Session, cam: str | None, after_s: float, timeout_s: float = 30.0):
    """When the first row captured after `after_s` was received (the camera live again)."""
    rows = s.wait_for(lambda: s.camera_rows(cam, after_s, by="t_s"), timeout_s)
    return None if not rows else min(r[1] for r in rows)


def store_written_again(s: Session, after_s: float, timeout_s: float = 30.0):
    sql = "select t_s from events where kind = 'store' and text like 'store written again%' "
    rows = s.wait_for(lambda: read_store(s.store, sql + "and t_s > ?", [after_s]), timeout_s)
    return None if not rows else rows[0][0]


def kill_worker(s: Session, rng: random.Random) -> Outcome:
    cam = rng.choice([c for c in s.cameras if c not in (s.PROXIED, s.FILE_CAMERA)])
    t0 = time.time()
    s.kill(cam)
    time.sleep(WORKER_RESTART_S)
    t1 = time.time()
    s.start_worker(cam)
    return Outcome("kill -9 worker", cam, t0, t1, first_fresh_row(s, cam, t1))


def kill_hub(s: Session, rng: random.Random) -> Outcome:
    t0 = time.time()
    s.kill("hub")
    time.sleep(HUB_RESTART_S)
    t1 = time.time()
    s.start_hub()
    return Outcome("kill -9 hub", None, t0, t1, first_fresh_row(s, None, t1))


def kill_console(s: Session, rng: random.Random) -> Outcome:
    if s.console is None or s.console.poll() is not None:
        s.start_console()
        time.sleep(3.0)
    alive = s.console.poll() is None
    t0 = time.time()
    s.console.kill()
    s.console.wait(5)
    t1 = time.time()
    s.start_console()
    # A console joining gets the hub's last values at once: when would it show the cones?
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(s.publish)
    sub.setsockopt(zmq.SUBSCRIBE, b"cone.")
    got = sub.poll(10_000)
    t2 = time.time() if got else None
    sub.close(0)
    note = "" if alive else "the console had stopped before the kill"
    return Outcome("kill -9 console", None, t0, t1, t2, note=note)


def stall_worker(s: Session, rng: random.Random) -> Outcome:
    cam = rng.choice([c for c in s.cameras if c not in (s.PROXIED, s.FILE_CAMERA)])
    p = s.proc(cam)
    t0 = time.time()
    p.send_signal(signal.SIGSTOP)
    time.sleep(4.0)
    t1 = time.time()
    p.send_signal(signal.SIGCONT)
    return Outcome("worker stalled (SIGSTOP 4 s)", cam, t0, t1, first_fresh_row(s, cam, t1))


def stream_dies(s: Session, rng: random.Random, video: Path) -> Outcome:
    data = video.read_bytes()
    t0 = time.time()
    with open(video, "r+b") as fh:  # under the worker's open file: its stream ends
        fh.truncate(0)
    time.sleep(4.0)
    tmp = video.with_name(".restore-" + video.name)
    tmp.write_bytes(data)
    t1 = time.time()
    os.replace(tmp, video)
    cam = s.FILE_CAMERA
    return Outcome("stream dies (file cut 4 s)", cam, t0, t1, first_fresh_row(s, cam, t1))


def link_cut(s: Session, rng: random.Random) -> Outcome:
    t0 = time.time()
    s.proxy.cut()
    time.sleep(4.0)
    t1 = time.time()
    s.proxy.restore()
    cam = s.PROXIED
    return Outcome("link cut 4 s (proxy)", cam, t0, t1, first_fresh_row(s, cam, t1))


def link_reset(s: Session, rng: random.Random) -> Outcome:
    """As link_cut, but the connections are closed at once (a router restarting): what was in
    flight is gone, and the hub's ZeroMQ connects again through the proxy."""
    t0 = time.time()
    s.proxy.cut()
    s.proxy.reset()
    time.sleep(4.0)
    t1 = time.time()
    s.proxy.restore()
    cam = s.PROXIED
    return Outcome("link reset, down 4 s (proxy)", cam, t0, t1, first_fresh_row(s, cam, t1))


def disk_full(s: Session, rng: random.Random, mounted: str | None) -> Outcome:
    t0 = time.time()
    if mounted is not None:
        return Outcome("disk full 4 s", None, t0, t0, None, note=f"not run: {mounted}")
    filler = s.store.parent / "filler"
    with contextlib.suppress(OSError), open(filler, "wb") as fh:  # ENOSPC: full
        while True:
            fh.write(b"\0" * 65536)
            fh.flush()
    with contextlib.suppress(OSError), open(filler, "ab") as fh:  # the last bytes too
        while True:
            fh.write(b"\0" * 512)
            fh.flush()
    t0 = time.time()
    # The WAL's pages are written again after each checkpoint: the first write that fails is
    # the one that must grow a file. From then on, 4 s more.
    sql = "select count(*) from events where kind = 'store' and t_s >= ?"
    failing = s.wait_for(lambda: hub_says(s, "disk is full"), 30.0)
    time.sleep(4.0)
    t1 = time.time()
    filler.unlink()
    note = "" if failing else "no write failed in 30 s"
    written = store_written_again(s, t1)
    if written is not None and not read_store(s.store, sql, [t0 - 1.0])[0][0]:
        note = "no store event recorded"
    return Outcome("disk full 4 s (after failing)", None, t0, t1, written, note=note)


def hub_says(s: Session, words: str, timeout_s: float = 1.5) -> bool:
    """Whether the hub's next session message has `words` in its last error."""
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(s.publish)
    sub.setsockopt(zmq.SUBSCRIBE, b"session.")
    try:
        if not sub.poll(int(timeout_s * 1000)):
            return False
        body = protocol.decode(sub.recv_multipart()).body
        return words in (body.get("last_error") or "") and body.get("rows_pending", 0) > 0
    finally:
        sub.close(0)


def reader_lock(s: Session, rng: random.Random) -> Outcome:
    db = sqlite3.connect(s.store, isolation_level=None)
    t0 = time.time()
    db.execute("begin")
    db.execute("select count(*) from pair_measurements").fetchone()
    time.sleep(6.0)
    t1 = time.time()
    db.execute("rollback")
    db.close()
    wal = Path(f"{s.store}-wal")
    note = f"WAL {wal.stat().st_size / 1e6:.1f} MB after" if wal.exists() else ""
    return Outcome("store read-locked 6 s", None, t0, t1, first_fresh_row(s, None, t1), note=note)


def writer_lock(s: Session, rng: random.Random) -> Outcome:
    db = sqlite3.connect(s.store, isolation_level=None)
    t0 = time.time()
    db.execute("begin immediate")
    time.sleep(7.0)
    t1 = time.time()
    db.execute("rollback")
    db.close()
    return Outcome("store write-locked 7 s", None, t0, t1, store_written_again(s, t1))


# ---------------------------------------------------------------- the run


def mount_tmpfs(folder: Path, size: str) -> str | None:
    """None when a tmpfs of `size` is mounted on folder, else why not (one line)."""
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(folder)],
        capture_output=True,
        text=True,
    )
    return None if r.returncode == 0 else f"mount tmpfs failed: {r.stderr.strip() or r.returncode}"


def render_video(scenario: str, camera: str, folder: Path, seconds: float) -> Path:
    """The scenario's video of one camera at the half model, as a bundle renders it."""
    from worker.sim.bundle import render_bundle

    out = render_bundle(scenario, folder / "bundle", camera="half", duration_s=seconds)
    return out / "videos" / f"{camera}.avi"


def run(seed: int, scenario: str, fps: float, emit: Callable[[str], None]) -> list[Outcome]:
    rng = random.Random(seed)
    outcomes: list[Outcome] = []
    with tempfile.TemporaryDirectory(prefix="topside-faults-") as tmp:
        tmp_path = Path(tmp)
        store_dir = tmp_path / "store"
        store_dir.mkdir(mode=0o700)
        mounted = mount_tmpfs(store_dir, "64m")
        try:
            log("[faults] rendering the file camera's video")
            video = render_video(scenario, Session.FILE_CAMERA, tmp_path, 4.0)
            video = Path(shutil.copy(video, tmp_path / "stream.avi"))
            s = Session(store_dir, tmp_path, scenario, fps, video)
            try:
                s.start_console()
                ok = s.wait_for(lambda: len(s.camera_rows(None, 0.0)) > 300, 60)
                if not ok:
                    raise RuntimeError(f"the session did not start: logs in {tmp_path}")
                (first_session,) = read_store(s.store, "select id from sessions")[0]
                faults = [
                    kill_worker, kill_hub, kill_console, stall_worker,
                    lambda s, r: stream_dies(s, r, video), link_cut, link_reset,
                    lambda s, r: disk_full(s, r, mounted), reader_lock, writer_lock,
                ]  # fmt: skip
                for fault in faults:
                    time.sleep(rng.uniform(1.0, 4.0))  # a random moment
                    before = committed(s.store)
                    o = fault(s, rng)
                    log(f"[faults] {o.fault}: recovered {o.recovered_s}")
                    time.sleep(3.0)  # settle: the camera's next rows, the events
                    o.window_end_s = time.time()
                    o.committed_lost = committed_lost(s.store, before)
                    o.hub_up = s.hub_alive()
                    o.integrity = integrity(s.store)
                    o.session_ids = [r[0] for r in read_store(s.store, "select id from sessions")]
                    outcomes.append(o)
                time.sleep(1.0)
            finally:
                codes = s.close()
            emit(f"processes stopped: exit codes {codes}")
            finish(s, outcomes, first_session)
        finally:
            if mounted is None:
                subprocess.run(["umount", "-l", str(store_dir)], check=False)
    return outcomes


def finish(s: Session, outcomes: list[Outcome], first_session: int) -> None:
    """After the hub's clean stop: what the witness saw sent and never landed, the gaps, the
    events of each fault's window."""
    stored = {
        (c, t, p)
        for c, t, p in read_store(s.store, "select camera, t_s, pair from pair_measurements")
    }
    events = read_store(s.store, "select t_s, kind, source, text from events order by t_s")
    alarms = read_store(
        s.store, "select t_s, alarm, what from alarm_log where what = 'raised' order by t_s"
    )
    for k, o in enumerate(outcomes):
        start = o.fault_s - 1.0
        end = outcomes[k + 1].fault_s - 1.0 if k + 1 < len(outcomes) else o.window_end_s
        sent = [key for key in s.witness.rows if start <= key[1] < end]
        if o.camera is not None:
            sent = [key for key in sent if key[0] == o.camera]
        o.sent = len(sent)
        o.not_landed = sum(key not in stored for key in sent)
        gaps = []  # of each camera hit: a hole in one is not filled by another's rows
        for cam in [o.camera] if o.camera else s.cameras:
            sql = "select t_s from pair_measurements where camera = ? and t_s between ? and ?"
            times = read_store(s.store, sql, [cam, o.fault_s - 1.0, o.window_end_s])
            gap_s, from_s = max_gap_s([r[0] for r in times])
            gaps.append(gap_s)
            if from_s is not None:
                o.gaps.append(f"{cam} {gap_s:.2f} s from {from_s - o.fault_s:+.2f} s")
        o.gap_s = min(gaps)  # the hole every camera hit has
        inside = [e for e in events if o.fault_s - 0.5 <= e[0] <= o.window_end_s]
        said = [(t, f"{kind}: {text}") for t, kind, _, text in inside if kind != "late"]
        said += [(t, f"alarm raised: {a}") for t, a, _ in alarms if o.fault_s - 0.5 <= t]
        o.events = [
            f"{t - o.fault_s:+6.2f} s  {text}" for t, text in sorted(said) if t <= o.window_end_s
        ]
        o.session_ids = sorted(set(o.session_ids))
        if o.session_ids != [first_session]:
            o.note = (o.note + f"; sessions {o.session_ids}").strip("; ")


def survived(o: Outcome) -> bool:
    return (
        o.hub_up
        and o.recovered_s is not None
        and o.committed_lost == 0
        and o.integrity == "ok"
        and len(o.session_ids) == 1
    )


def report(outcomes: list[Outcome], emit: Callable[[str], None]) -> None:
    head = (
        f"{'fault':<30} {'survived':<9} {'committed lost':>14} {'not landed/sent':>16} "
        f"{'recover s':>9} {'gap s / held s':>15}  integrity"
    )
    emit(head)
    emit("-" * len(head))
    for o in outcomes:
        rec = "-" if o.recovered_s is None else f"{o.recovered_s - o.removed_s:.2f}"
        held = o.removed_s - o.fault_s
        emit(
            f"{o.fault:<30} {'yes' if survived(o) else 'no':<9} {o.committed_lost:>14} "
            f"{f'{o.not_landed}/{o.sent}':>16} {rec:>9} {f'{o.gap_s:.2f} / {held:.2f}':>15}  "
            f"{o.integrity}" + (f"  ({o.note})" if o.note else "")
        )
    legend = (
        "committed lost: rows committed before the fault and missing after it (all tables); "
        "not landed/sent: the pair measurements a witness subscribed to the workers saw sent "
        "from 1 s before the fault to the next fault, of the camera hit (all cameras for the "
        "hub and the store), that are not in pair_measurements; recover s: from the fault's "
        "removal to the first row captured after it recorded (the store faults: to the hub's "
        "'store written again' event; the console: a new subscriber's first cone state); gap s: "
        "the largest gap in the capture times of the camera's rows around the fault (the hub "
        "and the store faults: the least of the cameras' largest gaps, the hole they all have); "
        "held s: how long the fault was in place"
    )
    emit(textwrap.fill(legend, 100))
    emit("")
    emit("What each fault left in the store (events and alarms raised in its window):")
    for o in outcomes:
        emit(f"  {o.fault}" + (f" [{o.camera}]" if o.camera else ""))
        emit(f"    (times from the fault; removed at +{o.removed_s - o.fault_s:.2f} s; "
             f"largest gaps in the capture times: {'; '.join(o.gaps) or 'none'})")  # fmt: skip
        seen = []
        for e in o.events:
            short = e if len(e) <= 140 else e[:137] + "..."
            if short not in seen:
                seen.append(short)
        for e in seen[:16]:
            emit(f"    {e}")
        if len(seen) > 16:
            emit(f"    ... and {len(seen) - 16} more")


# ---------------------------------------------------------------- outages and the radio link


OUTAGE_CAMERAS = ("stern-a", "drone-d1")


def percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else math.nan


def outages(scenario: str, fps: float, seconds: tuple[float, ...], emit) -> None:
    """The hub killed -9 for each of `seconds` and started again: per camera the seqs it did
    not get live, those still missing after the catch-up (seqs of pair_measurements), and the
    times from its restart to the first live row and to nothing missing."""
    emit(f"Hub outages (kill -9, restarted after the outage; {', '.join(OUTAGE_CAMERAS)} at "
         f"{fps:g} fps):")  # fmt: skip
    head = (f"  {'outage s':>8} {'camera':<9} {'missed live':>11} {'recorded late':>13} "
            f"{'lost':>5} {'reconnect s':>11} {'caught up s':>11}")  # fmt: skip
    emit(head)
    with tempfile.TemporaryDirectory(prefix="topside-outage-") as tmp:
        folder = Path(tmp)
        (folder / "store").mkdir()
        s = Session(folder / "store", folder, scenario, fps, model="half", cameras=OUTAGE_CAMERAS)
        try:
            if not s.wait_for(lambda: all(s.camera_rows(c, 0.0) for c in s.cameras), 90):
                raise RuntimeError(f"the session did not start: logs in {folder}")
            for out_s in seconds:
                time.sleep(3.0)
                late_before = {c: late_rows(s.store, c) for c in s.cameras}

                def caught_up(before=late_before) -> bool:
                    return all(
                        not seq_holes(s.store, c) and late_rows(s.store, c) > before[c]
                        for c in s.cameras
                    )

                s.kill("hub")
                time.sleep(out_s)
                t1 = time.time()
                s.start_hub()
                first = first_fresh_row(s, None, t1, timeout_s=60.0)
                done = s.wait_for(caught_up, 120.0 + out_s)
                caught = time.time() - t1 if done else None
                for cam in s.cameras:
                    late = late_rows(s.store, cam) - late_before[cam]
                    lost = len(seq_holes(s.store, cam))
                    emit(
                        f"  {out_s:>8.0f} {cam:<9} {late + lost:>11} {late:>13} {lost:>5} "
                        f"{'-' if first is None else f'{first - t1:.2f}':>11} "
                        f"{'-' if caught is None else f'{caught:.2f}':>11}"
                    )
        finally:
            codes = s.close()
    emit(f"  processes stopped: exit codes {codes}")
    emit(textwrap.fill(
        "missed live: seqs the hub did not receive live (the outage and the rows the killed "
        "hub had not committed); recorded late: of those, recorded from the worker's spool "
        "(late = 1); lost: seqs still missing between each camera's first row and its newest; "
        "reconnect s: from the restart to the first row captured after it; caught up s: to no "
        "seq missing. Before the catch-up (faults-4c305eb.txt, issue 18) every seq measured "
        "while no hub listened was lost: 164 of 331 in the fault matrix's 1 s outage.",
        100, initial_indent="  ", subsequent_indent="  "))  # fmt: skip


def radio(
    scenario: str, fps: float, steady_s: float, cut_s: float, emit, datagrams: bool = True
) -> None:
    """drone-a's worker behind RadioLink: the link's latency and loss as the hub sees them,
    capture to fused cone at a console, then a cut of cut_s and what it lost. datagrams: the
    camera's datagrams = true and link_kbps the link's (else the ZeroMQ link alone)."""
    emit("")
    how = (
        "with datagrams beside the link, link_kbps 2000"
        if datagrams
        else "the ZeroMQ link alone, no datagrams, full snapshots"
    )
    emit(f"Radio link (drone-a's worker in its own network namespace, {fps:g} fps; each way "
         f"100 +- 50 ms, 5 % loss, 2 Mbit/s), {how}:")  # fmt: skip
    try:
        link = RadioLink(f"b{os.getpid() % 100000}")
    except NetworkError as exc:
        emit(f"  not run: {exc}")
        return
    try:
        with tempfile.TemporaryDirectory(prefix="topside-radio-") as tmp:
            s = RadioSession(link, Path(tmp), scenario, fps, datagrams=datagrams)
            cam = s.CAMERA
            sql = "select count(*) from pair_measurements where camera = ? and t_s > ?"
            try:
                rows = lambda after: read_store(s.store, sql, [cam, after])[0][0]  # noqa: E731
                started = s.wait_for(lambda: rows(0.0) >= 50, 240.0)
                if not started:
                    raise RuntimeError(f"the radio session did not start: logs in {tmp}")
                n0 = len(s.cone_latency_ms)
                time.sleep(steady_s)
                steady = s.link_health()
                cone = s.cone_latency_ms[n0:]
                p50 = steady.get("latency_ms_p50") or math.nan
                p99 = steady.get("latency_ms_p99") or math.nan
                emit(f"  steady {steady_s:.0f} s: capture to hub p50 {p50:.0f} "
                     f"ms, p99 {p99:.0f} ms; capture to fused cone at a "
                     f"console p50 {percentile(cone, 50):.0f} ms, p99 {percentile(cone, 99):.0f} "
                     f"ms, max {percentile(cone, 100):.0f} "
                     f"ms ({len(cone)} states); seqs missed live {steady.get('lost_live')} of "
                     f"{steady.get('received', 0) + steady.get('lost_live', 0)}; packets carried "
                     f"{link.carried}, dropped {link.dropped}")  # fmt: skip
                if datagrams:
                    loss = steady.get("datagram_loss")
                    emit(f"  datagrams: {steady.get('datagrams')} received, "
                         f"{steady.get('datagram_first')} measurements first by one; the "
                         f"radio's loss by their counters "
                         f"{'-' if loss is None else f'{100 * loss:.1f} %'}")  # fmt: skip
                link.cut()
                time.sleep(cut_s)
                link.restore()
                t1 = time.time()
                first = first_fresh_row(s, cam, t1, timeout_s=120.0)
                done = s.wait_for(
                    lambda: not seq_holes(s.store, cam) and s.link_health().get("missing") == 0,
                    300.0,
                )  # fmt: skip
                caught = time.time() - t1 if done else None
                t2 = time.time()  # the link's figures of a heartbeat after the catch-up
                after = s.wait_for(lambda: (h := s.link_health(t2)).get("missing") == 0 and h, 30.0)
                after = after or s.link_health()
                emit(f"  cut {cut_s:.0f} s: reconnect (restored -> first row captured after) "
                     f"{'-' if first is None else f'{first - t1:.2f}'} s; caught up "
                     f"{'-' if caught is None else f'{caught:.2f}'} s; missed live "
                     f"{after.get('lost_live')}, recorded late {after.get('recovered')}, gone "
                     f"{after.get('gone')}; lost (seqs missing in the store) "
                     f"{len(seq_holes(s.store, cam))}")  # fmt: skip
            finally:
                codes = s.close()
            emit(f"  processes stopped: exit codes {codes}")
    finally:
        link.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, help="for the random moments (default: from the clock)")
    p.add_argument("--scenario", default="c2-p8")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--out", type=Path, help="results file (default bench/results/...)")
    p.add_argument(
        "--sections",
        default="matrix,outage,radio",
        help="of matrix (the faults above), outage (the hub killed for 5 s and 60 s), radio "
        "(a lossy radio link and a 30 s cut of it); comma-separated",
    )
    args = p.parse_args(argv)
    sections = set(args.sections.split(","))
    seed = args.seed if args.seed is not None else int(time.time()) % 100_000
    from bench.accuracy import environment, format_environment

    env = environment()
    lines: list[str] = []

    def emit(text: str) -> None:
        print(text, flush=True)
        lines.append(text)

    emit(format_environment(env, "topside fault matrix"))
    emit(
        f"seed {seed}; {args.scenario}, four workers at the half model (960x540) at "
        f"{args.fps:g} fps: three sim://, one a looping video file; drone-a behind the proxy; "
        "the console a real `topside console` on a pseudo-terminal"
    )
    t0 = time.time()
    outcomes = []
    if "matrix" in sections:
        outcomes = run(seed, args.scenario, args.fps, emit)
        emit("")
        report(outcomes, emit)
        emit(f"\n{sum(survived(o) for o in outcomes)} of {len(outcomes)} survived")
    if "outage" in sections:
        emit("")
        outages(args.scenario, args.fps, (5.0, 60.0), emit)
    if "radio" in sections:
        radio(args.scenario, 10.0, 60.0, 30.0, emit, datagrams=False)
        radio(args.scenario, 10.0, 60.0, 30.0, emit, datagrams=True)
    emit(f"({time.time() - t0:.0f} s)")
    out = args.out or RESULTS / f"faults-{env['git_commit'] or 'unknown'}.txt"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    log(f"written to {out}")
    return 0 if all(survived(o) for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
