"""The set-down window live (issue 21, item 4): a real Hub in this process, on real sockets and
a real SQLite file, fed two cameras' measurements of a cone heaving in waves on a clock the test
sets: it announces a window when the heave is slow enough and none when it is not, publishes
`window.topside` with each cone's predicted heave, records the predictions, and DO NOT LOWER
says when the next window comes. The console draws the line (Pilot, 80x24 and 160x48)."""

import math

import numpy as np
import pytest
import sqlite_utils
import zmq

from console.cli.demo import free_port
from console.hub.rules import cone_conditions
from console.hub.service import Hub
from console.hub.setdown import SetDown
from console.tracking.cones import ConeState
from console.tui import present
from console.tui.app import TopsideConsole
from console.tui.client import SUBSCRIBE, HubClient, LiveState
from db.sitefile import parse_site
from tests.test_hub import SITE, beat, meas  # the hub tests' site: cone A, two cameras
from worker import protocol

FPS = 10.0
RUN_S = 75.0  # past the predictor's 60 s of history


def run_hub(tmp_path, heave_m: float, period_s: float = 8.0):
    """A hub fed RUN_S of a cone heaving heave_m (amplitude) at period_s, 2 m over its bucket;
    its window.topside body at the end and its store."""
    ports = {"p1": free_port(), "p2": free_port(), "hub": free_port()}
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(**ports))
    site = parse_site(path, check_files=False)
    store = tmp_path / "store.sqlite"
    hub_publish = f"tcp://127.0.0.1:{free_port()}"
    hub = Hub(site, store, publish=hub_publish)
    t0 = 1.8e9
    msgs = []
    for k in range(int(RUN_S * FPS)):
        t = t0 + k / FPS
        dz = 2.0 + heave_m * math.sin(2 * math.pi * (t - t0) / period_s)
        off = [0.02, -0.01, dz]
        msgs += [(t + 0.005, meas("cam1", k, t, off)), (t + 0.006, meas("cam2", k, t, off))]
    for j in range(int(RUN_S * 2)):
        t = t0 + j * 0.5
        msgs += [(t, beat("cam1", j, t)), (t, beat("cam2", j, t))]
    msgs.sort(key=lambda m: m[0])
    sub = zmq.Context.instance().socket(zmq.SUB)  # a console's subscription, as the TUI's
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(hub_publish)
    for prefix in SUBSCRIBE:
        sub.setsockopt(zmq.SUBSCRIBE, prefix)
    bodies, i, now = [], 0, t0
    try:
        while now < t0 + RUN_S:
            while i < len(msgs) and msgs[i][0] <= now:
                hub.handle(msgs[i][1], msgs[i][0])
                i += 1
            hub.lvc.subscriptions()  # as the hub's loop: admits the subscription
            hub.tick(now)
            while sub.poll(0):
                m = protocol.decode(sub.recv_multipart())
                if m.kind == "window":
                    bodies.append((now, m.body))
            now += 0.02
    finally:
        sub.close(0)
        hub.close()
    return bodies, store, hub


def test_a_slow_heave_gets_a_window_and_its_predictions_are_recorded(tmp_path):
    bodies, store, _ = run_hub(tmp_path, heave_m=0.2)  # at most 0.16 m/s of the 0.5 allowed
    first_t = bodies[0][0]
    learning = [b for t, b in bodies if t - first_t < 50.0]
    assert learning and all(not b["predicting"] for b in learning)
    assert "learning the motion" in learning[-1]["words"]
    _, last = bodies[-1]
    assert last["predicting"] and last["window"] is not None, last["words"]
    assert last["words"].startswith("window in ")
    strip = last["cones"]["A"]
    assert len(strip["dz_m"]) == len(strip["lead_s"]) == 21  # 0..20 s, a value a second
    assert min(strip["dz_m"]) > 1.7 and max(strip["dz_m"]) < 2.3  # the heave it has seen
    rows = list(sqlite_utils.Database(store)["predictions"].rows)
    assert rows and {r["cone"] for r in rows} == {"A"}
    assert abs(rows[-1]["dz2_m"] - 2.0) <= 0.25 and rows[-1]["sz2_m"] > 0.0
    assert rows[-1]["window"].startswith("window in ")


def test_a_heave_too_fast_for_the_limit_gets_no_window(tmp_path):
    bodies, store, _ = run_hub(tmp_path, heave_m=1.0)  # 0.79 m/s at its fastest
    _, last = bodies[-1]
    assert last["predicting"] and last["window"] is None
    assert last["words"] == "no window in the next 20 s"
    rows = list(sqlite_utils.Database(store)["predictions"].rows)
    assert rows[-1]["window"] == "no window in the next 20 s" and rows[-1]["window_in_s"] is None


def test_do_not_lower_says_when_the_next_window_comes():
    state = ConeState(
        t_s=0.0,
        frame=0,
        cone="A",
        offset_m=np.array([0.3, 0.0, 1.2]),
        cov_m2=np.diag([1e-4, 1e-4, 1e-4]),
        quality="fused",
        s_m=1.0,
        cameras=("c1", "c2"),
    )  # fmt: skip  (0.2 m over its bucket, 0.3 m to port: DO NOT LOWER whatever it does)
    (c,) = [
        c
        for c in cone_conditions("A", state, 0.0, 0.15, 100.0, 0.1, "next window in 7 s")
        if c.id == "do-not-lower.A"
    ]
    assert c.text.endswith("; next window in 7 s")


def window_state(now_s: float, body: dict) -> LiveState:
    state = LiveState()
    body = {"t_s": now_s, "horizon_s": 20.0, **body}
    state.take(protocol.encode("window", "topside", body), now_s)
    return state


def strip(values):
    return {"A": {"lead_s": list(range(21)), "dz_m": values, "sz_m": [0.01] * 21}}


def test_the_window_line_counts_down_and_draws_each_cones_heave():
    now = 1.8e9
    heave = [0.1 * math.sin(k / 3) for k in range(21)]
    w = {"start_s": now + 7.0, "end_s": now + 13.0, "open": False}
    body = {
        "predicting": True,
        "words": "window in 7 s for 6 s",
        "window": w,
        "cones": strip(heave),
    }
    state = window_state(now, body)
    text, style = present.window_line(state, now + 2.0, 160)
    assert text.startswith("set-down: window in 5 s for 6 s")  # counted down between messages
    assert "heave next 20 s (0.20 m): A ▅▆▇█" in text  # the middle of its range, then up
    text, style = present.window_line(window_state(now + 7.5, body), now + 8.0, 160)
    assert text.startswith("set-down: WINDOW NOW, 5 s left") and "reverse" in style
    text, _ = present.window_line(window_state(now + 5.5, body), now + 6.0, 60)  # words alone
    two = window_state(now, {**body, "cones": {**strip(heave), "D": strip(heave)["A"]}})
    for width in range(60, 161):
        assert len(present.window_line(two, now + 2.0, width)[0]) <= width  # never cut off
    assert text == "set-down: window in 1 s for 6 s"
    assert "no prediction from the hub for 9 s" in present.window_line(state, now + 9.0, 80)[0]
    assert "yet" in present.window_line(LiveState(), now, 80)[0]
    learning = {"predicting": False, "words": "window: learning the motion (12 of 60 s)",
                "window": None, "cones": {}}  # fmt: skip
    text, _ = present.window_line(window_state(now, learning), now, 80)
    assert text == "set-down: window: learning the motion (12 of 60 s)"


def test_a_malformed_window_message_is_drawn_as_far_as_it_goes():
    """Numbers that are not numbers (from a broken or hostile hub) never stop the console."""
    now = 1.8e9
    strips = {"A": {"lead_s": [0, 1], "dz_m": ["1", None, float("nan")]}, "D": 7}
    bad = {"predicting": True, "words": "window in 3 s for 5 s", "window": {"start_s": "x"}}
    bad["cones"] = strips
    text, _ = present.window_line(window_state(now, bad), now, 160)
    assert text.startswith("set-down: window in 3 s for 5 s")
    assert present.spark(["1", True, 0.5], 0.0, 1.0, 3) == "  ▅"


def test_spark_is_one_scale_for_all_and_blank_where_unknown():
    assert present.spark([0.0, 0.5, 1.0], 0.0, 1.0, 3) == "▁▅█"
    assert present.spark([0.0, None, 1.0], 0.0, 1.0, 3) == "▁ █"
    assert present.spark([0.5] * 5, 0.5, 0.5, 5) == "▁" * 5


@pytest.mark.parametrize("size", [(80, 24), (160, 48)])
def test_the_console_shows_the_window_under_the_cones(size):
    now = 1.8e9
    w = {"start_s": now + 7.0, "end_s": now + 13.0, "open": True}
    body = {"predicting": True, "words": "", "window": w, "cones": strip([0.0] * 21)}
    state = window_state(now, body)
    client = HubClient(f"tcp://127.0.0.1:{free_port()}", state, clock=lambda: now)

    async def go() -> None:
        app = TopsideConsole(client.endpoint, client=client, clock=lambda: now)
        async with app.run_test(size=size) as pilot:
            for _ in range(100):  # laid out and drawn (a loaded machine takes its time)
                await pilot.pause(0.1)
                if app.window_text:
                    break
            assert app.window_text.startswith("set-down: window in 7 s for 6 s or more")
            assert "heave next 20 s (0.00 m): A ▁▁▁▁▁" in app.window_text
            assert len(app.window_text) <= size[0]  # never cut: the strips fit what is left

    import asyncio

    asyncio.run(go())


def test_the_report_sets_the_predictions_against_what_happened(tmp_path):
    from console.analysis.report import build_report
    from console.analysis.report.data import read_session
    from console.analysis.report.prediction import score

    _, store, _ = run_hub(tmp_path, heave_m=0.2)
    data = read_session(store, 1)
    scored = score(data)
    (two,) = [h for h in scored.horizons if h.horizon_s == 2]
    assert two.n > 5 and two.ratio[2] < 0.5  # a clean sine, 2 s ahead: far better than its RMS
    assert scored.windows.announced == 0  # every window open from now: none 3 s ahead to score
    out = tmp_path / "report.html"
    result = build_report(store, 1, out)
    assert "prediction" in result["plots"]
    page = out.read_text()
    assert "Set-down prediction against what happened" in page and "RMS z / motion" in page


def test_an_announced_window_is_scored_by_what_the_cones_then_did():
    from console.analysis.report.data import ConeSeries, SessionData
    from console.analysis.report.prediction import score

    t = np.arange(0.0, 60.0, 0.1)
    calm = np.where((t > 20) & (t < 30), 0.0, 0.3)  # heave amplitude: calm from 20 to 30 s
    dz = 2.0 + calm * np.sin(2 * np.pi * t / 8.0)
    cone = ConeSeries(
        "A", 1.0, 0.15, t, np.arange(t.size), np.stack([0 * t, 0 * t, dz], 1), t * np.nan,
        dz - 1.0, np.array(["fused"] * t.size),
    )  # fmt: skip
    from console.analysis.report.data import PREDICTED

    pred = {"t_s": t[::10], **{k: np.full(60, np.nan) for k in PREDICTED}}  # only windows here
    data = SessionData(
        {"id": 1}, {"toml": "[site]\nheave_speed_limit_mps = 0.1\n"}, {}, {}, [], {"A": cone},
        {}, {}, [], [], (0.0, 60.0), {"A": pred},
        [(16.0, 5.0, 4.0), (17.0, 4.0, 4.0), (30.0, 5.0, 5.0), (40.0, 1.0, 5.0)],
    )  # fmt: skip
    w = score(data).windows
    # 21-25 s calm: held; the same window said again at 17 s: once; 35-40 s waves: not held;
    # one announced 1 s ahead: not scored
    assert (w.announced, w.held) == (2, 1)
    assert [held for *_, held in w.windows] == [True, False]


def test_a_cone_that_leaves_its_waves_is_no_longer_said_to_be_learning(tmp_path):
    """Past its minute of history, a cone whose present is no wave of its sea (a 1 m step)
    gets no forecast: the line says so, not 'learning the motion (60 of 60 s)'."""
    ports = {"p1": free_port(), "p2": free_port(), "hub": free_port()}
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(**ports))
    setdown = SetDown(parse_site(path, check_files=False))
    t0, said = 1.8e9, {}
    rng = np.random.default_rng(3)
    for k in range(int(100.0 * FPS)):
        t = k / FPS
        dz = 2.0 + 0.2 * math.sin(2 * math.pi * t / 8.0) - (1.0 if t >= 90.0 else 0.0)
        off = np.array([0.02, -0.01, dz]) + rng.normal(0.0, 0.002, 3)
        cov = np.eye(3) * 1e-6
        setdown.track(ConeState(t0 + t, k, "A", off, cov, "fused", 1.0))
        if k % FPS == 0:
            setdown.step(t0 + t)
            said[round(t)] = setdown.words(t0 + t)
    assert "learning the motion" in said[30]
    assert not said[85].startswith("window: learning"), said[85]
    assert said[92] == "window: no forecast now: a cone left its wave motion", said[92]


def test_a_cone_gone_silent_makes_no_window_from_its_old_forecast(tmp_path):
    """A calm heave, then the cone's tracked states stop for 10 s (its cameras lost): the
    window its last forecast showed was announced on through the whole silence. Now 2 s of
    silence (hub clock) withdraw it and its strip, and the line says why; the forecast is
    back 4 s after the data are."""
    ports = {"p1": free_port(), "p2": free_port(), "hub": free_port()}
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(**ports))
    setdown = SetDown(parse_site(path, check_files=False))
    t0, said, bodies = 1.8e9, {}, {}
    rng = np.random.default_rng(1)
    for k in range(int(120.0 * FPS)):
        t = k / FPS
        if not 90.0 <= t < 100.0:
            dz = 2.0 + 0.05 * math.sin(2 * math.pi * t / 8.0)
            off = np.array([0.02, -0.01, dz]) + rng.normal(0.0, 0.002, 3)
            setdown.track(ConeState(t0 + t, k, "A", off, np.eye(3) * 1e-6, "fused", 1.0), t0 + t)
        if k % FPS == 0:
            bodies[round(t)], _ = setdown.step(t0 + t)
            said[round(t)] = setdown.words(t0 + t)
    assert bodies[89]["window"] is not None, said[89]  # 5 cm of heave: quiet
    for second in range(93, 100):
        assert said[second] == "window: no forecast now: a cone's data broke off", said[second]
        assert bodies[second]["window"] is None and bodies[second]["cones"] == {}
    assert bodies[110]["window"] is not None, said[110]


def test_once_every_cone_is_in_its_bucket_no_window_is_waited_for(tmp_path):
    """A heave 2 m over the bucket, then the cone lowered into it (clearance below 0) and
    held there: the landed demo's line read 'a cone left its wave motion'. Now it says that no
    window is needed, and the lowering's line before the entry is the predictor's own; once its
    data stop, that they did."""
    ports = {"p1": free_port(), "p2": free_port(), "hub": free_port()}
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(**ports))
    setdown = SetDown(parse_site(path, check_files=False))
    s_m = 1.0  # the cone's conical part: entered once dz is below it
    t0, said, bodies = 1.8e9, {}, {}
    rng = np.random.default_rng(4)
    for k in range(int(130.0 * FPS)):
        t = k / FPS
        dz = 2.0 + 0.1 * math.sin(2 * math.pi * t / 8.0) - min(max(t - 90.0, 0.0) * 0.1, 1.5)
        off = np.array([0.02, -0.01, dz]) + rng.normal(0.0, 0.002, 3)
        setdown.track(ConeState(t0 + t, k, "A", off, np.eye(3) * 1e-6, "fused", s_m), t0 + t)
        if k % FPS == 0:
            bodies[round(t)], _ = setdown.step(t0 + t)
            said[round(t)] = setdown.words(t0 + t)
    entered = [t for t in said if 2.0 + 0.1 - min(max(t - 90.0, 0.0) * 0.1, 1.5) < s_m - 0.1]
    assert entered and min(entered) > 90
    assert "every cone is in its bucket" not in said[85], said[85]
    for t in entered:
        assert said[t] == "window: none needed: every cone is in its bucket", (t, said[t])
        assert bodies[t]["landed"] and bodies[t]["monitored"] == ["A"]  # the console checks
    assert not bodies[85]["landed"]
    # its newest state arrives late (a loaded box: 1.5 s old), then its data stop: its last
    # word is not enough
    late = np.array([0.02, -0.01, 0.4])
    setdown.track(
        ConeState(t0 + 130.0, 1300, "A", late, np.eye(3) * 1e-6, "fused", s_m), t0 + 131.5
    )
    setdown.step(t0 + 131.5)
    assert "every cone is in its bucket" not in setdown.words(t0 + 131.5)
    setdown.step(t0 + 134.0)
    assert setdown.words(t0 + 134.0) == "window: no forecast now: a cone's data broke off"


def test_the_console_says_no_window_nor_landed_while_a_cone_it_shows_is_stale():
    """The hub judges its cones' freshness when it publishes, once a second; on a loaded box
    the demo's console showed four panels 'STALE, newest 1 s old' under 'every cone is in its
    bucket'. The console checks the hub's monitored cones by its own clock."""
    now = 1.8e9
    landed = {"predicting": False, "landed": True, "monitored": ["A", "B"], "window": None,
              "words": "window: none needed: every cone is in its bucket", "cones": {}}  # fmt: skip
    window = {"predicting": True, "landed": False, "monitored": ["A", "B"],
              "words": "window in 7 s for 6 s", "cones": strip([0.0] * 21),
              "window": {"start_s": now + 7.0, "end_s": now + 13.0, "open": False}}  # fmt: skip

    def console(body: dict, b_age_s: float | None) -> LiveState:
        state = window_state(now, body)
        for cone, age in (("A", 0.2), ("B", b_age_s)):
            if age is not None:
                cone_body = {"t_s": now - age, "offset_m": [0.0, 0.0, 0.4], "quality": "fused"}
                state.take(protocol.encode("cone", cone, cone_body), now)
        return state

    fresh = present.window_line(console(landed, 0.3), now + 0.1, 160)[0]
    assert fresh == "set-down: window: none needed: every cone is in its bucket"
    # landed and predicting (cones at rest in their buckets make a window that never ends):
    # the hub's words, not a countdown (the demo's landed topside read "WINDOW NOW, 19 s
    # left")
    resting = {**window, "landed": True, "words": landed["words"]}
    text = present.window_line(console(resting, 0.3), now + 0.2, 160)[0]
    assert text == "set-down: window: none needed: every cone is in its bucket", text  # no strip
    assert present.window_line(console(window, 0.3), now + 0.1, 160)[0].startswith(
        "set-down: window in 7 s for 6 s"
    )
    for body in (landed, window):
        for b_age_s in (1.5, None):  # B's data late on this console, or never heard from
            text, style = present.window_line(console(body, b_age_s), now + 0.1, 160)
            assert text == "set-down: window: no forecast now: a cone's data is late", text
            assert "bold" in style
    # a hub that names no monitored cones: the cones this console has heard from
    old_hub = {k: v for k, v in landed.items() if k != "monitored"}
    assert "is late" in present.window_line(console(old_hub, 1.5), now + 0.1, 160)[0]
    assert "bucket" in present.window_line(console(old_hub, 0.3), now + 0.1, 160)[0]
