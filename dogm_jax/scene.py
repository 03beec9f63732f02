"""The scene-source contract: what every data source (simulator, nuScenes) hands the pipeline.

A *source* is a collection of named scenes. A `Scene` is a time-ordered sequence of `Frame` s
plus the scene's vector map. Everything is NumPy and in one right-handed *world* frame per
scene (x, y on the ground plane, z up, metres, radians, yaw counter-clockwise from +x);
the dataset pipeline turns it into each sequence's allo-centric grid frame.

Per frame:

- ``timestamp_s``: seconds from the scene start (strictly increasing over frames).
- ``points`` ``(P, 3)`` float32 lidar points in the **sensor** frame and ``mask`` ``(P,)`` bool
  (True = a real return). P may differ between frames; the pipeline pads to its static size.
- ``sensor_pose`` ``(4, 4)`` float64: sensor -> world (as nuScenes' calibrated sensor composed
  with the ego pose). ``ego_pose`` ``(4, 4)`` float64: ego -> world, ego origin on the ground.
- ``ego_box`` ``(6,)`` the ego vehicle's box, columns as in `Boxes`.
- ``vehicles``: the annotated vehicles (`Annotations`).
- ``objects``: other annotated things (`Objects`): pedestrians, barriers, poles, vegetation,
  buildings; class names from `OBJECT_CLASSES`.

Boxes are ``(cx, cy, yaw, length, width, height)`` in the world: centre on the ground plane,
length along the heading. Categories are plain strings (`VEHICLE_CLASSES`, `OBJECT_CLASSES`).

The map (`VectorMap`) holds polygons and polylines in the world frame: drivable area polygons
(simple polygons, either orientation), lane centre lines (with the heading of travel at each
vertex), lane dividers and road edges.

`validate_scene` / `validate_frame` check all of this at the boundary and name what is wrong.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np

VEHICLE_CLASSES = ("car", "truck", "bus", "trailer", "construction", "emergency")
OBJECT_CLASSES = ("pedestrian", "cyclist", "barrier", "traffic_cone", "pole", "vegetation", "building", "other")


@dataclasses.dataclass(frozen=True)
class Annotations:
    """K annotated vehicles of one frame.

    instance_id: ``(K,)`` int64, stable over the scene (the same vehicle keeps its id).
    category: ``(K,)`` str, one of `VEHICLE_CLASSES`.
    box: ``(K, 6)`` float64 ``(cx, cy, yaw, length, width, height)``, world frame.
    speed: ``(K,)`` float64 m/s (ground speed, >= 0).
    moving: ``(K,)`` bool: the vehicle is in motion (False: parked or stopped).
    """

    instance_id: np.ndarray
    category: np.ndarray
    box: np.ndarray
    speed: np.ndarray
    moving: np.ndarray

    @staticmethod
    def empty() -> "Annotations":
        return Annotations(np.zeros((0,), np.int64), np.zeros((0,), "<U16"), np.zeros((0, 6)),
                           np.zeros((0,)), np.zeros((0,), bool))

    def __len__(self) -> int:
        return int(self.instance_id.shape[0])


@dataclasses.dataclass(frozen=True)
class Objects:
    """M other (non-vehicle) objects of one frame.

    category: ``(M,)`` str, one of `OBJECT_CLASSES`.
    footprint: ``(M, V, 2)`` float64 polygon vertices in the world (padded: vertices beyond
      ``num_vertices[m]`` repeat the last one). height: ``(M,)`` metres.
    num_vertices: ``(M,)`` int, >= 3.
    """

    category: np.ndarray
    footprint: np.ndarray
    height: np.ndarray
    num_vertices: np.ndarray

    @staticmethod
    def empty() -> "Objects":
        return Objects(np.zeros((0,), "<U16"), np.zeros((0, 4, 2)), np.zeros((0,)), np.zeros((0,), np.int64))

    def __len__(self) -> int:
        return int(self.category.shape[0])


@dataclasses.dataclass(frozen=True)
class Frame:
    """One lidar sweep with its poses and annotations (see the module docstring)."""

    timestamp_s: float
    points: np.ndarray
    mask: np.ndarray
    sensor_pose: np.ndarray
    ego_pose: np.ndarray
    ego_box: np.ndarray
    vehicles: Annotations
    objects: Objects


@dataclasses.dataclass(frozen=True)
class VectorMap:
    """Map layers of a scene, world frame.

    drivable_area: polygons, each ``(V, 2)``.
    lane_centerlines: polylines, each ``(L, 2)``; lane_headings: matching ``(L,)`` radians, the
      direction of travel at each vertex.
    lane_dividers: polylines between lanes (dashed or solid); road_edges: polylines at the
      border of the drivable area (kerbs).
    """

    drivable_area: tuple[np.ndarray, ...]
    lane_centerlines: tuple[np.ndarray, ...]
    lane_headings: tuple[np.ndarray, ...]
    lane_dividers: tuple[np.ndarray, ...]
    road_edges: tuple[np.ndarray, ...]


@dataclasses.dataclass(frozen=True)
class Scene:
    """A scene: frames in time order (``frames`` may be a lazy sequence) and its map."""

    name: str
    frames: Sequence[Frame]
    map: VectorMap
    frame_interval_s: float  # nominal time between frames (0.1 s for both sources)

    def __len__(self) -> int:
        return len(self.frames)


class SceneSource(Protocol):
    """A data source: names its scenes and loads one by name."""

    def scene_names(self) -> Sequence[str]:
        """The names of the scenes this source holds, in a fixed order."""
        ...

    def load_scene(self, name: str) -> Scene:
        """The scene called ``name``; raises `KeyError` naming the available ones otherwise."""
        ...


def _check(condition: bool, where: str, message: str):
    if not condition:
        raise ValueError(f"{where}: {message}")


def _check_pose(pose, where: str):
    pose = np.asarray(pose)
    _check(pose.shape == (4, 4), where, f"must be a (4, 4) transform, got shape {pose.shape}")
    _check(bool(np.all(np.isfinite(pose))), where, "contains NaN/inf")
    _check(np.allclose(pose[3], [0, 0, 0, 1]), where, "last row must be [0, 0, 0, 1]")
    rotation = pose[:3, :3]
    _check(np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4), where, "rotation part is not orthonormal")


def _check_boxes(box, count, where: str):
    _check(box.shape == (count, 6), where, f"must be ({count}, 6) (cx, cy, yaw, length, width, height), got {box.shape}")
    _check(bool(np.all(np.isfinite(box))), where, "contains NaN/inf")
    _check(bool(np.all(box[:, 3:6] > 0)), where, "length, width and height must be > 0")


def validate_frame(frame: Frame, where: str = "frame") -> None:
    """Raise `ValueError` naming the field if ``frame`` breaks the contract."""
    points, mask = np.asarray(frame.points), np.asarray(frame.mask)
    _check(points.ndim == 2 and points.shape[1] == 3, f"{where}.points", f"must be (P, 3), got {points.shape}")
    _check(mask.shape == (points.shape[0],) and mask.dtype == bool, f"{where}.mask",
           f"must be a ({points.shape[0]},) bool array, got {mask.shape} {mask.dtype}")
    _check(np.isfinite(frame.timestamp_s), f"{where}.timestamp_s", "must be finite")
    _check_pose(frame.sensor_pose, f"{where}.sensor_pose")
    _check_pose(frame.ego_pose, f"{where}.ego_pose")
    _check_boxes(np.asarray(frame.ego_box).reshape(1, -1), 1, f"{where}.ego_box")
    v = frame.vehicles
    k = len(v)
    _check_boxes(np.asarray(v.box), k, f"{where}.vehicles.box")
    for name in ("category", "speed", "moving"):
        _check(np.shape(getattr(v, name)) == (k,), f"{where}.vehicles.{name}", f"must have shape ({k},)")
    _check(len(np.unique(v.instance_id)) == k, f"{where}.vehicles.instance_id", "ids must be unique within a frame")
    unknown = set(np.asarray(v.category).tolist()) - set(VEHICLE_CLASSES)
    _check(not unknown, f"{where}.vehicles.category", f"unknown classes {sorted(unknown)}; use {VEHICLE_CLASSES}")
    o = frame.objects
    m = len(o)
    fp = np.asarray(o.footprint)
    _check(fp.ndim == 3 and fp.shape[0] == m and fp.shape[2] == 2, f"{where}.objects.footprint",
           f"must be ({m}, V, 2), got {fp.shape}")
    _check(np.shape(o.height) == (m,) and np.shape(o.num_vertices) == (m,), f"{where}.objects",
           "height and num_vertices must have one entry per object")
    _check(bool(np.all(np.asarray(o.num_vertices) >= 3)), f"{where}.objects.num_vertices", "polygons need >= 3 vertices")
    unknown = set(np.asarray(o.category).tolist()) - set(OBJECT_CLASSES)
    _check(not unknown, f"{where}.objects.category", f"unknown classes {sorted(unknown)}; use {OBJECT_CLASSES}")


def validate_map(vector_map: VectorMap, where: str = "map") -> None:
    """Raise `ValueError` naming the layer if the map breaks the contract."""
    for layer, min_vertices in (("drivable_area", 3), ("lane_centerlines", 2), ("lane_dividers", 2), ("road_edges", 2)):
        for i, line in enumerate(getattr(vector_map, layer)):
            line = np.asarray(line)
            _check(line.ndim == 2 and line.shape[1] == 2 and line.shape[0] >= min_vertices, f"{where}.{layer}[{i}]",
                   f"must be (L >= {min_vertices}, 2), got {line.shape}")
            _check(bool(np.all(np.isfinite(line))), f"{where}.{layer}[{i}]", "contains NaN/inf")
    _check(len(vector_map.lane_headings) == len(vector_map.lane_centerlines), f"{where}.lane_headings",
           "needs one heading array per centre line")
    for i, (line, heading) in enumerate(zip(vector_map.lane_centerlines, vector_map.lane_headings)):
        _check(np.shape(heading) == (len(line),), f"{where}.lane_headings[{i}]", f"must have shape ({len(line)},)")


def validate_scene(scene: Scene, check_frames: bool = True) -> None:
    """Check a scene: its map, the frame timing and (optionally, loading them) every frame."""
    validate_map(scene.map, f"scene {scene.name!r}.map")
    _check(len(scene.frames) > 0, f"scene {scene.name!r}", "has no frames")
    _check(scene.frame_interval_s > 0, f"scene {scene.name!r}.frame_interval_s", "must be > 0")
    if check_frames:
        previous = -np.inf
        for i, frame in enumerate(scene.frames):
            validate_frame(frame, f"scene {scene.name!r}.frames[{i}]")
            _check(frame.timestamp_s > previous, f"scene {scene.name!r}.frames[{i}].timestamp_s",
                   "timestamps must increase strictly")
            previous = frame.timestamp_s
