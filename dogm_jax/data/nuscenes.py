"""A native nuScenes reader: a `SceneSource` over ``<dataroot>/<version>/*.json`` (no devkit).

    source = NuScenesSource("/data/nuscenes", "v1.0-mini", split="mini_train")
    scene = source.load_scene("scene-0061")          # a dogm_jax.scene.Scene

What it reads (the public format; see ``shared/notes/nuscenes.md``):

- **Frames** every ``frame_interval_s`` (0.1 s) from a scene's first to its last keyframe, each
  the LIDAR_TOP sweep (keyframe or intermediate) nearest that time; a scene whose nearest sweep
  is farther than ``max_sweep_offset_s`` from some frame time fails, naming the gap.
- **Points**: ``.pcd.bin`` float32 ``(N, 5)`` (x, y, z, intensity, ring) in the lidar frame; the
  first three columns are kept. ``sensor_pose`` = global_from_ego(sweep time) @ ego_from_lidar;
  ``ego_pose`` = global_from_ego. The world frame is nuScenes' global frame.
- **Vehicles**: annotations exist at keyframes (2 Hz); between two keyframes a box is
  interpolated linearly (centre, size; yaw along the shorter arc) when the instance is annotated
  at both, else the nearer keyframe's annotation is used (an instance seen only at the later one
  appears half-way). Speed: central differences of the annotated centres; ``moving`` from the
  ``vehicle.moving`` / ``.parked`` / ``.stopped`` attribute of the nearer keyframe, else speed >
  0.5 m/s. Categories: `CATEGORY_MAP` (two-wheelers are the ``cyclist`` *objects*, not vehicles:
  a documented choice, the paper forecasts cars and larger).
- **Other objects**: every other mapped annotation as its box footprint (4 vertices).
- **Ego box**: the Renault Zoe of the nuScenes fleet (`EGO_SIZE`), its centre `EGO_CENTER_X`
  ahead of the ego origin (the rear axle).
- **Map**: ``maps/expansion/<location>.json``, cropped to the scene's ego trajectory plus
  ``map_margin_m``: drivable-area polygons (exteriors; holes are not represented), their
  exteriors as road edges, lane and road dividers, and lane centre lines sampled every 0.5 m
  from the ``arcline_path_3`` records (start pose, three L/S/R segments of one radius) with the
  heading of travel at each vertex.
- **Splits**: ``mini_train`` / ``mini_val`` (built in), ``all`` (every scene of the version), the
  official ``train`` / ``val`` (from nuscenes-devkit's split lists when it is importable:
  ``pip install --no-deps nuscenes-devkit``), or a JSON file ``{"<split>": [scene names]}``
  passed as ``splits_file``.

Extracting what a scene needs from the tables takes over a minute on v1.0-trainval; the result
(`SceneRecord` s, a few MB) is cached in ``cache_dir`` (default ``~/.cache/dogm_jax/nuscenes``)
as plain JSON (data only: reading a cache file never runs code), keyed by the SHA-256 of the
version's table files' contents, so a changed table is never served a stale index. A cache file
that does not parse as an index is rebuilt.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
from typing import Sequence

import numpy as np

from dogm_jax import geometry
from dogm_jax.checks import check_fields, text
from dogm_jax.data.schema import write_json_atomically
from dogm_jax.errors import DogmError
from dogm_jax.scene import Annotations, Frame, Objects, Scene, VectorMap

CATEGORY_MAP = {
    "vehicle.car": ("vehicle", "car"),
    "vehicle.truck": ("vehicle", "truck"),
    "vehicle.bus.bendy": ("vehicle", "bus"),
    "vehicle.bus.rigid": ("vehicle", "bus"),
    "vehicle.trailer": ("vehicle", "trailer"),
    "vehicle.construction": ("vehicle", "construction"),
    "vehicle.emergency.ambulance": ("vehicle", "emergency"),
    "vehicle.emergency.police": ("vehicle", "emergency"),
    "vehicle.bicycle": ("object", "cyclist"),
    "vehicle.motorcycle": ("object", "cyclist"),
    "human.pedestrian.adult": ("object", "pedestrian"),
    "human.pedestrian.child": ("object", "pedestrian"),
    "human.pedestrian.construction_worker": ("object", "pedestrian"),
    "human.pedestrian.police_officer": ("object", "pedestrian"),
    "human.pedestrian.personal_mobility": ("object", "pedestrian"),
    "human.pedestrian.stroller": ("object", "pedestrian"),
    "human.pedestrian.wheelchair": ("object", "pedestrian"),
    "movable_object.barrier": ("object", "barrier"),
    "movable_object.trafficcone": ("object", "traffic_cone"),
    "movable_object.pushable_pullable": ("object", "other"),
    "movable_object.debris": ("object", "other"),
    "static_object.bicycle_rack": ("object", "other"),
    "animal": ("object", "other"),
}
MINI_SPLITS = {
    "mini_train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
                   "scene-1100"),
    "mini_val": ("scene-0103", "scene-0916"),
}
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation", "instance",
          "category", "attribute", "log")
EGO_SIZE = (4.084, 1.730, 1.562)  # length, width, height (m)
EGO_CENTER_X = 1.3  # box centre ahead of the rear axle (m)
MOVING_SPEED_MPS = 0.5
CACHE_VERSION = 2  # 2: JSON, keyed by table contents


@dataclasses.dataclass(frozen=True)
class NuScenesConfig:
    """Where a dataset build finds nuScenes (`dogm_jax.data.build.BuildConfig.nuscenes`).

    dataroot: the folder with ``<version>/``, ``samples/``, ``sweeps/``, ``maps/``.
    train_split / val_split / test_split: split names (see `split_scene_names`; no test split
    when test_split is ""); splits_file: optional JSON of split lists; cache_dir: where the extracted index is cached ("" = the default).
    """

    dataroot: str = ""
    version: str = "v1.0-mini"
    train_split: str = "mini_train"
    val_split: str = "mini_val"
    test_split: str = ""
    splits_file: str = ""
    cache_dir: str = ""

    def __post_init__(self):
        check_fields(self, {"dataroot": text(), "version": text(nonempty=True), "train_split": text(nonempty=True),
                            "val_split": text(nonempty=True), "test_split": text(), "splits_file": text(), "cache_dir": text()})


class NuScenesError(DogmError):
    """A nuScenes folder is missing something the reader needs (the message names it)."""


# ----------------------------------------------------------------------------- geometry


def quaternion_matrix(q) -> np.ndarray:
    """``(3, 3)`` rotation of a unit quaternion ``[w, x, y, z]`` (nuScenes' order)."""
    q = np.asarray(q, np.float64)
    norm = np.linalg.norm(q) if q.shape == (4,) else 0.0
    if not np.isfinite(norm) or norm < 1e-9:
        raise NuScenesError(f"rotation {q.tolist()} is not a quaternion [w, x, y, z] of non-zero length")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def pose_matrix(translation, rotation) -> np.ndarray:
    """``(4, 4)`` transform from a translation ``[x, y, z]`` and a quaternion ``[w, x, y, z]``."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_matrix(rotation)
    pose[:3, 3] = translation
    return pose


def quaternion_yaw(q) -> float:
    """Heading (rotation about z) of a quaternion ``[w, x, y, z]``."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def arcline_points(path: dict, step_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Sample a lane's ``arcline_path_3`` record: ``(points (L, 2), headings (L,))``.

    The record: ``start_pose`` ``[x, y, yaw]``, ``shape`` (three letters of L = left turn, S =
    straight, R = right turn), ``radius`` and ``segment_length`` (three lengths, m).
    """
    x, y, yaw = (float(v) for v in path["start_pose"][:3])
    radius = float(path["radius"])
    points, headings = [(x, y)], [yaw]
    for letter, length in zip(path["shape"], path["segment_length"]):
        if letter not in "LSR":
            raise NuScenesError(f"arcline path shape {path['shape']!r}: segments are L, S or R")
        length = float(length)
        if length <= 0:
            continue
        n = max(int(math.ceil(length / step_m)), 1)
        ds = length / n
        turn = 0.0 if letter == "S" or radius <= 0 else (1.0 if letter == "L" else -1.0) / radius
        for _ in range(n):
            if turn == 0.0:
                x, y = x + ds * math.cos(yaw), y + ds * math.sin(yaw)
            else:  # exact arc of curvature `turn`
                new_yaw = yaw + turn * ds
                x += (math.sin(new_yaw) - math.sin(yaw)) / turn
                y -= (math.cos(new_yaw) - math.cos(yaw)) / turn
                yaw = new_yaw
            points.append((x, y))
            headings.append(yaw)
    return np.asarray(points), np.asarray(headings)


# ----------------------------------------------------------------------------- the index


@dataclasses.dataclass(frozen=True)
class SweepRecord:
    """One LIDAR_TOP sample_data record (keyframe or sweep) with its composed poses."""

    timestamp_us: int
    filename: str
    sensor_pose: np.ndarray  # (4, 4) lidar -> global
    ego_pose: np.ndarray  # (4, 4) ego -> global


@dataclasses.dataclass(frozen=True)
class BoxRecord:
    """One mapped annotation at a keyframe (global frame; metres, radians, m/s)."""

    instance: int  # instance index (stable over the version)
    kind: str  # "vehicle" or "object"
    category: str  # the dogm_jax class
    center: tuple[float, float]
    yaw: float
    size: tuple[float, float, float]  # length, width, height
    velocity: tuple[float, float]  # m/s, central differences of the annotations
    moving: bool | None  # from the attribute; None when it has none


@dataclasses.dataclass(frozen=True)
class SceneRecord:
    """What the reader extracts from the tables for one scene."""

    name: str
    location: str
    sweeps: tuple[SweepRecord, ...]  # LIDAR_TOP, time order
    keyframe_us: tuple[int, ...]
    keyframe_boxes: tuple[tuple[BoxRecord, ...], ...]


def _table_dir(dataroot, version) -> pathlib.Path:
    root = pathlib.Path(dataroot)
    if not root.is_dir():
        raise NuScenesError(f"nuScenes dataroot {root} is not a folder; set NUSCENES_DATAROOT (which "
                            f"experiments/configs/nuscenes.py reads) or --set data.nuscenes.dataroot=DIR to the folder that "
                            f"holds {version}/, samples/, sweeps/ and maps/")
    tables = root / version
    if not tables.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise NuScenesError(f"no version folder {tables}; {root} has {found or 'no v1.0-* folders'} "
                            f"(version is e.g. 'v1.0-mini' or 'v1.0-trainval')")
    return tables


def load_tables(dataroot, version) -> dict[str, list[dict]]:
    """The JSON tables the reader needs, each a list of records."""
    tables = _table_dir(dataroot, version)
    out = {}
    for name in TABLES:
        path = tables / f"{name}.json"
        if not path.is_file():
            raise NuScenesError(f"{path} is missing: a nuScenes version folder holds {', '.join(t + '.json' for t in TABLES)}")
        try:
            out[name] = json.loads(path.read_text())
        except ValueError as error:
            raise NuScenesError(f"{path} is not valid JSON ({error})") from None
    return out


class _Table(dict):
    """A table's records by token; a token no record has is named in the error, with its table."""

    def __init__(self, name: str, records: list[dict]):
        super().__init__((r["token"], r) for r in records)
        self.name = name

    def __missing__(self, token):
        raise NuScenesError(f"{self.name}.json has no record with token {token!r}, yet another table refers to it "
                            "(tables of different versions mixed, or a truncated download?)")


def build_index(tables: dict[str, list[dict]]) -> dict[str, SceneRecord]:
    """Extract every scene's sweeps, poses and keyframe boxes from the tables."""
    by_token = {name: _Table(name, records) for name, records in tables.items()}
    lidar_sensors = {t for t, r in by_token["sensor"].items() if r["channel"] == "LIDAR_TOP"}
    lidar_calibrations = {t for t, r in by_token["calibrated_sensor"].items() if r["sensor_token"] in lidar_sensors}
    instance_index = {t: i for i, t in enumerate(r["token"] for r in tables["instance"])}
    attributes = {t: r["name"] for t, r in by_token["attribute"].items()}
    annotations_of: dict[str, list[dict]] = {}
    for ann in tables["sample_annotation"]:
        annotations_of.setdefault(ann["sample_token"], []).append(ann)
    lidar_of_sample: dict[str, dict] = {}
    for sd in tables["sample_data"]:
        if sd["calibrated_sensor_token"] in lidar_calibrations and sd["is_key_frame"]:
            lidar_of_sample[sd["sample_token"]] = sd
    samples = by_token["sample"]

    def pose(sd):
        calib = by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]
        ego = by_token["ego_pose"][sd["ego_pose_token"]]
        try:
            global_from_ego = pose_matrix(ego["translation"], ego["rotation"])
            return global_from_ego @ pose_matrix(calib["translation"], calib["rotation"]), global_from_ego
        except NuScenesError as error:
            raise NuScenesError(f"sample_data {sd['token']} (ego_pose {ego['token']}, calibrated_sensor "
                                f"{calib['token']}): {error}") from None

    index = {}
    for scene in tables["scene"]:
        keyframes, token = [], scene["first_sample_token"]
        while token:
            keyframes.append(samples[token])
            token = samples[token]["next"]
        first = lidar_of_sample.get(keyframes[0]["token"])
        if first is None:
            raise NuScenesError(f"scene {scene['name']}: its first keyframe has no LIDAR_TOP sample_data record")
        sweeps, sd = [], first
        last_us = keyframes[-1]["timestamp"]
        while sd is not None and sd["timestamp"] <= last_us:
            sensor_pose, ego_pose = pose(sd)
            sweeps.append(SweepRecord(int(sd["timestamp"]), sd["filename"], sensor_pose, ego_pose))
            sd = by_token["sample_data"].get(sd["next"]) if sd["next"] else None
        boxes = [_keyframe_boxes(annotations_of.get(k["token"], []), by_token, instance_index, attributes) for k in keyframes]
        location = by_token["log"][scene["log_token"]]["location"]
        index[scene["name"]] = SceneRecord(scene["name"], location, tuple(sweeps), tuple(int(k["timestamp"]) for k in keyframes),
                                           tuple(boxes))
    return index


def _keyframe_boxes(annotations, by_token, instance_index, attributes) -> tuple[BoxRecord, ...]:
    boxes = []
    for ann in annotations:
        category = by_token["category"][by_token["instance"][ann["instance_token"]]["category_token"]]["name"]
        mapped = CATEGORY_MAP.get(category)
        if mapped is None:
            continue
        names = {attributes[a] for a in ann["attribute_tokens"]}
        moving = True if "vehicle.moving" in names else False if names & {"vehicle.parked", "vehicle.stopped"} else None
        width, length, height = (float(v) for v in ann["size"])  # nuScenes order: w, l, h
        center = (float(ann["translation"][0]), float(ann["translation"][1]))
        velocity = _velocity(ann, by_token["sample_annotation"], by_token["sample"])
        boxes.append(BoxRecord(instance_index[ann["instance_token"]], mapped[0], mapped[1], center,
                               quaternion_yaw(ann["rotation"]), (length, width, height), velocity, moving))
    return tuple(boxes)


def _velocity(ann, annotations, samples) -> tuple[float, float]:
    """Central (or one-sided) difference of an annotation's centre with its prev / next."""
    before = annotations.get(ann["prev"]) if ann["prev"] else None
    after = annotations.get(ann["next"]) if ann["next"] else None
    a, b = before or ann, after or ann
    dt = (samples[b["sample_token"]]["timestamp"] - samples[a["sample_token"]]["timestamp"]) * 1e-6
    if a is b or dt <= 0:
        return (0.0, 0.0)
    return ((b["translation"][0] - a["translation"][0]) / dt, (b["translation"][1] - a["translation"][1]) / dt)


def _cache_key(dataroot, version) -> str:
    """SHA-256 of the cache format and the contents of the version's table files."""
    tables = _table_dir(dataroot, version)
    digest = hashlib.sha256(json.dumps([CACHE_VERSION, version]).encode())
    for name in TABLES:
        path = tables / f"{name}.json"
        if path.is_file():
            digest.update(name.encode())
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 22), b""):
                    digest.update(block)
    return digest.hexdigest()[:32]


def _index_to_json(index: dict[str, SceneRecord]) -> dict:
    def sweep(r: SweepRecord):
        return [r.timestamp_us, r.filename, r.sensor_pose.tolist(), r.ego_pose.tolist()]

    def box(b: BoxRecord):
        return [b.instance, b.kind, b.category, list(b.center), b.yaw, list(b.size), list(b.velocity), b.moving]

    return {"format": CACHE_VERSION, "scenes": [
        {"name": r.name, "location": r.location, "sweeps": [sweep(w) for w in r.sweeps], "keyframe_us": list(r.keyframe_us),
         "keyframe_boxes": [[box(b) for b in boxes] for boxes in r.keyframe_boxes]} for r in index.values()]}


def _index_from_json(data: dict) -> dict[str, SceneRecord]:
    """The index of `_index_to_json`'s output; raises ValueError / KeyError / TypeError if it is not one."""
    if not isinstance(data, dict) or data.get("format") != CACHE_VERSION:
        raise ValueError("not a nuScenes index cache of this format")
    index = {}
    for r in data["scenes"]:
        sweeps = tuple(SweepRecord(int(t), str(f), np.asarray(sp, np.float64).reshape(4, 4), np.asarray(ep, np.float64).reshape(4, 4))
                       for t, f, sp, ep in r["sweeps"])
        boxes = tuple(tuple(BoxRecord(int(i), str(k), str(c), (float(ce[0]), float(ce[1])), float(y), tuple(map(float, sz)),
                                      (float(v[0]), float(v[1])), None if m is None else bool(m))
                            for i, k, c, ce, y, sz, v, m in frame) for frame in r["keyframe_boxes"])
        index[str(r["name"])] = SceneRecord(str(r["name"]), str(r["location"]), sweeps, tuple(int(t) for t in r["keyframe_us"]), boxes)
    return index


def cached_index(dataroot, version, cache_dir=None) -> dict[str, SceneRecord]:
    """`build_index` of the version's tables, cached as JSON (see the module docstring)."""
    directory = pathlib.Path(cache_dir or os.path.expanduser("~/.cache/dogm_jax/nuscenes"))
    path = directory / f"{version}-{_cache_key(dataroot, version)}.json"
    if path.is_file():
        try:
            return _index_from_json(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError, IndexError):
            pass  # damaged or foreign: rebuilt and rewritten below
    index = build_index(load_tables(dataroot, version))
    directory.mkdir(parents=True, exist_ok=True)
    write_json_atomically(path, _index_to_json(index))
    return index


# ----------------------------------------------------------------------------- the map


def load_map(dataroot, location: str) -> dict:
    """The expansion map of a location (the raw JSON)."""
    path = pathlib.Path(dataroot) / "maps" / "expansion" / f"{location}.json"
    if not path.is_file():
        raise NuScenesError(f"{path} is missing: the vector maps come with the nuScenes map expansion "
                            f"(maps/expansion/<location>.json, v1.3 or later)")
    return json.loads(path.read_text())


def vector_map(raw: dict, bounds: tuple[float, float, float, float], step_m: float = 0.5) -> VectorMap:
    """The `VectorMap` of the map elements whose bounding box meets ``bounds`` (x0, y0, x1, y1)."""
    nodes = {n["token"]: (n["x"], n["y"]) for n in raw.get("node", [])}
    polygons = {p["token"]: p for p in raw.get("polygon", [])}
    lines = {ln["token"]: ln for ln in raw.get("line", [])}
    x0, y0, x1, y1 = bounds

    def near(points):
        return (len(points) > 0 and points[:, 0].max() >= x0 and points[:, 0].min() <= x1
                and points[:, 1].max() >= y0 and points[:, 1].min() <= y1)

    def polygon_points(token):
        return np.asarray([nodes[n] for n in polygons[token]["exterior_node_tokens"]], np.float64)

    def line_points(token):
        return np.asarray([nodes[n] for n in lines[token]["node_tokens"]], np.float64)

    drivable = [polygon_points(t) for area in raw.get("drivable_area", []) for t in area["polygon_tokens"]]
    drivable = [p for p in drivable if len(p) >= 3 and near(p)]
    edges = [np.vstack([p, p[:1]]) for p in drivable]
    dividers = [line_points(r["line_token"]) for layer in ("lane_divider", "road_divider") for r in raw.get(layer, [])]
    dividers = [d for d in dividers if len(d) >= 2 and near(d)]
    centerlines, headings = [], []
    for paths in raw.get("arcline_path_3", {}).values():
        for path in paths:
            points, heading = arcline_points(path, step_m)
            if len(points) >= 2 and near(points):
                centerlines.append(points)
                headings.append(heading)
    return VectorMap(tuple(drivable), tuple(centerlines), tuple(headings), tuple(dividers), tuple(edges))


# ----------------------------------------------------------------------------- frames


def read_points(dataroot, filename: str) -> np.ndarray:
    """``(N, 3)`` float32 lidar points of a ``.pcd.bin`` file (5 float32 per point)."""
    path = pathlib.Path(dataroot) / filename
    if not path.is_file():
        raise NuScenesError(f"lidar file {path} is missing (sample_data lists it; are the samples/ and sweeps/ folders "
                            f"of this version unpacked under {dataroot}?)")
    size = path.stat().st_size
    if size == 0 or size % 20:
        raise NuScenesError(f"{path} has {size} bytes: a .pcd.bin holds 5 float32 (x, y, z, intensity, ring) = 20 bytes "
                            "per point and at least one point (a truncated or damaged download?)")
    raw = np.fromfile(path, np.float32)
    return raw.reshape(-1, 5)[:, :3].copy()


def interpolate_boxes(record: SceneRecord, time_us: float) -> list[BoxRecord]:
    """The scene's boxes at ``time_us`` (see the module docstring for the rule)."""
    times = record.keyframe_us
    j = int(np.clip(np.searchsorted(times, time_us, side="right") - 1, 0, len(times) - 1))
    if j == len(times) - 1 or time_us <= times[0]:
        return list(record.keyframe_boxes[j])
    a = (time_us - times[j]) / (times[j + 1] - times[j])
    before = {b.instance: b for b in record.keyframe_boxes[j]}
    after = {b.instance: b for b in record.keyframe_boxes[j + 1]}
    out = []
    for instance in sorted(set(before) | set(after)):
        p, q = before.get(instance), after.get(instance)
        if p is not None and q is not None:
            mix = lambda u, v: tuple((1 - a) * np.asarray(u) + a * np.asarray(v))
            yaw = p.yaw + a * math.remainder(q.yaw - p.yaw, 2 * math.pi)
            out.append(dataclasses.replace(p, center=mix(p.center, q.center), yaw=yaw, size=mix(p.size, q.size),
                                           velocity=mix(p.velocity, q.velocity), moving=p.moving if a < 0.5 else q.moving))
        elif p is not None and a < 0.5:
            out.append(p)
        elif q is not None and a >= 0.5:
            out.append(q)
    return out


def _annotations(boxes: list[BoxRecord]) -> tuple[Annotations, Objects]:
    vehicles = [b for b in boxes if b.kind == "vehicle"]
    others = [b for b in boxes if b.kind == "object"]
    if vehicles:
        speed = np.array([math.hypot(*b.velocity) for b in vehicles])
        moving = np.array([b.moving if b.moving is not None else s > MOVING_SPEED_MPS for b, s in zip(vehicles, speed)])
        annotations = Annotations(np.array([b.instance for b in vehicles], np.int64), np.array([b.category for b in vehicles]),
                                  np.array([[*b.center, b.yaw, *b.size] for b in vehicles], np.float64), speed, moving)
    else:
        annotations = Annotations.empty()
    if not others:
        return annotations, Objects.empty()
    boxes6 = np.array([[*b.center, b.yaw, *b.size] for b in others], np.float64)
    footprints = geometry.box_corners(boxes6, xp=np)
    return annotations, Objects(np.array([b.category for b in others]), footprints, boxes6[:, 5],
                                np.full((len(others),), 4, np.int64))


def ego_box(ego_pose) -> np.ndarray:
    """``(6,)`` the ego's box in the world from its ``(4, 4)`` pose."""
    center = ego_pose[:3, :3] @ np.array([EGO_CENTER_X, 0.0, 0.0]) + ego_pose[:3, 3]
    yaw = math.atan2(ego_pose[1, 0], ego_pose[0, 0])
    return np.array([center[0], center[1], yaw, *EGO_SIZE])


class NuScenesFrames(Sequence):
    """A scene's frames, read lazily (one ``.pcd.bin`` per access)."""

    def __init__(self, dataroot, record: SceneRecord, frame_times_us: np.ndarray, sweep_index: np.ndarray):
        self.dataroot, self.record = dataroot, record
        self.frame_times_us, self.sweep_index = frame_times_us, sweep_index

    def __len__(self) -> int:
        return len(self.frame_times_us)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        sweep = self.record.sweeps[int(self.sweep_index[i])]
        points = read_points(self.dataroot, sweep.filename)
        vehicles, objects = _annotations(interpolate_boxes(self.record, float(sweep.timestamp_us)))
        return Frame(timestamp_s=(sweep.timestamp_us - self.record.keyframe_us[0]) * 1e-6, points=points,
                     mask=np.ones((len(points),), bool), sensor_pose=sweep.sensor_pose, ego_pose=sweep.ego_pose,
                     ego_box=ego_box(sweep.ego_pose), vehicles=vehicles, objects=objects)


class NuScenesSource:
    """The scenes of a nuScenes version (or one split of it) as a `SceneSource`."""

    def __init__(self, dataroot, version: str = "v1.0-mini", split: str = "all", splits_file: str | None = None,
                 cache_dir: str | None = None, frame_interval_s: float = 0.1, max_sweep_offset_s: float = 0.05,
                 map_margin_m: float = 80.0):
        if frame_interval_s <= 0 or max_sweep_offset_s <= 0 or map_margin_m < 0:
            raise ValueError("NuScenesSource needs frame_interval_s > 0, max_sweep_offset_s > 0 and map_margin_m >= 0")
        self.dataroot, self.version = str(dataroot), version
        self.frame_interval_s, self.max_sweep_offset_s, self.map_margin_m = frame_interval_s, max_sweep_offset_s, map_margin_m
        self.index = cached_index(dataroot, version, cache_dir)
        self._names = split_scene_names(split, list(self.index), splits_file)
        self._maps: dict[str, dict] = {}

    def scene_names(self) -> list[str]:
        return list(self._names)

    def frame_schedule(self, record: SceneRecord) -> tuple[np.ndarray, np.ndarray]:
        """``(frame times (T,) µs, sweep index (T,))``: the sweep nearest every frame time."""
        start, end = record.keyframe_us[0], record.keyframe_us[-1]
        step = self.frame_interval_s * 1e6
        times = start + step * np.arange(int(math.floor((end - start) / step + 1e-9)) + 1)
        sweep_us = np.array([s.timestamp_us for s in record.sweeps], np.float64)
        if len(sweep_us) == 0:
            raise NuScenesError(f"scene {record.name} has no LIDAR_TOP sweeps")
        right = np.clip(np.searchsorted(sweep_us, times), 0, len(sweep_us) - 1)
        left = np.clip(right - 1, 0, len(sweep_us) - 1)
        nearest = np.where(np.abs(sweep_us[left] - times) <= np.abs(sweep_us[right] - times), left, right)
        offset = np.abs(sweep_us[nearest] - times) * 1e-6
        if offset.max() > self.max_sweep_offset_s:
            k = int(np.argmax(offset))
            raise NuScenesError(f"scene {record.name}: no LIDAR_TOP sweep within {self.max_sweep_offset_s} s of frame "
                                f"{k} (t = {(times[k] - start) * 1e-6:.2f} s; nearest {offset[k]:.3f} s away): sweeps are "
                                f"missing from sample_data or sweeps/; raise max_sweep_offset_s to accept the gap")
        if len(np.unique(nearest)) != len(nearest):
            raise NuScenesError(f"scene {record.name}: two frames share a sweep (sweeps are sparser than "
                                f"frame_interval_s = {self.frame_interval_s} s)")
        return times, nearest

    def load_scene(self, name: str) -> Scene:
        if name not in self.index:
            raise KeyError(f"no scene {name!r} in {self.dataroot}/{self.version}; it has {sorted(self.index)[:5]} ...")
        record = self.index[name]
        times, sweep_index = self.frame_schedule(record)
        if record.location not in self._maps:
            self._maps[record.location] = load_map(self.dataroot, record.location)
        xy = np.array([s.ego_pose[:2, 3] for s in record.sweeps])
        m = self.map_margin_m
        bounds = (xy[:, 0].min() - m, xy[:, 1].min() - m, xy[:, 0].max() + m, xy[:, 1].max() + m)
        return Scene(name, NuScenesFrames(self.dataroot, record, times, sweep_index),
                     vector_map(self._maps[record.location], bounds), self.frame_interval_s)


def split_scene_names(split: str, available: list[str], splits_file: str | None = None) -> list[str]:
    """Scene names of ``split`` (in the order of the version's scene table), see the module docstring."""
    if split == "all":
        return list(available)
    if splits_file:
        path = pathlib.Path(splits_file)
        if not path.is_file():
            raise NuScenesError(f"splits_file {path} not found")
        lists = json.loads(path.read_text())
        if split not in lists:
            raise NuScenesError(f"{path} has no split {split!r}; it has {sorted(lists)}")
        wanted = lists[split]
    elif split in MINI_SPLITS:
        wanted = MINI_SPLITS[split]
    else:
        try:
            from nuscenes.utils.splits import create_splits_scenes  # the official lists, if the devkit is there
        except ImportError:
            raise NuScenesError(f"split {split!r} needs the official scene lists: install them with "
                                "`pip install --no-deps nuscenes-devkit`, or pass splits_file (JSON "
                                "{split: [scene names]}); built in: 'all', 'mini_train', 'mini_val'") from None
        lists = create_splits_scenes()
        if split not in lists:
            raise NuScenesError(f"unknown split {split!r}; nuscenes-devkit has {sorted(lists)}")
        wanted = lists[split]
    missing = sorted(set(wanted) - set(available))
    if missing:
        raise NuScenesError(f"split {split!r} names {len(missing)} scenes this version does not have, e.g. {missing[:3]}; "
                            "is it the right version (v1.0-mini / v1.0-trainval)?")
    return [name for name in available if name in set(wanted)]
