"""Traffic from highway-env: IDM + MOBIL vehicles on real lane geometry, recorded at 10 Hz.

highway-env builds the road network and the traffic of a scene type; this module replaces its
controlled vehicle with the same driver model as everyone else (an `IDMVehicle`: no learning
agent), steps the road at ``substeps`` times the frame rate and records every vehicle's box and
speed at each frame. It also samples the lane geometry around the ego's path, from which
`dogm_jax.sim.world` builds the map and the static world.

Frames: highway-env draws with y pointing down, so its (x, y) frame is left-handed as seen from
above. Everything recorded here is mirrored into a right-handed world (x, -y, yaw -> -yaw), so
traffic keeps to the right and roundabouts turn counter-clockwise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings

import numpy as np

from dogm_jax.checks import check_fields, integer, number, one_of

# Scene type -> (highway-env id, its configuration). Speeds are the env's own lane limits.
SCENE_TYPES = {
    "highway": ("highway-v0", {"lanes_count": 3, "vehicles_count": 30}),
    "urban": ("two-way-v0", {}),
    "intersection": ("intersection-v0", {"spawn_probability": 0.6}),
    "roundabout": ("roundabout-v0", {}),
    "merge": ("merge-v0", {}),
    "exit": ("exit-v0", {"lanes_count": 3, "vehicles_count": 20}),
}
# Scene types of the SUMO engine (`dogm_jax.sim.sumo`): "sumo-" + its network type.
SUMO_SCENE_TYPES = ("sumo-freeway", "sumo-grid", "sumo-arterial", "sumo-roundabout")
ALL_SCENE_TYPES = (*SCENE_TYPES, *SUMO_SCENE_TYPES)
# Scene types whose roads are urban streets: parked cars, sidewalks, pedestrians, buildings.
URBAN_SCENE_TYPES = ("urban", "intersection", "roundabout", "sumo-grid", "sumo-arterial", "sumo-roundabout")
# Where the future branches: scene types whose roads meet at intersections or roundabouts (a
# vehicle chooses among exits: its route's, drawn at random per vehicle) against those of
# through roads (freeways, their ramps, two-way streets: lane changes, merges, an off-ramp).
JUNCTION_SCENE_TYPES = ("intersection", "roundabout", "sumo-grid", "sumo-arterial", "sumo-roundabout")
SCENE_LAYOUTS = ("intersection / roundabout", "highway / through road")


def scene_layout(scene_type: str) -> str:
    """The `SCENE_LAYOUTS` entry of a scene type (one of `ALL_SCENE_TYPES`)."""
    if scene_type not in ALL_SCENE_TYPES:
        raise ValueError(f"unknown scene type {scene_type!r}; expected one of {ALL_SCENE_TYPES}")
    return SCENE_LAYOUTS[0] if scene_type in JUNCTION_SCENE_TYPES else SCENE_LAYOUTS[1]


@dataclasses.dataclass(frozen=True)
class TrafficConfig:
    """How one traffic scene is simulated.

    scene_type: a key of `SCENE_TYPES` (highway-env) or one of `SUMO_SCENE_TYPES`.
    duration_s: recorded length; num_frames = round(duration_s / frame_interval_s) + 1.
    frame_interval_s: time between recorded frames (0.1 s = 10 Hz, as nuScenes sweeps are used).
    substeps: simulation steps per frame (IDM at 20 Hz is smoother and crashes less than at 10;
      SUMO's step length is frame_interval_s / substeps).
    speed_factor: multiplies every vehicle's initial and desired speed.
    density: traffic density multiplier (highway / exit: vehicles per lane length; intersection:
      spawn rate; urban: inverse of the gaps between vehicles); 1 is highway-env's default.
      SUMO: the arrival rate at every entry (1 = free flow; 3-4 = near and beyond capacity).
    truck_fraction: share of the other vehicles that are trucks (longer, wider, taller).
    seed: seeds highway-env and the vehicle sizes.
    """

    scene_type: str = "highway"
    duration_s: float = 20.0
    frame_interval_s: float = 0.1
    substeps: int = 2
    speed_factor: float = 1.0
    density: float = 1.0
    truck_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self):
        check_fields(self, {
            "scene_type": one_of(*ALL_SCENE_TYPES), "duration_s": number(0, lo_open=True), "frame_interval_s": number(0, lo_open=True),
            "substeps": integer(1), "speed_factor": number(0.2, 2.0), "density": number(0.25, 4.0),
            "truck_fraction": number(0, 1), "seed": integer(0)})

    @property
    def num_frames(self) -> int:
        return int(round(self.duration_s / self.frame_interval_s)) + 1


@dataclasses.dataclass(frozen=True)
class LaneGeometry:
    """One lane sampled about every metre (world frame).

    center: ``(L, 2)``; heading: ``(L,)`` direction of travel; width: ``(L,)``;
    borders: ``(2, L, 2)`` the two border lines (index 0 and 1 as highway-env's line types);
    border_types: highway-env `LineType` of each border (0 none, 1 striped, 2 continuous,
    3 continuous line).
    """

    center: np.ndarray
    heading: np.ndarray
    width: np.ndarray
    borders: np.ndarray
    border_types: tuple[int, int]


@dataclasses.dataclass(frozen=True)
class TrafficRecord:
    """Vehicles over T frames (world frame). Track n is one vehicle; the ego is separate.

    times: ``(T,)`` seconds from the first frame.
    ego_box: ``(T, 6)`` ``(cx, cy, yaw, length, width, height)``; ego_speed: ``(T,)``.
    track_ids: ``(N,)`` int64 instance ids (1, 2, ...; the ego is 0).
    category: ``(N,)`` str ("car" / "truck").
    present: ``(T, N)`` bool; box: ``(T, N, 6)`` (zeros where absent); speed: ``(T, N)``.
    lanes: the lane geometry within ``region_margin_m`` of the ego's path.
    unusable: the ego collided (SUMO: or was teleported, could not enter the network or reached
      the end of its route early); such scenes are redrawn by `dogm_jax.sim.scene.simulate_scene`.
    junctions: polygons ``(J_k, 2)`` of the junction areas (drivable, between lanes); the SUMO
      source fills them, highway-env's lanes cover its junctions.
    """

    times: np.ndarray
    ego_box: np.ndarray
    ego_speed: np.ndarray
    track_ids: np.ndarray
    category: np.ndarray
    present: np.ndarray
    box: np.ndarray
    speed: np.ndarray
    lanes: tuple[LaneGeometry, ...]
    unusable: bool
    junctions: tuple[np.ndarray, ...] = ()


def _vehicle_classes() -> list[type]:
    """Every road-object class highway-env has defined (its vehicles' behaviour lives in class attributes)."""
    import highway_env  # noqa: F401  (imports every environment, and so every vehicle class)
    from highway_env.vehicle.objects import RoadObject

    found, todo = [], [RoadObject]
    while todo:
        cls = todo.pop()
        if cls not in found:
            found.append(cls)
            todo.extend(cls.__subclasses__())
    return found


_PRISTINE: dict[type, dict] = {}


@contextlib.contextmanager
def pristine_traffic_engine():
    """Run highway-env from its pristine class attributes, and leave them pristine afterwards.

    highway-env changes class attributes of its vehicle types for the whole process: the
    intersection environment sets `IDMVehicle.DISTANCE_WANTED` 10 -> 7, `COMFORT_ACC_MAX` 3 -> 6 and
    `COMFORT_ACC_MIN` -5 -> -3 at every reset. So a scene simulated after an intersection scene
    would differ from the same scene simulated first. Every class attribute of every road-object
    class is snapshotted the first time (before any simulation) and restored on entry and exit,
    which makes each scene a pure function of its config, whatever ran before it.
    """
    classes = _vehicle_classes()
    for cls in classes:
        _PRISTINE.setdefault(cls, dict(vars(cls)))
    _restore(classes)
    try:
        yield
    finally:
        _restore(classes)


def _restore(classes):
    missing = object()
    for cls in classes:
        pristine, current = _PRISTINE[cls], vars(cls)
        for name in [n for n in current if n not in pristine]:
            delattr(cls, name)
        for name, value in pristine.items():
            if current.get(name, missing) is not value:
                setattr(cls, name, value)


def _make_env(config: TrafficConfig):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    env_id, env_config = SCENE_TYPES[config.scene_type]
    env_config = dict(env_config)
    if config.scene_type in ("highway", "exit"):
        env_config["vehicles_density"] = config.density
    if config.scene_type == "intersection":
        env_config["spawn_probability"] = min(1.0, env_config["spawn_probability"] * config.density)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's deprecation chatter about env attributes
        env = gym.make(env_id, render_mode=None)
        env.unwrapped.configure(
            {"simulation_frequency": int(round(config.substeps / config.frame_interval_s)),
             "policy_frequency": int(round(1.0 / config.frame_interval_s)),
             "duration": config.duration_s + 10.0, **env_config}
        )
        env.reset(seed=config.seed)
    return env.unwrapped


def _populate_two_way(env, rng, density: float):
    """Urban two-way street: replace highway-env's five fast cars by a seeded stream each way.

    The ego starts 100 m down the 800 m street, so there is street (and traffic) behind it too.
    Nobody changes lanes (highway-env's MOBIL would overtake into the oncoming lane).
    """
    from highway_env.vehicle.behavior import IDMVehicle

    road = env.road
    own_lane = road.network.get_lane(("a", "b", 1))
    env.vehicle.position = own_lane.position(100.0, 0.0)
    road.vehicles = [env.vehicle]
    env.vehicle.enable_lane_change = False
    # Only the stretch the ego can meet within ~25 s (highway-env's neighbour search is
    # quadratic in the number of vehicles): its own lane from 70 m behind to ~330 m ahead, and
    # oncoming traffic up to ~600 m down the street (arc length along b -> a runs backwards).
    for lane_index, start, stop in ((("a", "b", 1), 30.0, 430.0), (("b", "a", 0), 100.0, 700.0)):
        lane = road.network.get_lane(lane_index)
        s = start + rng.uniform(0.0, 20.0)
        while s < stop:
            if lane_index[1] == "b" and abs(s - 100.0) < 12.0:  # leave room around the ego
                s += 12.0
                continue
            vehicle = IDMVehicle(road, lane.position(s, 0.0), heading=lane.heading_at(s), speed=rng.uniform(8.0, 13.0),
                                 enable_lane_change=False)
            vehicle.target_lane_index = lane_index
            vehicle.target_speed = rng.uniform(9.0, 14.0)
            road.vehicles.append(vehicle)
            s += rng.uniform(14.0, 45.0) / density


def _mirror_xy(xy):
    xy = np.asarray(xy, np.float64)
    return np.stack([xy[..., 0], -xy[..., 1]], -1)


def _mirror_pose(position, heading) -> list[float]:
    """highway-env ``(position, heading)`` -> world ``[x, y, yaw]`` (mirrored; yaw in (-pi, pi])."""
    x, y = _mirror_xy(position)
    return [float(x), float(y), float(np.angle(np.exp(-1j * heading)))]


def _sample_lane(lane, step_m: float = 1.0) -> LaneGeometry:
    length = float(min(lane.length, 20000.0))
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step_m)) + 1))
    width = np.array([lane.width_at(v) for v in s])
    center = np.array([lane.position(v, 0.0) for v in s])
    borders = np.stack([np.array([lane.position(v, side * w / 2) for v, w in zip(s, width)]) for side in (-1.0, 1.0)])
    heading = np.array([lane.heading_at(v) for v in s])
    return LaneGeometry(_mirror_xy(center), -heading, width, _mirror_xy(borders), tuple(int(t) for t in lane.line_types))


def true_runs(flags, min_length: int = 2) -> list[slice]:
    """Slices of the runs of consecutive True entries of ``flags`` ``(L,)`` (at least ``min_length`` long)."""
    runs, start = [], None
    for i, flag in enumerate(np.append(np.asarray(flags, bool), False)):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start >= min_length:
                runs.append(slice(start, i))
            start = None
    return runs


def clip_lane(lane: LaneGeometry, lo, hi) -> list[LaneGeometry]:
    """The runs of a lane's samples inside the box [lo, hi] (each with >= 2 samples)."""
    inside = np.all((lane.center >= lo) & (lane.center <= hi), axis=-1)
    return [LaneGeometry(lane.center[run], lane.heading[run], lane.width[run], lane.borders[:, run], lane.border_types)
            for run in true_runs(inside)]


def _receding(vehicle, ego, radius_m: float) -> bool:
    offset = vehicle.position - ego.position
    return bool(np.linalg.norm(offset) > radius_m and np.dot(offset, vehicle.velocity - ego.velocity) > 0)


def simulate_traffic(config: TrafficConfig, region_margin_m: float = 90.0, cull_radius_m: float = 300.0) -> TrafficRecord:
    """Simulate one traffic scene and record it (deterministic given the config).

    Vehicles farther than ``cull_radius_m`` from the ego and moving away from it are removed
    from the road (their tracks end); ``region_margin_m`` bounds the lane geometry kept around the ego's path.
    """
    with pristine_traffic_engine():
        return _simulate_traffic(config, region_margin_m, cull_radius_m)


def _simulate_traffic(config: TrafficConfig, region_margin_m: float, cull_radius_m: float) -> TrafficRecord:
    from highway_env.vehicle.behavior import IDMVehicle

    env = _make_env(config)
    road = env.road
    rng = np.random.default_rng([config.seed, 7])
    if config.scene_type == "urban":
        env.vehicle.speed, env.vehicle.target_speed = 11.0, 12.0
        _populate_two_way(env, rng, config.density)
    ego = IDMVehicle.create_from(env.vehicle)
    ego.enable_lane_change = config.scene_type != "urban"
    road.vehicles[road.vehicles.index(env.vehicle)] = ego
    ego.speed *= config.speed_factor
    ego.target_speed *= config.speed_factor

    ids: dict[int, int] = {}  # id(vehicle) -> track index
    sizes: list[tuple[str, float, float, float]] = []  # category, length, width, height

    def register(vehicle):
        if id(vehicle) in ids:
            return
        if rng.uniform() < config.truck_fraction:
            size = ("truck", rng.uniform(7.0, 11.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 4.0))
        else:
            size = ("car", rng.uniform(4.0, 5.2), rng.uniform(1.75, 2.0), rng.uniform(1.4, 1.9))
        # Per-instance sizes: highway-env's collision checks and IDM gaps then use them too.
        vehicle.LENGTH, vehicle.WIDTH = size[1], size[2]
        vehicle.diagonal = float(np.hypot(size[1], size[2]))
        vehicle.speed *= config.speed_factor
        if hasattr(vehicle, "target_speed"):
            vehicle.target_speed *= config.speed_factor * rng.uniform(0.85, 1.1)
        ids[id(vehicle)] = len(sizes)
        sizes.append(size)

    ego_dims = (4.6, 1.9, 1.7)
    ego.LENGTH, ego.WIDTH = ego_dims[0], ego_dims[1]
    steps: list[list[tuple[int, list[float], float]]] = []  # per frame: (track, world pose, speed)
    ego_boxes, ego_speeds = [], []
    dt = config.frame_interval_s / config.substeps
    ego_crashed = False
    for frame in range(config.num_frames):
        if frame > 0:
            for _ in range(config.substeps):
                road.act()
                road.step(dt)
            # The intersection keeps its traffic flowing with spawns and removals at the exits.
            if config.scene_type == "intersection":
                env._clear_vehicles()
                # Its spawn probability is per second; spawns are tried once per frame here.
                env._spawn_vehicle(spawn_probability=SCENE_TYPES["intersection"][1]["spawn_probability"] * config.frame_interval_s)
        # Vehicles far from the ego and getting farther will not come back into the lidar's
        # range; dropping them keeps highway-env's quadratic neighbour search small.
        road.vehicles = [v for v in road.vehicles if v is ego or not _receding(v, ego, cull_radius_m)]
        ego_crashed |= bool(ego.crashed)
        rows = []
        for vehicle in road.vehicles:
            if vehicle is ego:
                continue
            register(vehicle)
            rows.append((ids[id(vehicle)], _mirror_pose(vehicle.position, vehicle.heading), float(vehicle.speed)))
        steps.append(rows)
        ego_boxes.append([*_mirror_pose(ego.position, ego.heading), *ego_dims])
        ego_speeds.append(float(ego.speed))

    num_frames, num_tracks = config.num_frames, len(sizes)
    present = np.zeros((num_frames, num_tracks), bool)
    box = np.zeros((num_frames, num_tracks, 6))
    speed = np.zeros((num_frames, num_tracks))
    for t, rows in enumerate(steps):
        for n, pose, v in rows:
            present[t, n] = True
            box[t, n] = [*pose, *sizes[n][1:]]
            speed[t, n] = abs(v)
    ego_box = np.asarray(ego_boxes, np.float64)

    lo = ego_box[:, :2].min(0) - region_margin_m
    hi = ego_box[:, :2].max(0) + region_margin_m
    lanes = []
    for start in road.network.graph:
        for end in road.network.graph[start]:
            for lane in road.network.graph[start][end]:
                lanes.extend(clip_lane(_sample_lane(lane), lo, hi))
    return TrafficRecord(
        times=np.arange(num_frames) * config.frame_interval_s,
        ego_box=ego_box,
        ego_speed=np.asarray(ego_speeds),
        track_ids=np.arange(1, num_tracks + 1, dtype=np.int64),
        category=np.array([s[0] for s in sizes], dtype="<U16"),
        present=present,
        box=box,
        speed=speed,
        lanes=tuple(lanes),
        unusable=ego_crashed,
    )
