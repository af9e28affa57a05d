"""`topside demo`: the whole live pipeline on this box from the repository alone.

It writes a site whose cameras are the simulator's (sim:// sources, one calibration each), starts
the hub and one worker process per camera, and shows the state the hub publishes, until Ctrl-C
or --seconds. Every process it started is stopped on the way out (SIGTERM, then SIGKILL after
a grace period), whatever ends the demo.
"""

from __future__ import annotations

import math
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import zmq

from db.site import site_to_toml
from worker import protocol
from worker.protocol import ProtocolError

DEFAULT_SCENARIO = "c2-p8"
DEFAULT_MODEL = "half"
DEFAULT_FPS = 15.0
GRACE_S = 5.0
REDRAW_S = 0.5
STALE_S = 1.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_live_site(scenario: str, model_name: str, fps: float, folder: Path) -> Path:
    """The scenario's site with sim:// cameras, each publishing on a free local port."""
    from worker.sim.bundle import bundle_site, calibration_for
    from worker.sim.scenarios import CAMERA_MODELS, SCENARIOS

    spec = SCENARIOS[scenario]
    model = CAMERA_MODELS[model_name]
    layout = spec.layout
    (folder / "calib").mkdir(parents=True, exist_ok=True)
    for cam in layout.cameras:
        calibration_for(model, cam).save(folder / "calib" / f"{cam.id}.json")
    path = folder / "site.toml"
    site = bundle_site(layout, f"demo {scenario}", path)
    epoch = time.time()
    cameras = tuple(
        replace(
            c,
            source=f"sim://{scenario}?model={model_name}&fps={fps:g}&epoch={epoch:.3f}",
            endpoint=f"tcp://127.0.0.1:{free_port()}",
        )
        for c in site.cameras
    )
    path.write_text(site_to_toml(replace(site, cameras=cameras)))
    return path


@dataclass
class Processes:
    """The demo's children; stopped all together, never left behind."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)

    def start(self, name: str, args: list[str], log_dir: Path) -> None:
        log = log_dir / f"{name}.log"
        fh = log.open("w")
        cmd = [sys.executable, "-m", "console.cli", *args]
        self.procs[name] = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        self.logs[name] = log
        fh.close()

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def last_line(self, name: str) -> str:
        try:
            lines = self.logs[name].read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return lines[-1] if lines else ""

    def stop(self) -> dict[str, int | None]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + GRACE_S
        codes: dict[str, int | None] = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        return codes


@dataclass
class LiveState:
    cones: dict[str, dict] = field(default_factory=dict)
    health: dict[str, dict] = field(default_factory=dict)
    session: dict | None = None
    received_s: dict[str, float] = field(default_factory=dict)
    cone_messages: int = 0
    bad: int = 0

    def take(self, frames: list[bytes], now: float) -> None:
        try:
            msg = protocol.decode(frames)
        except ProtocolError:
            self.bad += 1
            return
        self.received_s[f"{msg.kind}.{msg.name}"] = now
        if msg.kind == "cone":
            self.cones[msg.name] = msg.body
            self.cone_messages += 1
        elif msg.kind == "health":
            self.health[msg.name] = msg.body
        elif msg.kind == "session":
            self.session = msg.body


def words(dx: float, dy: float) -> str:
    """The crew's words for a horizontal offset: x to port, y astern."""
    side = f"{abs(dx):.2f} m to {'port' if dx >= 0 else 'starboard'}"
    fore = f"{abs(dy):.2f} m {'astern' if dy >= 0 else 'ahead'}"
    return f"{side}, {fore}"


def render(state: LiveState, now: float, width: int = 80) -> str:
    """The plain live text view (until the console): cones, cameras, session; 80 columns."""
    lines = [f"topside demo  {time.strftime('%H:%M:%S', time.localtime(now))}  (Ctrl-C stops)"]
    heading = None
    for name in sorted(state.cones):
        c = state.cones[name]
        age = now - float(c.get("t_s", 0.0))  # a cached value from the hub is old, not new
        dx, dy, dz = c["offset_m"]
        quality = "STALE" if age > STALE_S else c["quality"].upper()
        if c.get("heading_deg") is not None:
            heading = c["heading_deg"]
        lines.append(
            f"cone {name}  {quality:<8} dx {dx:+.3f}  dy {dy:+.3f}  dz {dz:+.3f} m"
            f"   clearance {c['clearance_m']:+.2f} m"[:width]
        )
        lines.append(f"        {words(dx, dy)}"[:width])
    if heading is not None:
        lines.append(f"heading {heading:+.2f} deg")
    lines.append("camera      state        fps  p99 ms  markers  last error")
    for name in sorted(state.health):
        h = state.health[name]
        age = now - float(h.get("t_s", 0.0))
        st = "STALE" if age > 2 * STALE_S else h.get("state", "?")
        seen = len(h.get("markers_seen") or [])
        expected = len(h.get("markers_expected") or [])
        p99 = h.get("proc_ms_p99")
        p99_text = f"{p99:7.1f}" if isinstance(p99, int | float) else "      -"
        lines.append(
            f"{name:<11} {st:<11}{h.get('fps', 0.0):5.1f} {p99_text}  {seen:>3}/{expected:<3}"
            f"  {h.get('last_error') or ''}"[:width]
        )
    s = state.session
    if s:
        lines.append(
            f"session {s['session']}: recording, {s['rows_written']} rows, "
            f"store {s['store_bytes'] / 1e6:.1f} MB, {s['decode_errors']} bad messages"[:width]
        )
    return "\n".join(lines)


def run_demo(
    scenario: str = DEFAULT_SCENARIO,
    model: str = DEFAULT_MODEL,
    fps: float = DEFAULT_FPS,
    seconds: float | None = None,
    headless: bool = False,
    keep: Path | None = None,
    emit: Callable[[str], None] = print,
) -> dict:
    """Runs the demo; returns the summary (the headless output)."""
    scratch = Path(tempfile.mkdtemp(prefix="topside-demo-")) if keep is None else Path(keep)
    scratch.mkdir(parents=True, exist_ok=True)
    procs = Processes()
    state = LiveState()
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    started = time.monotonic()
    try:
        site_path = write_live_site(scenario, model, fps, scratch)
        store = scratch / "topside.sqlite"
        publish = f"tcp://127.0.0.1:{free_port()}"
        env_site = ["--site", str(site_path)]
        procs.start("hub", ["hub", *env_site, "--db", str(store), "--publish", publish], scratch)
        from db.site import parse_site

        site = parse_site(site_path)
        for cam in site.cameras:
            procs.start(cam.id, ["worker", "--camera", cam.id, *env_site], scratch)
        sub.connect(publish)
        for prefix in (b"cone.", b"health.", b"session."):
            sub.setsockopt(zmq.SUBSCRIBE, prefix)
        last_draw = 0.0
        while seconds is None or time.monotonic() - started < seconds:
            if sub.poll(50):
                while True:
                    try:
                        state.take(sub.recv_multipart(zmq.NOBLOCK), time.time())
                    except zmq.Again:
                        break
            dead = procs.dead()
            if dead:
                name = dead[0]
                raise RuntimeError(
                    f"the {name} process stopped: {procs.last_line(name)} (log: {procs.logs[name]})"
                )
            if not headless and time.monotonic() - last_draw >= REDRAW_S:
                last_draw = time.monotonic()
                emit("\x1b[H\x1b[2J" + render(state, time.time()))
    except KeyboardInterrupt:
        pass
    finally:
        sub.close(0)
        codes = procs.stop()
        if keep is None:
            shutil.rmtree(scratch, ignore_errors=True)
    summary = {
        "scenario": scenario,
        "seconds": time.monotonic() - started,
        "exit_codes": codes,
        "cone_messages": state.cone_messages,
        "cones": {
            k: {"quality": v["quality"], "offset_m": v["offset_m"]} for k, v in state.cones.items()
        },
        "cameras": {
            k: {"state": v.get("state"), "fps": v.get("fps"), "proc_ms_p99": v.get("proc_ms_p99")}
            for k, v in state.health.items()
        },
        "rows_written": (state.session or {}).get("rows_written", 0),
        "folder": str(scratch) if keep is not None else None,
    }
    return summary


def format_summary(s: dict) -> str:
    lines = [f"demo {s['scenario']}: ran {s['seconds']:.1f} s"]
    for name, cam in sorted(s["cameras"].items()):
        fps = cam["fps"] if isinstance(cam["fps"], int | float) else math.nan
        lines.append(f"  camera {name:<10} {cam['state']:<8} {fps:5.1f} fps")
    for name, cone in sorted(s["cones"].items()):
        dx, dy, dz = cone["offset_m"]
        lines.append(
            f"  cone {name}: {cone['quality']:<8} dx {dx:+.3f} dy {dy:+.3f} dz {dz:+.3f} m"
        )
    lines.append(f"  {s['cone_messages']} cone states received, {s['rows_written']} rows recorded")
    clean = all(c == 0 for c in s["exit_codes"].values())
    lines.append("  every process stopped cleanly" if clean else f"  exit codes: {s['exit_codes']}")
    return "\n".join(lines)
