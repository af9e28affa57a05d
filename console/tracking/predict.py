"""The next seconds of each cone's wave-driven relative motion, and the next quiet window for
set-down (issue 21). Pure numpy, no I/O: `topside predict` and the hub run the same code.

Each cone's offsets are resampled to RATE_HZ. The slow part is a straight line fitted to the last
slow_s; the waves are the rest, predicted per axis by an autoregressive model fitted by Burg's
method to the last fit_s (ten minutes of a hold; a crane move restarts the history), refitted
every refit_s and iterated to every step up to horizon_s ahead. σ per step ahead is the RMS of
this predictor's own errors, scored as the outcomes arrive (out of sample by construction), the
model's own h-step error its prior: the band widens with the sea and with the horizon.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from db.site import DEFAULT_HEAVE_SPEED_LIMIT_MPS, DEFAULT_WINDOW_MIN_S, Site

RATE_HZ = 4.0
ROUNDING = 1e-12  # of the signal's power: below it Burg's recursion stops (rounding only)
MAX_POLE_RADIUS = 0.999  # per sample: a resonance rings down over at least 1000 samples
FALLBACK_ORDERS = (64, 32, 16)  # shorter models for a history broken within the longest
# a wave part further from its mean than this many of its RMS over the fit is no wave of the
# sea (a Gaussian sea passes 6 RMS once in 10^9 samples): a step (a 2 m one was forecast to
# go on to 22 m for 0.7 s) or a new course, and no forecast is made from it
OUTSIDE_SIGMAS = 6.0
REPORT_HORIZONS_S = (2.0, 5.0, 10.0)  # the columns of `topside predict`


@dataclass(frozen=True)
class PredictorConfig:
    """The predictor's settings; the defaults are the ones bench/prediction.py measured."""

    rate_hz: float = RATE_HZ
    horizon_s: float = 20.0
    lags: int = 120  # samples of history per axis, lag_step apart: the last 30 s (AR order)
    lag_step: int = 1
    # the model's data: the last ten minutes (a hold above the jacket lasts that long; a crane
    # move restarts it). A 120-order model from three minutes erred 0.18-0.32 of the motion's
    # RMS 2 s ahead on six seas, from ten minutes 0.15-0.29 (the 30 s bound: 0.08-0.28)
    fit_s: float = 600.0
    min_fit_s: float = 60.0  # no forecast before this much history
    refit_s: float = 5.0
    slow_s: float = 600.0  # a straight line over the whole fit: waves of 24 s barely tilt it
    # ... unless a line over the last recent_s parts from it by more than part_sigmas of the
    # waves' scatter about it (over independent spans of wave_group_s) and part_floor_m: the
    # crane moved and stopped, and the history restarts (MotionPredictor._moved)
    recent_s: float = 40.0
    wave_group_s: float = 10.0
    part_sigmas: float = 8.0
    part_floor_m: float = 0.02
    # ... and at once, not at the next refit, when the crane starts (or the cone lands): the
    # forecasts change_lead_s ahead miss, on one axis and the same side, by more than
    # change_sigmas of their own σ for change_run_s in a row (MotionPredictor._off_course).
    # Then the history restarts from the last change_keep_s, with no forecast meanwhile.
    change_lead_s: float = 2.0
    change_run_s: float = 1.0
    change_sigmas: float = 6.0
    change_keep_s: float = 2.0
    change_ref_s: float = 60.0  # ... σ as the median over this long: a miss does not widen it
    ridge: float = 1e-2  # Tikhonov weight, relative to the mean diagonal of X'X
    sigma_s: float = 240.0  # the errors σ is scored over
    prior_weight: int = 120  # the fit's own residual counts as this many scored errors
    max_gap_s: float = 1.0  # longer gaps are not interpolated: the history restarts there
    local_s: float = 12.0  # the local wave RMS σ scales with (about one wave group)
    scale_floor_m: float = 0.005
    # "burg": an autoregressive model per axis by Burg's method (lag_step 1); the comparisons:
    # "covariance", one regression on all three axes' lags from the sample covariances
    # (Wiener-Hopf), and "lags", least squares on the lag rows themselves
    method: str = "burg"

    def __post_init__(self) -> None:
        if self.method not in ("burg", "covariance", "lags"):
            raise ValueError(f"predictor method {self.method!r}: burg, covariance or lags")
        if self.method == "burg" and self.lag_step != 1:
            raise ValueError("the burg predictor takes every sample (lag_step 1)")

    @property
    def dt_s(self) -> float:
        """The resampled step (s)."""
        return 1.0 / self.rate_hz

    @property
    def steps(self) -> int:
        """How many steps ahead are predicted."""
        return round(self.horizon_s * self.rate_hz)


@dataclass(frozen=True)
class Forecast:
    """One cone's predicted path from t_s: at t_s + lead_s[k], offset_m[k] +- sigma_m[k] (1σ),
    and the heave speed dz/dt with its own σ. lead_s[0] = 0 is the present (σ 0)."""

    t_s: float
    lead_s: np.ndarray  # (k,)
    offset_m: np.ndarray  # (k, 3)
    sigma_m: np.ndarray  # (k, 3)
    heave_mps: np.ndarray  # (k,)
    heave_sigma_mps: np.ndarray  # (k,)

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(offset (3,), σ (3,)) at an absolute time, linear between steps; nan beyond."""
        lead = t_s - self.t_s
        if not 0.0 <= lead <= self.lead_s[-1]:
            return np.full(3, math.nan), np.full(3, math.nan)
        off = np.array([np.interp(lead, self.lead_s, self.offset_m[:, a]) for a in range(3)])
        sig = np.array([np.interp(lead, self.lead_s, self.sigma_m[:, a]) for a in range(3)])
        return off, sig


@dataclass
class MotionPredictor:
    """One cone's online predictor: feed it every tracked offset in time order (update), ask for
    the forecast from the latest resampled instant (forecast). Nothing after a forecast's t_s
    is used to make it."""

    config: PredictorConfig = field(default_factory=PredictorConfig)

    def __post_init__(self) -> None:
        c = self.config
        self._first = 0  # absolute grid index of _values[0]; grid time = index * dt
        self._values: list[np.ndarray] = []  # (3,) per grid step, nan across long gaps
        self._last: tuple[float, np.ndarray] | None = None
        self._coef: np.ndarray | None = None  # (3 lags, 3 steps)
        self._shorter: dict[int, np.ndarray] = {}  # order -> (3 order, 3 steps): after a gap
        self._slow: np.ndarray | None = None  # (3, 2): per axis, value and slope at _slow_t
        self._slow_t = 0.0
        self._mean = np.zeros(3)
        self._prior: np.ndarray | None = None  # (steps, 4) fit residual RMS: x, y, z, heave
        self._fit_scale = np.ones(4)  # the wave part's RMS over the fit: x, y, z, z
        self._next_fit = 0
        # grid index -> (predicted (steps, 4), the scales then (steps, 4): _scales)
        self._made: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # per grid step of the last sigma_s: (steps, 4) errors, nan unknown; and their running
        # sums of squares and counts (_sigma reads them every step)
        self._errors: deque[np.ndarray] = deque(maxlen=max(1, round(c.sigma_s * c.rate_hz)))
        self._error_sq = np.zeros((c.steps, 4))
        self._error_count = np.zeros((c.steps, 4))
        self._summed = 0  # rows added to the running sums since they were last summed afresh
        self._forecast: Forecast | None = None
        # why the latest step has no forecast: "learning" (too little history or no fit yet),
        # "gap" (the data broke off within the shortest model's lags), "outside" (the present
        # is no wave of the fit); "" when it has one
        self.withheld = "learning"
        self.restarts = 0  # the history restarted after the slow motion changed its course
        self.changes = 0  # ... of those, at once: the forecasts missed (_off_course)
        # the forecasts' misses change_lead_s ahead (m), and their σ then (m), for _off_course
        self._misses: deque[np.ndarray] = deque(maxlen=max(1, round(c.change_run_s * c.rate_hz)))
        self._miss_sigmas: deque[np.ndarray] = deque(maxlen=round(c.change_ref_s * c.rate_hz))
        self._keep = round((c.fit_s + c.horizon_s + c.lags * c.lag_step + 10) * c.rate_hz)

    # ---------------------------------------------------------------- input

    def update(self, t_s: float, offset_m: np.ndarray) -> None:
        """One tracked offset (3,) at t_s; earlier or repeated times are ignored."""
        v = np.asarray(offset_m, dtype=np.float64)
        if not np.all(np.isfinite(v)):
            return
        c = self.config
        if self._last is None:
            k = math.ceil(t_s * c.rate_hz - 1e-9)
            self._first = k
            self._last = (t_s, v)
            if abs(k * c.dt_s - t_s) < 1e-9:
                self._append(v)
            return
        t0, v0 = self._last
        if t_s <= t0:
            return
        self._last = (t_s, v)
        k = self._first + len(self._values)
        while k * c.dt_s <= t_s + 1e-9:
            g = k * c.dt_s
            if t_s - t0 > c.max_gap_s:
                self._append(v if abs(g - t_s) < 1e-9 else np.full(3, math.nan))
            else:
                u = min(max((g - t0) / (t_s - t0), 0.0), 1.0)
                self._append(v0 + u * (v - v0))
            k += 1

    def forecast(self) -> Forecast | None:
        """The latest forecast, None until there is enough history."""
        return self._forecast

    @property
    def history_s(self) -> float:
        """How much resampled history it holds (kept up to about fit_s and the horizon)."""
        return len(self._values) * self.config.dt_s

    # ---------------------------------------------------------------- internals

    def _append(self, v: np.ndarray) -> None:
        c = self.config
        self._values.append(v)
        i = self._first + len(self._values) - 1
        self._score(i)
        if self._off_course():
            self._restart(i, c.change_keep_s)
            self.changes += 1
        if i >= self._next_fit and self._fit(i):
            self._next_fit = i + round(c.refit_s * c.rate_hz)
        self._forecast = self._predict(i)
        if len(self._values) > 2 * self._keep:
            cut = len(self._values) - self._keep
            del self._values[:cut]
            self._first += cut

    def _array(self, start: int, stop: int) -> np.ndarray:
        """Grid values of absolute indices [start, stop) as (n, 3)."""
        a, b = start - self._first, stop - self._first
        if a < 0 or b > len(self._values):
            raise IndexError("grid range out of the kept history")
        return np.array(self._values[a:b]).reshape(-1, 3)

    def _score(self, i: int) -> None:
        """The errors of the forecasts made before i, now that i's value is known."""
        c = self.config
        n = c.steps
        row = np.full((n, 4), math.nan)
        v = self._values[-1]
        heave = math.nan
        if len(self._values) >= 3:
            heave = (v[2] - self._values[-3][2]) / (2 * c.dt_s)  # at i - 1
        kc = round(c.change_lead_s * c.rate_hz)
        made = self._made.get(i - kc) if 1 <= kc <= n else None
        self._misses.append(np.full(3, math.nan) if made is None else v - made[0][kc - 1, :3])
        for k in range(1, n + 1):
            made = self._made.get(i - k)
            if made is not None:
                row[k - 1, :3] = (v - made[0][k - 1, :3]) / made[1][k - 1, :3]
            made = self._made.get(i - 1 - k)
            if made is not None:
                row[k - 1, 3] = (heave - made[0][k - 1, 3]) / made[1][k - 1, 3]
        self._add_errors(row)  # in units of the local wave RMS when each forecast was made
        self._made.pop(i - n - 1, None)

    def _lag_rows(self, w: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Features of rows (indices into w): the lags of all three axes and a constant."""
        c = self.config
        lags = np.arange(c.lags) * c.lag_step
        X = w[rows[:, None] - lags[None, :], :]  # (m, lags, 3)
        return np.concatenate([X.reshape(rows.size, -1), np.ones((rows.size, 1))], axis=1)

    def _fit(self, i: int) -> bool:
        c = self.config
        span = c.lags * c.lag_step
        have = i + 1 - self._first
        need = round(c.min_fit_s * c.rate_hz)
        if have < need:
            return False
        m = min(have, round(c.fit_s * c.rate_hz) + span + c.steps)
        raw = self._array(i + 1 - m, i + 1)
        t = (np.arange(i + 1 - m, i + 1)) * c.dt_s
        if self._moved(t, raw):
            self._restart(i)
            return False
        slow = self._slow_line(t, raw)
        if slow is None:
            return False
        w = raw - (slow[:, 0][None, :] + np.outer(t - t[-1], slow[:, 1]))
        self._mean = np.nanmean(w, axis=0)
        w = w - self._mean
        good = np.isfinite(w).all(axis=1)
        if good.sum() < need // 2:
            return False
        if c.method == "burg":
            coef, prior = self._autoregressive(w)
        elif c.method == "lags":
            coef, prior = self._least_squares(w)
        else:
            coef, prior = self._normal_equations(np.where(good[:, None], w, 0.0), good)
        if coef is None:
            return False
        self._coef = coef
        self._slow, self._slow_t = slow, float(t[-1])
        scale = np.sqrt(np.nanmean(w**2, axis=0))
        self._fit_scale = np.maximum(scale[[0, 1, 2, 2]], c.scale_floor_m)
        self._prior = prior / self._fit_scale
        return True

    def _autoregressive(self, w: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """Per axis, an AR model of order lags fitted by Burg's method to the wave part's
        unbroken stretches together, iterated to every step ahead and written as the regression's
        coefficients (each axis from its own lags); the prior σ per step from the model's
        innovation variance and impulse response. Burg's estimate resolves the narrow peak of a
        sea from a few minutes of data where the sample covariances (Yule-Walker) smear it: on
        seven unseen seas it took the 2 s error from 0.48 to 0.30 of the motion's RMS."""
        c = self.config
        good = np.isfinite(w).all(axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], good.astype(int), [0]])))
        runs = [w[s:e] for s, e in zip(edges[::2], edges[1::2], strict=True)]
        runs = [r for r in runs if len(r) > min(FALLBACK_ORDERS)]  # long enough to inform
        n = sum(len(r) for r in runs)
        longest = max((len(r) for r in runs), default=0)
        # the order the data carry: a third of them (80 at the first forecast), and under the
        # longest unbroken stretch
        p = min(c.lags, n // 3, longest - 1)
        if n < round(c.min_fit_s * c.rate_hz) // 2 or p < 2:
            return None, np.zeros((c.steps, 4))
        coef = np.zeros((c.lags, 3, c.steps, 3))
        rms = np.zeros((c.steps, 3))
        shorter = {q: np.zeros((q, 3, c.steps, 3)) for q in FALLBACK_ORDERS if q < p}
        for a in range(3):
            models = burg_orders([r[:, a] for r in runs], (p, *shorter))
            ar, innovation = models[p]
            gain, psi = ar_ahead(ar, c.steps)
            coef[:p, a, :, a] = gain
            for q, cq in shorter.items():
                cq[:, a, :, a] = ar_ahead(models[q][0], c.steps)[0]
            # Akaike's final prediction error: a model fitted to n samples errs on new data
            # by (n + p) / (n - p) of its own residual (its coefficients are estimates)
            fpe = (n + p) / (n - p)
            rms[:, a] = np.sqrt(fpe * innovation * np.cumsum(psi**2))
        z = np.concatenate([r[:, 2] for r in runs])
        dz = np.concatenate([np.diff(r[:, 2]) for r in runs])
        ratio = float(np.std(dz)) / c.dt_s / max(float(np.std(z)), 1e-9)
        prior = np.concatenate([rms, ratio * rms[:, 2:3]], axis=1)
        self._shorter = {q: cq.reshape(3 * q, 3 * c.steps) for q, cq in shorter.items()}
        return coef.reshape(3 * c.lags, 3 * c.steps), prior

    def _least_squares(self, w: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """The same regression solved on the lag rows themselves (the comparison)."""
        c = self.config
        span = c.lags * c.lag_step
        rows = np.arange(span - c.lag_step, len(w) - c.steps)
        X = self._lag_rows(w, rows)[:, :-1]
        Y = w[rows[:, None] + np.arange(1, c.steps + 1)[None, :], :].reshape(rows.size, -1)
        ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(Y), axis=1)
        if ok.sum() < 2 * X.shape[1]:
            return None, np.zeros((c.steps, 4))
        X, Y = X[ok], Y[ok]
        A = X.T @ X
        A[np.diag_indices_from(A)] += c.ridge * np.mean(np.diag(A))
        coef = np.linalg.solve(A, X.T @ Y)
        resid = (Y - X @ coef).reshape(len(X), c.steps, 3)
        dof = max(len(X) - X.shape[1], 1)
        rms = np.sqrt((resid**2).sum(axis=0) / dof)
        dz = np.concatenate([np.zeros((len(X), 1)), resid[:, :, 2]], axis=1)
        heave = np.sqrt((np.gradient(dz, c.dt_s, axis=1)[:, 1:] ** 2).sum(axis=0) / dof)
        return coef, np.concatenate([rms, heave[:, None]], axis=1)

    def _normal_equations(
        self, w: np.ndarray, good: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """The regression's coefficients (3 lags, 3 steps) from the wave part's auto- and
        cross-covariances (Wiener-Hopf, as Yule-Walker does for an AR model): every pair of
        samples informs every lag, which a few minutes of data need (the least squares on the
        lag rows themselves overfitted them); and the prior σ per step (x, y, z, heave speed)."""
        c = self.config
        n = max(int(good.sum()), 1)
        lags = np.arange(c.lags) * c.lag_step
        top = int(lags[-1]) + c.steps + 1
        if len(w) <= 2 * top:
            return None, np.zeros((c.steps, 4))
        C = np.stack([w[tau:].T @ w[: len(w) - tau] for tau in range(top)]) / n  # (top, 3, 3)
        d = lags[None, :] - lags[:, None]  # l_j - l_i
        R = np.where((d >= 0)[:, :, None, None], C[np.abs(d)], np.swapaxes(C[np.abs(d)], 2, 3))
        R = R.transpose(0, 2, 1, 3).reshape(3 * c.lags, 3 * c.lags)  # E[w_a(t-l_i) w_b(t-l_j)]
        steps = np.arange(1, c.steps + 1)
        P = C[steps[None, :] + lags[:, None]]  # (i, h, c, a): E[w_c(t+h) w_a(t-l_i)]
        P = P.transpose(0, 3, 1, 2).reshape(3 * c.lags, 3 * c.steps)
        R[np.diag_indices_from(R)] += c.ridge * np.mean(np.diag(R))
        coef = np.linalg.solve(R, P)
        var = np.diag(C[0])[None, :] - (P * coef).sum(axis=0).reshape(c.steps, 3)
        rms = np.sqrt(np.clip(var, 0.0, None))
        z = w[good, 2]
        ratio = float(np.std(np.diff(z))) / c.dt_s / max(float(np.std(z)), 1e-9)
        return coef, np.concatenate([rms, ratio * rms[:, 2:3]], axis=1)

    def _moved(self, t: np.ndarray, raw: np.ndarray) -> bool:
        """Whether the slow motion changed its course within the history (the crane lowered,
        then stopped): a line over the last recent_s parts from the line over slow_s, at its
        middle or at now, by more than part_sigmas of what the waves' scatter about it leaves
        uncertain. One line cannot be the slow part of such a history: its slope would carry
        the lowering on for minutes, and the waves' regression would learn the step."""
        c = self.config
        n = min(len(t), round(c.slow_s * c.rate_hz))
        tt, vv = t[-n:] - t[-1], raw[-n:]
        good = np.all(np.isfinite(vv), axis=1)
        recent = good & (tt > -c.recent_s)
        if recent.sum() < round(c.recent_s * c.rate_hz) // 2 or recent.sum() == good.sum():
            return False
        A = np.stack([np.ones(good.sum()), tt[good]], axis=1)
        long, *_ = np.linalg.lstsq(A, vv[good], rcond=None)  # (2, 3): value at now, slope
        B = np.stack([np.ones(recent.sum()), tt[recent]], axis=1)
        near, *_ = np.linalg.lstsq(B, vv[recent], rcond=None)
        scatter = np.std(vv[recent] - B @ near, axis=0)
        groups = max(c.recent_s / c.wave_group_s, 1.0)  # about independent samples of it
        mid = -c.recent_s / 2
        part = np.maximum(
            np.abs(long[0] - near[0]), np.abs(long[0] + mid * long[1] - near[0] - mid * near[1])
        )
        return bool(np.any(part > c.part_sigmas * scatter / math.sqrt(groups) + c.part_floor_m))

    def _off_course(self) -> bool:
        """Whether the forecasts made change_lead_s ago have missed, for change_run_s in a row
        and on the same side of one axis, by more than change_sigmas of their σ (its median
        over change_ref_s, in metres: neither the misses nor the local wave RMS a new course
        raises can widen it): the slow part changed its course (the crane started lowering,
        the cone landed). The regression would read the new course as a wave and predict it
        undone: a cone lowered at 0.1 m/s was predicted 0.5-1.3 m higher than it came 5 s
        later, for the 24 s until the next refit saw the change, in a band of 0.1-0.5 m."""
        c = self.config
        if self._coef is None or len(self._misses) < (self._misses.maxlen or 1):
            return False
        if len(self._miss_sigmas) < (self._miss_sigmas.maxlen or 1):  # a young fit errs more
            return False
        ref = np.median(np.array(self._miss_sigmas), axis=0)
        z = np.array(self._misses) / np.maximum(ref, 1e-9)
        if not np.isfinite(z).all():
            return False
        far = c.change_sigmas
        return bool(np.any(np.all(z > far, axis=0) | np.all(z < -far, axis=0)))

    def _restart(self, i: int, keep_s: float | None = None) -> None:
        """Forget the history before the last keep_s (recent_s unless told) and the fit made
        on it: no forecast until min_fit_s of the new course is known (as after a gap)."""
        c = self.config
        keep = round((c.recent_s if keep_s is None else keep_s) * c.rate_hz)
        cut = max(0, len(self._values) - keep)
        del self._values[:cut]
        self._first += cut
        self._coef = self._slow = self._prior = None
        self._shorter = {}
        self._forecast = None
        self._misses.clear()
        self._miss_sigmas.clear()
        self._made.clear()
        self.restarts += 1

    def _slow_line(self, t: np.ndarray, raw: np.ndarray) -> np.ndarray | None:
        """(3, 2): per axis the slow part's value at t[-1] and its slope, over the last slow_s."""
        c = self.config
        n = min(len(t), round(c.slow_s * c.rate_hz))
        tt, vv = t[-n:] - t[-1], raw[-n:]
        good = np.all(np.isfinite(vv), axis=1)
        if good.sum() < n // 2:
            return None
        A = np.stack([np.ones(good.sum()), tt[good]], axis=1)
        sol, *_ = np.linalg.lstsq(A, vv[good], rcond=None)  # (2, 3)
        return sol.T.copy()

    def _add_errors(self, row: np.ndarray) -> None:
        """One grid step's scored errors into the window of the last sigma_s and its sums (once
        a window, summed afresh: no rounding creeps in)."""
        if len(self._errors) == self._errors.maxlen:
            old = self._errors[0]
            known = np.isfinite(old)
            self._error_sq -= np.where(known, old, 0.0) ** 2
            self._error_count -= known
        self._errors.append(row)
        known = np.isfinite(row)
        self._error_sq += np.where(known, row, 0.0) ** 2
        self._error_count += known
        self._summed += 1
        if self._summed >= (self._errors.maxlen or 1):
            errs = np.array(self._errors)
            known = np.isfinite(errs)
            self._error_sq = (np.where(known, errs, 0.0) ** 2).sum(axis=0)
            self._error_count = known.sum(axis=0).astype(np.float64)
            self._summed = 0

    def _sigma(self) -> np.ndarray:
        """(steps, 4) σ: the scored errors of the last sigma_s, with the fit's residual as prior."""
        c = self.config
        prior = self._prior if self._prior is not None else np.zeros((c.steps, 4))
        w = c.prior_weight
        sq = np.maximum(self._error_sq, 0.0)  # a difference of sums can round below 0
        return np.sqrt((sq + w * prior**2) / (self._error_count + w))

    def _scales(self, i: int) -> np.ndarray:
        """(steps, 4) the scale σ is scored in and made of, per step ahead: the local wave RMS
        (_local_scale) weighted exp(-lead / local_s), the fit's RMS the rest. A quiet spell or
        a big group says much about the next seconds and little about the waves 10 s on: with
        the local scale alone, 2σ held 81-92 % of the outcomes 10 s ahead on four seas."""
        c = self.config
        lead = np.arange(1, c.steps + 1) * c.dt_s
        w = np.exp(-lead / c.local_s)[:, None]
        return self._local_scale(i)[None, :] ** w * self._fit_scale[None, :] ** (1.0 - w)

    def _local_scale(self, i: int) -> np.ndarray:
        """(4,) the wave part's RMS over the last local_s, x y z z: the errors grow with the
        waves, so σ is scored in these units and a quiet spell gets a narrower band."""
        c = self.config
        n = min(round(c.local_s * c.rate_hz), i + 1 - self._first)
        raw = self._array(i + 1 - n, i + 1)
        t = np.arange(i + 1 - n, i + 1) * c.dt_s
        assert self._slow is not None
        w = raw - self._slow[:, 0][None, :] - np.outer(t - self._slow_t, self._slow[:, 1])
        w = w - self._mean
        rms = np.sqrt(np.nanmean(w**2, axis=0)) if np.isfinite(w).any() else np.ones(3)
        return np.maximum(rms[[0, 1, 2, 2]], c.scale_floor_m)

    def _predict(self, i: int) -> Forecast | None:
        c = self.config
        self.withheld = "learning"
        if self._coef is None or self._slow is None:
            return None
        span = c.lags * c.lag_step
        try:
            raw = self._array(i + 1 - span, i + 1)
        except IndexError:
            return None
        t = np.arange(i + 1 - span, i + 1) * c.dt_s
        slow = self._slow[:, 0][None, :] + np.outer(t - self._slow_t, self._slow[:, 1])
        w = raw - slow
        if np.any(np.abs(w[-1] - self._mean) > OUTSIDE_SIGMAS * self._fit_scale[:3]):
            self.withheld = "outside"
            return None  # the present is no wave of this sea: a step, or the course changed
        x = self._lag_rows(w - self._mean, np.array([span - 1]))[:, :-1]
        coef = self._coef
        if not np.all(np.isfinite(x)):
            # a gap within the longest model's lags: the longest shorter model that fits in
            # the history since (the same fit's lower orders), else none
            whole = np.isfinite(x).reshape(-1, 3).all(axis=1)
            since = int(np.argmin(whole)) if not whole.all() else whole.size
            fits = [q for q in self._shorter if q <= since]
            if not fits:
                self.withheld = "gap"
                return None
            coef = self._shorter[max(fits)]
            x = x[:, : coef.shape[0]]
        self.withheld = ""
        wave = (x @ coef).reshape(c.steps, 3) + self._mean
        lead = np.arange(c.steps + 1) * c.dt_s
        t_now = i * c.dt_s
        slow_ahead = self._slow[:, 0][None, :] + np.outer(
            t_now + lead[1:] - self._slow_t, self._slow[:, 1]
        )
        path = np.concatenate([raw[-1:], wave + slow_ahead], axis=0)  # (steps + 1, 3)
        heave = np.gradient(path[:, 2], c.dt_s)
        scale = self._scales(i)
        self._made[i] = (np.concatenate([path[1:], heave[1:, None]], axis=1), scale)
        sigma = np.concatenate([np.zeros((1, 4)), self._sigma() * scale], axis=0)
        kc = round(c.change_lead_s * c.rate_hz)
        if 1 <= kc <= c.steps:
            self._miss_sigmas.append(sigma[kc, :3])
        return Forecast(t_now, lead, path, sigma[:, :3], heave, sigma[:, 3])


def burg(x: np.ndarray | list[np.ndarray], order: int) -> tuple[np.ndarray, float]:
    """AR coefficients a (x_t = a_1 x_(t-1) + ... + a_order x_(t-order) + e_t) and the
    innovation variance of e, by Burg's method: each order's reflection coefficient minimises
    the forward and backward prediction errors together, so the model is stable. x may be a
    list of unbroken stretches of one series (gaps between them): their errors are pooled,
    each stretch taking part up to the orders it is long enough for."""
    return burg_orders(x, (order,))[order]


def burg_orders(
    x: np.ndarray | list[np.ndarray], orders: tuple[int, ...]
) -> dict[int, tuple[np.ndarray, float]]:
    """burg at each of orders, from one recursion (it passes through every lower order)."""
    parts = [np.asarray(x, dtype=np.float64)] if isinstance(x, np.ndarray) else list(x)
    fs = [np.array(part, dtype=np.float64) for part in parts if len(part) > 1]
    bs = [f.copy() for f in fs]
    a = np.zeros(0)
    n = sum(len(f) for f in fs)
    var = var0 = sum(float(f @ f) for f in fs) / max(n, 1)
    out: dict[int, tuple[np.ndarray, float]] = {}
    top = max(orders)
    for m in range(top + 1):
        if m in orders:
            out[m] = (np.pad(inside(a), (0, m - a.size)), var)
        live = [j for j, f in enumerate(fs) if len(f) > m + 1]
        if m == top or not live:
            break
        num = den = 0.0
        count = 0
        for j in live:
            ff, bb = fs[j][m + 1 :], bs[j][m:-1]
            num += float(ff @ bb)
            den += float(ff @ ff + bb @ bb)
            count += len(ff)
        if den <= ROUNDING * 2 * count * var0 or var <= ROUNDING * var0:
            break  # what is left is rounding: orders fitted to it are not stable in floats
        k = 2.0 * num / den
        a = np.concatenate([a - k * a[::-1], [k]])
        for j in live:
            ff, bb = fs[j][m + 1 :], bs[j][m:-1]
            fs[j][m + 1 :], bs[j][m + 1 :] = ff - k * bb, bb - k * ff
        var *= 1.0 - k * k
    for q in orders:  # orders the recursion did not reach: the model it stopped at
        if q not in out:
            out[q] = (np.pad(inside(a), (0, max(q - a.size, 0)))[:q], var)
    return out


def inside(a: np.ndarray, radius: float = MAX_POLE_RADIUS) -> np.ndarray:
    """The AR model a with its poles pulled to within radius of the origin (a_k r^k scales
    every pole by r): a sea's motion is damped, but a nearly noiseless record (a pure
    sinusoid, or one quantised to 1 mm) puts Burg's poles on the unit circle, and rounding
    a hair outside it, where the forecast grows without bound."""
    if a.size == 0 or within(a, radius):
        return a
    biggest = float(np.abs(np.roots(np.concatenate([[1.0], -a]))).max())
    if biggest <= radius:
        return a
    return a * (radius / biggest) ** np.arange(1, a.size + 1)


def within(a: np.ndarray, radius: float) -> bool:
    """Whether every pole of the AR model a lies inside radius, by the step-down (Schur-Cohn)
    recursion on the model with its poles scaled by 1/radius: Levinson's run backwards, every
    reflection coefficient under 1 in size exactly when the poles are inside. O(p^2), and 20x
    cheaper than np.roots at order 120, which was a third of the predictor's time. Rounding
    that makes a coefficient not finite answers False (np.roots then decides)."""
    b = a / radius ** np.arange(1, a.size + 1)
    for m in range(b.size, 0, -1):
        k = float(b[m - 1])
        if not abs(k) < 1.0:
            return False
        head = b[: m - 1]
        b = (head + k * head[::-1]) / (1.0 - k * k)
    return True


def ar_ahead(a: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """For an AR model a (order p): the (p, steps) gains giving the forecast s steps ahead from
    the last p values, newest first (forecast_s = x_recent @ gain[:, s - 1]), and the impulse
    response psi_0 .. psi_(steps-1) (the s-step error variance is var_e * sum psi_j^2, j < s)."""
    p = a.size
    # row m: x_(t - p + 1 + m) as a combination of the known values (newest first); the first
    # p rows are those values themselves, each later one the model applied to the p before it
    rows = np.zeros((p + steps, p))
    rows[np.arange(p), np.arange(p)[::-1]] = 1.0
    back = a[::-1]  # a_p .. a_1: the oldest of the p rows first
    psi = np.zeros(steps + p)
    psi[p] = 1.0
    for s in range(steps):
        rows[p + s] = back @ rows[s : p + s]
        if s + 1 < steps:
            psi[p + s + 1] = a @ psi[p + s : s : -1]
    return rows[p:].T.copy(), psi[p:]


# -------------------------------------------------------------------- windows


@dataclass(frozen=True)
class Limits:
    """What a set-down needs of every monitored cone: horizontal offset within tolerance_m (per
    cone), heave speed within heave_speed_mps, for at least min_s."""

    tolerance_m: Mapping[str, float]
    heave_speed_mps: float = DEFAULT_HEAVE_SPEED_LIMIT_MPS
    min_s: float = DEFAULT_WINDOW_MIN_S
    k_sigma: float = 2.0  # the band the prediction must keep inside the limits

    @classmethod
    def of_site(cls, site: Site, k_sigma: float = 2.0) -> Limits:
        """The site file's limits: each cone's tolerance, the heave speed and the window."""
        tolerance = {c.name: c.tolerance_m for c in site.cones}
        return cls(tolerance, site.heave_speed_limit_mps, site.window_min_s, k_sigma)


@dataclass(frozen=True)
class Window:
    """A predicted quiet period, absolute times; open: it lasts at least to the horizon."""

    start_s: float
    end_s: float
    open: bool

    def words(self, now_s: float) -> str:
        """What the crew reads: 'window in 7 s for 6 s' (or 'for 12 s or more')."""
        length = f"{self.end_s - self.start_s:.0f} s" + (" or more" if self.open else "")
        return f"window in {max(self.start_s - now_s, 0.0):.0f} s for {length}"


def no_window_words(horizon_s: float) -> str:
    """What the console says when no window is foreseen within the horizon."""
    return f"no window in the next {horizon_s:.0f} s"


def quiet_mask(
    offset_m: np.ndarray,
    heave_mps: np.ndarray,
    tolerance_m: float,
    heave_limit_mps: float,
    sigma_m: np.ndarray | None = None,
    heave_sigma_mps: np.ndarray | None = None,
    k_sigma: float = 0.0,
) -> np.ndarray:
    """Per step, whether |offset_xy| + kσ_xy <= tolerance and |heave| + kσ <= the limit."""
    xy = np.hypot(offset_m[:, 0], offset_m[:, 1])
    vz = np.abs(heave_mps)
    if sigma_m is not None:
        xy = xy + k_sigma * np.hypot(sigma_m[:, 0], sigma_m[:, 1])
    if heave_sigma_mps is not None:
        vz = vz + k_sigma * heave_sigma_mps
    return (xy <= tolerance_m) & (vz <= heave_limit_mps)


def first_run(ok: np.ndarray, dt_s: float, min_s: float) -> tuple[int, int] | None:
    """(first, last) step of the first run of True lasting at least min_s, None without one."""
    need = max(round(min_s / dt_s), 1)
    run = 0
    for k, good in enumerate(ok):
        run = run + 1 if good else 0
        if run == need:
            start = k - need + 1
            end = start
            while end + 1 < len(ok) and ok[end + 1]:
                end += 1
            return start, end
    return None


def next_window(forecasts: Mapping[str, Forecast], limits: Limits) -> Window | None:
    """The first period of at least limits.min_s in which every cone's predicted path, widened by
    k_sigma σ, stays within the limits; None if there is none within the horizon (or no
    forecast). The forecasts must share t_s (one resampled instant)."""
    if not forecasts:
        return None
    first = next(iter(forecasts.values()))
    ok = np.ones(first.lead_s.size, dtype=bool)
    for cone, f in forecasts.items():
        if f.t_s != first.t_s or f.lead_s.size != ok.size:
            return None
        ok &= quiet_mask(
            f.offset_m,
            f.heave_mps,
            limits.tolerance_m[cone],
            limits.heave_speed_mps,
            f.sigma_m,
            f.heave_sigma_mps,
            limits.k_sigma,
        )
    dt = float(first.lead_s[1] - first.lead_s[0])
    run = first_run(ok[1:], dt, limits.min_s)  # from the next step: the present is no window
    if run is None:
        return None
    start, end = run[0] + 1, run[1] + 1
    t0 = first.t_s
    return Window(t0 + first.lead_s[start], t0 + first.lead_s[end], end == ok.size - 1)


@dataclass
class SetDownWatch:
    """Every cone's predictor and the next window over the monitored cones (those measured, not
    derived, so far): what the hub runs live and `topside predict` runs as if live."""

    limits: Limits
    config: PredictorConfig = field(default_factory=PredictorConfig)
    predictors: dict[str, MotionPredictor] = field(default_factory=dict)
    monitored: set[str] = field(default_factory=set)

    def update(self, cone: str, t_s: float, offset_m: np.ndarray, derived: bool = False) -> None:
        """One tracked state of a cone, in time order."""
        p = self.predictors.get(cone)
        if p is None:
            p = self.predictors[cone] = MotionPredictor(self.config)
        p.update(t_s, offset_m)
        if not derived and cone in self.limits.tolerance_m:
            self.monitored.add(cone)

    def forecasts(self) -> dict[str, Forecast] | None:
        """The monitored cones' latest forecasts, None until every one of them has one."""
        if not self.monitored:
            return None
        out = {c: self.predictors[c].forecast() for c in sorted(self.monitored)}
        return None if any(f is None for f in out.values()) else out  # type: ignore[return-value]

    def withheld(self) -> set[str]:
        """Why the monitored cones without a forecast have none (MotionPredictor.withheld)."""
        return {
            p.withheld
            for c in self.monitored
            if (p := self.predictors[c]).forecast() is None and p.withheld
        }

    def history_s(self) -> float:
        """The least history of the monitored cones' predictors (0 before any)."""
        return min((self.predictors[c].history_s for c in self.monitored), default=0.0)

    def window(self) -> tuple[Window | None, float] | None:
        """(the next window or None when none is foreseen, the forecasts' t_s); None while the
        predictors still gather their history (config.min_fit_s)."""
        forecasts = self.forecasts()
        if forecasts is None:
            return None
        t_s = next(iter(forecasts.values())).t_s
        return next_window(forecasts, self.limits), t_s
