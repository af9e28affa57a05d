"""`topside predict`: the motion predictor run over a tracked-cones CSV (`replay --cones`) as if
live: each frame's rows are fed in time order and its predictions are made before the next frame
is read, so nothing after a row's time informs it (docs/cones.md, "Prediction")."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator
from itertools import groupby
from pathlib import Path

import numpy as np

from console.tracking.predict import (
    REPORT_HORIZONS_S,
    Limits,
    PredictorConfig,
    SetDownWatch,
    no_window_words,
)
from db.errors import TopsideError

NEEDED = ("t_s", "frame", "cone", "dx_m", "dy_m", "dz_m", "quality")
MAX_OFFSET_M = 1000.0  # farther is no offset a tracker gives (1e300 ran the σ to overflow)
PRED_COLUMNS = (
    "t_s",
    "frame",
    "cone",
    *(f"{q}{a}{h:.0f}_m" for h in REPORT_HORIZONS_S for q in ("d", "s") for a in ("x", "y", "z")),
    "window_in_s",
    "window_for_s",
    "window",
)


class PredictError(TopsideError, ValueError):
    pass


def read_cones(path: Path) -> list[dict]:
    """The rows of a tracked-cones CSV, checked for the columns the predictor needs."""
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in NEEDED if c not in (reader.fieldnames or ())]
            if missing:
                raise PredictError(
                    f"{path}: not a tracked-cones CSV (`topside replay --cones`): "
                    f"no column {', '.join(missing)}"
                )
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    row["_t"] = float(row["t_s"])
                    row["_v"] = np.array([float(row[k] or "nan") for k in NEEDED[3:6]])
                except ValueError:
                    text = f"{path}:{line}: not a number in t_s, dx_m, dy_m or dz_m"
                    raise PredictError(text) from None
                far = np.abs(row["_v"]) > MAX_OFFSET_M  # nan compares False: a gap, kept
                if far.any():
                    name = NEEDED[3 + int(np.argmax(far))]
                    raise PredictError(
                        f"{path}:{line}: {name} {row[name]} is beyond ±{MAX_OFFSET_M:g} m: "
                        "not a cone's offset from its bucket"
                    )
                rows.append(row)
    except OSError as exc:
        raise PredictError(f"{path}: cannot read: {exc.strerror}") from None
    return rows


def _fmt(x: float, digits: int = 6) -> str:
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"


def predict_rows(
    rows: Iterable[dict], limits: Limits | None = None, config: PredictorConfig | None = None
) -> Iterator[dict]:
    """One output row (PRED_COLUMNS) per input row, frame by frame, as the live hub would.
    Windows are over the monitored cones: those measured (not derived) so far."""
    config = config or PredictorConfig()
    cones = Limits({}) if limits is None else limits
    watch = SetDownWatch(cones, config)
    for _, group in groupby(rows, key=lambda r: (r["frame"], r["_t"])):
        frame = list(group)
        for r in frame:
            watch.update(r["cone"], r["_t"], r["_v"], derived=r["quality"] == "derived")
        window_cells = {"window_in_s": "", "window_for_s": "", "window": ""}
        found = watch.window() if limits is not None else None
        if found is not None:
            w, now = found[0], frame[0]["_t"]
            if w is None:
                window_cells["window"] = no_window_words(config.horizon_s)
            else:
                window_cells = {
                    "window_in_s": _fmt(w.start_s - now, 2),
                    "window_for_s": _fmt(w.end_s - w.start_s, 2),
                    "window": w.words(now),
                }
        for r in frame:
            out = {"t_s": r["t_s"], "frame": r["frame"], "cone": r["cone"]}
            f = watch.predictors[r["cone"]].forecast()
            for h in REPORT_HORIZONS_S:
                off, sig = f.at(r["_t"] + h) if f is not None else (np.full(3, math.nan),) * 2
                for a, axis in enumerate("xyz"):
                    out[f"d{axis}{h:.0f}_m"] = _fmt(off[a])
                    out[f"s{axis}{h:.0f}_m"] = _fmt(sig[a])
            out.update(window_cells)
            yield out


def predict_file(
    src: Path, dst: Path, limits: Limits | None = None, config: PredictorConfig | None = None
) -> int:
    """Runs the predictor over src (tracked cones) and writes dst (PRED_COLUMNS); rows written.
    Without limits, each cone's tolerance is the site default and the limits the defaults."""
    rows = read_cones(src)
    if limits is None:
        from db.site import Cone

        cones = {r["cone"] for r in rows}
        limits = Limits({c: Cone.tolerance_m for c in cones})
    n = 0
    with open(dst, "w", newline="") as fh:
        writer = csv.DictWriter(fh, PRED_COLUMNS)
        writer.writeheader()
        for out in predict_rows(rows, limits, config):
            writer.writerow(out)
            n += 1
    return n
