"""A camera's annotated snapshot (thesis Fig. 5.10): the frame, scaled down, with every marker
outlined and numbered and each measured pair's two targets joined by a line labelled with the
pair and its offset; as a JPEG for `snap.CAMERA` (docs/protocol.md).

The drawing is done on the scaled-down copy, so a snapshot costs a resize, some lines and a
JPEG of at most MAX_WIDTH_PX, whatever the camera's resolution.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from db.site import Pair
from worker.detect import Detection

MAX_WIDTH_PX = 640
JPEG_QUALITY = 70
SNAPSHOT_S = 1.0  # one snapshot per second of capture time
# BGR. A marker of this camera's pairs, any other marker, a measured pair's line and label.
MARKER_BGR = (0, 255, 0)
OTHER_BGR = (0, 0, 255)
PAIR_BGR = (255, 0, 255)
SHADOW_BGR = (0, 0, 0)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def annotate(
    image: np.ndarray,
    detections: Iterable[Detection],
    pairs: Iterable,
    site_pairs: Mapping[str, Pair],
    expected_ids: set[int],
    max_width_px: int = MAX_WIDTH_PX,
) -> np.ndarray:
    """A BGR copy of image at most max_width_px wide, annotated. pairs: the frame's
    worker.measure.PairMeasurement (pair, offset_m); site_pairs: pair id -> its site entry."""
    h, w = image.shape[:2]
    scale = min(1.0, max_width_px / w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    out = cv2.resize(image, size, interpolation=cv2.INTER_AREA) if scale < 1 else image.copy()
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    centres_px: dict[int, np.ndarray] = {}
    for d in detections:
        corners = np.asarray(d.corners_px, dtype=np.float64).reshape(4, 2) * scale
        centres_px[int(d.marker_id)] = corners.mean(axis=0)
        colour = MARKER_BGR if d.marker_id in expected_ids else OTHER_BGR
        cv2.polylines(out, [np.round(corners).astype(np.int32)], True, colour, 2, cv2.LINE_AA)
        _text(out, str(d.marker_id), corners[0] + (3, -5), colour)
    for m in pairs:
        pair = site_pairs.get(m.pair)
        if pair is None:
            continue
        jacket = [centres_px[i] for i in pair.jacket_ids if i in centres_px]
        topside = [centres_px[i] for i in pair.topside_ids if i in centres_px]
        if not jacket or not topside:
            continue
        a, b = np.mean(jacket, axis=0), np.mean(topside, axis=0)
        cv2.line(out, _pt(a), _pt(b), PAIR_BGR, 2, cv2.LINE_AA)
        dx, dy, dz = (float(v) for v in m.offset_m)
        label = f"{m.pair} dx {dx:+.3f} dy {dy:+.3f} dz {dz:+.3f} m"
        _text(out, label, (a + b) / 2 + (8, 0), PAIR_BGR, box=True)
    return out


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("the snapshot could not be encoded as JPEG")
    return buf.tobytes()


def snapshot_body(camera: str, seq: int, t_s: float, frame: int, image: np.ndarray) -> dict:
    """The body of `snap.CAMERA` for an annotated image."""
    return {
        "camera": camera,
        "seq": seq,
        "t_s": float(t_s),
        "frame": int(frame),
        "width_px": int(image.shape[1]),
        "height_px": int(image.shape[0]),
        "jpeg": encode_jpeg(image),
    }


def _pt(p: np.ndarray) -> tuple[int, int]:
    return round(float(p[0])), round(float(p[1]))


def _text(image: np.ndarray, text: str, at, colour, box: bool = False) -> None:
    """Text with a dark edge (or on a dark box), readable on sky and steel alike."""
    x, y = _pt(np.asarray(at, dtype=np.float64))
    h, w = image.shape[:2]
    (tw, th), base = cv2.getTextSize(text, FONT, 0.45, 1)
    x, y = min(max(2, x), max(2, w - tw - 2)), min(max(th + 2, y), h - base - 2)
    if box:
        cv2.rectangle(image, (x - 2, y - th - 2), (x + tw + 2, y + base + 1), SHADOW_BGR, -1)
    else:
        cv2.putText(image, text, (x, y), FONT, 0.45, SHADOW_BGR, 3, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), FONT, 0.45, colour, 1, cv2.LINE_AA)
