"""ArUco detection on OpenCV's own tutorial photos against the gold values of its tests.

The gold values, dictionaries, parameters and tolerances are read from the expected_*.json files
(copied from modules/objdetect/test/test_aruco_tutorial.cpp); nothing is hard-coded here.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from worker.detect import (
    Detection,
    detect,
    make_detector,
    read_detector_params,
    read_dictionary,
    read_image,
)

MARKER_TESTS = ["singlemarkersoriginal", "gboriginal", "choriginal", "chocclusion_original"]
SUBPIX_TOLERANCE_PX = 1.5


def load_gold(real_data: Path, name: str) -> dict:
    return json.loads((real_data / "aruco" / f"expected_{name}.json").read_text())


def gold_dictionary(real_data: Path, gold: dict) -> str | cv2.aruco.Dictionary:
    """The dictionary the json states: a custom yml file, or a predefined name."""
    if "dictionary_file" in gold:
        return read_dictionary(real_data / "aruco" / gold["dictionary_file"])
    return gold["dictionary"]


def match_to_gold(found: list[Detection], ids: list[int], corners_px: np.ndarray) -> list[float]:
    """Max |x|/|y| corner deviation of each detection from its gold marker (same id, nearest).

    Ids may repeat (diamonds), so each gold marker is used once, by corner proximity.
    """
    free = set(range(len(ids)))
    devs_px: list[float] = []
    for d in found:
        candidates = [k for k in free if ids[k] == d.marker_id]
        assert candidates, f"marker {d.marker_id} found but not in the gold set (or found twice)"
        k = min(candidates, key=lambda k: float(np.abs(corners_px[k] - d.corners_px).max()))
        free.remove(k)
        devs_px.append(float(np.abs(corners_px[k] - d.corners_px).max()))
    return devs_px


def check_against_gold(found: list[Detection], gold: dict, tolerance_px: float) -> float:
    ids = [int(i) for i in gold["ids"]]
    corners_px = np.asarray(gold["corners"], dtype=np.float64)  # (n, 4, 2)
    assert corners_px.shape == (len(ids), 4, 2)
    assert len(found) == gold["expected_count"] == len(ids)
    assert {d.marker_id for d in found} <= set(ids)
    devs_px = match_to_gold(found, ids, corners_px)
    worst = max(devs_px)
    assert worst <= tolerance_px + 1e-9, f"{gold['image']}: a corner is {worst:.3f} px off gold"
    return worst


@pytest.mark.parametrize("name", MARKER_TESTS)
def test_markers_match_opencv_gold(real_data: Path, name: str) -> None:
    gold = load_gold(real_data, name)
    assert gold["detector_parameters"].startswith("default"), "this test uses default parameters"
    detector = make_detector(gold_dictionary(real_data, gold), refine="none")
    found = detect(detector, read_image(real_data / "aruco" / gold["image"]))
    check_against_gold(found, gold, float(gold["tolerance_px"]))
    assert [d.marker_id for d in found] == sorted(d.marker_id for d in found)
    for d in found:
        assert d.corners_px.shape == (4, 2) and d.corners_px.dtype == np.float64


def test_gray_and_bgr_give_the_same_detections(real_data: Path) -> None:
    gold = load_gold(real_data, "choriginal")
    detector = make_detector(gold["dictionary"], refine="none")
    bgr = read_image(real_data / "aruco" / gold["image"])
    from_bgr = detect(detector, bgr)
    from_gray = detect(detector, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    assert [d.marker_id for d in from_bgr] == [d.marker_id for d in from_gray]
    for a, b in zip(from_bgr, from_gray, strict=True):
        np.testing.assert_array_equal(a.corners_px, b.corners_px)


def test_subpixel_refinement_keeps_corners_near_gold(real_data: Path) -> None:
    gold = load_gold(real_data, "singlemarkersoriginal")
    detector = make_detector(gold["dictionary"], refine="subpix")
    found = detect(detector, read_image(real_data / "aruco" / gold["image"]))
    check_against_gold(found, gold, SUBPIX_TOLERANCE_PX)


def test_diamonds_match_newer_opencv_gold(real_data: Path) -> None:
    """Markers from our detector (APRILTAG refinement) feed OpenCV's diamond detection."""
    gold = load_gold(real_data, "diamondmarkers")
    version = next(v for v in gold["source"]["versions"] if v["validBitIdThreshold"] is not None)
    m = re.search(
        r"Size\((\d+),\s*(\d+)\),\s*squareLength ([\d.]+),\s*markerLength ([\d.]+)", gold["board"]
    )
    assert m, f"cannot read the board from {gold['board']!r}"
    folder = real_data / "aruco"
    dictionary = read_dictionary(folder / gold["dictionary_file"])
    params = read_detector_params(folder / gold["detector_parameters_file"])
    params.validBitIdThreshold = float(version["validBitIdThreshold"])
    image = read_image(folder / gold["image"])

    found = detect(make_detector(dictionary, refine="apriltag", params=params), image)
    assert len(found) == gold["expected_marker_count"]
    assert sorted(d.marker_id for d in found) == sorted(gold["expected_marker_ids_multiset"])

    size = (int(m.group(1)), int(m.group(2)))
    board = cv2.aruco.CharucoBoard(size, float(m.group(3)), float(m.group(4)), dictionary)
    marker_corners = [d.corners_px.astype(np.float32).reshape(1, 4, 2) for d in found]
    marker_ids = np.array([d.marker_id for d in found], dtype=np.int32)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectDiamonds(
        image, markerCorners=marker_corners, markerIds=marker_ids
    )
    assert len(corners) == gold["expected_diamond_count"]
    expected = version["gold_diamond_corners"]
    for c, i in zip(corners, ids, strict=True):
        key = ",".join(str(int(v)) for v in np.asarray(i).reshape(-1))
        dev_px = np.abs(np.asarray(expected[key]) - np.asarray(c).reshape(4, 2)).max()
        assert dev_px <= gold["tolerance_px"], f"diamond {key} is {dev_px:.3f} px off gold"


def test_detector_does_not_change_callers_params() -> None:
    params = cv2.aruco.DetectorParameters()
    make_detector("DICT_6X6_250", refine="apriltag", params=params)
    assert params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_NONE


def test_bad_images_raise_clear_errors(real_data: Path, tmp_path: Path) -> None:
    detector = make_detector("DICT_6X6_250")
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"this is not a jpeg\x00\xff" * 10)
    for path in (tmp_path / "missing.jpg", garbage):
        with pytest.raises(ValueError, match="cannot read as an image"):
            read_image(path)
        with pytest.raises(ValueError, match="None"):
            detect(detector, cv2.imread(str(path)))
    with pytest.raises(ValueError, match="empty"):
        detect(detector, np.zeros((0, 640), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        detect(detector, np.zeros((480, 640), np.float32))
    with pytest.raises(ValueError, match="shape"):
        detect(detector, np.zeros((480, 640, 2), np.uint8))


def test_unknown_names_raise_clear_errors(real_data: Path) -> None:
    with pytest.raises(ValueError, match="DICT_ARUCO_MIP_36h12"):
        make_detector("DICT_NO_SUCH")
    with pytest.raises(ValueError, match="subpix"):
        make_detector("DICT_6X6_250", refine="sharpen")
    with pytest.raises(ValueError, match="no such dictionary"):
        read_dictionary(real_data / "aruco" / "no_such_dict.yml")
    assert isinstance(make_detector("ARUCO_MIP_36h12"), cv2.aruco.ArucoDetector)
