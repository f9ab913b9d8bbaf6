"""The segmenter a SegmenterConfig names (its kind): the synthetic stand-in, Mask2Former, or a label folder."""

from __future__ import annotations

from mapping.semantics.label_dir import LabelDirSegmenter
from mapping.semantics.mask2former import Mask2FormerSegmenter
from mapping.semantics.segmenters import Segmenter, SegmenterConfig, SyntheticSegmenter


def make_segmenter(cfg: SegmenterConfig) -> Segmenter:
    if cfg.kind == "mask2former":
        return Mask2FormerSegmenter(cfg)
    if cfg.kind == "label_dir":
        return LabelDirSegmenter(cfg)
    return SyntheticSegmenter(cfg)
