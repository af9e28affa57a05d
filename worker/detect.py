"""ArUco marker detection: a detector built once per camera, then one call per frame.

Small pure functions around cv2.aruco (OpenCV 5). Corners are float64 pixels in ArUco order
(TL, TR, BR, BL in the marker's own frame), so a pose solver can take them as they come.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from db.site import dictionary_id

REFINE_METHODS = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


@dataclass(frozen=True)
class Detection:
    marker_id: int
    corners_px: np.ndarray  # (4, 2) float64, TL, TR, BR, BL
    refined: bool = False  # corners taken again from the fitted marker edges (worker.edges)
    blurred: bool = False  # ... or, blurred past a module, from its whole pattern (patternfit)
    edge_width_px: float = 0.0  # the refined edges' widest transition (worker.edgefit); 0 unknown
    held: bool = False  # not detected: found where it last was by its pattern (worker.measure)


def get_dictionary(dictionary: str | cv2.aruco.Dictionary) -> cv2.aruco.Dictionary:
    """A predefined dictionary by name, or a custom one passed through unchanged."""
    if isinstance(dictionary, cv2.aruco.Dictionary):
        return dictionary
    if not isinstance(dictionary, str):
        raise TypeError(
            f"dictionary must be a name or a cv2.aruco.Dictionary, not {type(dictionary).__name__}"
        )
    try:
        return cv2.aruco.getPredefinedDictionary(dictionary_id(dictionary))
    except ValueError:
        raise ValueError(
            f"unknown ArUco dictionary '{dictionary}': name a predefined one as "
            "'DICT_ARUCO_MIP_36h12' or 'ARUCO_MIP_36h12' (any cv2.aruco.DICT_* name), "
            "or pass a custom dictionary from read_dictionary(path)"
        ) from None


def read_dictionary(path: str | Path) -> cv2.aruco.Dictionary:
    """A custom dictionary from a yml file (nmarkers, markersize, marker_<i> bit strings)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such dictionary file")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: cannot open as an OpenCV yml/xml file")
        dictionary = cv2.aruco.Dictionary()
        if not dictionary.readDictionary(fs.root()):
            raise ValueError(f"{path}: not an ArUco dictionary (needs nmarkers, markersize)")
    finally:
        fs.release()
    return dictionary


def read_detector_params(path: str | Path) -> cv2.aruco.DetectorParameters:
    """Detector parameters from a yml file such as OpenCV's detector_params.yml."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such detector parameters file")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: cannot open as an OpenCV yml/xml file")
        params = cv2.aruco.DetectorParameters()
        if not params.readDetectorParameters(fs.root()):
            raise ValueError(f"{path}: not a detector parameters file")
    finally:
        fs.release()
    return params


def copy_params(params: cv2.aruco.DetectorParameters) -> cv2.aruco.DetectorParameters:
    """A field-by-field copy, so that make_detector never changes the caller's parameters."""
    out = cv2.aruco.DetectorParameters()
    for name in dir(params):
        if not name.startswith("_") and not callable(getattr(params, name)):
            setattr(out, name, getattr(params, name))
    return out


def make_detector(
    dictionary: str | cv2.aruco.Dictionary = "DICT_ARUCO_MIP_36h12",
    *,
    refine: str = "subpix",
    params: cv2.aruco.DetectorParameters | None = None,
) -> cv2.aruco.ArucoDetector:
    """An ArucoDetector; refine always sets cornerRefinementMethod, overriding params."""
    if refine not in REFINE_METHODS:
        known = ", ".join(f"'{k}'" for k in REFINE_METHODS)
        raise ValueError(f"unknown corner refinement '{refine}' (known: {known})")
    aruco_dict = get_dictionary(dictionary)
    p = cv2.aruco.DetectorParameters() if params is None else copy_params(params)
    p.cornerRefinementMethod = REFINE_METHODS[refine]
    return cv2.aruco.ArucoDetector(aruco_dict, p)


def to_gray(image: np.ndarray | None, where: str = "image") -> np.ndarray:
    """A (h, w) uint8 view of a gray or BGR/BGRA uint8 image; ValueError on anything else."""
    if image is None:
        raise ValueError(
            f"{where} is None (cv2.imread gives None for a missing or unreadable file)"
        )
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{where} must be a numpy array, not {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"{where} is empty (shape {image.shape})")
    if image.dtype != np.uint8:
        raise ValueError(f"{where} must be uint8 (8-bit gray or BGR), not {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"{where} must be (h, w) gray or (h, w, 3) BGR, not shape {image.shape}")


def read_image(path: str | Path) -> np.ndarray:
    """An image file as BGR uint8; ValueError naming the file when it is missing or not an image."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise ValueError(f"{path}: cannot read as an image (missing file or not an image)")
    return image


def detect(detector: cv2.aruco.ArucoDetector, image: np.ndarray) -> list[Detection]:
    """The markers found in one frame, sorted by id (then by position for repeated ids)."""
    gray = to_gray(image)
    corners, ids, _rejected = detector.detectMarkers(gray)
    if ids is None or len(corners) == 0:
        return []
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)  # OpenCV 5 gives (n,), 4.x gives (n, 1)
    found = [
        Detection(int(i), np.asarray(c, dtype=np.float64).reshape(4, 2))
        for i, c in zip(ids, corners, strict=True)
    ]
    found.sort(key=lambda d: (d.marker_id, d.corners_px[0, 1], d.corners_px[0, 0]))
    return found
