"""A segmenter that reads precomputed fine-label PNGs from a directory.

Layout: ``<label_dir>/<image path with its suffix replaced by .png>``, where the image
path is SegmentRequest.image_path (relative to the dataset root, as records carry it):
``samples/CAM_FRONT/x.jpg`` -> ``<label_dir>/samples/CAM_FRONT/x.png``. Each PNG is a
single-channel uint8 image of fine (Mapillary Vistas v2) ids of the image's size, e.g.
written by an offline Mask2Former run or by mapping.data.nuscenes.export (true labels).
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Iterable

import numpy as np

from mapping.data.io import DataError, read_image
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest


def label_relpath(image_path: str) -> str:
    """The label file of an image, relative to the label folder."""
    p = PurePosixPath(image_path)
    if p.is_absolute() or ".." in p.parts:
        raise ValueError(f"image_path must be relative to the dataset root without '..', got {image_path!r}")
    return str(p.with_suffix(".png"))


class LabelDirSegmenter:
    name = "label_dir"

    def __init__(self, cfg: SegmenterConfig):
        self.root = Path(cfg.label_dir)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: label folder not found (segmenter.label_dir)")

    def path(self, image_path: str) -> Path:
        return self.root / label_relpath(image_path)

    def missing(self, image_paths: Iterable[str]) -> list[Path]:
        """Label files absent for these images (check a whole run before it starts)."""
        return [p for p in (self.path(i) for i in image_paths) if not p.is_file()]

    def check(self, image_paths: Iterable[str]) -> None:
        paths = list(image_paths)
        gone = self.missing(paths)
        if gone:
            shown = ", ".join(str(p) for p in gone[:5])
            raise DataError(f"{self.root}: no label PNG for {len(gone)} of {len(paths)} images, e.g. {shown}")

    def segment(self, request: SegmentRequest) -> np.ndarray:
        if request.image_path is None:
            raise ValueError(f"LabelDirSegmenter needs SegmentRequest.image_path (image {request.key!r})")
        path = self.path(request.image_path)
        if not path.is_file():
            raise DataError(f"{path}: no precomputed label for image {request.image_path} (segmenter.label_dir = {self.root})")
        label = read_image(path, rgb=False)
        if label.dtype != np.uint8:
            raise DataError(f"{path}: labels must be a uint8 PNG of fine ids, got {label.dtype}")
        if label.shape != request.rgb.shape[:2]:
            raise DataError(f"{path}: label size {label.shape} differs from image {request.image_path} {request.rgb.shape[:2]}")
        return label
