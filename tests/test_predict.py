"""The wave-motion predictor and the set-down windows (issue 21, console/tracking/predict.py)."""

from __future__ import annotations

import csv
import math
import shutil
import subprocess
import sys

import numpy as np

from console.analysis.predict import PRED_COLUMNS, predict_file, predict_rows
from console.tracking.predict import (
    Limits,
    MotionPredictor,
    PredictorConfig,
    Window,
    ar_ahead,
    burg,
    first_run,
    inside,
    next_window,
    quiet_mask,
    within,
)

FPS = 15.0
# A narrow-band sea: three close components per axis, heave a quarter period from the
# horizontal as in the sim's waves, plus 3 mm of measurement noise.
PERIODS_S = (7.3, 8.0, 8.9)
AMPS_M = (0.10, 0.20, 0.12)


def synthetic(duration_s: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1 / FPS)
    x = np.zeros((t.size, 3))
    for period, amp in zip(PERIODS_S, AMPS_M, strict=True):
        phase = rng.uniform(0, 2 * math.pi)
        arg = 2 * math.pi * t / period + phase
        x[:, 0] += 0.7 * amp * np.sin(arg)
        x[:, 1] += 0.5 * amp * np.sin(arg + 0.3)
        x[:, 2] += amp * np.cos(arg)
    x[:, 2] += 1.5  # the hold height
    return t, x + rng.normal(0.0, 0.003, x.shape)


def scores(t, x, horizons=(2.0, 5.0), warm_s=90.0):
    """Per horizon: RMS error / motion RMS of ours, hold-last and constant velocity, and the
    fraction of outcomes in our 2σ band (all axes), and our mean σ / motion RMS."""
    p = MotionPredictor()
    out = {h: {"ours": [], "hold": [], "cv": [], "in": [], "sigma": []} for h in horizons}
    back = round(0.2 * FPS)
    for k in range(t.size):
        p.update(t[k], x[k])
        f = p.forecast()
        if t[k] < warm_s or f is None or k % 3:
            continue
        for h in horizons:
            j = k + round(h * FPS)
            if j >= t.size:
                continue
            off, sig = f.at(t[k] + h)
            vel = (x[k] - x[k - back]) / (back / FPS)
            out[h]["ours"].append(x[j] - off)
            out[h]["hold"].append(x[j] - x[k])
            out[h]["cv"].append(x[j] - x[k] - h * vel)
            out[h]["in"].append(np.abs(x[j] - off) <= 2 * sig)
            out[h]["sigma"].append(sig)
    rms = x[t >= warm_s].std(axis=0)
    res = {}
    for h in horizons:
        r = {
            k: np.sqrt((np.array(v) ** 2).mean(axis=0)) / rms
            for k, v in out[h].items()
            if k != "in"
        }
        r["in"] = np.array(out[h]["in"]).mean()
        res[h] = r
    return res


def test_beats_hold_last_and_constant_velocity_with_an_honest_band():
    t, x = synthetic(300.0)
    res = scores(t, x)
    for h in (2.0, 5.0):
        ours, hold, cv = res[h]["ours"], res[h]["hold"], res[h]["cv"]
        assert np.all(ours < 0.5 * hold), (h, ours, hold)
        assert np.all(ours < 0.5 * cv), (h, ours, cv)
        # the band holds the outcomes, and is not merely wide: σ within 3x the actual error
        assert res[h]["in"] >= 0.85, (h, res[h]["in"])
        assert np.all(res[h]["sigma"] < 3 * ours), (h, res[h]["sigma"], ours)
    assert np.all(res[2.0]["ours"] < 0.2)


def test_no_look_ahead_a_forecast_ignores_later_data():
    t, x = synthetic(140.0)
    cut = 110.0
    short, full = MotionPredictor(), MotionPredictor()
    made_short = None
    for ti, xi in zip(t, x, strict=True):
        if ti <= cut:
            short.update(ti, xi)
            made_short = short.forecast()
        full.update(ti, xi)
        if ti <= cut:
            made_full = full.forecast()
    assert made_short is not None and made_full is not None
    assert made_short.t_s == made_full.t_s
    np.testing.assert_array_equal(made_short.offset_m, made_full.offset_m)
    np.testing.assert_array_equal(made_short.sigma_m, made_full.sigma_m)

    rows = [
        {"t_s": f"{ti:.6f}", "frame": str(k), "cone": "A", "quality": "fused", "_t": ti, "_v": xi}
        for k, (ti, xi) in enumerate(zip(t, x, strict=True))
    ]
    limits = Limits({"A": 0.5})
    whole = list(predict_rows(rows, limits))
    part = list(predict_rows([r for r in rows if r["_t"] <= cut], limits))
    assert part == whole[: len(part)]
    assert any(r["dz2_m"] != "" for r in part)


def test_first_run_and_quiet_mask():
    ok = np.array([1, 1, 0, 1, 1, 1, 1, 0, 1], dtype=bool)
    assert first_run(ok, 1.0, 3.0) == (3, 6)
    assert first_run(ok, 1.0, 5.0) is None
    off = np.array([[0.1, 0.0, 1.0], [0.0, 0.2, 1.0]])
    assert quiet_mask(off, np.array([0.1, 0.1]), 0.15, 0.5).tolist() == [True, False]
    assert quiet_mask(off, np.array([0.6, 0.1]), 0.25, 0.5).tolist() == [False, True]
    sigma = np.full((2, 3), 0.05)
    # 0.1 + 2 x 0.05 x sqrt(2) > 0.15: the band, not the path, must stay within the tolerance
    assert not quiet_mask(off, np.zeros(2), 0.15, 0.5, sigma, np.zeros(2), 2.0)[0]
    assert Window(17.0, 23.0, False).words(10.0) == "window in 7 s for 6 s"


def test_announced_windows_are_within_limits_when_they_come():
    # A calm narrow-band sea whose horizontal motion comes and goes in groups: windows exist.
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 300.0, 1 / FPS)
    group = 0.5 * (1 + np.cos(2 * math.pi * t / 60.0))  # a wave group every 60 s
    x = np.zeros((t.size, 3))
    x[:, 0] = 0.25 * group * np.sin(2 * math.pi * t / 8.0)
    x[:, 1] = 0.15 * group * np.sin(2 * math.pi * t / 8.0 + 0.4)
    x[:, 2] = 1.5 + 0.3 * group * np.cos(2 * math.pi * t / 8.0)
    x += rng.normal(0.0, 0.002, x.shape)
    limits = Limits({"A": 0.15}, heave_speed_mps=0.5, min_s=5.0)
    p = MotionPredictor()
    heave = np.gradient(x[:, 2], 1 / FPS)
    truly = quiet_mask(x, heave, 0.15, 0.5)
    announced = checked = 0
    for k in range(t.size):
        p.update(t[k], x[k])
        f = p.forecast()
        if f is None or k % 15:
            continue
        w = next_window({"A": f}, limits)
        if w is None or w.start_s + limits.min_s > t[-1]:
            continue
        announced += 1
        sel = (t >= w.start_s) & (t <= w.start_s + limits.min_s)
        checked += bool(truly[sel].all())
    assert announced >= 10
    assert checked / announced >= 0.9, (checked, announced)


def test_topside_predict_writes_the_columns(tmp_path):
    """`topside predict` over a real replayed cones CSV (a short render, so mostly empty cells:
    the predictor needs min_fit_s of history; with less, the columns are still all there)."""
    bundle = tmp_path / "b"
    run = [sys.executable, "-m", "console.cli"]
    subprocess.run(
        [*run, "sim", "c1-p3", "--out", str(bundle), "--camera", "small", "--fps", "5",
         "--duration", "3"], check=True, capture_output=True,
    )  # fmt: skip
    subprocess.run(
        [*run, "replay", str(bundle), "--out", str(bundle / "o.csv"), "--track", "--cones"],
        check=True,
        capture_output=True,
    )
    out = tmp_path / "pred.csv"
    r = subprocess.run(
        [*run, "predict", str(bundle / "o.csv"), "--out", str(out), "--site",
         str(bundle / "site.toml")], capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0 and "rows of predictions written" in r.stdout, r.stderr
    with open(out, newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == PRED_COLUMNS
        rows = list(reader)
    with open(bundle / "o.csv", newline="") as fh:
        assert len(rows) == sum(1 for _ in csv.DictReader(fh))
    assert {"dx2_m", "sz10_m", "window_in_s", "window_for_s"} <= set(PRED_COLUMNS)
    # the same rows through the function, the look-ahead-free path the command uses
    assert predict_file(bundle / "o.csv", tmp_path / "again.csv") == len(rows)
    shutil.rmtree(bundle)


def test_config_defaults_are_consistent():
    c = PredictorConfig()
    assert c.steps == round(c.horizon_s * c.rate_hz)
    assert c.min_fit_s <= c.fit_s


def test_a_crane_stop_restarts_the_history_instead_of_carrying_the_lowering_on():
    """Lowered from 3.0 to 1.3 m at 0.1 m/s, then stopped: one 180 s line through that history
    kept the lowering's slope for minutes (a 1.3 m fall predicted 20 s ahead of a stopped cone,
    the demo's heave strip). The history restarts when the recent line parts from the long one;
    from then on the forecast holds the stop height. A sea alone never restarts it."""
    t = np.arange(0.0, 200.0, 1 / FPS)
    rng = np.random.default_rng(2)
    x = rng.normal(0.0, 0.002, (t.size, 3))
    x[:, 2] += np.clip(3.0 - 0.1 * np.clip(t - 6.0, 0.0, None), 1.3, 3.0)
    p = MotionPredictor()
    ahead = []
    for k in range(t.size):
        p.update(t[k], x[k])
        f = p.forecast()
        if f is not None and t[k] > 100.0:
            ahead.append(f.at(f.t_s + 20.0)[0][2])
    assert p.restarts >= 1 and ahead
    assert max(abs(z - 1.3) for z in ahead) < 0.05, (min(ahead), max(ahead))
    t, x = synthetic(400.0)
    sea = MotionPredictor()
    for k in range(t.size):
        sea.update(t[k], x[k])
    assert sea.restarts == 0 and sea.changes == 0


def test_a_crane_starting_to_lower_withholds_the_forecast_at_once():
    """Held at 1.5 m under a sea for 200 s, then lowered at 0.1 m/s: the regression read the
    lowering as a wave and predicted it undone (a cone 0.5-1.6 m higher 5 s later than it
    came) for the 24 s until a refit saw the change. Now the forecasts' misses 2 s ahead,
    beyond 6 of their σ for 1 s, withhold the forecast within a few seconds, and no forecast
    comes back while the new course is too short to fit (60 s). The sea alone never does so
    (here, and in the crane-stop test's 400 s)."""
    for seed in (1, 2, 3):
        t, x = synthetic(260.0, seed)
        x[:, 2] -= 0.1 * np.clip(t - 200.0, 0.0, None)
        p = MotionPredictor()
        given = []  # the times after the start with a forecast
        for k in range(t.size):
            p.update(t[k], x[k])
            if t[k] < 200.0:
                forecasting = p.forecast() is not None and p.changes == 0
            elif p.forecast() is not None:
                given.append(t[k])
        assert forecasting  # up to the start, the sea alone never withheld one
        # withheld within 5 s; back only once the new course (and the 2 s kept from before the
        # restart) fills min_fit_s
        back = 200.0 + p.config.min_fit_s - p.config.change_keep_s
        assert p.changes >= 1 and given and min(given) < 205.0, (seed, given[:1])
        assert all(g < 205.0 or g >= back for g in given), (seed, given[-1:])


def test_burg_recovers_a_known_autoregressive_model_and_its_forecasts():
    """A resonance like a sea's (AR(2), poles at radius 0.97, a 8 s period at 4 Hz): Burg's
    method gives its coefficients and innovation variance back from 3 minutes; the iterated
    gains are the model run forward, and the impulse response the known psi weights."""
    rng = np.random.default_rng(5)
    r, w = 0.97, 2 * math.pi / 32
    a_true = np.array([2 * r * math.cos(w), -(r**2)])
    x = np.zeros(720 + 200)
    e = rng.normal(0.0, 0.01, x.size)
    for k in range(2, x.size):
        x[k] = a_true @ x[k - 2 : k][::-1] + e[k]
    a, var = burg(x[200:], 2)
    np.testing.assert_allclose(a, a_true, atol=0.02)
    assert 0.8 < var / 0.01**2 < 1.2, var
    var6 = burg(x[200:], 6)[1]  # more orders than it has fit a little of the noise, no more
    assert 0.9 * var < var6, (var6, var)
    gain, psi = ar_ahead(a_true, 10)
    history = list(x[:50])
    for _ in range(10):
        history.append(a_true @ np.array(history[-2:])[::-1])
    recent = x[:50][::-1][:2]
    np.testing.assert_allclose(recent @ gain, history[50:], rtol=1e-9, atol=1e-12)
    expected = [1.0, a_true[0]]
    for _ in range(8):
        expected.append(a_true @ np.array(expected[-2:])[::-1])
    np.testing.assert_allclose(psi, expected, rtol=1e-9)


def test_the_wave_covariance_is_the_long_run_average_of_the_motion():
    """WaveField.covariance_m2, which bench/prediction.py's bound rests on, against 10 000 s."""
    from worker.sim.waves import WaveField, WaveSpec

    field = WaveField(WaveSpec(hs_m=1.0, tp_s=8.0, seed=3))
    u = field.displacement_m(np.arange(0.0, 10000.0, 0.25))
    for lag in (0, 8, 20):
        seen = u[lag:].T @ u[: len(u) - lag] / (len(u) - lag)
        np.testing.assert_allclose(seen, field.covariance_m2(np.array([lag * 0.25]))[0], atol=1e-3)


def _run(t, x, config=None):
    """(times, forecasts) of a predictor fed t, x as live."""
    p = MotionPredictor(config or PredictorConfig())
    out = []
    for k in range(t.size):
        p.update(float(t[k]), x[k])
        if p.forecast() is not None:
            out.append((float(t[k]), p.forecast()))
    return out


def test_the_step_down_test_of_the_poles_agrees_with_their_roots():
    """within (Schur-Cohn, O(p^2)) says what np.roots says of whether every pole is inside a
    radius, on models of order 1 to 130 with poles on both sides of it; inside leaves a model
    with its poles inside alone and pulls one with a pole outside to the radius."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(120):
        p = int(rng.integers(1, 131))
        r = rng.uniform(0.3, 1.1, p // 2)
        poles = r * np.exp(1j * rng.uniform(0.0, np.pi, p // 2))
        poles = np.concatenate([poles, poles.conj(), rng.uniform(-1.05, 1.05, p % 2)])
        a = -np.real(np.poly(poles))[1:]
        biggest = float(np.abs(np.roots(np.concatenate([[1.0], -a]))).max())
        for radius in (0.9, 0.999):
            if abs(biggest - radius) > 1e-6:  # rounding decides nearer than that
                assert within(a, radius) == (biggest < radius), (p, biggest, radius)
                checked += 1
        pulled = inside(a, 0.999)
        after = float(np.abs(np.roots(np.concatenate([[1.0], -pulled]))).max())
        assert after <= 0.999 + 1e-6 and (biggest > 0.999 or np.array_equal(pulled, a))
    assert checked > 200
    assert not within(np.array([np.nan, 0.1]), 0.999)  # not finite: np.roots decides


def test_a_noiseless_record_keeps_its_forecast_bounded():
    """A pure sinusoid (and one quantised to 1 mm) puts Burg's poles on the unit circle and
    rounding a hair outside it: its forecasts grew to 6e3 m. Now the recursion stops where only
    rounding is left, and the poles are kept inside: no forecast leaves the amplitude by 10 %."""
    t = np.arange(0.0, 200.0, 1 / FPS)
    sine = np.stack([np.sin(2 * math.pi * t / 8.0)] * 3, axis=1)
    for x in (sine, np.round(sine, 3)):
        forecasts = _run(t, x)
        assert len(forecasts) > 0.5 * t.size
        assert max(float(np.abs(f.offset_m).max()) for _, f in forecasts) < 1.1


def test_a_gap_every_20_s_still_leaves_forecasts():
    """1.5 s lost every 20 s (a drone's link, say): the model is fitted over the unbroken
    stretches together, and between gaps the forecast comes from its shorter orders."""
    t, x = synthetic(300.0)
    keep = (t % 20.0) > 1.5
    times = np.array([ti for ti, _ in _run(t[keep], x[keep])])
    for gap_end in np.arange(101.5, 290.0, 20.0):  # back 4 s after each gap (16 samples)
        assert np.any((times > gap_end) & (times < gap_end + 4.5)), gap_end


def test_a_step_in_the_offsets_is_no_wave_to_forecast_from():
    """A 2 m step (a marker pair re-acquired elsewhere, a bad fix): read as a wave it was
    forecast to go on to 22 m for 0.7 s. A present beyond 6 of the sea's RMS is no wave: no
    forecast is made from it, and none strays 3 m from the present."""
    t, x = synthetic(300.0)
    x[t >= 200.0, 2] -= 2.0
    forecasts = _run(t, x)
    assert any(ti < 200.0 for ti, _ in forecasts)
    assert max(float(np.abs(f.offset_m - f.offset_m[0]).max()) for _, f in forecasts) < 3.0


def test_the_first_forecasts_band_allows_for_a_model_fitted_to_a_minute():
    """Before its own errors are scored, σ is the model's: its h-step error times Akaike's
    final prediction error factor (n + p) / (n - p) for order p fitted to n samples (2 at
    the first forecast). The 2σ band of the first 30 s of forecasts, 2 s ahead, holds most
    of the outcomes of a sea the sim makes."""
    from worker.sim.waves import WaveField, WaveSpec

    t = np.arange(0.0, 100.0, 1 / FPS)
    x = WaveField(WaveSpec(hs_m=1.0, tp_s=8.0, seed=5)).displacement_m(t)
    x += np.random.default_rng(5).normal(0.0, 0.003, x.shape)
    inside = []
    for ti, f in _run(t, x):
        if ti < 90.0 and ti + 2.0 <= t[-1]:
            off, sig = f.at(ti + 2.0)
            k = round((ti + 2.0) * FPS)
            inside.append(np.abs(x[k] - off) <= 2 * sig)
    assert len(inside) > 300
    assert np.mean(inside) >= 0.85, np.mean(inside)


def test_topside_predict_refuses_an_offset_no_tracker_gives(tmp_path):
    """1e300 m ran the σ to overflow and wrote 1e300 forecasts: now one line names the row."""
    path = tmp_path / "cones.csv"
    path.write_text(
        "t_s,frame,cone,dx_m,dy_m,dz_m,quality\n0.0,0,A,0.1,0.0,2.0,fused\n"
        "0.1,1,A,0.1,1e300,2.0,fused\n"
    )
    r = subprocess.run(
        [sys.executable, "-m", "console.cli", "predict", str(path), "--out", str(tmp_path / "p")],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and not (tmp_path / "p").exists()
    assert f"{path}:3: dy_m 1e300 is beyond ±1000 m" in r.stderr, r.stderr


def test_ten_minutes_of_a_hold_predict_better_than_three():
    """A sea held 900 s (the sim's JONSWAP, Hs 1 m, Tp 8 s), scored from 620 s: fitted over the
    last ten minutes, the 120-order model erred 0.18-0.19 of the motion's RMS 2 s ahead; over
    three minutes 0.20-0.23 (the best any predictor does from 30 s of this sea: 0.13-0.15)."""
    from worker.sim.waves import WaveField, WaveSpec

    t = np.arange(0.0, 900.0, 0.25)
    sea = WaveField(WaveSpec(hs_m=1.0, tp_s=8.0, seed=23)).displacement_m(t)
    x = sea + np.random.default_rng(5).normal(0.0, 0.003, sea.shape)
    ratios = {}
    for fit_s in (PredictorConfig().fit_s, 180.0):
        p = MotionPredictor(PredictorConfig(fit_s=fit_s, slow_s=fit_s))
        made = {}
        for k in range(t.size):
            p.update(float(t[k]), x[k])
            f = p.forecast()
            if f is not None and t[k] >= 620.0 and k + 8 < t.size:
                made[k] = f.offset_m[8]  # 2 s ahead
        e = np.array([x[k + 8] - v for k, v in made.items()])
        assert len(e) > 1000
        ratios[fit_s] = np.sqrt((e**2).mean(axis=0)) / x[t >= 620.0].std(axis=0)
    assert PredictorConfig().fit_s >= 600.0
    long, short = ratios[PredictorConfig().fit_s], ratios[180.0]
    assert long.max() < 0.21, long
    assert long.mean() < 0.92 * short.mean(), (long, short)
