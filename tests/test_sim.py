"""The simulated world: valid scenes for every scene type, lidar consistent with annotations,
determinism by seed, and the filter's verdict on a simulated street."""

import jax
import numpy as np
import pytest
from matplotlib.path import Path

from dogm_jax import geometry
from dogm_jax.data.frames import boxes_to_frame, filter_input, points_to_frame, world_to_frame
from dogm_jax.filter import FilterParams, dominance_counts, init, run
from dogm_jax.grid import GridSpec
from dogm_jax.scene import validate_scene
from dogm_jax.sim.lidar import LidarSpec
from dogm_jax.sim.scene import SimConfig, SimSource
from dogm_jax.sim.traffic import ALL_SCENE_TYPES


def box_corners(box):
    return geometry.box_corners(box, xp=np)


FAST_LIDAR = LidarSpec(num_rings=16, num_azimuth=500, range_noise_std_m=0.02, dropout=0.0)


def short_config(scene_type, duration_s=3.0, lidar=FAST_LIDAR):
    return SimConfig(scene_types=(scene_type,), duration_s=duration_s, lidar=lidar)


@pytest.fixture(scope="module")
def scenes():
    """One short scene of every type, highway-env's and SUMO's (seed 5)."""
    return {t: SimSource(1, seed=5, config=short_config(t)).simulate("sim-0000") for t in ALL_SCENE_TYPES}


def convex_overlap(a, b, tolerance=1e-6) -> bool:
    """Separating-axis test for two convex polygons ``(V, 2)`` (touching does not count)."""
    for polygon in (a, b):
        edges = np.roll(polygon, -1, axis=0) - polygon
        for ex, ey in edges:
            axis = np.array([-ey, ex])
            if np.hypot(*axis) < 1e-9:
                continue
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() + tolerance or pb.max() <= pa.min() + tolerance:
                return False
    return True


def inside_any(polygons, points) -> np.ndarray:
    hit = np.zeros(len(points), bool)
    for polygon in polygons:
        hit |= Path(polygon).contains_points(points)
    return hit


def near_any(polygons, points, tolerance) -> np.ndarray:
    """``(P,)`` bool: the point is inside some polygon or within ``tolerance`` of its boundary."""
    hit = inside_any(polygons, points)
    for polygon in polygons:
        a, b = polygon, np.roll(polygon, -1, axis=0)
        ab = b - a
        t = np.clip(np.einsum("pvk,vk->pv", points[:, None] - a[None], ab) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        nearest = a[None] + t[..., None] * ab[None]
        hit |= np.linalg.norm(points[:, None] - nearest, axis=-1).min(axis=1) <= tolerance
    return hit


def lane_polygons(sim):
    return [np.concatenate([lane.borders[0], lane.borders[1][::-1]]) for lane in sim.traffic.lanes]


@pytest.mark.parametrize("scene_type", ALL_SCENE_TYPES)
def test_scene_is_valid_and_nothing_overlaps_at_spawn(scenes, scene_type):
    sim = scenes[scene_type]
    scene = sim.to_scene()
    validate_scene(scene)  # every frame: shapes, poses, classes, increasing timestamps
    assert len(scene) == 31 and np.allclose(np.diff([f.timestamp_s for f in scene.frames]), 0.1)
    frame = scene.frames[0]
    moving = frame.vehicles.box[frame.vehicles.speed > 0.5]
    parked = sim.world.parked_cars
    lanes = lane_polygons(sim)
    # Moving vehicles drive on lanes; parked cars stand off every lane.
    assert inside_any(lanes, moving[:, :2]).all()
    for box in parked:
        corners = box_corners(box)
        assert not inside_any(lanes, np.vstack([corners * 0.98 + 0.02 * box[:2], box[None, :2]])).any()
    # Static clutter stands off the drivable area (which includes the parking strips).
    objects = frame.objects
    static = objects.category != "pedestrian"
    centroids = objects.footprint[static].mean(axis=1)
    assert not inside_any(scene.map.drivable_area, centroids).any()
    # Nothing overlaps at spawn: vehicles, the ego, parked cars, clutter, pedestrians.
    polygons = [box_corners(frame.ego_box)] + [box_corners(b) for b in frame.vehicles.box]
    polygons += [fp[:n] for fp, n in zip(objects.footprint, objects.num_vertices)]
    centres = np.array([p.mean(0) for p in polygons])
    radii = np.array([np.linalg.norm(p - p.mean(0), axis=1).max() for p in polygons])
    close = np.linalg.norm(centres[:, None] - centres[None], axis=-1) < radii[:, None] + radii[None]
    overlaps = [(i, j) for i, j in zip(*np.nonzero(np.triu(close, 1))) if convex_overlap(polygons[i], polygons[j])]
    assert not overlaps, f"{scene_type}: {len(overlaps)} overlapping pairs at spawn, e.g. {overlaps[:3]}"
    if scene_type in ("urban", "intersection", "sumo-grid", "sumo-arterial"):
        assert len(parked) > 0 and (objects.category == "pedestrian").any() and (objects.category == "building").any()
    if scene_type == "urban":  # parked cars along both kerbs, as in the paper's first scene
        ego_frame = np.linalg.inv(frame.ego_pose)
        lateral = (parked[:, :2] @ ego_frame[:2, :2].T + ego_frame[:2, 3])[:, 1]
        assert (lateral > 0).any() and (lateral < 0).any()
    if scene_type in ("highway", "sumo-freeway"):
        assert (objects.category == "barrier").any()


def world_points(frame):
    pts = frame.points[frame.mask]
    return pts @ frame.sensor_pose[:3, :3].T + frame.sensor_pose[:3, 3]


@pytest.mark.parametrize("scene_type", ["urban", "highway", "roundabout", "sumo-grid", "sumo-freeway"])
def test_lidar_returns_match_the_annotations(scenes, scene_type):
    sim = scenes[scene_type]
    frame = sim.frame(10)
    pts = world_points(frame)
    above_ground = pts[pts[:, 2] > 0.1]
    # Every return above the ground lies on an annotated vehicle or object (no phantom points).
    polygons = [box_corners(b) for b in frame.vehicles.box] + [fp[:n] for fp, n in zip(frame.objects.footprint, frame.objects.num_vertices)]
    # Within 0.1 m of one: range noise (0.02 m std) moves a return off a thin barrier by up to ~5 sigma.
    assert near_any(polygons, above_ground[:, :2], 0.1).all()
    # Each vehicle with a clear line of sight within 30 m has returns on it.
    sensor = frame.sensor_pose[:2, 3]
    others = polygons
    for k, box in enumerate(frame.vehicles.box):
        if np.linalg.norm(box[:2] - sensor) > 30.0:
            continue
        sight = sensor + np.linspace(0.05, 0.95, 40)[:, None] * (box[:2] - sensor)
        blocked = inside_any([p for i, p in enumerate(others) if i != k], sight).any()
        if blocked:
            continue
        on_box = near_any([polygons[k]], above_ground[:, :2], 0.1)
        assert on_box.sum() >= 5, f"vehicle {frame.vehicles.instance_id[k]} in clear sight has {on_box.sum()} returns"


def test_same_seed_gives_identical_frames_and_different_seeds_differ():
    config = short_config("intersection", duration_s=1.0)
    a = SimSource(2, seed=3, config=config)
    b = SimSource(2, seed=3, config=config)
    fa, fb = a.load_scene("sim-0001").frames[5], b.load_scene("sim-0001").frames[5]
    assert np.array_equal(fa.points, fb.points) and np.array_equal(fa.mask, fb.mask)
    assert np.array_equal(fa.vehicles.box, fb.vehicles.box) and np.array_equal(fa.objects.footprint, fb.objects.footprint)
    other = SimSource(2, seed=4, config=config).load_scene("sim-0001").frames[5]
    assert not np.array_equal(fa.points, other.points)
    assert a.load_scene("sim-0000").frames[5].vehicles.box.shape != fa.vehicles.box.shape or not np.array_equal(
        a.load_scene("sim-0000").frames[5].vehicles.box, fa.vehicles.box)


def test_bad_configs_and_names_fail_clearly():
    with pytest.raises(ValueError, match="scene_types"):
        SimConfig(scene_types=("motorway",))
    with pytest.raises(ValueError, match="density_range"):
        SimConfig(density_range=(2.0, 1.0))
    with pytest.raises(KeyError, match="sim-0000"):
        SimSource(1).load_scene("sim-0042")


@pytest.mark.slow
def test_filter_on_a_simulated_street():
    """Moving vehicles end dynamic-dominant; parked cars and buildings static-dominant."""
    config = short_config("urban", duration_s=2.5, lidar=LidarSpec(num_rings=32, num_azimuth=1084, dropout=0.02))
    sim = SimSource(1, seed=2, config=config).simulate("sim-0000")
    frames = [sim.frame(i) for i in range(len(sim.traffic.times))]
    origin = frames[0].ego_pose
    to_grid = world_to_frame(origin)
    grid = GridSpec(-10.0, 30.0, -20.0, 20.0, 0.2)
    params = FilterParams(grid=grid, num_particles=2**16, num_birth_particles=2**13, num_azimuth_bins=720)
    seq = filter_input(frames, origin)
    final, _ = run(init(params), seq.points, seq.mask, seq.sensor_poses, seq.dts, params, jax.random.key(0))
    last = frames[-1]
    boxes = boxes_to_frame(to_grid, last.vehicles.box)
    movers = np.asarray(geometry.box_masks(grid, boxes[last.vehicles.speed > 3.0, :5])).any(0)
    parked = np.asarray(geometry.box_masks(grid, boxes[~last.vehicles.moving, :5])).any(0)
    buildings = np.zeros(grid.shape, bool)
    for fp, n, category in zip(last.objects.footprint, last.objects.num_vertices, last.objects.category):
        if category == "building":
            buildings |= np.asarray(geometry.polygon_masks(grid, points_to_frame(to_grid, fp[:n])[None])[0])
    (n_moving, moving_dynamic, _), (n_parked, _, parked_static), (n_building, _, building_static) = (
        dominance_counts(final, region) for region in (movers, parked, buildings))
    print(f"moving vehicles: {n_moving} cells, dynamic-dominant {moving_dynamic / n_moving:.2f}; parked cars: "
          f"{n_parked} cells, static-dominant {parked_static / n_parked:.2f}; buildings: {n_building} cells, "
          f"static-dominant {building_static / n_building:.2f}")
    assert n_moving >= 20 and n_parked >= 50 and n_building >= 50
    assert moving_dynamic / n_moving > 0.6
    assert parked_static / n_parked > 0.8
    assert building_static / n_building > 0.9
