"""Frame sources. Each yields (frame index, capture time t_s, BGR image).

This build reads video files (replay, post-processing); live devices and streams come with the
worker process.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


class SourceError(RuntimeError):
    pass


@dataclass(frozen=True)
class FileSource:
    path: Path

    def open(self) -> tuple[cv2.VideoCapture, float, int]:
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such video file")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceError(f"{self.path}: cannot open as video (unknown format or corrupt)")
        fps = cap.get(cv2.CAP_PROP_FPS)
        if not fps or fps <= 0 or fps > 1000:
            cap.release()
            raise SourceError(f"{self.path}: video has no valid frame rate ({fps})")
        return cap, float(fps), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))

    def frames(self) -> Iterator[tuple[int, float, np.ndarray]]:
        cap, fps, _ = self.open()
        try:
            index = 0
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                yield index, index / fps, image
                index += 1
        finally:
            cap.release()
        if index == 0:
            raise SourceError(f"{self.path}: no frame could be decoded")

    def frame_count(self) -> int:
        cap, _, n = self.open()
        cap.release()
        return n


def open_source(uri: str, base_dir: Path) -> FileSource:
    """A source from its site-file URI: 'file:relative/or/absolute.avi' or a plain path."""
    if uri.startswith("file://"):
        target = uri[len("file://") :]
    elif uri.startswith("file:"):
        target = uri[len("file:") :]
    elif "://" in uri or uri.startswith("/dev/") or uri.isdigit():
        raise SourceError(
            f"source '{uri}': live devices and streams are read by `topside worker`, "
            "not by replay; give a video file"
        )
    else:
        target = uri
    path = Path(target)
    return FileSource(path if path.is_absolute() else base_dir / path)
