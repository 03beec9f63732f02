import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dogm_jax import geometry
from dogm_jax.grid import GridSpec


def test_paper_grid_is_600_by_600_with_the_frame_conventions():
    grid = GridSpec.paper()
    assert grid.shape == (600, 600)
    # Row 0 is the far edge (50 m ahead), column 0 the left edge (+30 m).
    flat, inside = grid.flat_index(jnp.array([[49.95, 29.95], [-9.95, -29.95], [0.05, 0.05]]))
    assert bool(jnp.all(inside))
    rows, cols = np.divmod(np.asarray(flat), 600)
    assert rows.tolist() == [0, 599, 499]
    assert cols.tolist() == [0, 599, 299]
    x, y = grid.cell_centers()
    assert x.shape == (600, 1) and y.shape == (1, 600)
    assert float(x[0, 0]) == pytest.approx(49.95) and float(y[0, 0]) == pytest.approx(29.95)
    np.testing.assert_allclose(np.asarray(grid.flat_to_center(flat)), [[49.95, 29.95], [-9.95, -29.95], [0.05, 0.05]], atol=1e-5)


def test_outside_and_huge_coordinates_are_outside_without_overflow():
    grid = GridSpec.paper()
    pts = jnp.array([[50.01, 0.0], [-10.0, 0.0], [0.0, -30.0], [0.0, 30.01], [1e30, -1e30], [jnp.nan, 0.0], [jnp.inf, 1.0]])
    flat, inside = grid.flat_index(pts)
    assert not bool(jnp.any(inside))
    assert bool(jnp.all(flat == 0))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(resolution_m=0.0), "resolution_m"),
        (dict(x_min_m=10.0, x_max_m=5.0), "x_max_m"),
        (dict(resolution_m=0.07), "whole number of cells"),
        (dict(y_max_m=float("nan")), "y_max_m"),
    ],
)
def test_invalid_grid_specs_fail_with_the_field_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GridSpec(**kwargs)


def test_box_mask_area_and_orientation():
    grid = GridSpec(-10.0, 10.0, -10.0, 10.0, 0.1)
    boxes = jnp.array([[2.0, -3.0, 0.0, 4.0, 2.0], [0.0, 4.0, np.pi / 4, 4.0, 1.0]])
    masks = geometry.box_masks(grid, boxes)
    assert masks.shape == (2, 200, 200)
    areas = np.asarray(masks.sum(axis=(1, 2))) * 0.01
    # Cell-centre sampling: the rotated 1 m wide box is off by up to ~perimeter * res / 2.
    np.testing.assert_allclose(areas, [8.0, 4.0], rtol=0.1)
    # The first box spans x in [0, 4], y in [-4, -2]: rows 60..99, cols 120..139.
    rows, cols = np.nonzero(np.asarray(masks[0]))
    assert rows.min() == 60 and rows.max() == 99 and cols.min() == 120 and cols.max() == 139
    # Clockwise winding gives the same mask; invalid polygons give none.
    cw = geometry.box_corners(boxes)[:, ::-1]
    np.testing.assert_array_equal(np.asarray(geometry.convex_polygon_masks(grid, cw)), np.asarray(masks))
    none = geometry.box_masks(grid, boxes, valid=jnp.array([False, True]))
    assert not bool(none[0].any()) and bool(none[1].any())


def test_polygon_mask_handles_a_non_convex_polygon_and_padding():
    grid = GridSpec(-5.0, 5.0, -5.0, 5.0, 0.1)
    # An L shape: the square [0,4]x[0,4] minus [2,4]x[2,4]; area 12 m^2. Padded with 2 vertices.
    l_shape = jnp.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4], [9, 9], [9, 9]], jnp.float32)
    valid = jnp.array([True] * 6 + [False] * 2)
    mask = np.asarray(geometry.polygon_mask(grid, l_shape, valid))
    assert mask.sum() * 0.01 == pytest.approx(12.0, rel=0.03)
    inside_notch = np.asarray(grid.flat_index(jnp.array([[3.0, 3.0], [1.0, 3.0], [3.0, 1.0]]))[0])
    assert mask.reshape(-1)[inside_notch].tolist() == [False, True, True]


def test_se3_inverse_and_relative_pose():
    pose = geometry.se2_to_se3(jnp.array([3.0, -2.0, 0.7]), z=1.8)
    pts = jax.random.normal(jax.random.key(0), (10, 3))
    back = geometry.transform_points(geometry.invert_se3(pose), geometry.transform_points(pose, pts))
    np.testing.assert_allclose(np.asarray(back), np.asarray(pts), atol=1e-5)
    frame = jnp.array([10.0, 5.0, np.pi / 2])
    rel = geometry.relative_pose2(frame, jnp.array([[10.0, 7.0, np.pi / 2], [9.0, 5.0, 0.0]]))
    # 2 m along the frame's heading (+y world); -x world is the frame's left: 1 m left.
    np.testing.assert_allclose(np.asarray(rel), [[2.0, 0.0, 0.0], [0.0, 1.0, -np.pi / 2]], atol=1e-5)
