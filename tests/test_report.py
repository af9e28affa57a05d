"""The session report: one self-contained HTML file with its plots, on a session recorded by real
workers and a real hub from simulated cameras (the truth recomputed from the scene clock), and
on a store the hub's Recorder filled with known errors against a bundle's truth.csv (the thesis
metrics, exactly)."""

import base64
import csv
import json
import math
import re
import stat

import cv2
import numpy as np
import pytest

from console.cones import ConeState
from console.evaluate import read_truth
from console.report import state_segments, thin, with_gaps
from db.record import Recorder, open_session, site_id_for
from db.site import parse_site, site_to_toml
from db.store import open_store
from tests.cli import topside
from worker.sim.bundle import bundle_site, write_truth
from worker.sim.scenarios import SCENARIOS

PLOTS = ["offsets", "clearance", "heading", "rate", "health", "timeline"]
TRUTH_PLOTS = ["truth", "errors", "distribution"]


def images(page: str) -> list[np.ndarray]:
    """Every image of the page, decoded; the page must hold no other source of anything."""
    sources = re.findall(r"""src=['"]([^'"]+)['"]""", page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in page and "<link" not in page and "url(" not in page
    out = []
    for s in sources:
        png = np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8)
        out.append(cv2.imdecode(png, cv2.IMREAD_COLOR))
    return out


@pytest.fixture(scope="module")
def sim_report(sim_session, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "report.html"
    r = topside("report", "last", "--db", sim_session, "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    return out, json.loads(r.stdout)


def test_the_report_of_a_recorded_session_has_every_plot_embedded(sim_report):
    out, result = sim_report
    assert result["plots"] == PLOTS + TRUTH_PLOTS
    page = out.read_text()
    pictures = images(page)
    assert len(pictures) == len(result["plots"])
    for image in pictures:
        assert image is not None and image.shape[1] == 1000 and image.std() > 10
    for name in result["plots"]:
        assert f"id='{name}'" in page
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert "Session 1: demo c2-p5" in page and "stern-a (sim://c2-p5?" in page
    assert "No alarms (not in this store)" in page and "hub started a new session" in page


def test_a_simulated_session_is_scored_against_the_truth_of_its_scene_clock(sim_report):
    """Matched by the clock the cameras rendered by: an error in it would cost metres (the
    topside moves at up to 0.5 m/s)."""
    out, result = sim_report
    assert result["truth"].startswith("the simulator: scenario c2-p5 at 10 fps")
    scores = result["scores"]["per_cone"]
    assert {(s["group"], s["axis"]) for s in scores} == {
        (f"cone {c}", a) for c in "AD" for a in "xyz"
    }
    for s in scores:
        assert s["n"] >= 20 and s["p95_m"] < 0.02, s
    assert {s["group"] for s in result["scores"]["derived"]} == {"cone B derived", "cone C derived"}
    page = out.read_text()
    assert "MAE, MAX, sigma and mu" in page and "tolerance (150 mm)" in page


@pytest.fixture(scope="module")
def known_errors(tmp_path_factory):
    """A bundle's truth.csv (scenario c2-p8: lowering, sway and yaw) and a store in which the
    hub's Recorder wrote the cones of each of its frames with known errors: A +10 mm in x,
    D -20 mm in z, the heading +0.05 deg, the derived cones B and C exact."""
    folder = tmp_path_factory.mktemp("known")
    spec = SCENARIOS["c2-p8"]
    layout = spec.layout
    fps, n = 10.0, 120
    write_truth(folder / "truth.csv", np.arange(n) / fps, spec.motion(), layout)
    site_path = folder / "site.toml"
    site_path.write_text(site_to_toml(bundle_site(layout, "known errors", site_path)))
    site = parse_site(site_path, check_files=False)
    truth, heading, _ = read_truth(folder / "truth.csv")
    db = open_store(folder / "store.sqlite")
    session, _ = open_session(db, site_id_for(db, site))
    rec = Recorder(db, session)
    error = {"A": (0.010, 0.0, 0.0), "D": (0.0, 0.0, -0.020)}
    cov = np.diag([1e-6, 1e-6, 1e-6])
    for k in range(n):
        for cone in site.cones:
            offset = truth[cone.name][k] + np.array(error.get(cone.name, (0.0, 0.0, 0.0)))
            quality = "fused" if cone.name in error else "derived"
            rec.cone(
                ConeState(
                    1.7e9 + k / fps, k, cone.name, offset, cov, quality, cone.s_m, heading[k] + 0.05
                )
            )
    assert rec.flush().error is None
    db.conn.close()
    return folder


def test_a_bundle_truth_gives_the_thesis_metrics_of_the_known_errors(known_errors, tmp_path):
    out = tmp_path / "r.html"
    r = topside(
        "report",
        "1",
        "--db",
        known_errors / "store.sqlite",
        "--out",
        out,
        "--truth",
        known_errors / "truth.csv",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["plots"] == PLOTS + TRUTH_PLOTS
    want = {("A", "x"): 0.010, ("D", "z"): -0.020}
    for s in result["scores"]["per_cone"]:
        e = want.get((s["group"].split()[1], s["axis"]), 0.0)
        assert s["n"] == 120 and s["avail_pct"] == 100.0
        assert s["mae_m"] == pytest.approx(abs(e), abs=1e-9)
        assert s["max_m"] == pytest.approx(abs(e), abs=1e-9)
        assert s["mu_m"] == pytest.approx(e, abs=1e-9)
        assert s["sigma_m"] == pytest.approx(0.0, abs=1e-9)
    for s in result["scores"]["derived"]:
        assert s["mae_m"] == pytest.approx(0.0, abs=1e-9)
    assert result["scores"]["heading"]["mu_m"] == pytest.approx(0.05, abs=1e-6)
    overall = result["scores"]["overall"]["mae_m"]
    assert overall == pytest.approx((0.010 + 0.020) / 6, abs=1e-9)
    page = out.read_text()
    assert len(images(page)) == 9
    assert "<td>cone A</td><td>x</td><td>120</td><td>10.0</td><td>10.0</td>" in page
    assert "<td>cone D</td><td>z</td><td>120</td><td>20.0</td><td>20.0</td><td>0.0</td>" in page


def test_without_truth_the_report_says_why_and_a_foreign_truth_is_refused(known_errors, tmp_path):
    out = tmp_path / "r.html"
    store = known_errors / "store.sqlite"
    r = topside("report", "1", "--db", store, "--out", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"report of session 1 written to {out}")
    assert "no ground truth: its cameras are not simulated (sim://): give --truth" in r.stdout
    page = out.read_text()
    assert len(images(page)) == len(PLOTS)
    assert "No ground truth: its cameras are not simulated" in page

    foreign = tmp_path / "truth.csv"
    with (known_errors / "truth.csv").open(newline="") as src, foreign.open("w") as dst:
        rows = list(csv.DictReader(src))
        w = csv.DictWriter(dst, list(rows[0]))
        w.writeheader()
        w.writerows({**row, "frame": int(row["frame"]) + 10_000} for row in rows)
    r = topside("report", "1", "--db", store, "--out", tmp_path / "f.html", "--truth", foreign)
    assert r.returncode == 2 and "no row of session 1 matches the truth" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "f.html").exists()


def test_thin_draws_like_the_whole_series():
    t = np.arange(100_000) / 30.0
    y = np.sin(t) + (t > 1000) * (t < 1000.05) * 5.0  # a one-frame spike
    tt, yy = thin(t, y, 1000)
    assert tt.size <= 2 * 1000 + 100 and np.all(np.diff(tt) >= 0)
    assert yy.max() == y.max() and yy.min() == y.min()


def test_gaps_and_lost_heartbeats():
    t, y = with_gaps(np.array([0.0, 0.1, 0.2, 5.0, 5.1]), np.arange(5.0), 1.0)
    assert np.isnan(y[3]) and np.isnan(t[3]) and y.size == 6
    beats = np.array([0.0, 0.5, 1.0, 6.0, 6.5])
    states = np.array(["live", "live", "live", "stalled", "live"], dtype=object)
    segments = state_segments(beats, states, stale_s=2.0)
    assert [s[2] for s in segments] == ["live", "lost", "stalled", "live"]
    assert segments[1][:2] == (3.0, 6.0) and math.isclose(segments[0][1], 3.0)
