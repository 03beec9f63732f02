"""The simulated data source: traffic (highway-env or SUMO) + a static world + a ray-cast lidar.

`SimSource` implements `dogm_jax.scene.SceneSource`. Scene ``i`` of a source with seed
``s`` is drawn from ``SeedSequence([s, i])``: its scene type, traffic density, speeds, parked
cars and clutter, the traffic itself and the lidar noise. The same seed gives bit-identical
frames (on the same machine and library versions).

Traffic is simulated and the world built when a scene is loaded (well under a second); lidar
sweeps are cast when a frame is read (`Scene.frames` is a lazy sequence, with a small cache).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import numpy as np

from dogm_jax import geometry
from dogm_jax.checks import check_fields, instance_of, interval, number, subset_of
from dogm_jax.scene import Annotations, Frame, Objects, Scene
from dogm_jax.sim.lidar import LidarSpec, cast_scan
from dogm_jax.sim.sumo import simulate_sumo_traffic
from dogm_jax.sim.traffic import ALL_SCENE_TYPES, SUMO_SCENE_TYPES, URBAN_SCENE_TYPES, TrafficConfig, TrafficRecord, simulate_traffic
from dogm_jax.sim.world import World, WorldConfig, build_world

SENSOR_HEIGHT_M = 1.8  # LIDAR_TOP above the ground, at the ego's centre
MOVING_SPEED_MPS = 0.5  # annotated "moving" above this speed
ANNOTATION_RANGE_M = 100.0  # vehicles and objects farther from the ego are not annotated
_MAX_ATTEMPTS = 8  # an unusable scene (the ego crashed, ...) is redrawn (deterministically) up to this often


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """The simulated dataset.

    scene_types: which of `ALL_SCENE_TYPES` to draw from (uniformly): highway-env's `SCENE_TYPES`
      and SUMO's `SUMO_SCENE_TYPES`.
    duration_s: seconds per scene (nuScenes scenes are ~20 s); frame_interval_s: 0.1 (10 Hz).
    density_range / speed_factor_range: traffic density and speed multipliers, drawn per scene
      (highway-env scenes).
    sumo_density_range: the SUMO scenes' demand multiplier (1 = free flow, 3-4 = congestion), drawn per scene.
    sumo_parking_range: parking probability of the SUMO scenes' urban streets, drawn per scene
      (lower than highway-env's: the SUMO world is tuned to recorded traffic, mostly moving).
    The default world is the four SUMO network types (how it was chosen: the README's traffic
    statistics); highway-env's six scene types stay available (`SCENE_TYPES`).
    parking_range: probability that a parking slot is taken, drawn per scene.
    pedestrians_per_100m_range, clutter_range: drawn per scene.
    lidar: the sensor (`LidarSpec`, nuScenes-like by default).
    """

    scene_types: tuple[str, ...] = SUMO_SCENE_TYPES
    duration_s: float = 20.0
    frame_interval_s: float = 0.1
    density_range: tuple[float, float] = (0.8, 1.8)
    sumo_density_range: tuple[float, float] = (0.5, 3.0)
    sumo_parking_range: tuple[float, float] = (0.1, 0.5)
    speed_factor_range: tuple[float, float] = (0.8, 1.1)
    parking_range: tuple[float, float] = (0.3, 0.9)
    pedestrians_per_100m_range: tuple[float, float] = (0.5, 4.0)
    clutter_range: tuple[float, float] = (0.5, 1.5)
    lidar: LidarSpec = LidarSpec()

    @property
    def num_frames(self) -> int:
        """Frames per scene (both ends included)."""
        return int(round(self.duration_s / self.frame_interval_s)) + 1

    def __post_init__(self):
        # The ranges are those the drawn TrafficConfig / WorldConfig accept.
        check_fields(self, {"scene_types": subset_of(ALL_SCENE_TYPES), "duration_s": number(0, lo_open=True),
                            "frame_interval_s": number(0, lo_open=True), "density_range": interval(0.25, 4.0), "sumo_density_range": interval(0.25, 4.0),
                            "sumo_parking_range": interval(0.0, 1.0),
                            "speed_factor_range": interval(0.2, 2.0), "parking_range": interval(0.0, 1.0),
                            "pedestrians_per_100m_range": interval(0.0), "clutter_range": interval(0.0),
                            "lidar": instance_of(LidarSpec)})


@dataclasses.dataclass(frozen=True)
class SceneRecipe:
    """What one scene seed drew (kept with the scene for reports)."""

    seed: int
    traffic: TrafficConfig
    world: WorldConfig
    attempts: int


def draw_recipe(config: SimConfig, seed: int, attempt: int = 0) -> SceneRecipe:
    """The scene parameters drawn from ``seed`` (the ``attempt``-th redraw of the traffic)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    scene_type = config.scene_types[int(rng.integers(len(config.scene_types)))]
    urban = scene_type in URBAN_SCENE_TYPES
    speed = rng.uniform(*config.speed_factor_range)
    density = rng.uniform(*config.density_range)
    if scene_type in SUMO_SCENE_TYPES:
        # A separate draw, so adding the field left the highway-env scenes' recipes unchanged.
        density = float(np.random.default_rng(np.random.SeedSequence([seed, 29])).uniform(*config.sumo_density_range))
    traffic = TrafficConfig(
        scene_type=scene_type, duration_s=config.duration_s, frame_interval_s=config.frame_interval_s,
        speed_factor=speed, density=density, truck_fraction=0.05 if urban else 0.12,
        seed=int(np.random.SeedSequence([seed, 13, attempt]).generate_state(1)[0] % (2**31)),
    )
    parking = rng.uniform(*config.parking_range)
    if scene_type in SUMO_SCENE_TYPES:
        parking = float(np.random.default_rng(np.random.SeedSequence([seed, 31])).uniform(*config.sumo_parking_range))
    world = WorldConfig(
        urban=urban,
        parking_probability=parking,
        pedestrians_per_100m=rng.uniform(*config.pedestrians_per_100m_range) if urban else 0.0,
        clutter=rng.uniform(*config.clutter_range),
        building_probability=rng.uniform(0.6, 0.95),
    )
    return SceneRecipe(seed, traffic, world, attempt + 1)


def _box_footprints(boxes, num_vertices: int) -> np.ndarray:
    """``(K, num_vertices, 2)`` box corners, padded by repeating the last corner."""
    corners = geometry.box_corners(np.asarray(boxes, np.float64).reshape(-1, 6), xp=np)
    return np.concatenate([corners, np.repeat(corners[:, -1:], num_vertices - 4, axis=1)], axis=1)


class _LazyFrames(Sequence):
    """Frames of a simulated scene, cast on access (the last few are cached)."""

    def __init__(self, scene: "SimScene"):
        self._scene = scene
        self._get = functools.lru_cache(maxsize=16)(scene.frame)

    def __len__(self):
        return len(self._scene.traffic.times)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for a scene of {len(self)} frames")
        return self._get(int(index) % len(self))


@dataclasses.dataclass(frozen=True)
class SimScene:
    """A simulated scene before it becomes a `Scene`: traffic, world, lidar and the noise key."""

    name: str
    recipe: SceneRecipe
    traffic: TrafficRecord
    world: World
    lidar: LidarSpec
    seed: int

    def vehicles_at(self, index: int) -> Annotations:
        """Traffic present at frame ``index`` plus parked cars, within the annotation range."""
        tr = self.traffic
        present = tr.present[index]
        parked = self.world.parked_cars
        first_parked_id = len(tr.track_ids) + 1
        ids = np.concatenate([tr.track_ids[present], first_parked_id + np.arange(len(parked))])
        box = np.concatenate([tr.box[index, present], parked])
        speed = np.concatenate([tr.speed[index, present], np.zeros(len(parked))])
        category = np.concatenate([tr.category[present], np.full(len(parked), "car", "<U16")])
        near = np.linalg.norm(box[:, :2] - tr.ego_box[index, :2], axis=1) <= ANNOTATION_RANGE_M
        return Annotations(ids[near], category[near], box[near], speed[near], speed[near] > MOVING_SPEED_MPS)

    def objects_at(self, index: int) -> Objects:
        """Static objects and pedestrians within the annotation range at frame ``index``."""
        static = self.world.static
        walkers = self.world.pedestrians.boxes_at(float(self.traffic.times[index]))
        footprint = np.concatenate([static.footprint, _box_footprints(walkers, static.footprint.shape[1])])
        category = np.concatenate([static.category, np.full(len(walkers), "pedestrian", "<U16")])
        height = np.concatenate([static.height, walkers[:, 5]])
        num_vertices = np.concatenate([static.num_vertices, np.full(len(walkers), 4, np.int64)])
        ego_xy = self.traffic.ego_box[index, :2]
        near = np.linalg.norm(footprint.mean(axis=1) - ego_xy, axis=1) <= ANNOTATION_RANGE_M
        return Objects(category[near], footprint[near], height[near], num_vertices[near])

    def frame(self, index: int) -> Frame:
        """Frame ``index``: the sweep cast against everything but the ego, with its annotations."""
        vehicles, objects = self.vehicles_at(index), self.objects_at(index)
        ego_box = self.traffic.ego_box[index]
        polygons = np.concatenate([_box_footprints(vehicles.box, objects.footprint.shape[1]), objects.footprint])
        heights = np.concatenate([vehicles.box[:, 5], objects.height])
        sensor_pose = geometry.se2_to_se3(ego_box[:3], SENSOR_HEIGHT_M, xp=np)
        key = jax.random.fold_in(jax.random.key(self.seed), index)
        points, mask = cast_scan(self.lidar, np.array([ego_box[0], ego_box[1], SENSOR_HEIGHT_M, ego_box[2]]),
                                 polygons, heights, np.ones(len(heights), bool), key)
        return Frame(
            timestamp_s=float(self.traffic.times[index]),
            points=np.asarray(points),
            mask=np.asarray(mask),
            sensor_pose=sensor_pose,
            ego_pose=geometry.se2_to_se3(ego_box[:3], 0.0, xp=np),
            ego_box=ego_box.copy(),
            vehicles=vehicles,
            objects=objects,
        )

    def to_scene(self) -> Scene:
        return Scene(self.name, _LazyFrames(self), self.world.map, self.recipe.traffic.frame_interval_s)


def simulate_any_traffic(config: TrafficConfig) -> TrafficRecord:
    """The traffic of one scene from its engine: SUMO for `SUMO_SCENE_TYPES`, else highway-env."""
    if config.scene_type in SUMO_SCENE_TYPES:
        return simulate_sumo_traffic(config, config.scene_type.removeprefix("sumo-"))[0]
    return simulate_traffic(config)


def simulate_scene(config: SimConfig, seed: int, name: str | None = None) -> SimScene:
    """Draw, simulate and build one scene from ``seed`` (redrawing the traffic while it is unusable)."""
    for attempt in range(_MAX_ATTEMPTS):
        recipe = draw_recipe(config, seed, attempt)
        traffic = simulate_any_traffic(recipe.traffic)
        if not traffic.unusable:
            break
    else:
        raise RuntimeError(f"scene seed {seed}: the traffic was unusable (ego crashed, stuck or out of road) in all {_MAX_ATTEMPTS} draws")
    world = build_world(traffic.lanes, recipe.world, np.random.default_rng(np.random.SeedSequence([seed, 17])), traffic.junctions)
    return SimScene(name or f"sim-{seed}", recipe, traffic, world, config.lidar, seed)


class SimSource:
    """``num_scenes`` simulated scenes named ``sim-0000`` ... ; scene i uses seed (seed, i)."""

    def __init__(self, num_scenes: int, seed: int = 0, config: SimConfig = SimConfig()):
        if num_scenes < 1:
            raise ValueError(f"SimSource needs num_scenes >= 1, got {num_scenes}")
        self.num_scenes, self.seed, self.config = num_scenes, seed, config

    def scene_names(self) -> list[str]:
        return [f"sim-{i:04d}" for i in range(self.num_scenes)]

    def scene_seed(self, name: str) -> int:
        names = self.scene_names()
        if name not in names:
            raise KeyError(f"no scene {name!r} in this SimSource; it has {names[0]} ... {names[-1]}")
        index = names.index(name)
        return int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0] % (2**31))

    def simulate(self, name: str) -> SimScene:
        """The scene with its simulation internals (traffic tracks, world, recipe)."""
        return simulate_scene(self.config, self.scene_seed(name), name)

    def load_scene(self, name: str) -> Scene:
        return self.simulate(name).to_scene()
