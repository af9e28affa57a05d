"""A fault switched on in a live simulated camera for a while, to see the alarms raised and cleared:

    sim://c2-p5?fault=fog:0.9&fault_from_s=3&fault_to_s=8

`fault=KIND:VALUE` holds from `fault_from_s` (default 0) to `fault_to_s` (default for ever),
seconds of the source's own clock (its frame number / fps; with ?epoch= the scene's clock, so
every camera of a scene agrees). The kinds:

- `fog:F`, `dark:L`, `defocus:PX`, `blur:PX`: the image effects of worker/sim/effects.py
  (fog 0..1, low light 0..1, Gaussian defocus and motion blur in HD px) over the frame;
- `bright:G`: the frame's gain times G, clipped (an iris wide open, the sun in the lens);
- `hide:ID`: marker ID covered by a dark shape a quarter larger than it (a tarpaulin, a rigger);
- `swap:ID-NEW`: marker ID drawn with the pattern of NEW (a wrong marker mounted or printed);
- `turn:ID-DEG`: marker ID turned DEG degrees in its own plane (mounted askew);
- `shift:ID-M`: marker ID moved M metres along its own x axis (knocked on its plate): the pair's
  offset jumps by more than the topside can move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from worker.sim.effects import EffectsPipeline, ImageEffects

KINDS = ("fog", "dark", "defocus", "blur", "bright", "hide", "swap", "turn", "shift")
MARKER_KINDS = ("swap", "turn", "shift")  # KIND:ID-VALUE
HIDE_GROW = 1.25  # the cover's side against the marker's
HIDE_BGR = (40, 42, 46)


class FaultError(ValueError):
    """A malformed fault option; one line saying what is allowed."""


@dataclass(frozen=True)
class Fault:
    kind: str
    value: float  # strength, gain, or the marker id (hide, swap, turn, shift)
    amount: float = 0.0  # swap: the id drawn instead; turn: degrees; shift: metres
    from_s: float = 0.0
    to_s: float = math.inf

    def active(self, t_s: float) -> bool:
        return self.from_s <= t_s < self.to_s


def parse_fault(options: dict[str, str]) -> Fault | None:
    """The fault of a sim:// source's options, None without one; raises FaultError."""
    text = options.get("fault")
    if text is None:
        return None
    kind, _, value = text.partition(":")
    if kind not in KINDS or not value:
        raise FaultError(f"fault '{text}': write KIND:VALUE with KIND one of {', '.join(KINDS)}")
    try:
        from_s = float(options.get("fault_from_s", 0.0))
        to_s = float(options.get("fault_to_s", math.inf))
        if kind in MARKER_KINDS:
            marker, _, amount = value.partition("-")
            fault = Fault(kind, float(int(marker)), float(amount), from_s, to_s)
        else:
            fault = Fault(kind, float(value), 0.0, from_s, to_s)
    except ValueError:
        raise FaultError(
            f"fault '{text}': VALUE must be a number ({', '.join(MARKER_KINDS)}: ID-NUMBER), "
            "fault_from_s and fault_to_s numbers"
        ) from None
    if not (math.isfinite(fault.value) and fault.value >= 0 and from_s < to_s):
        raise FaultError(f"fault '{text}': VALUE must be >= 0 and fault_from_s < fault_to_s")
    if kind in ("fog", "dark") and fault.value > 1:
        raise FaultError(f"fault '{text}': {kind} is 0..1")
    return fault


class FaultyCamera:
    """Renders a camera's frame with the fault on while it is active."""

    def __init__(self, fault: Fault, renderer) -> None:
        self.fault = fault
        self.renderer = renderer
        field = {"fog": "fog", "dark": "low_light", "defocus": "defocus_px", "blur": "blur_px"}
        self.pipeline = None
        if fault.kind in field:
            effects = ImageEffects(**{field[fault.kind]: fault.value, "blur_deg": 30.0})
            self.pipeline = EffectsPipeline(effects, renderer.size_px, renderer.seed)
        self.swapped = tuple(
            _faulty_marker(fault, m) if m.id == int(fault.value) else m for m in renderer.markers
        )

    def render(self, scene_s: float, clock_s: float) -> np.ndarray:
        """The frame at scene time scene_s; the fault follows the source's clock_s."""
        r, f = self.renderer, self.fault
        if not f.active(clock_s):
            return r.render(scene_s)
        if f.kind in MARKER_KINDS:
            markers, r.markers = r.markers, self.swapped
            try:
                return r.render(scene_s)
            finally:
                r.markers = markers
        frame = r.render(scene_s)
        if self.pipeline is not None:
            return self.pipeline.apply(frame, scene_s)
        if f.kind == "bright":
            return cv2.convertScaleAbs(frame, alpha=f.value)
        corners = r.marker_corners_px(scene_s).get(int(f.value))  # hide
        if corners is not None:
            centre = corners.mean(axis=0)
            cover = centre + HIDE_GROW * (corners - centre)
            cv2.fillConvexPoly(frame, np.round(cover).astype(np.int32), HIDE_BGR, cv2.LINE_AA)
        return frame


def _faulty_marker(fault: Fault, m):
    """A worker.sim.render.MarkerSpec with a marker fault: another id, turned or moved."""
    if fault.kind == "swap":
        return replace(m, id=int(fault.amount))
    a = math.radians(fault.amount)
    turn = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]])
    shift_m = fault.amount if fault.kind == "shift" else 0.0
    pose_at = m.pose_at

    def faulty_pose(t_s: float):
        pose = pose_at(t_s)
        R = pose.R @ turn if fault.kind == "turn" else pose.R
        return replace(pose, position_m=pose.position_m + shift_m * pose.R[:, 0], R=R)

    return replace(m, pose_at=faulty_pose)
