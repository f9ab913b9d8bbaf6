import numpy as np
import pytest

from mapping.conventions import RoadClass
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest, SyntheticSegmenter
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT, fine_id


def _scene(h=112, w=400):
    label = np.full((h, w), fine_id("construction--flat--road"), np.uint8)
    label[: h // 3] = fine_id("nature--sky")
    label[:, 190:196] = fine_id("marking--continuous--dashed")  # a thin divider
    label[60:80, 300:360] = fine_id("object--vehicle--car")
    depth = np.zeros((h, w), np.float32)
    t = (h - 1 - np.arange(h // 3, h)) / (h - 1 - h // 3)  # 0 at the bottom row, 1 at the horizon
    depth[h // 3 :] = (3.0 + 80.0 * t**2)[:, None]
    return label, depth


def _req(label, depth, key="f0/CAM_FRONT", night=False):
    return SegmentRequest(rgb=np.zeros((*label.shape, 3), np.uint8), key=key, true_label=label, depth=depth, night=night)


def test_strength_zero_is_exact():
    label, depth = _scene()
    out = SyntheticSegmenter(SegmenterConfig(strength=0.0)).segment(_req(label, depth))
    np.testing.assert_array_equal(out, label)


def test_markings_fade_with_distance_and_night():
    label, depth = _scene()
    seg = SyntheticSegmenter(SegmenterConfig(strength=0.8))
    lane = FINE_TO_ROAD_LUT[label] == RoadClass.LANE_MARKING
    near, far = lane & (depth > 0) & (depth < 8), lane & (depth > 30)
    kept = lambda out, sel: float((FINE_TO_ROAD_LUT[out][sel] == RoadClass.LANE_MARKING).mean())  # noqa: E731
    day = seg.segment(_req(label, depth))
    night = seg.segment(_req(label, depth, night=True))
    assert kept(day, near) > 0.6  # jitter and edge confusion move some paint pixels, fading does not act near
    assert kept(day, far) < kept(day, near)
    assert kept(night, far) <= kept(day, far)


def test_objects_dilated_and_deterministic():
    label, depth = _scene()
    seg = SyntheticSegmenter(SegmenterConfig(strength=1.0, false_blobs=0.0))
    a, b = seg.segment(_req(label, depth)), seg.segment(_req(label, depth))
    np.testing.assert_array_equal(a, b)
    car = fine_id("object--vehicle--car")
    assert (a == car).sum() > (label == car).sum()
    c = seg.segment(_req(label, depth, key="f1/CAM_FRONT"))
    assert (a != c).any()


def test_bad_config_and_input():
    with pytest.raises(ValueError, match="segmenter.strength"):
        SegmenterConfig(strength=2.0)
    with pytest.raises(ValueError, match="true_label"):
        SyntheticSegmenter(SegmenterConfig()).segment(SegmentRequest(rgb=np.zeros((4, 4, 3), np.uint8), key="x"))
