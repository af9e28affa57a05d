"""The `topside` command line."""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import cv2

from console.cones import FILTERS, FUSIONS
from db.site import SITE_ENV
from db.store import DB_ENV, DEFAULT_DB
from worker import software_version
from worker.calibration import CalibrationError
from worker.measure import CORNERS, METHODS
from worker.sim.scenarios import CAMERA_MODELS, SCENARIOS
from worker.sources import SourceError

EPILOG = f"""
The store: the commands that read or write it (site import, calibrate, hub) take --db PATH, else
${DB_ENV}, else ./{DEFAULT_DB}. Commands that print figures take --json for scripts.
Vessel axes throughout: x to port, y astern, z up; offsets in metres.
"""


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


def _emit(args: argparse.Namespace, data: object, text: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(data, indent=1, default=_json_default))
    else:
        print(text)


def _json_default(o: object) -> object:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


@contextmanager
def _progress(enabled: bool):
    """A progress bar on a terminal (stderr); a no-op callback elsewhere."""
    if not enabled or not sys.stderr.isatty():
        yield lambda label, done, total: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        transient=True,
    ) as bar:
        tasks: dict[str, int] = {}

        def update(label: str, done: int, total: int) -> None:
            if label not in tasks:
                tasks[label] = bar.add_task(label, total=total or None)
            bar.update(tasks[label], completed=done)

        yield update


# ---- site -------------------------------------------------------------------------------------


def cmd_site_check(args: argparse.Namespace) -> int:
    from db.site import SiteError, parse_site

    try:
        site = parse_site(args.file)
    except SiteError as exc:
        _emit(args, {"ok": False, "problems": [vars(p) for p in exc.problems]}, str(exc))
        return 1
    summary = {
        "ok": True,
        "site": site.name,
        "cones": [c.name for c in site.cones],
        "pairs": [p.id for p in site.pairs],
        "cameras": [c.id for c in site.cameras],
    }
    _emit(
        args,
        summary,
        f"{args.file}: OK: site '{site.name}', {len(site.cones)} cones, "
        f"{len(site.pairs)} marker pairs, {len(site.cameras)} cameras",
    )
    return 0


def cmd_site_import(args: argparse.Namespace) -> int:
    from db.site import SiteError, parse_site
    from db.store import db_path, import_site, open_store

    try:
        site = parse_site(args.file)
    except SiteError as exc:
        print(str(exc), file=sys.stderr)
        print("nothing imported: fix the problems above and run again", file=sys.stderr)
        return 1
    db = open_store(args.db)
    site_id = import_site(db, site)
    _emit(
        args,
        {"site_id": site_id, "db": str(db_path(args.db))},
        f"imported site '{site.name}' as site {site_id} into {db_path(args.db)}",
    )
    return 0


# ---- calibrate --------------------------------------------------------------------------------


def _positive(text: str) -> float:
    """An argparse type: a finite number above zero."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: '{text}'") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be above zero, got {text}")
    return value


def _grid(text: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must look like 9x6, got '{text}'") from None
    if a < 2 or b < 2:
        raise argparse.ArgumentTypeError(f"{what} needs at least 2x2, got '{text}'")
    return a, b


def cmd_calibrate(args: argparse.Namespace) -> int:
    from db.store import db_path, open_store, store_calibration
    from worker.calibrate import calibrate_charuco, calibrate_chessboard

    paths = [str(p) for p in args.images]
    try:
        if args.charuco:
            report = calibrate_charuco(
                paths,
                squares=_grid(args.charuco, "--charuco"),
                square_m=args.square_m,
                marker_m=args.marker_m,
                dictionary=args.dictionary,
            )
        else:
            report = calibrate_chessboard(
                paths,
                inner_corners=_grid(args.chessboard, "--chessboard"),
                square_m=args.square_m,
                fix_aspect_ratio=args.fix_aspect_ratio,
            )
    except (ValueError, argparse.ArgumentTypeError) as exc:
        raise UserError(str(exc)) from None
    c = report.calibration
    if args.out:
        c.save(args.out)
    store_calibration(open_store(args.db), args.camera, c)
    data = {
        "camera": args.camera,
        "image_size_px": [c.width_px, c.height_px],
        "K": c.K,
        "dist": c.dist,
        "rms_px": c.rms_px,
        "per_view_px": report.per_view_px,
        "used": report.used,
        "missing_board": report.missing_board,
        "unreadable": report.unreadable,
        "coverage": report.coverage,
        "warnings": report.warnings,
    }
    lines = [
        f"camera {args.camera}: {len(report.used)} views, image {c.width_px}x{c.height_px} px",
        f"fx={c.K[0, 0]:.4f} fy={c.K[1, 1]:.4f} cx={c.K[0, 2]:.4f} cy={c.K[1, 2]:.4f}",
        "dist=[" + ", ".join(f"{v:.6f}" for v in c.dist) + "]",
        f"RMS={c.rms_px:.4f} px   coverage={100 * report.coverage:.0f}% of the image",
        "per view (px): " + ", ".join(f"{k} {v:.3f}" for k, v in report.per_view_px.items()),
    ]
    if report.missing_board:
        lines.append("no board found in: " + ", ".join(report.missing_board))
    if report.unreadable:
        lines.append("unreadable: " + ", ".join(report.unreadable))
    lines += [f"warning: {w}" for w in report.warnings]
    lines.append(f"stored in {db_path(args.db)}" + (f" and {args.out}" if args.out else ""))
    _emit(args, data, "\n".join(lines))
    return 0


# ---- sim, replay, eval, demo ------------------------------------------------------------------


def cmd_sim(args: argparse.Namespace) -> int:
    from worker.sim.bundle import render_bundle

    if args.name == "list":
        rows = {name: spec.description for name, spec in SCENARIOS.items()}
        _emit(args, rows, "\n".join(f"{n:<22} {d}" for n, d in rows.items()))
        return 0
    if args.name not in SCENARIOS:
        raise UserError(f"unknown scenario '{args.name}': see `topside sim list`")
    if not args.out:
        raise UserError("give the bundle folder: topside sim NAME --out DIR")
    with _progress(not args.json) as bar:
        try:
            out = render_bundle(
                args.name,
                Path(args.out),
                camera=args.camera,
                fps=args.fps,
                duration_s=args.duration,
                seed=args.seed,
                progress=lambda done, total: bar("render", done, total),
            )
        except ValueError as exc:
            raise UserError(str(exc)) from None
    _emit(args, {"bundle": str(out)}, f"bundle written to {out}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from console.replay import ReplayError, pairs_path, replay, singles_path
    from db.site import SiteError

    t0 = time.perf_counter()
    try:
        with _progress(not args.json) as bar:
            rows = replay(
                Path(args.bundle),
                Path(args.out),
                method=args.method,
                corners=args.corners,
                cameras=args.camera,
                progress=bar,
                cones={"filter": args.filter, "fusion": args.fusion} if args.cones else None,
                tracking=args.track,
            )
    except (ReplayError, SiteError, KeyError) as exc:
        raise UserError(str(exc).strip("'\"")) from None
    dt = time.perf_counter() - t0
    singles = singles_path(Path(args.out))
    what = "cone states" if args.cones else "pair measurements"
    text = f"{rows} {what} written to {args.out} in {dt:.1f} s"
    if args.cones:
        text += f"; raw pair rows in {pairs_path(Path(args.out))}"
    if singles.exists():
        text += f"; single markers in {singles}"
    _emit(args, {"rows": rows, "out": args.out, "seconds": dt}, text)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from console.evaluate import (
        EvalError,
        evaluate,
        evaluate_cones,
        format_cones_table,
        format_table,
        is_cones_file,
    )

    offsets, truth = Path(args.offsets), Path(args.truth)
    try:
        if is_cones_file(offsets):
            ev = evaluate_cones(offsets, truth, truth.with_name("visibility.csv"))
            _emit(args, ev.to_json(), format_cones_table(ev))
        else:
            ev = evaluate(offsets, truth)
            _emit(args, ev.to_json(), format_table(ev))
    except EvalError as exc:
        raise UserError(str(exc)) from None
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from console.demo import format_summary, run_demo

    if args.scenario not in SCENARIOS:
        raise UserError(f"unknown scenario '{args.scenario}': see `topside sim list`")
    if args.headless and args.seconds is None:
        raise UserError("--headless needs --seconds N (there is no Ctrl-C without a terminal)")
    try:
        summary = run_demo(
            args.scenario,
            args.camera,
            args.fps,
            seconds=args.seconds,
            headless=args.headless or args.json,
            keep=args.out,
        )
    except RuntimeError as exc:
        raise UserError(str(exc)) from None
    _emit(args, summary, format_summary(summary))
    return 0


# ---- live: hub, worker -------------------------------------------------------------------------


def _load_site(args: argparse.Namespace, check_files: bool = True):
    """The site file of --site, else $TOPSIDE_SITE; problems as one block, then what to do."""
    import os

    from db.site import SiteError, parse_site

    path = args.site or os.environ.get(SITE_ENV)
    if not path:
        raise UserError(f"name the site file with --site FILE or ${SITE_ENV}")
    try:
        return parse_site(path, check_files=check_files)
    except SiteError as exc:
        raise UserError(
            f"{exc}\nfix the site file and start again (`topside site check`)"
        ) from None


def cmd_hub(args: argparse.Namespace) -> int:
    from console.hub import run_hub

    site = _load_site(args, check_files=False)  # the calibrations are the workers' business
    return run_hub(
        site,
        args.db,
        publish=args.publish,
        connect=args.connect,
        bind=args.bind,
        new_session=args.new_session,
        seconds=args.seconds,
        latency_s=args.latency_ms / 1000.0,
    )


def cmd_worker(args: argparse.Namespace) -> int:
    from worker.run import main as worker_main

    return worker_main(args)


def cmd_marker_size(args: argparse.Namespace) -> int:
    from worker.geometry import marker_size_px

    px = marker_size_px(
        args.marker_m, args.focal_mm, args.distance_m, args.sensor_mm, args.sensor_px
    )
    _emit(args, {"marker_px": px}, f"{px:.0f} px (thesis eq. 4.1)")
    return 0


# ---- parser -----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="topside",
        description="Marker-pair tracking of stabbing cones for unmanned topside installation.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=software_version())
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", help="print machine-readable JSON")
    store = argparse.ArgumentParser(add_help=False)
    store.add_argument(
        "--db", metavar="PATH", help=f"the SQLite store (default ${DB_ENV}, else ./{DEFAULT_DB})"
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def add(
        name: str, func: Callable, help_: str, description: str, uses_store: bool = False
    ) -> argparse.ArgumentParser:
        parents = [common, store] if uses_store else [common]
        sp = sub.add_parser(name, parents=parents, help=help_, description=description)
        sp.set_defaults(func=func)
        return sp

    site = sub.add_parser(
        "site", help="check or import a site file", description="Site files (docs/site.md)."
    )
    site_sub = site.add_subparsers(dest="site_command", metavar="ACTION", required=True)
    for name, func, text, parents in (
        (
            "check",
            cmd_site_check,
            "validate a site file; list every problem with its line",
            [common],
        ),
        (
            "import",
            cmd_site_import,
            "validate a site file and store it with its calibrations",
            [common, store],
        ),
    ):
        sp = site_sub.add_parser(name, parents=parents, help=text, description=text + ".")
        sp.add_argument("file", type=Path, help="the site TOML file")
        sp.set_defaults(func=func)

    cal = add(
        "calibrate",
        cmd_calibrate,
        "calibrate a camera from chessboard or ChArUco images",
        "Calibrate a camera from 10 or more images of a chessboard (default) or a ChArUco board. "
        "Prints K, distortion, RMS and per-image error, names images with no board, warns when "
        "RMS exceeds 1 px or the views cover too little of the image, and stores the result.",
        uses_store=True,
    )
    cal.add_argument(
        "--camera", required=True, metavar="ID", help="camera id (as in the site file)"
    )
    cal.add_argument("images", nargs="+", type=Path, help="board images, all of one size")
    cal.add_argument(
        "--chessboard", default="9x6", metavar="COLSxROWS", help="inner corners (default 9x6)"
    )
    cal.add_argument(
        "--charuco", metavar="SQXxSQY", help="use a ChArUco board of SQX x SQY squares"
    )
    cal.add_argument(
        "--square-m", type=_positive, default=0.025, help="square side in metres (default 0.025)"
    )
    cal.add_argument(
        "--marker-m", type=_positive, default=0.02, help="ChArUco marker side in metres"
    )
    cal.add_argument(
        "--dictionary", default="DICT_6X6_250", help="ChArUco dictionary (default DICT_6X6_250)"
    )
    cal.add_argument("--fix-aspect-ratio", action="store_true", help="force fx = fy")
    cal.add_argument("--out", type=Path, help="also write the calibration JSON here")

    sim = add(
        "sim",
        cmd_sim,
        "list or render simulated scenarios with ground truth",
        "Render a simulated installation into a bundle (docs/bundle.md): `topside sim list` shows "
        "the scenarios, `topside sim NAME --out DIR` renders one. Names: " + ", ".join(SCENARIOS),
    )
    sim.add_argument("name", help="scenario name, or 'list'")
    sim.add_argument("--out", type=Path, help="bundle folder to write")
    sim.add_argument(
        "--camera",
        choices=tuple(CAMERA_MODELS),
        default="hd",
        help="1920x1080 or the thesis 936x594 camera",
    )
    sim.add_argument("--fps", type=_positive, default=30.0, help="frame rate (default 30)")
    sim.add_argument("--duration", type=_positive, help="truncate to this many seconds")
    sim.add_argument("--seed", type=int, default=0, help="random seed of the scene")

    rep = add(
        "replay",
        cmd_replay,
        "measure every video of a bundle, as a live worker would",
        "Run each camera's video of a bundle through the measurement path of a live worker and "
        "write one row per frame and pair seen (a frame where a pair is not seen has no row).",
    )
    rep.add_argument("bundle", type=Path, help="bundle folder (or its site.toml)")
    rep.add_argument("--out", required=True, type=Path, help="offsets CSV to write")
    rep.add_argument(
        "--method",
        choices=METHODS,
        default="joint",
        help="joint: both markers solved as parallel planes (default); marker: each marker "
        "alone, ambiguity resolved with priors; thesis: each marker alone, no memory, as the "
        "thesis did (for comparison)",
    )
    rep.add_argument(
        "--camera", action="append", metavar="ID", help="only this camera (repeatable)"
    )
    rep.add_argument(
        "--corners",
        choices=CORNERS,
        default="edges",
        help="edges: corners from the four fitted marker edges (default); subpix: ArUco's own",
    )
    rep.add_argument(
        "--track",
        action="store_true",
        help="detect markers as `topside worker --track` does: in crops round each marker's "
        "last place, new ones by a scan spread over frames (worker/track.py); default: the "
        "whole frame",
    )
    rep.add_argument(
        "--cones",
        action="store_true",
        help="write the tracked cones (fused, filtered, heading, derived cones, clearance) to "
        "OUT and the raw pair rows to OUT-pairs.csv",
    )
    rep.add_argument(
        "--filter",
        choices=FILTERS,
        default="kalman",
        help="with --cones: kalman: constant-velocity Kalman filter (default); average: the "
        "thesis's 10-sample running average; none",
    )
    rep.add_argument(
        "--fusion",
        choices=FUSIONS,
        default="information",
        help="with --cones: information: each axis by its inverse variance, disagreeing cameras "
        "rejected (default); axes: the thesis's, in-plane axes and z alike, depth ignored",
    )

    ev = add(
        "eval",
        cmd_eval,
        "accuracy of offsets against truth (thesis metrics)",
        "Per cone and axis: e_MAE, |e|_MAX, sigma_e (N-1), mu_e (thesis eqs 5.3-5.6), p95 |e|, "
        "availability and lag in frames. Of pair rows: per camera in its own pair frame, per "
        "cone fused. Of tracked cones (replay --cones): monitored and derived cones apart, the "
        "heading, and with the bundle's visibility.csv each camera's availability over the "
        "frames its pair was in view.",
    )
    ev.add_argument(
        "offsets", type=Path, help="offsets CSV from `topside replay` (with or without --cones)"
    )
    ev.add_argument("truth", type=Path, help="truth.csv of the bundle")

    demo = add(
        "demo",
        cmd_demo,
        "the live pipeline on this box: simulated cameras, hub and a live view",
        "The main job: writes a site whose cameras are the simulator's, starts the hub and one "
        "worker process per camera, and shows the cones, cameras and session live until Ctrl-C "
        "(or --seconds). Every process it started is stopped on the way out. --headless runs "
        "without a terminal and prints a summary.",
    )
    demo.add_argument(
        "--scenario", default="c2-p8", help="scenario (default c2-p8: configuration 2, set-down)"
    )
    demo.add_argument(
        "--camera",
        choices=tuple(CAMERA_MODELS),
        default="half",
        help="camera model (default half: the HD lenses at 960x540, four fit on two cores)",
    )
    demo.add_argument(
        "--fps", type=_positive, default=15.0, help="frame rate of every camera (default 15)"
    )
    demo.add_argument("--seconds", type=_positive, help="stop after this long")
    demo.add_argument(
        "--headless", action="store_true", help="no live view; print a summary at the end"
    )
    demo.add_argument(
        "--out", type=Path, help="keep the site, store and logs here (default: a temporary folder)"
    )

    from worker.run import add_arguments as worker_arguments

    wk = add(
        "worker",
        cmd_worker,
        "measure one camera live and publish over ZeroMQ",
        "One process per camera (systemd: topside-worker@CAMERA.service): opens the camera's "
        "source (/dev/videoN or usb:N, an HDMI capture device, file:PATH, rtsp://, rtmp://, "
        "http(s)://, sim://SCENARIO), timestamps every frame at capture, measures every pair it "
        "sees and publishes the measurements and a 1 Hz heartbeat (docs/protocol.md). A source "
        "that fails is retried with back-off; the worker itself keeps running.",
    )
    worker_arguments(wk)

    hub = add(
        "hub",
        cmd_hub,
        "subscribe to every worker, track the cones, record, republish for consoles",
        "The headless hub (systemd: topside-hub.service): subscribes to the workers of the site "
        "(each camera's endpoint, docs/protocol.md), tracks the cones, records the session into "
        "the store and republishes the state for consoles, the last value of every topic kept "
        "for those that join late. An open session of the site is resumed. Stops on SIGTERM or "
        "Ctrl-C after writing what it holds.",
        uses_store=True,
    )
    hub.add_argument("--site", help=f"site file (default ${SITE_ENV})")
    hub.add_argument(
        "--publish",
        default="tcp://127.0.0.1:5600",
        help="where consoles subscribe (default tcp://127.0.0.1:5600)",
    )
    hub.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="a worker endpoint to subscribe to (repeatable; default: every camera of the site)",
    )
    hub.add_argument(
        "--bind",
        action="append",
        metavar="ENDPOINT",
        help="also bind a subscriber here for workers that connect (worker --connect)",
    )
    hub.add_argument("--new-session", action="store_true", help="start a new session")
    hub.add_argument(
        "--latency-ms",
        type=_positive,
        default=50.0,
        help="how long to wait past a capture time for the other cameras' frames of it "
        "(default 50; raise it for a drone's radio link)",
    )
    hub.add_argument("--seconds", type=_positive, help="stop after this long (tests, demos)")

    ms = add(
        "marker-size",
        cmd_marker_size,
        "expected marker size in pixels (thesis eq. 4.1)",
        "h_px = h_m f_mm / (l_m s_mm) s_px: the marker's size in the image for a lens and sensor.",
    )
    ms.add_argument("--marker-m", type=_positive, default=1.0, help="marker side (m, default 1.0)")
    ms.add_argument("--focal-mm", type=_positive, required=True, help="lens focal length (mm)")
    ms.add_argument(
        "--distance-m", type=_positive, required=True, help="distance to the marker (m)"
    )
    ms.add_argument("--sensor-mm", type=_positive, required=True, help="sensor height (mm)")
    ms.add_argument("--sensor-px", type=_positive, required=True, help="image height (px)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as exc:
        print(f"topside {args.command}: {exc}", file=sys.stderr)
        return 2
    except sqlite3.Error as exc:
        where = getattr(args, "db", None) or "the store"
        print(
            f"topside {args.command}: {where}: not a usable SQLite store ({exc}); "
            "name another with --db or $TOPSIDE_DB",
            file=sys.stderr,
        )
        return 2
    except (CalibrationError, SourceError, cv2.error, OSError) as exc:
        text = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        print(f"topside {args.command}: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
