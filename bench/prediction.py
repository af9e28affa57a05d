"""Prediction bench (issue 21): per scenario and axis, the RMS error of the predicted offsets at
2, 5 and 10 s as a fraction of the motion's own RMS, for ours, hold-last and constant velocity;
our 2σ band's coverage; and the set-down windows' precision and recall.

  python bench/prediction.py BUNDLE... [--synthetic] [--k-sigma 1 0.5]
  python bench/prediction.py --render DIR   # the wave bundles below, 200 s, 640x360 at 15 fps

BUNDLE: a folder with cones.csv (`topside replay BUNDLE --out BUNDLE/cones.csv --track --cones`);
its pred.csv is written by the same code as `topside predict` (limits from its site.toml), and
the figures are from the tracked offsets, not the truth. --synthetic adds seas the bench does not
tune on, from the sim's true motion plus 3 mm noise at 15 Hz (no rendering): labelled as such.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from console.analysis.predict import predict_file, predict_rows
from console.tracking.predict import REPORT_HORIZONS_S, Limits, PredictorConfig, quiet_mask
from db.site import DEFAULT_HEAVE_SPEED_LIMIT_MPS, DEFAULT_WINDOW_MIN_S
from db.sitefile import parse_site

WARM_S = 60.0  # the predictor's first forecast (min_fit_s): scored from here (--score-from)
CV_SPAN_S = 0.2  # constant velocity: the tracked offsets' velocity over the last 0.2 s
AHEAD_S = 3.0  # windows count when announced at least this far ahead
SAME_GAP_S = 1.0  # announcements this close in time, of starts this close, are one window
SAME_START_S = 1.0
TOLERANCE_M: float | None = None  # --tolerance: every cone's, instead of the site file's


def _series(rows: list[dict], cone: str, keys: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    sel = [r for r in rows if r["cone"] == cone]
    t = np.array([float(r["t_s"]) for r in sel])
    v = np.array([[float(r[k]) if r[k] != "" else math.nan for k in keys] for r in sel])
    return t, v


def _interp(t: np.ndarray, v: np.ndarray, at: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at, t, v[:, a], left=np.nan, right=np.nan) for a in range(3)], 1)


NOISE_M = 0.003  # the synthetic seas' measurement noise, and the bound's


def linear_bound(field, config: PredictorConfig, noise_m: float = NOISE_M) -> dict:
    """Per report horizon, (3,) the RMS error / motion RMS of the best any linear predictor can
    do from config.lags samples of all three axes at config.rate_hz, knowing the sea's true
    covariance (worker.sim.waves) and the noise: the floor the targets meet or not. The wave
    motion is Gaussian, so no predictor from that history does better in the mean."""
    lags = np.arange(config.lags) * config.lag_step
    dt = config.dt_s
    d = lags[None, :] - lags[:, None]  # l_j - l_i: E[u(t-l_i) u(t-l_j)^T] = C(l_j - l_i)
    R = field.covariance_m2(d.reshape(-1) * dt).reshape(lags.size, lags.size, 3, 3)
    R = R.transpose(0, 2, 1, 3).reshape(3 * lags.size, 3 * lags.size)
    R += noise_m**2 * np.eye(R.shape[0])
    var = np.diag(field.covariance_m2(np.zeros(1))[0])
    out = {}
    for h in REPORT_HORIZONS_S:
        # E[u(t+h) u(t-l)^T] = C(h + l): rows (l, a), columns the predicted axis
        P = field.covariance_m2(h + lags * dt).transpose(0, 2, 1).reshape(3 * lags.size, 3)
        err = var - (P * np.linalg.solve(R, P)).sum(axis=0)
        out[h] = np.sqrt(np.clip(err, 0.0, None) / var)
    return out


def _bundle_waves(folder: Path):
    """The sim's wave field of a rendered bundle (bundle.json), None without waves."""
    import json

    from worker.sim.waves import WaveField, WaveSpec

    meta = (
        json.loads((folder / "bundle.json").read_text())
        if (folder / "bundle.json").exists()
        else {}
    )
    w = (meta.get("motion") or {}).get("waves")
    if not w:
        return None
    keys = ("hs_m", "tp_s", "heading_deg", "spreading_s", "gamma", "components", "seed")
    return WaveField(WaveSpec(**{k: w[k] for k in keys if k in w}))


def errors_table(
    name: str, cones: list[dict], preds: list[dict], monitored: list[str], bound=None
) -> list:
    """Lines of the error and coverage table, the monitored cones pooled per axis; bound: the
    linear_bound beside them (rendered: the sea's translation alone, the cones also tilt)."""
    acc = {h: {"ours": [], "hold": [], "cv": [], "in": []} for h in REPORT_HORIZONS_S}
    motion = []
    for cone in monitored:
        t, v = _series(cones, cone, ("dx_m", "dy_m", "dz_m"))
        keep = t >= WARM_S
        motion.append(v[keep] - v[keep].mean(axis=0))
        back = _interp(t, v, t - CV_SPAN_S)
        vel = (v - back) / CV_SPAN_S
        for h in REPORT_HORIZONS_S:
            cols = tuple(f"{q}{a}{h:.0f}_m" for q in "ds" for a in "xyz")
            _, p = _series(preds, cone, cols)
            outcome = _interp(t, v, t + h)
            ok = (
                keep & np.isfinite(outcome).all(1) & np.isfinite(p).all(1) & np.isfinite(vel).all(1)
            )
            e = outcome[ok] - p[ok, :3]
            acc[h]["ours"].append(e)
            acc[h]["hold"].append(outcome[ok] - v[ok])
            acc[h]["cv"].append(outcome[ok] - (v[ok] + h * vel[ok]))
            acc[h]["in"].append(np.abs(e) <= 2 * p[ok, 3:])
    rms = np.sqrt((np.concatenate(motion) ** 2).mean(axis=0))
    out = [f"{name}: motion RMS x {rms[0]:.3f} y {rms[1]:.3f} z {rms[2]:.3f} m"]
    out.append("  horizon axis   ours   hold     cv  bound   2σ coverage   n")
    for h in REPORT_HORIZONS_S:
        errs = {k: np.concatenate(acc[h][k]) for k in ("ours", "hold", "cv")}
        cover = np.concatenate(acc[h]["in"]).mean(axis=0)
        for a, axis in enumerate("xyz"):
            f = {k: math.sqrt(float((e[:, a] ** 2).mean())) / rms[a] for k, e in errs.items()}
            floor = f"{bound[h][a]:6.2f}" if bound is not None else "     -"
            out.append(
                f"  {h:5.0f} s {axis:>4} {f['ours']:6.2f} {f['hold']:6.2f} {f['cv']:6.2f} {floor}"
                f"   {100 * cover[a]:9.1f} %   {len(errs['ours'])}"
            )
    return out


def windows_table(cones: list[dict], preds: list[dict], monitored: list[str], limits: Limits):
    """(announced >= AHEAD_S ahead, of them truly quiet, true windows, of them announced)."""
    step = 0.25
    series = {c: _series(cones, c, ("dx_m", "dy_m", "dz_m")) for c in monitored}
    t0 = max(s[0][0] for s in series.values())
    t1 = min(s[0][-1] for s in series.values())
    grid = np.arange(math.ceil(t0 / step) * step, t1, step)
    quiet = np.ones(grid.size, dtype=bool)
    for c, (t, v) in series.items():
        g = _interp(t, v, grid)
        heave = np.gradient(g[:, 2], step)
        quiet &= quiet_mask(g, heave, limits.tolerance_m[c], limits.heave_speed_mps)
    need = round(limits.min_s / step)
    runs, k = [], 0
    while k < grid.size:
        if quiet[k]:
            j = k
            while j + 1 < grid.size and quiet[j + 1]:
                j += 1
            if j - k + 1 >= need:
                runs.append((grid[k], grid[j]))
            k = j + 1
        else:
            k += 1

    def truly_quiet(a: float, b: float) -> bool | None:
        sel = (grid >= a - 1e-9) & (grid <= b + 1e-9)
        if b > grid[-1]:
            return None
        return bool(quiet[sel].all())

    announced: list[tuple[float, float]] = []  # (made at, start)
    seen: set[str] = set()
    for r in preds:
        if r["frame"] in seen or r["window_in_s"] == "":
            continue
        seen.add(r["frame"])
        t, lead = float(r["t_s"]), float(r["window_in_s"])
        if t >= WARM_S and lead >= AHEAD_S:
            announced.append((t, t + lead))
    verdicts = [truly_quiet(a, a + limits.min_s) for _, a in announced]
    judged = [v for v in verdicts if v is not None]
    # the same announcements as distinct windows: one announced on, frame after frame, with its
    # start refined by under SAME_START_S, is one window, judged as last announced >= AHEAD_S
    # ahead (what the crew acts on); a row count weighs a long-announced window more
    last: list[tuple[float, float]] = []  # per distinct window: (made at, start), its last word
    for made, a in announced:
        if last and made - last[-1][0] <= SAME_GAP_S and abs(a - last[-1][1]) <= SAME_START_S:
            last[-1] = (made, a)
        else:
            last.append((made, a))
    by_window = [v for v in (truly_quiet(a, a + limits.min_s) for _, a in last) if v is not None]
    first = WARM_S + AHEAD_S
    eligible = [(s, e) for s, e in runs if s >= first]
    hit = 0
    for s, e in eligible:
        if any(
            made <= a - AHEAD_S and a >= s - step and a + limits.min_s <= e + step
            for made, a in announced
        ):
            hit += 1
    return len(judged), sum(judged), len(eligible), hit, len(by_window), sum(by_window)


def _limits(site_path: Path | None, cones: list[str]) -> Limits:
    if site_path is not None and site_path.exists():
        limits = Limits.of_site(parse_site(site_path, check_files=False))
    else:
        limits = Limits(
            {c: 0.150 for c in cones}, DEFAULT_HEAVE_SPEED_LIMIT_MPS, DEFAULT_WINDOW_MIN_S
        )
    if TOLERANCE_M is not None:
        limits = replace(limits, tolerance_m=dict.fromkeys(limits.tolerance_m, TOLERANCE_M))
    return limits


def _read(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _feed(cones: list[dict]) -> list[dict]:
    keys = ("dx_m", "dy_m", "dz_m")
    return [dict(r, _t=float(r["t_s"]), _v=np.array([float(r[k]) for k in keys])) for r in cones]


def _other_bands(cones, monitored, limits, k_sigmas) -> list[str]:
    """The windows again with other bands than 2σ (precision traded for recall)."""
    out = []
    for k in k_sigmas:
        lim = replace(limits, k_sigma=k)
        preds = list(predict_rows(_feed(cones), lim))
        out += _window_lines(cones, preds, monitored, lim)[:-1]
    return out + ([""] if out else [])


def bundle_report(folder: Path, k_sigmas: tuple[float, ...] = ()) -> list[str]:
    cones_csv = folder / "cones.csv"
    cones = _read(cones_csv)
    monitored = sorted({r["cone"] for r in cones if r["quality"] != "derived"})
    limits = _limits(folder / "site.toml", sorted({r["cone"] for r in cones}))
    predict_file(cones_csv, folder / "pred.csv", limits)
    preds = _read(folder / "pred.csv")
    waves = _bundle_waves(folder)
    bound = linear_bound(waves, PredictorConfig()) if waves is not None else None
    name = f"{folder.name} (tracked, cones {' '.join(monitored)})"
    lines = errors_table(name, cones, preds, monitored, bound)
    lines += _window_lines(cones, preds, monitored, limits)
    return lines + _other_bands(cones, monitored, limits, k_sigmas)


def _window_lines(cones, preds, monitored, limits) -> list[str]:
    n_ann, n_ok, n_true, n_hit, n_win, n_win_ok = windows_table(cones, preds, monitored, limits)
    prec = f"{100 * n_ok / n_ann:.0f} %" if n_ann else "-"
    prec_win = f"{100 * n_win_ok / n_win:.0f} %" if n_win else "-"
    rec = f"{100 * n_hit / n_true:.0f} %" if n_true else "-"
    return [
        f"  windows ({limits.k_sigma:g}σ band, tolerance {min(limits.tolerance_m.values()):.3f} m, "
        f"heave "
        f"{limits.heave_speed_mps} m/s, >= {limits.min_s:.0f} s, announced >= {AHEAD_S:.0f} s "
        f"ahead): precision {prec} ({n_ok}/{n_ann} announcements; {prec_win}, {n_win_ok}/{n_win} "
        f"distinct windows), recall {rec} ({n_hit}/{n_true} true windows)",
        "",
    ]


# (scenario, Hs, Tp, wave seed): procedures 3 and 4 under their own seas (the ones the bench
# tunes on) and three it does not, held 200 s.
RENDERED = (
    ("c1-p3", 1.0, 8.0, 3),
    ("c2-p4", 1.0, 10.0, 4),
    ("c1-p3", 0.5, 6.0, 11),
    ("c2-p4", 1.6, 12.0, 12),
    ("c1-p4", 1.2, 7.0, 13),
)
HOLD_S = 200.0


def render(out_dir: Path, hold_s: float = HOLD_S, which: list[int] | None = None) -> list[Path]:
    """Renders RENDERED (those of which) into out_dir, each sea held hold_s, and replays each
    (tracked cones to BUNDLE/cones.csv)."""
    import subprocess
    from dataclasses import replace as with_

    from worker.sim.bundle import render_bundle
    from worker.sim.scenarios import SCENARIOS
    from worker.sim.waves import WaveSpec

    done = []
    for j, (base, hs, tp, wseed) in enumerate(RENDERED):
        if which is not None and j not in which:
            continue
        name = f"{base}-hs{hs}-tp{tp:g}-w{wseed}" + ("" if hold_s == HOLD_S else f"-{hold_s:g}s")
        waves = WaveSpec(hs_m=hs, tp_s=tp, seed=wseed)
        SCENARIOS[name] = with_(SCENARIOS[base], name=name, waves=waves, hold_s=hold_s)
        folder = out_dir / name
        if not (folder / "bundle.json").exists():
            render_bundle(name, folder, camera="small", fps=15.0)
        if not (folder / "cones.csv").exists():
            # this interpreter's topside (the venv's, where `topside` may not be on PATH)
            cmd = [sys.executable, "-m", "console.cli", "replay", str(folder)]
            cmd += ["--out", str(folder / "cones.csv")]
            subprocess.run([*cmd, "--track", "--cones"], check=True)
        done.append(folder)
    return done


SYNTHETIC = ((0.5, 6.0, 21), (0.5, 10.0, 22), (1.0, 8.0, 23), (1.5, 12.0, 24), (2.0, 9.0, 25))


def synthetic_report(
    hs_m: float, tp_s: float, seed: int, duration_s: float, k_sigmas: tuple[float, ...] = ()
) -> list[str]:
    """One unseen sea from the sim's true motion (two cones alike) plus 3 mm noise at 15 Hz."""
    from worker.sim.waves import WaveField, WaveSpec

    t = np.arange(0.0, duration_s, 1 / 15)
    field = WaveField(WaveSpec(hs_m=hs_m, tp_s=tp_s, seed=seed))
    x = field.displacement_m(t)
    x += np.random.default_rng(seed).normal(0.0, NOISE_M, x.shape)
    cones = [
        {"t_s": f"{ti:.6f}", "frame": str(k), "cone": c, "quality": "fused",
         "dx_m": f"{xi[0]:.6f}", "dy_m": f"{xi[1]:.6f}", "dz_m": f"{xi[2]:.6f}"}
        for k, (ti, xi) in enumerate(zip(t, x, strict=True)) for c in ("A", "B")
    ]  # fmt: skip
    limits = _limits(None, ["A", "B"])
    preds = list(predict_rows(_feed(cones), limits, PredictorConfig()))
    name = f"sea Hs {hs_m} m Tp {tp_s} s seed {seed} (sim truth + 3 mm noise, not tracked)"
    lines = errors_table(name, cones, preds, ["A", "B"], linear_bound(field, PredictorConfig()))
    lines += _window_lines(cones, preds, ["A", "B"], limits)
    return lines + _other_bands(cones, ["A", "B"], limits, k_sigmas)


def cost_lines(duration_s: float = 400.0) -> list[str]:
    """CPU time of one cone's predictor per second of its data (15 Hz, a 1 m, 8 s sea), this
    process alone: ours beside the regression it replaced."""
    import time

    from console.tracking.predict import MotionPredictor
    from worker.sim.waves import WaveField, WaveSpec

    t = np.arange(0.0, duration_s, 1 / 15)
    x = WaveField(WaveSpec(hs_m=1.0, tp_s=8.0, seed=3)).displacement_m(t)
    out = []
    for label, config in (
        ("burg, 120 lags (ours)", PredictorConfig()),
        ("covariance, 16 lags (before)", PredictorConfig(method="covariance", lags=16)),
    ):
        p = MotionPredictor(config)
        start = time.process_time()
        for k in range(t.size):
            p.update(float(t[k]), x[k])
        ms = 1000 * (time.process_time() - start) / duration_s
        out.append(f"cost {label}: {ms:.1f} ms CPU per second of one cone's data")
    return out


def main(argv: list[str] | None = None) -> int:
    global WARM_S, TOLERANCE_M
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundles", nargs="*", type=Path)
    ap.add_argument("--synthetic", action="store_true")
    ap.add_argument("--duration", type=float, default=200.0, help="synthetic seas' length (s)")
    ap.add_argument(
        "--k-sigma", type=float, nargs="*", default=(), help="windows also with these bands"
    )
    ap.add_argument("--seas", help="synthetic seas to run, e.g. 0,1 (default all)")
    ap.add_argument(
        "--sea",
        action="append",
        default=[],
        metavar="HS,TP,SEED",
        help="a synthetic sea of your own (repeatable), e.g. 1.2,9,43",
    )
    ap.add_argument("--render", type=Path, metavar="DIR", help="render and replay RENDERED")
    ap.add_argument(
        "--hold", type=float, default=HOLD_S, help="--render: how long each sea is held (s)"
    )
    ap.add_argument(
        "--only", help="--render: which of RENDERED, e.g. 0,4 (default all)", default=None
    )
    ap.add_argument(
        "--tolerance",
        type=float,
        metavar="M",
        help="every cone's horizontal tolerance for the windows (default: the site file's)",
    )
    ap.add_argument(
        "--score-from",
        type=float,
        default=WARM_S,
        metavar="S",
        help="score the forecasts made from S s on (default: the first forecast)",
    )
    ap.add_argument("--cost", action="store_true", help="the predictor's CPU time, then exit")
    args = ap.parse_args(argv)
    WARM_S = max(args.score_from, WARM_S)
    TOLERANCE_M = args.tolerance
    if args.cost:
        print("\n".join(cost_lines()))
        return 0
    if args.render:
        which = [int(x) for x in args.only.split(",")] if args.only else None
        for folder in render(args.render, args.hold, which):
            print(folder)
        return 0
    c = PredictorConfig()
    print(
        f"predictor: {c.method}, {c.rate_hz:g} Hz, {c.lags} lags x {c.lag_step}, fit over the last "
        f"{c.fit_s:g} s (first forecast after {c.min_fit_s:g} s), refit every {c.refit_s:g} s, "
        f"ridge {c.ridge:g}; scored from {WARM_S:g} s; ratios are RMS error / motion RMS"
    )
    print(
        f"bound: the best linear predictor from the same {c.lags / c.rate_hz:g} s of history, "
        f"knowing the sea's true covariance, {1000 * NOISE_M:g} mm noise (linear_bound)"
    )
    print()
    for folder in args.bundles:
        print("\n".join(bundle_report(folder, tuple(args.k_sigma))), flush=True)
    seas = []
    if args.synthetic:
        which = [int(x) for x in args.seas.split(",")] if args.seas else range(len(SYNTHETIC))
        seas += [SYNTHETIC[i] for i in which]
    for text in args.sea:
        try:
            hs, tp, seed = text.split(",")
            seas.append((float(hs), float(tp), int(seed)))
        except ValueError:
            ap.error(f"--sea {text!r}: give HS,TP,SEED, e.g. 1.2,9,43")
    for hs, tp, seed in seas:
        lines = synthetic_report(hs, tp, seed, args.duration, tuple(args.k_sigma))
        print("\n".join(lines), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
