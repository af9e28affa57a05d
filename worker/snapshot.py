"""A camera's annotated snapshot (thesis Fig. 5.10): the frame, scaled down, with every marker
outlined and numbered and each measured pair's two targets joined by a line labelled with the
pair and its offset; as a JPEG for `snap.CAMERA` (docs/protocol.md).

The drawing is done on the scaled-down copy, so a snapshot costs a resize, some lines and a
JPEG of at most MAX_WIDTH_PX, whatever the camera's resolution. Its lines and ids are drawn in
proportion to its width, thick enough to survive the console's scaling to VIEW_PX (half-blocks
across a 160-column terminal: docs/console.md).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from db.site import Pair
from worker.detect import Detection

# 960 px: a graphics terminal's full-width view without much upscaling; an HD frame's JPEG at
# this width is about 42 kB (0.34 Mbit/s at one a second), 640 px about 25 kB, 1280 px 61 kB.
MAX_WIDTH_PX = 960
VIEW_PX = 160  # the narrowest full-width view: an outline stays at least a pixel wide there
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
    line_px, id_scale, label_scale = strokes(out.shape[1])
    centres_px: dict[int, np.ndarray] = {}
    for d in detections:
        corners = np.asarray(d.corners_px, dtype=np.float64).reshape(4, 2) * scale
        centres_px[int(d.marker_id)] = corners.mean(axis=0)
        colour = MARKER_BGR if d.marker_id in expected_ids else OTHER_BGR
        outline = np.round(corners).astype(np.int32)
        cv2.polylines(out, [outline], True, colour, line_px, cv2.LINE_AA)
        _text(out, str(d.marker_id), corners[0] + (line_px, -2 * line_px), colour, id_scale)
    for m in pairs:
        pair = site_pairs.get(m.pair)
        if pair is None:
            continue
        jacket = [centres_px[i] for i in pair.jacket_ids if i in centres_px]
        topside = [centres_px[i] for i in pair.topside_ids if i in centres_px]
        if not jacket or not topside:
            continue
        a, b = np.mean(jacket, axis=0), np.mean(topside, axis=0)
        cv2.line(out, _pt(a), _pt(b), PAIR_BGR, line_px, cv2.LINE_AA)
        dx, dy, dz = (float(v) for v in m.offset_m)
        label = f"{m.pair} dx {dx:+.3f} dy {dy:+.3f} dz {dz:+.3f} m"
        _text(out, label, (a + b) / 2 + (4 * line_px, 0), PAIR_BGR, label_scale, box=True)
    return out


def strokes(width_px: int) -> tuple[int, float, float]:
    """(line width in px, the ids' font scale, the pair labels' font scale) for a snapshot
    width_px wide: an outline a 120th of the width (1.3 px in a VIEW_PX-wide view), an id
    a thirtieth of the width high (Hershey simplex is 27 px high at scale 1), a label half that."""
    line_px = max(2, round(width_px / 120))
    id_scale = max(0.45, width_px / 30 / 27)
    return line_px, id_scale, max(0.45, id_scale / 2)


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("the snapshot could not be encoded as JPEG")
    return buf.tobytes()


# Smaller snapshots for a slow link, largest first: (width px, JPEG quality).
SMALLER = ((640, JPEG_QUALITY), (480, JPEG_QUALITY), (320, JPEG_QUALITY), (320, 50), (240, 40))


def fitted(draw, budget_bytes: float | None) -> tuple[np.ndarray, bytes]:
    """The annotated image and its JPEG: draw(max_width_px) at MAX_WIDTH_PX, or, when its JPEG
    is over budget_bytes, the first of SMALLER within it (the last if none is)."""
    image = draw(MAX_WIDTH_PX)
    jpeg = encode_jpeg(image)
    for width_px, quality in SMALLER:
        if budget_bytes is None or len(jpeg) <= budget_bytes:
            break
        image = draw(width_px)
        jpeg = encode_jpeg(image, quality)
    return image, jpeg


def snapshot_body(
    camera: str, seq: int, t_s: float, frame: int, image: np.ndarray, jpeg: bytes | None = None
) -> dict:
    """The body of `snap.CAMERA` for an annotated image (and its JPEG, when made already)."""
    return {
        "camera": camera,
        "seq": seq,
        "t_s": float(t_s),
        "frame": int(frame),
        "width_px": int(image.shape[1]),
        "height_px": int(image.shape[0]),
        "jpeg": encode_jpeg(image) if jpeg is None else jpeg,
    }


def _pt(p: np.ndarray) -> tuple[int, int]:
    return round(float(p[0])), round(float(p[1]))


def _text(image: np.ndarray, text: str, at, colour, font_scale: float, box: bool = False) -> None:
    """Text with a dark edge (or on a dark box), readable on sky and steel alike."""
    x, y = _pt(np.asarray(at, dtype=np.float64))
    h, w = image.shape[:2]
    thick = max(1, round(2 * font_scale))
    (tw, th), base = cv2.getTextSize(text, FONT, font_scale, thick)
    x, y = min(max(2, x), max(2, w - tw - 2)), min(max(th + 2, y), h - base - 2)
    if box:
        p = thick + 1
        cv2.rectangle(image, (x - p, y - th - p), (x + tw + p, y + base + p), SHADOW_BGR, -1)
    else:
        cv2.putText(image, text, (x, y), FONT, font_scale, SHADOW_BGR, thick + 2, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), FONT, font_scale, colour, thick, cv2.LINE_AA)
