"""One camera's frames -> marker-pair offsets in vessel axes. The code path of live workers and
of `topside replay`: both call `CameraMeasurer.measure` on every frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from db.calibration import Calibration
from db.site import Camera, Pair, Site
from worker.detect import Detection, detect, make_detector, to_gray
from worker.edges import MAX_MOVE_PX, refine_detections
from worker.geometry import (
    MARKER_TO_LOCAL,
    camera_rotation,
    covariance_to_vessel,
    local_to_vessel,
    marker_object_points,
    marker_to_local,
)
from worker.patternfit import (
    BLUR_FROM_PX,
    PatternFit,
    blur_estimate,
    fit_pattern,
    marker_template,
)
from worker.pose import MarkerPose, solve_pair_joint, solve_pair_separate, solve_target
from worker.targets import pair_target_corners_m
from worker.track import TrackConfig, TrackingDetector

# joint: both targets solved as parallel planes; marker: each target alone, its IPPE ambiguity
# resolved with priors; thesis: each marker alone with no memory, the lower-error IPPE solution
# taken as it comes (as the thesis's estimatePoseSingleMarkers did), for comparison only.
METHODS = ("joint", "marker", "thesis")
# edges: from the four fitted outer edges, and for a marker blurred past half a module, or
# whose edges fail, from its whole pattern's fit (worker.patternfit), a marker hidden from the
# detector held where it was (HOLD_S); edges-only: the edges alone (as before issue 16's blur
# work, for comparison); subpix: ArUco's own.
CORNERS = ("edges", "edges-only", "subpix")
# A confident normal is trusted as the prior for this many frames.
PRIOR_FRAMES = 30
# The pair's joint fit lets the topside target yaw and pitch relative to the jacket target
# (worker.pose.solve_pair_joint, free_tilt): a topside turning on the hooks by tenths of a
# degree otherwise turns the shared orientation, and the offset by that angle times the pair's
# separation (tens of mm at 20 m).
JOINT_FREE_TILT = True
# Tracking for edge corners: each crop runs the one threshold window that gave the whole set's
# corners when last checked (every 15 frames), 2.4x cheaper than the whole set. Its corners
# differ from the whole set's by up to 0.25 px when the set's pick flips, but the edge corners
# start from them and end within 0.03 px (tests/test_track.py); offsets within 0.13 mm on the
# speed bench's scene. With SUBPIX corners the crops run the whole set, as the full frame does.
EDGES_TRACKING = TrackConfig(verify_every_frames=15)
# Markers blurred past about half a module (their edges' transitions, worker.edgefit) take their
# corners from a fit of their whole known pattern under a fitted blur: their edge corners shift
# by a pixel or more there.
BLUR_FROM_MODULES = 0.5
FIT_MATCH = 0.5  # a detected marker's fit correlates this well with its pattern, or is not taken
# How far the pattern fit may move the detector's corners: as far as the edge fit may, or under
# a blur of up to two modules, where ArUco's corners sit 2-4 px off on 55 px markers, 0.8 of one.
PATTERN_MOVE_MODULES = 0.8
# A marker of a pair not detected (a cable across it, a blur the detector cannot read) but seen
# within HOLD_S, is looked for where it last was by fitting its
# pattern there; taken when the fit converges within the move above and the pixels correlate
# with the blurred pattern by HOLD_MATCH or more (a correct fit under the murky scene's noise
# and a cable: 0.8-0.99; the pattern over the backdrop beside it: below 0.5).
HOLD_S = 2.0
HOLD_MATCH = 0.7
# A held marker keeps the shape it was last detected with (the fit moves, turns and scales it
# only) and its size within this share of that detection's (at 19 m, 2 s of waves change it by
# well under 1 %; a fit pulled by the cable had grown 3-18 %).
HOLD_SCALE = 0.02


HOLD_CONTRAST = 8.0  # grey levels, white over black, at the least
# A pair with a held marker reports its covariance this many times over (sigma 3 times): its
# size may be 2 % out under the cable (HOLD_SCALE), hundreds of mm of depth at 19 m, and the
# pose's own covariance does not know it. The whole murky scene (45 s, 10 fps) had held pairs
# 50-96 mm out at a 17 mm sigma, and the tracker took one over the detected camera (MAX 136 mm;
# 48 with this). The hub's marker-size rule leaves held pairs out (console/hub/cameras.py).
HELD_COV_SCALE = 9.0
# ... and it is given up at the first look where the pixels correlate less than this with the
# pattern where it was (gone: the fit would only wander; the held fits of the murky scene end
# at 0.71-1.0).
HOLD_FIRST_MATCH = 0.5
HOLD_LOOKS = 20  # at most, a descent (a sharp held marker took 18: its blur shrinks from the guess)


def _mean_side(corners: np.ndarray) -> float:
    return float(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1).mean())


def _holds(fit: PatternFit | None, detected_px: np.ndarray) -> bool:
    """Whether a held marker's fit is the marker: converged, like its pattern (HOLD_MATCH), as
    large as when it was detected (HOLD_SCALE), white over black (HOLD_CONTRAST)."""
    if fit is None or not fit.match >= HOLD_MATCH:  # (a flat patch's match is no number)
        return False
    grown = _mean_side(fit.corners_px) / _mean_side(detected_px)
    return abs(grown - 1.0) <= HOLD_SCALE and fit.levels[1] - fit.levels[0] >= HOLD_CONTRAST


def edge_corners(
    gray: np.ndarray,
    dets: list[Detection],
    K: np.ndarray,
    dist: np.ndarray,
    module_count: int,
    tracker: TrackingDetector | None = None,
) -> list[Detection]:
    """The detections with corners from their edges (worker.edges). With the tracker that
    found them: a marker whose edges could not be fitted near its corners, from a crop that ran
    one learned window, is detected again with the whole set of windows and refined again."""
    refined = refine_detections(gray, dets, K, dist, module_count)
    if tracker is None:
        return refined
    again = tracker.recheck(gray, [d.marker_id for d in refined if not d.refined])
    if not again:
        return refined
    ids = list(again)
    redone = refine_detections(gray, [again[i] for i in ids], K, dist, module_count)
    fixed = dict(zip(ids, redone, strict=True))
    return [d if d.refined else fixed.get(d.marker_id, d) for d in refined]


def pattern_corners(
    gray: np.ndarray,
    found: list[Detection],
    refined: list[Detection],
    template,
    module_count: int,
) -> list[Detection]:
    """The refined detections, each blurred past BLUR_FROM_MODULES of a module (and past
    BLUR_FROM_PX; its edges' widest transition, worker.edgefit) or whose edges could not be
    fitted (a cable across it, blur past the profiles) with its corners from its pattern's fit
    instead (worker.patternfit), marked blurred; found: the detector's corners they came from,
    which bound the move; template(id): the marker's pattern. Each fit starts from
    blur_estimate's guess of the blur, not the blur fitted a frame before: that took a third
    fewer steps, but the murky scene's pairs read up to 10 mm out in depth on average."""
    out = []
    for d0, d in zip(found, refined, strict=True):
        c = d.corners_px
        module = float(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1).min()) / module_count
        gate = max(BLUR_FROM_PX, BLUR_FROM_MODULES * module)
        if d.refined and d.edge_width_px < gate:
            out.append(d)
            continue
        estimate = blur_estimate(gray, c)
        if estimate is None:
            out.append(d)
            continue
        limit = max(MAX_MOVE_PX, PATTERN_MOVE_MODULES * module)
        fit = fit_pattern(gray, c, template(d.marker_id), estimate[1], 2.0 * limit)
        if fit is None or np.linalg.norm(fit.corners_px - d0.corners_px, axis=1).max() > limit:
            out.append(d)
            continue
        if not fit.match >= FIT_MATCH or fit.levels[1] <= fit.levels[0]:
            out.append(d)  # not like its pattern, or white under black: a start gone wrong
            continue
        out.append(Detection(d.marker_id, fit.corners_px, True, True, d.edge_width_px))
    return out


@dataclass(frozen=True)
class PairMeasurement:
    t_s: float
    frame: int
    camera: str
    pair: str
    cone: str
    offset_m: np.ndarray  # (3,) dx, dy, dz in vessel axes, from the set-down position
    cov_m2: np.ndarray  # 3x3, vessel axes
    local_m: np.ndarray  # (3,) x', y' (depth), z' in the camera's pair frame
    jacket_px: float  # side lengths in px (for a board: the mean of the markers seen)
    topside_px: float
    jacket_area_px2: float  # for a board: the mean of the markers seen
    topside_area_px2: float
    reproj_px: float
    # The choices made: joint solve, jacket and topside pose, corners from edges (markers
    # refined / seen), markers seen of each target, e.g.
    # "J:clear W:prior/0 S:unresolved/1 E:7/7 M:3/4+4/4"
    solution: str
    method: str
    roll_deg: float = 0.0  # topside target turned in its plane against the jacket target
    jacket_markers_seen: int = 1  # markers of the target the pose came from (of rows x cols)
    topside_markers_seen: int = 1

    @property
    def sigma_m(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov_m2))


@dataclass(frozen=True)
class SingleMeasurement:
    """A single marker's centre in vessel axes, from a camera of known pose (thesis F.2)."""

    t_s: float
    frame: int
    camera: str
    single: str
    position_m: np.ndarray  # (3,)
    side_px: float
    reproj_px: float


@dataclass
class FrameResult:
    frame: int
    t_s: float
    detections: list[Detection]
    pairs: list[PairMeasurement] = field(default_factory=list)
    singles: list[SingleMeasurement] = field(default_factory=list)
    unknown_ids: list[int] = field(default_factory=list)  # in view, not in the site: wrong marker?
    foreign_ids: list[int] = field(default_factory=list)  # another camera's markers, in view
    duplicate_ids: list[int] = field(default_factory=list)


class CameraMeasurer:
    """Holds one camera's site entry, calibration, detector and pose priors between frames."""

    def __init__(
        self,
        site: Site,
        camera: Camera,
        calibration: Calibration,
        method: str = "joint",
        corners: str = "edges",
        tracking: bool = False,
    ):
        if method not in METHODS:
            raise ValueError(f"unknown method '{method}' (methods: {', '.join(METHODS)})")
        if corners not in CORNERS:
            raise ValueError(f"unknown corner method '{corners}' (known: {', '.join(CORNERS)})")
        self.corners = corners
        self.site = site
        self.camera = camera
        self.calibration = calibration
        self.method = method
        self.detector = make_detector(site.dictionary)
        self.module_count = self.detector.getDictionary().markerSize + 2  # bits and border
        self.pairs = [site.pair(p) for p in camera.pairs]
        # marker id -> its corners in its target's frame, for every marker of every pair here
        self._target_m = {p.id: pair_target_corners_m(p) for p in self.pairs}
        self.singles = [site.single(s) for s in camera.singles]
        self.expected_ids = {m for p in self.pairs for m in p.marker_ids}
        self.expected_ids |= {s.marker for s in self.singles}
        # Live workers track each marker in a crop round its last place (worker/track.py) and
        # find new ones in cheap whole-frame scans; replay detects on the whole frame.
        config = EDGES_TRACKING if corners != "subpix" else TrackConfig()
        self.tracker = (
            TrackingDetector(self.detector, self.expected_ids, config) if tracking else None
        )
        self.site_ids = {m for p in site.pairs for m in p.marker_ids}
        self.site_ids |= {s.marker for s in site.singles}  # every id the site knows
        self.foreign_ids = self.site_ids - self.expected_ids  # other cameras' markers
        self._prior: dict[int, tuple[int, np.ndarray]] = {}  # id -> (frame, normal)
        self._templates: dict[int, np.ndarray] = {}  # id -> its pattern (worker.patternfit)
        # id -> (t_s it was last detected, its corners as held since, its corners then, its blur
        # then or as held since: a PSF covariance, px^2, None if unknown)
        self._last_seen: dict[int, tuple[float, np.ndarray, np.ndarray, np.ndarray | None]] = {}

    def _template(self, marker_id: int) -> np.ndarray:
        if marker_id not in self._templates:
            self._templates[marker_id] = marker_template(self.detector.getDictionary(), marker_id)
        return self._templates[marker_id]

    def _held(self, gray: np.ndarray, t_s: float, present: set[int]) -> list[Detection]:
        """The markers of pairs not detected in this frame but within HOLD_S, found again by
        their pattern where they were last (HOLD_MATCH): one target or both (under a blur of two
        modules ArUco loses both markers of a pair at once). A marker
        that cannot be held is not tried again until it is detected: one fit a loss, not one a
        frame for HOLD_S (a marker that left the view, or was painted out)."""
        out = []
        for pair in self.pairs:
            jacket = any(i in present for i in pair.jacket_ids)
            topside = any(i in present for i in pair.topside_ids)
            if jacket and topside:  # both detected: nothing to hold
                continue
            missing = (() if topside else pair.topside_ids) + (() if jacket else pair.jacket_ids)
            for i in missing:
                last = self._last_seen.get(i)
                if last is None or not 0.0 < t_s - last[0] <= HOLD_S:
                    continue
                c = last[1]
                module = float(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1).min())
                module /= self.module_count
                # The blur as it was, or blur_estimate's of the patch where that is longer (the
                # blur grew: under two modules ArUco loses the markers): the fit starts in its
                # basin. (Where the marker has gone, the estimate reads a module or more and the
                # first look gives it up.)
                estimate = blur_estimate(gray, c)
                if estimate is None and last[3] is None:
                    continue
                guess = last[3] if estimate is None else estimate[1]
                if estimate is not None and last[3] is not None:
                    longer = np.linalg.eigvalsh(last[3]).max() >= np.linalg.eigvalsh(guess).max()
                    guess = last[3] if longer else guess
                limit = max(MAX_MOVE_PX, PATTERN_MOVE_MODULES * module)
                fit = fit_pattern(
                    gray,
                    c,
                    self._template(i),
                    guess,
                    limit,
                    rigid=True,
                    looks=HOLD_LOOKS,
                    first_match=HOLD_FIRST_MATCH,
                )
                if not _holds(fit, last[2]):
                    # gone, or a fit that swelled over the cable: not tried again until seen
                    del self._last_seen[i]
                    continue
                self._last_seen[i] = (last[0], fit.corners_px, last[2], fit.psf_cov_px2)
                out.append(Detection(i, fit.corners_px, True, True, held=True))
        return out

    def _prior_normal(self, marker_id: int, frame: int) -> np.ndarray | None:
        entry = self._prior.get(marker_id)
        if entry and frame - entry[0] <= PRIOR_FRAMES:
            return entry[1]
        return None

    def _solve(self, det: Detection, size_m: float, frame: int, partner: MarkerPose | None):
        """One lone marker's pose (a single, or a 1 x 1 target)."""
        return self._solve_target(det.marker_id, [det], None, size_m, frame, partner)

    def _solve_target(
        self,
        target_id: int,
        dets: list[Detection],
        corners_m: dict[int, np.ndarray] | None,
        size_m: float,
        frame: int,
        partner: MarkerPose | None,
        markers_total: int = 1,
    ) -> MarkerPose:
        """A target's pose from its markers seen; priors are kept per target (its first id),
        so a board's prior survives whichever of its markers is hidden."""
        K, dist = self.calibration.K, self.calibration.dist
        prior = self._prior_normal(target_id, frame)
        if prior is None and partner is not None and partner.reason == "clear":
            prior = partner.pose.normal
        if self.method == "thesis":
            prior = None
        if corners_m is None:
            objects = [marker_object_points(size_m)]
        else:
            objects = [corners_m[d.marker_id] for d in dets]
        pose = solve_target(
            target_id, [d.corners_px for d in dets], objects, size_m, K, dist, prior, markers_total
        )
        if pose.reason == "clear" and self.method != "thesis":  # a prior never renews itself
            self._prior[target_id] = (frame, pose.pose.normal)
        return pose

    def measure(self, image: np.ndarray, t_s: float, frame: int) -> FrameResult:
        where = f"camera {self.camera.id} frame {frame}"
        gray = to_gray(image, where=where)
        self.calibration.check_frame(gray, where=where)
        detections = self.tracker.detect(gray) if self.tracker else detect(self.detector, gray)
        if self.corners != "subpix":
            K, dist = self.calibration.K, self.calibration.dist
            mine = [d for d in detections if d.marker_id in self.expected_ids]
            refined = edge_corners(gray, mine, K, dist, self.module_count, self.tracker)
            if self.corners == "edges":
                refined = pattern_corners(gray, mine, refined, self._template, self.module_count)
            by_marker = iter(refined)
            detections = [
                next(by_marker) if d.marker_id in self.expected_ids else d for d in detections
            ]
            if self.corners == "edges":
                ids = [d.marker_id for d in refined]
                for d in refined:
                    if ids.count(d.marker_id) > 1:  # seen twice: which is it? neither is held
                        self._last_seen.pop(d.marker_id, None)
                        continue
                    width = d.edge_width_px  # a box blur of that length, at the least a pixel
                    blur = np.eye(2) * max(width, 1.0) ** 2 / 12.0 if width > 0 else None
                    self._last_seen[d.marker_id] = (t_s, d.corners_px, d.corners_px, blur)
                detections += self._held(gray, t_s, {d.marker_id for d in refined})
        by_id: dict[int, list[Detection]] = {}
        for d in detections:
            by_id.setdefault(d.marker_id, []).append(d)
        result = FrameResult(frame, t_s, detections)
        result.duplicate_ids = sorted(i for i, ds in by_id.items() if len(ds) > 1)
        result.unknown_ids = sorted(i for i in by_id if i not in self.site_ids)
        result.foreign_ids = sorted(i for i in by_id if i in self.foreign_ids)
        unique = {i: ds[0] for i, ds in by_id.items() if len(ds) == 1}
        for pair in self.pairs:
            # A target counts when any of its markers is seen (once): the pose comes from those.
            dw = [unique[i] for i in pair.jacket_ids if i in unique]
            ds = [unique[i] for i in pair.topside_ids if i in unique]
            if not dw or not ds:
                continue
            result.pairs.append(self._measure_pair(pair, dw, ds, t_s, frame))
        for single in self.singles:
            det = unique.get(single.marker)
            if det is not None:
                result.singles.append(self._measure_single(single, det, t_s, frame))
        return result

    def _measure_pair(
        self, pair: Pair, dw: list[Detection], ds: list[Detection], t_s: float, frame: int
    ):
        K, dist = self.calibration.K, self.calibration.dist
        corners_m, size, n = self._target_m[pair.id], pair.marker_size_m, pair.board_size

        def solve(target_id: int, dets: list[Detection], partner: MarkerPose | None):
            return self._solve_target(target_id, dets, corners_m, size, frame, partner, n)

        first = solve(pair.jacket_marker, dw, None)
        second = solve(pair.topside_marker, ds, first)
        if first.reason != "clear" and second.reason == "clear":
            first = solve(pair.jacket_marker, dw, second)
        if self.method == "joint":
            prior = self._prior_normal(pair.jacket_marker, frame)
            sol = solve_pair_joint(
                first, second, K, dist, prior_normal=prior, free_tilt=JOINT_FREE_TILT
            )
            if not sol.joint:
                joint = "not-parallel"
            elif sol.resolved:
                joint = "clear"
                for marker in (first, second):
                    self._prior[marker.marker_id] = (frame, sol.R_CW[:, 2].copy())
            else:
                joint = "prior" if prior is not None else "unresolved"
        else:
            sol = solve_pair_separate(first, second, K, dist)
            joint = "-"
        refined = sum(d.refined for d in dw + ds)
        blurred = sum(d.blurred for d in dw + ds)
        held = sum(d.held for d in dw + ds)
        seen = f"M:{len(dw)}/{n}+{len(ds)}/{n}"
        fitted = f" B:{blurred}" if blurred else ""  # markers fitted whole under blur
        fitted += f" H:{held}" if held else ""  # ... of those, held where they were
        local = marker_to_local(sol.w_t_s, pair.h_m)
        cov_local = MARKER_TO_LOCAL @ sol.cov_w @ MARKER_TO_LOCAL.T
        if held:  # a marker found where it was, not detected: its size is the least sure
            cov_local = cov_local * HELD_COV_SCALE
        yaw = self.camera.yaw_deg
        return PairMeasurement(
            t_s=t_s,
            frame=frame,
            camera=self.camera.id,
            pair=pair.id,
            cone=pair.cone,
            offset_m=local_to_vessel(local, yaw),
            cov_m2=covariance_to_vessel(cov_local, yaw),
            local_m=local,
            jacket_px=first.side_px,
            topside_px=second.side_px,
            jacket_area_px2=first.area_px2,
            topside_area_px2=second.area_px2,
            reproj_px=sol.reproj_px,
            solution=(
                f"J:{joint} W:{first.reason}/{first.chosen} S:{second.reason}/{second.chosen}"
                f"{fitted} E:{refined}/{len(dw) + len(ds)} {seen}"
            ),
            roll_deg=sol.roll_deg,
            method=self.method,
            jacket_markers_seen=len(dw),
            topside_markers_seen=len(ds),
        )

    def _measure_single(self, single, det: Detection, t_s: float, frame: int):
        pose = self._solve(det, single.marker_size_m, frame, None)
        cam_pose = self.camera.pose
        R_VC = camera_rotation(cam_pose.yaw_deg, cam_pose.pitch_deg, cam_pose.roll_deg)
        p_cam = np.array([cam_pose.x_m, cam_pose.y_m, cam_pose.z_m])
        return SingleMeasurement(
            t_s=t_s,
            frame=frame,
            camera=self.camera.id,
            single=single.id,
            position_m=p_cam + R_VC @ pose.pose.t,
            side_px=pose.side_px,
            reproj_px=pose.pose.reproj_px,
        )


def compiled_code_cached() -> bool:
    """Whether the measurer's compiled parts are in their cache already (warm_up is quick)."""
    from worker import jit

    return jit.cached()


def warm_up() -> None:
    """The measurer's compiled parts (worker.jointfit, worker.edgefit) compiled now, or loaded
    from their cache: a worker calls this before it reports ready, so that its first markers do
    not stall its frames (or, not yet cached, its watchdog) for the seconds a compile takes."""
    from worker import jointfit

    jointfit.warm_up()
    gray = np.full((120, 120), 230, dtype=np.uint8)
    gray[30:90, 30:90] = 20  # a black square on white
    corners = np.array([[29.5, 29.5], [89.5, 29.5], [89.5, 89.5], [29.5, 89.5]])
    K = np.array([[500.0, 0.0, 59.5], [0.0, 500.0, 59.5], [0.0, 0.0, 1.0]])
    refine_detections(gray, [Detection(0, corners)], K, np.zeros(5))
