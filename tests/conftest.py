"""Shared fixtures: the real OpenCV sample data in /work/shared/data/real, a recorded session."""

from pathlib import Path

import pytest

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session", autouse=True)
def compiled_fit() -> None:
    """The measurer's compiled parts compiled (or loaded from their cache) before any test
    starts a worker: on a fresh clone a compile takes seconds, and workers started at once would
    each compile them."""
    from worker.measure import warm_up

    warm_up()


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The real-data folder; a missing folder is a failure, never a skip."""
    if not REAL_DATA.is_dir():
        pytest.fail(
            f"real test data not found: looked for the folder {REAL_DATA} "
            "(tests/../../shared/data/real); restore it, these tests must not be skipped"
        )
    return REAL_DATA


@pytest.fixture(scope="session")
def sim_session(tmp_path_factory) -> Path:
    """A real recorded session, shared by the export and report tests (recording costs the
    most): four simulated cameras on one scene clock (sim://c2-p5?...&epoch=E), one worker
    process each and the hub recording into a SQLite file, as the demo runs them, until the
    store holds 4 s of tracked cones. The store."""
    import sqlite3
    import time
    from contextlib import closing

    from console.cli.demo import Processes, free_port, write_live_site
    from db.sitefile import parse_site

    folder = tmp_path_factory.mktemp("sim-session")
    site = write_live_site("c2-p5", "thesis", 10.0, folder)
    store = folder / "topside.sqlite"
    procs = Processes()
    args = ["--site", str(site)]
    publish = f"tcp://127.0.0.1:{free_port()}"
    try:
        procs.start("hub", ["hub", *args, "--db", str(store), "--publish", publish], folder)
        for cam in parse_site(site).cameras:
            procs.start(cam.id, ["worker", "--camera", cam.id, *args], folder)
        deadline = time.monotonic() + 120.0
        while True:
            assert not procs.dead(), f"{procs.dead()} stopped: see the logs in {folder}"
            assert time.monotonic() < deadline, f"too little recorded in 120 s: {folder}"
            time.sleep(0.5)
            if not store.exists():
                continue
            # Closed at once: a reader still open when the hub stops keeps the WAL beside it.
            with closing(sqlite3.connect(f"file:{store}?mode=ro", uri=True)) as db:
                try:
                    rows = db.execute("select count(*) from cone_offsets").fetchone()[0]
                    sql = "select count(*) from cone_offsets where quality = 'fused'"
                    fused = db.execute(sql).fetchone()[0]
                    sql = "select count(distinct camera) from pair_measurements"
                    n_cams = db.execute(sql).fetchone()[0]
                except sqlite3.Error:  # the hub is still making its tables
                    continue
            # 4 cones, 40 epochs at 10 fps, and cones A and D fused (both their cameras) in
            # 40 each: on a loaded box the drones' workers start late, and a session of one
            # camera per cone scores its depth bias on the moving topside as a frame of lag
            if rows >= 4 * 40 and n_cams == 4 and fused >= 2 * 40:
                break
    finally:
        codes = procs.stop()
    assert set(codes.values()) == {0}, codes
    return store
