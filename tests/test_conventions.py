import numpy as np
import pytest

from mapping.conventions import BEV, BevGrid, denormalize_points, normalize_points, pseudo_label_grid
from mapping.data.records import MapElement, VectorMap
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT, fine_id, remap_to_road
from mapping.conventions import RoadClass


def test_grid_sizes_derive_from_range():
    assert pseudo_label_grid().shape == (1200, 600)
    assert BEV.with_resolution(0.3).shape == (200, 100)
    assert pseudo_label_grid().padded(80).shape == (1360, 760)


def test_pixel_roundtrip_and_orientation(rng):
    grid = pseudo_label_grid()
    xy = rng.uniform([-30, -15], [30, 15], size=(100, 2))
    np.testing.assert_allclose(grid.pixel_to_xy(grid.xy_to_pixel(xy)), xy, atol=1e-9)
    # front-left corner is pixel (0, 0)
    np.testing.assert_allclose(grid.xy_to_pixel(np.array([30.0, 15.0])), [0.0, 0.0])
    centres = grid.cell_centres_xy()
    assert centres[0, 0, 0] > centres[-1, 0, 0] and centres[0, 0, 1] > centres[0, -1, 1]


def test_grid_rejects_bad_ranges():
    with pytest.raises(ValueError, match="x_range"):
        BevGrid(x_range=(1.0, -1.0))
    with pytest.raises(ValueError, match="whole number"):
        BevGrid(resolution=0.07)


def test_normalize_roundtrip(rng):
    xy = rng.uniform([-30, -15], [30, 15], size=(10, 2))
    uv = normalize_points(xy)
    assert uv.min() >= 0 and uv.max() <= 1
    np.testing.assert_allclose(denormalize_points(uv), xy)


def test_vector_map_transform_matches_pose():
    yaw = 0.3
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = [5.0, -2.0]
    m = VectorMap((MapElement(0, np.array([[0.0, 0.0], [1.0, 0.0]])),))
    out = m.transformed(t).elements[0].points
    np.testing.assert_allclose(out[1], [5.0 + np.cos(yaw), -2.0 + np.sin(yaw)])
    back = m.transformed(t).transformed(np.linalg.inv(t)).elements[0].points
    np.testing.assert_allclose(back, m.elements[0].points, atol=1e-12)


def test_map_element_validates():
    with pytest.raises(ValueError, match="cls"):
        MapElement(7, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="points"):
        MapElement(0, np.zeros((1, 2)))


def test_taxonomy_remap():
    assert FINE_TO_ROAD_LUT[fine_id("road")] == RoadClass.ROAD
    assert FINE_TO_ROAD_LUT[fine_id("marking--continuous--dashed")] == RoadClass.LANE_MARKING
    assert FINE_TO_ROAD_LUT[fine_id("marking--discrete--arrow--left")] == RoadClass.ROAD  # arrows vanish into road
    assert FINE_TO_ROAD_LUT[fine_id("marking--discrete--text")] == RoadClass.ROAD
    assert FINE_TO_ROAD_LUT[fine_id("construction--flat--service-lane")] == RoadClass.ROAD  # the reference drops it
    assert FINE_TO_ROAD_LUT[fine_id("marking--discrete--crosswalk-zebra")] == RoadClass.CROSSWALK
    assert FINE_TO_ROAD_LUT[fine_id("sidewalk")] == RoadClass.OUTSIDE
    assert FINE_TO_ROAD_LUT[fine_id("object--vehicle--car")] == RoadClass.MASK
    assert FINE_TO_ROAD_LUT[fine_id("sky")] == RoadClass.MASK
    assert FINE_TO_ROAD_LUT[fine_id("object--support--pole")] == RoadClass.BACKGROUND


def test_remap_dilates_movable_and_masks_ego_body():
    fine = np.full((20, 20), fine_id("road"), np.uint8)
    fine[10, 10] = fine_id("object--vehicle--car")
    out = remap_to_road(fine, movable_dilation_px=2, mask_bottom_fraction=0.1)
    assert out[10, 12] == RoadClass.MASK and out[10, 13] == RoadClass.ROAD
    assert (out[-2:] == RoadClass.MASK).all() and out[-3, 0] == RoadClass.ROAD
    with pytest.raises(ValueError, match="uint8"):
        remap_to_road(fine.astype(np.int32))
