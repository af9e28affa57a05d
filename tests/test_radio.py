"""A drone's worker behind a radio link (bench/faults.py RadioLink: its own network namespace,
a veth pair to the hub's namespace with netem's 100 +- 50 ms delay, 5 % loss and 2 Mbit/s):
nothing it measures is lost, across a cut of the link too, and the hub's health of the
camera shows the link's latency and loss; the camera's datagrams (docs/protocol.md) bring
measurements first and show the radio's loss before the cut. The cut outlasts the links'
heartbeat timeout, so the connection drops and the hub must ask the worker's spool (a cut
inside the timeout is bridged by TCP alone, and tests nothing of the catch-up). The 30 s cut:
bench/faults.py."""

import os
import sqlite3
import time

import pytest

from bench.faults import NetworkError, RadioLink, RadioSession, late_rows, read_store, seq_holes
from worker.run import LINK_PING_MS, LINK_TIMEOUT_MS

SCENARIO = "c2-p8"
FPS = 10.0
CUT_S = (LINK_TIMEOUT_MS + 2 * LINK_PING_MS) / 1000.0 + 2.0  # 9 s: past the timeout


def wait_for(test, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got = test()
        except sqlite3.Error:  # the store not made yet
            got = None
        if got:
            return got
        time.sleep(0.2)
    return None


def rows_after(s: RadioSession, t_s: float) -> int:
    sql = "select count(*) from pair_measurements where camera = ? and t_s > ? and late = 0"
    return read_store(s.store, sql, [s.CAMERA, t_s])[0][0]


def test_a_worker_behind_a_lossy_radio_link_loses_nothing_across_a_cut(tmp_path):
    try:
        link = RadioLink(f"t{os.getpid() % 100000}")
    except NetworkError as exc:
        pytest.skip(f"cannot make network namespaces here (needs CAP_NET_ADMIN): {exc}")
    try:
        s = RadioSession(link, tmp_path, SCENARIO, FPS)
        try:
            assert wait_for(lambda: rows_after(s, 0.0) >= 50, 300), f"no rows: see {tmp_path}"
            before_cut = wait_for(lambda: (h := s.link_health()).get("datagrams") and h, 30)
            link.cut()
            time.sleep(CUT_S)  # the cut itself: the worker measures on, nothing gets through
            link.restore()
            t1 = time.time()
            cam = s.CAMERA
            caught_up = wait_for(
                lambda: (
                    rows_after(s, t1) and not seq_holes(s.store, cam) and late_rows(s.store, cam)
                ),
                180,
            )
            holes = seq_holes(s.store, cam)
            # the figures of a heartbeat after the catch-up: the newest before it may be one
            # the new link brought before the gap was seen (none missing, none lost: the flake
            # of lost_live == 0, once in 22 loaded runs)
            t2 = time.time()
            health = wait_for(lambda: (h := s.link_health(t2)).get("missing") == 0 and h, 30)
            cone_ms = list(s.cone_latency_ms)
            said = read_store(s.store, "select t_s, kind, text from events order by t_s")
        finally:
            codes = s.close()
    finally:
        link.close()
    assert caught_up, f"seqs missing after the link came back: {holes[:10]} (see {tmp_path})"
    assert codes == {"hub": 0, "worker": 0}
    assert health, "the hub's health of the camera has no link figures"
    assert health["latency_ms_p50"] > 50.0  # netem's least delay: the link shows in it
    why = f"{health}; the hub said: {[e for e in said if e[1] in ('catchup', 'camera')]}"
    assert health["lost_live"] > 0 and health["recovered"] == health["lost_live"], why
    assert health["gone"] == 0, why
    # The datagrams beside the link (the site's datagrams = true): some measurements came first
    # by one, and their counters show the radio's own loss (5 %)
    assert health["datagram_first"] > 0
    assert before_cut and 0.0 <= before_cut["datagram_loss"] < 0.2, before_cut
    assert cone_ms, "no cone state reached a console through the hub"
