"""`topside sim`, `replay` and `eval`: simulated bundles, measured as a live worker would, and
scored against their ground truth."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from console.cli.common import command, emit, positive, progress
from db.errors import TopsideError


def register(sub: argparse._SubParsersAction) -> None:
    command(
        sub, "sim", "list or render simulated scenarios with ground truth", sim_arguments, cmd_sim
    )
    command(
        sub,
        "replay",
        "measure every video of a bundle, as a live worker would",
        replay_arguments,
        cmd_replay,
    )
    command(
        sub, "eval", "accuracy of offsets against truth (thesis metrics)", eval_arguments, cmd_eval
    )


def sim_arguments(p: argparse.ArgumentParser) -> None:
    from worker.sim.scenarios import CAMERA_MODELS, SCENARIOS

    p.description = (
        "Render a simulated installation into a bundle (docs/bundle.md): `topside sim list` shows "
        "the scenarios, `topside sim NAME --out DIR` renders one. Names: " + ", ".join(SCENARIOS)
    )
    p.add_argument("name", help="scenario name, or 'list'")
    p.add_argument("--out", type=Path, help="bundle folder to write")
    p.add_argument(
        "--camera",
        choices=tuple(CAMERA_MODELS),
        default="hd",
        help="1920x1080 or the thesis 936x594 camera",
    )
    p.add_argument("--fps", type=positive, default=30.0, help="frame rate (default 30)")
    p.add_argument("--duration", type=positive, help="truncate to this many seconds")
    p.add_argument("--seed", type=int, default=0, help="random seed of the scene")


def cmd_sim(args: argparse.Namespace) -> int:
    from worker.sim.bundle import render_bundle
    from worker.sim.scenarios import SCENARIOS

    if args.name == "list":
        rows = {name: spec.description for name, spec in SCENARIOS.items()}
        emit(args, rows, "\n".join(f"{n:<22} {d}" for n, d in rows.items()))
        return 0
    if args.name not in SCENARIOS:
        raise TopsideError(f"unknown scenario '{args.name}': see `topside sim list`")
    if not args.out:
        raise TopsideError("give the bundle folder: topside sim NAME --out DIR")
    with progress(not args.json) as bar:
        out = render_bundle(
            args.name,
            Path(args.out),
            camera=args.camera,
            fps=args.fps,
            duration_s=args.duration,
            seed=args.seed,
            progress=lambda done, total: bar("render", done, total),
        )
    emit(args, {"bundle": str(out)}, f"bundle written to {out}")
    return 0


def replay_arguments(p: argparse.ArgumentParser) -> None:
    from console.tracking.cones import FILTERS, FUSIONS
    from worker.measure import CORNERS, METHODS

    p.description = (
        "Run each camera's video of a bundle through the measurement path of a live worker and "
        "write one row per frame and pair seen (a frame where a pair is not seen has no row)."
    )
    p.add_argument("bundle", type=Path, help="bundle folder (or its site.toml)")
    p.add_argument("--out", required=True, type=Path, help="offsets CSV to write")
    p.add_argument(
        "--method",
        choices=METHODS,
        default="joint",
        help="joint: both markers solved as parallel planes (default); marker: each marker "
        "alone, ambiguity resolved with priors; thesis: each marker alone, no memory, as the "
        "thesis did (for comparison)",
    )
    p.add_argument("--camera", action="append", metavar="ID", help="only this camera (repeatable)")
    p.add_argument(
        "--corners",
        choices=CORNERS,
        default="edges",
        help=(
            "edges: corners from the four fitted marker edges, and from the whole pattern's fit "
            "for a marker blurred past half a module (default); edges-only: the edges alone; "
            "subpix: ArUco's own"
        ),
    )
    p.add_argument(
        "--track",
        action="store_true",
        help="detect markers as `topside worker` does (its default): in crops round each marker's "
        "last place, new ones by a scan spread over frames (worker/track.py); default: the "
        "whole frame",
    )
    p.add_argument(
        "--cones",
        action="store_true",
        help="write the tracked cones (fused, filtered, heading, derived cones, clearance) to "
        "OUT and the raw pair rows to OUT-pairs.csv",
    )
    p.add_argument(
        "--filter",
        choices=FILTERS,
        default="kalman",
        help="with --cones: kalman: constant-velocity Kalman filter (default); average: the "
        "thesis's 10-sample running average; none",
    )
    p.add_argument(
        "--fusion",
        choices=FUSIONS,
        default="information",
        help="with --cones: information: each axis by its inverse variance, disagreeing cameras "
        "rejected (default); axes: the thesis's, in-plane axes and z alike, depth ignored",
    )


def cmd_replay(args: argparse.Namespace) -> int:
    from console.analysis.replay import pairs_path, replay, singles_path

    t0 = time.perf_counter()
    with progress(not args.json) as bar:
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
    dt = time.perf_counter() - t0
    singles = singles_path(Path(args.out))
    what = "cone states" if args.cones else "pair measurements"
    text = f"{rows} {what} written to {args.out} in {dt:.1f} s"
    if args.cones:
        text += f"; raw pair rows in {pairs_path(Path(args.out))}"
    if singles.exists():
        text += f"; single markers in {singles}"
    emit(args, {"rows": rows, "out": args.out, "seconds": dt}, text)
    return 0


def eval_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Per cone and axis: e_MAE, |e|_MAX, sigma_e (N-1), mu_e (thesis eqs 5.3-5.6), p95 |e|, "
        "availability and lag in frames. Of pair rows: per camera in its own pair frame, per "
        "cone fused. Of tracked cones (replay --cones): monitored and derived cones apart, the "
        "heading, and with the bundle's visibility.csv each camera's availability over the "
        "frames its pair was in view."
    )
    p.add_argument(
        "offsets", type=Path, help="offsets CSV from `topside replay` (with or without --cones)"
    )
    p.add_argument("truth", type=Path, help="truth.csv of the bundle")


def cmd_eval(args: argparse.Namespace) -> int:
    from console.analysis.evaluate import (
        evaluate,
        evaluate_cones,
        format_cones_table,
        format_table,
        is_cones_file,
    )

    offsets, truth = Path(args.offsets), Path(args.truth)
    if is_cones_file(offsets):
        ev = evaluate_cones(offsets, truth, truth.with_name("visibility.csv"))
        emit(args, ev.to_json(), format_cones_table(ev))
    else:
        ev = evaluate(offsets, truth)
        emit(args, ev.to_json(), format_table(ev))
    return 0
