"""The set-down window live (issue 21): every tracked state feeds its cone's predictor
(console/tracking/predict.py); once a second the hub publishes `window.topside` (the next window
or none, and each monitored cone's predicted heave for the strip) and records each cone's
predictions at 2, 5 and 10 s ahead with the window announced (the store's `predictions`)."""

from __future__ import annotations

import math

import numpy as np

from console.tracking.cones import ConeState
from console.tracking.predict import (
    REPORT_HORIZONS_S,
    Limits,
    PredictorConfig,
    SetDownWatch,
    Window,
    no_window_words,
)
from db.site import Site

WINDOW_EVERY_S = 1.0  # published and recorded this often
STRIP_STEP_S = 1.0  # the strip's predicted heave: one value a second up to the horizon
# a monitored cone whose last tracked state is older than this (hub clock) makes no window:
# its forecast is of a motion no longer measured (a window was announced on through 10 s of
# a cone's silence)
STALE_S = 2.0
# ... and "every cone is in its bucket" is said only of cones whose newest tracked state is
# younger than this (capture time): the console's STALE (console/tui/present.py
# STALE_SHOWN_S). On a loaded box the demo said it under four cone panels reading STALE.
LANDED_FRESH_S = 1.0


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class SetDown:
    """The predictors of a site's cones and what the hub says of the next window."""

    def __init__(self, site: Site, config: PredictorConfig | None = None) -> None:
        self.config = config or PredictorConfig()
        self.watch = SetDownWatch(Limits.of_site(site), self.config)
        self.last_s = -math.inf
        self.window: Window | None = None
        self.predicting = False
        self.fed_s: dict[str, float] = {}  # cone -> hub time of its last tracked state
        # measured cone -> (its newest state's capture time, its tip in the bucket then)
        self.entered: dict[str, tuple[float, bool]] = {}

    def track(self, state: ConeState, now_s: float | None = None) -> None:
        """One tracked state, in time order per cone; now_s the hub's clock when it came."""
        self.watch.update(state.cone, state.t_s, state.offset_m, state.quality == "derived")
        if state.quality != "derived":
            self.entered[state.cone] = (state.t_s, state.entered)
        if now_s is not None:
            self.fed_s[state.cone] = now_s

    def stale(self, now_s: float) -> bool:
        """Whether a monitored cone has had no tracked state for STALE_S."""
        return any(now_s - self.fed_s.get(c, now_s) > STALE_S for c in self.watch.monitored)

    def due(self, now_s: float) -> bool:
        return now_s - self.last_s >= WINDOW_EVERY_S

    def landed(self, now_s: float) -> bool:
        """Whether every monitored cone's tip is in its bucket (clearance down to 0), by a
        tracked state younger than LANDED_FRESH_S."""
        monitored = self.watch.monitored

        def fresh_in(cone: str) -> bool:
            t_s, entered = self.entered.get(cone, (-math.inf, False))
            return entered and now_s - t_s <= LANDED_FRESH_S

        return bool(monitored) and all(fresh_in(c) for c in monitored)

    def words(self, now_s: float) -> str:
        """What the console shows: the window, none foreseen, or the history still wanted;
        once every monitored cone has entered its bucket, that no window is waited for (the
        demo's landed topside read 'a cone left its wave motion')."""
        if self.landed(now_s):  # a silent or late cone's last word is not enough
            return "window: none needed: every cone is in its bucket"
        if not self.predicting:
            need = self.config.min_fit_s
            have = self.watch.history_s()
            why = self.watch.withheld() if have >= need else set()
            if "gap" in why or self.stale(now_s):
                return "window: no forecast now: a cone's data broke off"
            if "outside" in why:
                return "window: no forecast now: a cone left its wave motion"
            return f"window: learning the motion ({min(have, need):.0f} of {need:.0f} s)"
        if self.window is None:
            return no_window_words(self.config.horizon_s)
        return self.window.words(now_s)

    def next_window_words(self, now_s: float) -> str | None:
        """For DO NOT LOWER: 'next window in 7 s', or None when none is foreseen."""
        if not self.predicting or self.window is None:
            return None
        return f"next window in {max(self.window.start_s - now_s, 0.0):.0f} s"

    def step(self, now_s: float) -> tuple[dict, list[tuple[float, str, list, tuple]]]:
        """The `window.topside` body now, and the prediction rows to record (t_s, cone, the 18
        values of db.record.PREDICTION_COLUMNS, (window in s, for s, words))."""
        self.last_s = now_s
        stale = self.stale(now_s)
        found = None if stale else self.watch.window()
        self.predicting = found is not None
        self.window = found[0] if found is not None else None
        words = self.words(now_s)
        landed = self.landed(now_s)
        w = self.window
        cells = (
            None if w is None else round(w.start_s - now_s, 2),
            None if w is None else round(w.end_s - w.start_s, 2),
            words,
        )
        forecasts = {} if stale else (self.watch.forecasts() or {})
        cones, rows = {}, []
        for cone, f in sorted(forecasts.items()):
            leads = np.arange(0.0, f.lead_s[-1] + 1e-9, STRIP_STEP_S)
            at = [f.at(f.t_s + lead) for lead in leads]
            cones[cone] = {
                "lead_s": [float(x) for x in leads],
                "dz_m": [_num(off[2]) for off, _ in at],
                "sz_m": [_num(sig[2]) for _, sig in at],
            }
            values: list[float | None] = []
            for h in REPORT_HORIZONS_S:
                off, sig = f.at(f.t_s + h)
                values += [_num(v) for v in (*off, *sig)]
            rows.append((f.t_s, cone, values, cells))
        body = {
            "t_s": now_s,
            "forecast_t_s": None if found is None else found[1],
            "predicting": self.predicting,
            "words": words,
            "landed": landed,
            "monitored": sorted(self.watch.monitored),
            "window": None
            if w is None
            else {"start_s": w.start_s, "end_s": w.end_s, "open": w.open},
            "horizon_s": self.config.horizon_s,
            "min_s": self.watch.limits.min_s,
            "k_sigma": self.watch.limits.k_sigma,
            "heave_speed_mps": self.watch.limits.heave_speed_mps,
            "cones": cones,
        }
        return body, rows
