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
    np.testing.assert_array_equal(np.asarray(geometry.polygon_masks(grid, cw)), np.asarray(masks))
    none = geometry.box_masks(grid, boxes, valid=jnp.array([False, True]))
    assert not bool(none[0].any()) and bool(none[1].any())


def test_polygon_mask_handles_a_non_convex_polygon_and_padding():
    grid = GridSpec(-5.0, 5.0, -5.0, 5.0, 0.1)
    # An L shape: the square [0,4]x[0,4] minus [2,4]x[2,4]; area 12 m^2. Padded by repeating the last vertex.
    l_shape = jnp.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4], [0, 4], [0, 4]], jnp.float32)
    mask = np.asarray(geometry.polygon_masks(grid, l_shape[None])[0])
    assert mask.sum() * 0.01 == pytest.approx(12.0, rel=0.03)
    inside_notch = np.asarray(grid.flat_index(jnp.array([[3.0, 3.0], [1.0, 3.0], [3.0, 1.0]]))[0])
    assert mask.reshape(-1)[inside_notch].tolist() == [False, True, True]
    np.testing.assert_array_equal(geometry.polygons_mask(grid, [np.asarray(l_shape)]), mask)


def test_one_rasteriser_host_and_jit_forms_agree_with_matplotlib():
    """The host form, the jitted form and matplotlib's point-in-path test (the rule the dataset
    was first built with) decide every cell the same, on random polygons and on grid-aligned
    boxes whose edges and corners pass exactly through cell centres."""
    from matplotlib.path import Path

    grid = GridSpec(-8.0, 8.0, -8.0, 8.0, 0.25)
    rng = np.random.default_rng(0)
    angles = np.sort(rng.uniform(0, 2 * np.pi, (20, 9)), axis=1)
    radii = rng.uniform(1.0, 6.0, (20, 9))
    polygons = [np.stack([r * np.cos(a), r * np.sin(a)], -1) + rng.uniform(-2, 2, 2) for r, a in zip(radii, angles)]
    # Edges at x = 0.125 + k/4 run through cell centres: the boundary decisions must match too.
    polygons += [geometry.box_corners(np.array([0.125, 0.125, 0.0, 2.5, 1.5]), xp=np),
                 np.array([[-2.375, 3.125], [1.625, 3.125], [1.625, 0.125], [-0.375, -1.875]])]  # exact in float32
    x, y = np.broadcast_arrays(*grid.cell_centers(xp=np))
    jitted = np.asarray(jax.jit(lambda p: geometry.polygon_masks(grid, p))(np.stack([p[:4] for p in polygons[-2:]])))
    for i, polygon in enumerate(polygons):
        expected = Path(polygon).contains_points(np.stack([x.ravel(), y.ravel()], -1)).reshape(grid.shape)
        np.testing.assert_array_equal(geometry.polygons_mask(grid, [polygon]), expected, err_msg=f"polygon {i}")
        if i >= len(polygons) - 2:
            np.testing.assert_array_equal(jitted[i - len(polygons) + 2], expected, err_msg=f"box {i} under jit")
