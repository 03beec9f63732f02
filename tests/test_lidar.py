import jax
import numpy as np
import pytest

from dogm_jax import geometry
from dogm_jax.sim.lidar import LidarSpec, cast_scan

SPEC = LidarSpec(num_rings=8, num_azimuth=360, range_noise_std_m=0.02, dropout=0.0)
SENSOR = np.array([0.0, 0.0, 1.8, 0.0], np.float32)


def scan(boxes, spec=SPEC, sensor=SENSOR, key=0):
    boxes = np.asarray(boxes, np.float32).reshape(-1, 6)
    polygons = np.asarray(geometry.box_corners(boxes[:, :5]))
    pts, mask = cast_scan(spec, sensor, polygons, boxes[:, 5], np.ones(len(boxes), bool), jax.random.key(key))
    return np.asarray(pts), np.asarray(mask)


def test_box_at_known_distance_returns_points_at_that_range():
    pts, mask = scan([[10.5, 0.0, 0.0, 1.0, 4.0, 3.0]])  # front face at x = 10
    hits = pts[mask & (pts[:, 2] > -1.7)]  # above the ground (sensor frame z > -1.7 m)
    ahead = hits[np.abs(np.arctan2(hits[:, 1], hits[:, 0])) < 0.15]
    assert len(ahead) > 10
    np.testing.assert_allclose(ahead[:, 0], 10.0, atol=0.08)  # range noise 0.02 m


def test_occluded_box_returns_no_points():
    near = [6.0, 0.0, 0.0, 1.0, 6.0, 3.0]
    far = [15.0, 0.0, 0.0, 2.0, 2.0, 1.5]  # fully behind the near wall, lower than its shadow
    pts, mask = scan([near, far])
    on_far = mask & (np.abs(pts[:, 0] - 14.0) < 1.0) & (np.abs(pts[:, 1]) < 1.0)
    assert on_far.sum() == 0
    pts_alone, mask_alone = scan([far])
    assert (mask_alone & (np.abs(pts_alone[:, 0] - 14.0) < 1.0) & (np.abs(pts_alone[:, 1]) < 1.0)).sum() > 0


def test_ground_returns_of_each_ring_land_at_the_expected_range():
    spec = LidarSpec(num_rings=4, elevation_min_deg=-30.0, elevation_max_deg=-5.0, num_azimuth=90,
                     range_noise_std_m=0.0, dropout=0.0)
    pts, mask = scan(np.zeros((0, 6)), spec=spec)
    assert mask.all()
    horizontal = np.hypot(pts[:, 0], pts[:, 1]).reshape(4, 90)
    elevation = np.deg2rad(np.linspace(-30.0, -5.0, 4))
    np.testing.assert_allclose(horizontal, (1.8 / np.tan(-elevation))[:, None].repeat(90, 1), rtol=1e-4)
    np.testing.assert_allclose(pts[:, 2], -1.8, atol=1e-4)


def test_dropout_and_max_range_remove_returns():
    spec = LidarSpec(num_rings=4, elevation_min_deg=-10.0, elevation_max_deg=-1.0, num_azimuth=100,
                     max_range_m=30.0, range_noise_std_m=0.0, dropout=0.5)
    pts, mask = scan(np.zeros((0, 6)), spec=spec)
    assert 0.3 < mask[:100].mean() < 0.7  # the -10 degree ring reaches ground at 10 m; half drop out
    assert not mask[300:].any()  # the -1 degree ring hits the ground at 103 m, beyond range
    assert np.all(pts[~mask] == 0)


def test_invalid_lidar_specs_fail():
    with pytest.raises(ValueError, match="dropout"):
        LidarSpec(dropout=1.0)
    with pytest.raises(ValueError, match="elevation"):
        LidarSpec(elevation_min_deg=10.0, elevation_max_deg=-10.0)
