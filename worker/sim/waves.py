"""Irregular waves: a JONSWAP spectrum with cos-2s spreading, summed from seeded random-phase
components, and the motion it gives the vessel relative to the jacket (thesis 5.3, Table 5.2).

The vessel is taken to follow the water surface one to one (unit response amplitude, deep water):
heave is the surface elevation, surge and sway are the horizontal particle displacement along each
component's direction. That overstates a semi-submersible's real response, which is the point:
it is the motion that made the thesis's running average lag (Table 5.4, procedure 4).

Pure numpy. One direction per frequency (drawn from the spreading function) keeps the sum
ergodic: a long record has the spectrum's Hs and peak, with no phase-locked repeats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

G_MPS2 = 9.81


@dataclass(frozen=True)
class WaveSpec:
    """A short-crested sea state. heading_deg is the direction the waves travel towards,
    counter-clockwise from vessel x (port) seen from above; 135 runs towards starboard-astern."""

    hs_m: float
    tp_s: float
    heading_deg: float = 135.0
    spreading_s: float = 4.0  # exponent s of cos^(2s)((theta - heading) / 2)
    gamma: float = 3.3  # JONSWAP peak enhancement
    components: int = 256
    seed: int = 0
    f_low: float = 0.5  # frequency band, in multiples of the peak frequency
    f_high: float = 3.0

    def __post_init__(self) -> None:
        if self.hs_m < 0 or self.tp_s <= 0 or self.components < 1 or self.gamma < 1:
            raise ValueError("waves need hs_m >= 0, tp_s > 0, gamma >= 1, components >= 1")

    def to_json(self) -> dict:
        return {
            "spectrum": "JONSWAP",
            "hs_m": self.hs_m,
            "tp_s": self.tp_s,
            "gamma": self.gamma,
            "heading_deg": self.heading_deg,
            "spreading_s": self.spreading_s,
            "components": self.components,
            "seed": self.seed,
            "response": "unit (heave = elevation, surge/sway = particle displacement)",
        }


def jonswap(omega_rad_s: np.ndarray, hs_m: float, tp_s: float, gamma: float = 3.3) -> np.ndarray:
    """S(omega) in m^2 s / rad, scaled so that its zeroth moment is Hs^2 / 16 over omega > 0."""
    w = np.asarray(omega_rad_s, dtype=np.float64)
    wp = 2 * math.pi / tp_s
    sigma = np.where(w <= wp, 0.07, 0.09)
    r = np.exp(-((w - wp) ** 2) / (2 * sigma**2 * wp**2))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        shape = np.where(w > 0, w**-5.0 * np.exp(-1.25 * (wp / w) ** 4) * gamma**r, 0.0)
    fine = np.linspace(0.2 * wp, 6 * wp, 4000)
    fs = np.where(fine <= wp, 0.07, 0.09)
    fr = np.exp(-((fine - wp) ** 2) / (2 * fs**2 * wp**2))
    m0 = np.trapezoid(fine**-5.0 * np.exp(-1.25 * (wp / fine) ** 4) * gamma**fr, fine)
    return shape * (hs_m**2 / 16.0) / m0


def spreading_directions_rad(
    n: int, heading_rad: float, s: float, rng: np.random.Generator
) -> np.ndarray:
    """n directions drawn from D(theta) ~ cos^(2s)((theta - heading) / 2), by inverse CDF."""
    grid = np.linspace(-math.pi, math.pi, 2001)
    pdf = np.cos(grid / 2) ** (2 * s)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (pdf[1:] + pdf[:-1]) * np.diff(grid))])
    cdf /= cdf[-1]
    return heading_rad + np.interp(rng.uniform(0.0, 1.0, n), cdf, grid)


@dataclass(frozen=True)
class WaveField:
    """The sum of spec.components deterministic components: elevation and displacement at the
    vessel's reference point (x = 0)."""

    spec: WaveSpec

    @cached_property
    def _components(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        sp = self.spec
        rng = np.random.default_rng([sp.seed, 7])
        wp = 2 * math.pi / sp.tp_s
        edges = np.linspace(sp.f_low * wp, sp.f_high * wp, sp.components + 1)
        d_omega = np.diff(edges)
        omega = edges[:-1] + d_omega * rng.uniform(0.0, 1.0, sp.components)
        amp = np.sqrt(2.0 * jonswap(omega, sp.hs_m, sp.tp_s, sp.gamma) * d_omega)
        heading = spreading_directions_rad(
            sp.components, math.radians(sp.heading_deg), sp.spreading_s, rng
        )
        phase = rng.uniform(0.0, 2 * math.pi, sp.components)
        return omega, amp, heading, phase

    def elevation_m(self, t_s: np.ndarray) -> np.ndarray:
        """Surface elevation at the reference point: (n,) -> (n,)."""
        omega, amp, _, phase = self._components
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        return np.cos(np.outer(t, omega) + phase) @ amp

    def displacement_m(self, t_s: np.ndarray) -> np.ndarray:
        """Vessel motion (x, y, z) in vessel axes at each time: (n,) -> (n, 3).

        For a component eta = a cos(w t + phi) travelling along theta, the deep-water surface
        particle moves a sin(w t + phi) along theta, a quarter period ahead of the crest."""
        omega, amp, heading, phase = self._components
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        arg = np.outer(t, omega) + phase
        horizontal = np.sin(arg) * amp
        out = np.empty((t.size, 3))
        out[:, 0] = horizontal @ np.cos(heading)
        out[:, 1] = horizontal @ np.sin(heading)
        out[:, 2] = np.cos(arg) @ amp
        return out

    def velocity_mps(self, t_s: np.ndarray) -> np.ndarray:
        """d/dt of displacement_m: (n,) -> (n, 3)."""
        omega, amp, heading, phase = self._components
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        arg = np.outer(t, omega) + phase
        horizontal = np.cos(arg) * (amp * omega)
        out = np.empty((t.size, 3))
        out[:, 0] = horizontal @ np.cos(heading)
        out[:, 1] = horizontal @ np.sin(heading)
        out[:, 2] = -np.sin(arg) @ (amp * omega)
        return out

    def covariance_m2(self, lag_s: np.ndarray) -> np.ndarray:
        """E[u(t + lag) u(t)^T] of the motion u = displacement_m over the random phases (the
        long-run average of one record, the sum being ergodic): (n,) -> (n, 3, 3)."""
        omega, amp, heading, _ = self._components
        lag = np.atleast_1d(np.asarray(lag_s, dtype=np.float64))
        cos, sin = np.cos(np.outer(lag, omega)), np.sin(np.outer(lag, omega))
        half = amp**2 / 2
        way = (np.cos(heading), np.sin(heading))
        out = np.empty((lag.size, 3, 3))
        for a in range(2):
            for b in range(2):
                out[:, a, b] = cos @ (half * way[a] * way[b])
            out[:, a, 2] = sin @ (half * way[a])  # horizontal a quarter period ahead of heave
            out[:, 2, a] = -out[:, a, 2]
        out[:, 2, 2] = cos @ half
        return out
