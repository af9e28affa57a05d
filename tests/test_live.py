"""The live pipeline end to end, all real: worker processes on a rendered bundle's videos publish
over ZeroMQ on 127.0.0.1 to a hub process that records into a SQLite file; a worker killed
mid-session leaves what was recorded intact, the hub reports the camera lost, and a restarted
worker resumes the same session. Also the demo, headless."""

import csv
import dataclasses
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import sqlite_utils
import zmq

from console.cli.demo import free_port
from db.sitefile import parse_site, site_to_toml
from tests.cli import topside
from worker import protocol
from worker.sim.bundle import render_bundle

TOPSIDE = [sys.executable, "-m", "console.cli"]
SECONDS = 1.0


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("live") / "c2-p5"
    return render_bundle("c2-p5", out, camera="thesis", duration_s=SECONDS)


def live_site(bundle: Path, folder: Path) -> Path:
    """The bundle's site, every camera publishing on a free port, paths absolute."""
    site = parse_site(bundle / "site.toml")
    cameras = tuple(
        dataclasses.replace(
            c,
            source=f"file:{bundle / 'videos' / (c.id + '.avi')}",
            calibration=str(c.calibration_path(site)),
            endpoint=f"tcp://127.0.0.1:{free_port()}",
        )
        for c in site.cameras
    )
    path = folder / "site.toml"
    path.write_text(site_to_toml(dataclasses.replace(site, path=path, cameras=cameras)))
    return path


@pytest.fixture
def spawn():
    """Starts `topside ...` processes; whatever happens, none outlives the test."""
    started: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        p = subprocess.Popen([*TOPSIDE, *args], stderr=subprocess.PIPE, text=True)
        started.append(p)
        return p

    yield start
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def wait_for_event(store: Path, text: str, timeout_s: float) -> list[str]:
    """The events' texts once one is text (or at timeout_s)."""
    deadline = time.monotonic() + timeout_s
    texts: list[str] = []
    while time.monotonic() < deadline and text not in texts:
        texts = [e["text"] for e in sqlite_utils.Database(store)["events"].rows]
        time.sleep(0.2)
    return texts


def wait_rows(store: Path, table: str, n: int, timeout_s: float = 30.0) -> int:
    deadline = time.monotonic() + timeout_s
    count = 0
    while time.monotonic() < deadline:
        if store.exists():
            try:
                count = sqlite_utils.Database(store)[table].count
            except Exception:  # the table is made by the hub's first migration
                count = 0
            if count >= n:
                return count
        time.sleep(0.2)
    return count


def stop(p: subprocess.Popen) -> int:
    p.send_signal(signal.SIGTERM)
    return p.wait(10)


def test_workers_to_hub_to_store_with_replay_values_and_a_killed_worker(bundle, tmp_path, spawn):
    site_path = live_site(bundle, tmp_path)
    site = parse_site(site_path)
    store = tmp_path / "store.sqlite"
    publish = f"tcp://127.0.0.1:{free_port()}"
    # epochs wait up to 5 s for a camera behind (the default 50 ms left a loaded box's late
    # frames recorded but untracked: 93 of 124 cone rows)
    hub = spawn("hub", "--site", str(site_path), "--db", str(store), "--publish", publish,
                "--latency-ms", "5000")  # fmt: skip
    time.sleep(1.0)
    cams = [c.id for c in site.cameras]
    workers = {c: spawn("worker", "--camera", c, "--site", str(site_path), "--rate", "fast")
               for c in cams}  # fmt: skip
    frames = sum(1 for _ in csv.DictReader((bundle / "truth.csv").open())) // 4
    expected = frames * len(cams)
    assert wait_rows(store, "pair_measurements", expected, 90) == expected
    time.sleep(0.5)
    for c, w in workers.items():  # the files have ended; the workers wait for more
        assert stop(w) == 0, f"{c}: {w.stderr.read()}"
    assert sqlite_utils.Database(store)["pair_measurements"].count == expected

    # The same values as `topside replay --track` (the workers' detection) of the same frames.
    replayed = tmp_path / "replay.csv"
    assert topside("replay", bundle, "--out", replayed, "--track").returncode == 0
    want = {
        (r["camera"], int(r["frame"])): [float(r[k]) for k in ("dx_m", "dy_m", "dz_m")]
        for r in csv.DictReader(replayed.open())
    }
    db = sqlite_utils.Database(store)
    got = {(r["camera"], r["frame"]): [r["dx_m"], r["dy_m"], r["dz_m"]]
           for r in db["pair_measurements"].rows}  # fmt: skip
    assert set(got) == set(want)
    worst = max(np.abs(np.subtract(got[k], want[k])).max() for k in want)
    assert worst <= 5e-7  # the replay CSV has six decimals
    assert wait_rows(store, "cone_offsets", frames * 4) >= frames * 4  # A, D tracked; B, C derived

    # A worker that dies mid-session: the hub says the camera is lost; the data stays.
    console = zmq.Context.instance().socket(zmq.SUB)
    console.setsockopt(zmq.LINGER, 0)
    console.setsockopt(zmq.RCVTIMEO, 500)
    console.connect(publish)
    console.setsockopt(zmq.SUBSCRIBE, b"health.drone-a")
    looping = spawn("worker", "--camera", "drone-a", "--site", str(site_path), "--loop")
    # measuring and recorded (a fixed 3 s could pass before a loaded box's worker had started)
    assert wait_rows(store, "pair_measurements", expected + 10, 60) >= expected + 10
    looping.kill()  # kill -9
    looping.wait(5)
    lost = None
    deadline = time.monotonic() + 8
    while time.monotonic() < deadline and lost is None:
        try:
            body = protocol.decode(console.recv_multipart()).body
        except zmq.Again:
            continue
        if body.get("lost"):
            lost = body
    assert lost is not None and lost["state"] == "lost"
    before = db["pair_measurements"].count
    assert before > expected

    again = spawn("worker", "--camera", "drone-a", "--site", str(site_path), "--loop")
    assert wait_rows(store, "pair_measurements", before + 10, 60) >= before + 10
    wait_for_event(store, "camera drone-a is back", 30)  # its heartbeat taken
    assert stop(again) == 0
    console.close(0)
    assert stop(hub) == 0, hub.stderr.read()
    db = sqlite_utils.Database(store)
    assert db["pair_measurements"].count > before  # resumed, in the same session
    assert [s["id"] for s in db["sessions"].rows] == [1]
    texts = [e["text"] for e in db["events"].rows]
    assert any("no heartbeat" in t for t in texts) and "camera drone-a is back" in texts
    assert db.execute("pragma integrity_check").fetchone()[0] == "ok"


def test_demo_headless_runs_every_part_and_leaves_nothing_behind(tmp_path):
    # 20 s: four sim workers open their scene in about 3 s here, but a fresh clone's CI, with
    # another test file's processes beside it, had all four still 'opening' after 12 s
    r = topside("demo", "--headless", "--seconds", "20", "--out", str(tmp_path / "d"), "--json")
    assert r.returncode == 0, r.stderr
    import json

    s = json.loads(r.stdout)
    assert set(s["exit_codes"].values()) == {0}, s["exit_codes"]
    assert len(s["cameras"]) == 4 and all(c["state"] == "live" for c in s["cameras"].values())
    assert set(s["cones"]) == {"A", "B", "C", "D"}
    assert {s["cones"][c]["quality"] for c in "BC"} == {"derived"}
    assert s["cone_messages"] > 0 and s["rows_written"] > 0
    left = subprocess.run(["pgrep", "-f", str(tmp_path / "d")], capture_output=True, text=True)
    assert left.stdout == "", "processes left behind: " + left.stdout
