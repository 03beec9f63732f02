"""The static world beside the road, and the vector map, built from the lane geometry.

From the lanes of a traffic scene (`dogm_jax.sim.traffic.LaneGeometry`, world frame) this builds:

- the map layers: drivable area (lane strips, plus parking strips on urban streets), lane
  centre lines with headings, lane dividers (striped / continuous lines between lanes) and road
  edges (the kerb: where the drivable area ends);
- the static world, placed outward from the road edges in bands:

  ======================  ==================================  =================================
  band (from the edge)    urban streets                       highways
  ======================  ==================================  =================================
  0 - 2.4 m               parking strip: parked cars          (hard shoulder)
  kerb + 0.35 - 0.65 m    poles                               barriers at edge + 1.0 m
  kerb + 1.3 - 1.9 m      pedestrians walking along it        poles at edge + 2.5 m
  kerb + 2.1 - 3.9 m      trees                               vegetation at edge + 4 - 12 m
  kerb + 4.5 m and on     buildings                           sparse buildings from edge + 15 m
  ======================  ==================================  =================================

Every placement is checked against a raster of the lanes and of what is already placed, so
nothing overlaps at spawn and nothing static stands on a lane (curves, junctions and facing
roads included). All randomness comes from the ``rng`` argument.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dogm_jax import geometry
from dogm_jax.checks import check_fields, flag, number
from dogm_jax.geometry import polygon_cells
from dogm_jax.grid import GridSpec
from dogm_jax.scene import VectorMap
from dogm_jax.sim.traffic import LaneGeometry, true_runs

_MAX_VERTICES = 8


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Clutter and parking of one scene (the simulator draws these per seed).

    urban: streets (parking, sidewalks, pedestrians, buildings) rather than a highway.
    parking_probability: chance that a parking slot holds a car.
    pedestrians_per_100m: pedestrians per 100 m of sidewalk.
    clutter: multiplies the density of poles, trees and vegetation.
    building_probability: chance of a building in each building slot.
    """

    urban: bool = True
    parking_probability: float = 0.6
    pedestrians_per_100m: float = 2.0
    clutter: float = 1.0
    building_probability: float = 0.8

    def __post_init__(self):
        check_fields(self, {"urban": flag(), "parking_probability": number(0, 1), "pedestrians_per_100m": number(0),
                            "clutter": number(0), "building_probability": number(0, 1)})


@dataclasses.dataclass(frozen=True)
class StaticObjects:
    """M static non-vehicle objects: category ``(M,)``, footprint ``(M, 8, 2)`` (padded by
    repeating the last vertex), num_vertices ``(M,)``, height ``(M,)``."""

    category: np.ndarray
    footprint: np.ndarray
    num_vertices: np.ndarray
    height: np.ndarray


@dataclasses.dataclass(frozen=True)
class Pedestrians:
    """Q pedestrians walking to and fro along sidewalk polylines at constant speed.

    paths: polylines ``(L, 2)``; path: ``(Q,)`` index into paths; start: ``(Q,)`` arc length at
    t = 0; speed: ``(Q,)`` m/s (sign = initial direction); size: ``(Q, 3)`` length, width, height.
    """

    paths: tuple[np.ndarray, ...]
    path: np.ndarray
    start: np.ndarray
    speed: np.ndarray
    size: np.ndarray

    def boxes_at(self, t: float) -> np.ndarray:
        """Boxes ``(Q, 6)`` ``(cx, cy, yaw, length, width, height)`` at time ``t``."""
        boxes = np.zeros((len(self.path), 6))
        for q, (p, s0, v) in enumerate(zip(self.path, self.start, self.speed)):
            line = self.paths[p]
            arc = _arc_length(line)
            seg = np.diff(arc)
            total = arc[-1]
            # Walk to the end, turn, walk back: a triangle wave in arc length. On the first half
            # of the period the arc length is the phase itself, on the second it runs back.
            phase = np.mod(s0 + v * t, 2.0 * total)
            first_half = phase <= total
            s = phase if first_half else 2.0 * total - phase
            i = int(np.clip(np.searchsorted(arc, s) - 1, 0, len(seg) - 1))
            frac = (s - arc[i]) / max(seg[i], 1e-9)
            xy = line[i] + frac * (line[i + 1] - line[i])
            d = line[i + 1] - line[i]
            walking_forward = first_half == (v >= 0)  # along the polyline's direction
            yaw = np.arctan2(d[1], d[0]) + (0.0 if walking_forward else np.pi)
            boxes[q] = [xy[0], xy[1], np.angle(np.exp(1j * yaw)), *self.size[q]]
        return boxes


@dataclasses.dataclass(frozen=True)
class World:
    """The map, the static objects, the parked cars ``(P, 6)`` boxes and the pedestrians."""

    map: VectorMap
    static: StaticObjects
    parked_cars: np.ndarray
    pedestrians: Pedestrians


class _Raster:
    """A boolean raster over a box of the world, for placement checks (0.25 m cells)."""

    def __init__(self, lo, hi, resolution=0.25):
        lo = np.floor((np.asarray(lo, np.float64) - 5.0) / resolution) * resolution
        hi = np.ceil((np.asarray(hi, np.float64) + 5.0) / resolution) * resolution
        # The world box as a grid frame at the world origin (identity pose).
        self.grid = GridSpec(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), resolution)
        self.cells = np.zeros(self.grid.shape, bool)

    def fill(self, polygon):
        self.cells[polygon_cells(self.grid, polygon)] = True

    def hits(self, xy) -> np.ndarray:
        """``(...)`` bool: the raster is set at these points (points outside it count as free)."""
        index, inside = self.grid.flat_index(np.asarray(xy, np.float64))
        return self.cells.reshape(-1)[index] & inside


def _box_samples(box, margin=0.1, step=0.25) -> np.ndarray:
    """Points covering a box grown by ``margin`` (placement checks)."""
    cx, cy, yaw, length, width = box[:5]
    u = np.linspace(-0.5 * length - margin, 0.5 * length + margin, max(2, int(np.ceil((length + 2 * margin) / step)) + 1))
    v = np.linspace(-0.5 * width - margin, 0.5 * width + margin, max(2, int(np.ceil((width + 2 * margin) / step)) + 1))
    uu, vv = (a.reshape(-1) for a in np.meshgrid(u, v))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([cx + c * uu - s * vv, cy + s * uu + c * vv], -1)


def _octagon(cx, cy, radius) -> np.ndarray:
    angle = np.arange(8) * (np.pi / 4) + np.pi / 8
    return np.stack([cx + radius * np.cos(angle), cy + radius * np.sin(angle)], -1)


def _arc_length(line) -> np.ndarray:
    """``(L,)`` cumulative length along a polyline ``(L, 2)`` (0 at its first vertex)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


@dataclasses.dataclass
class _Edge:
    """A road edge run: points ``(L, 2)``, outward unit normals ``(L, 2)``, headings ``(L,)``."""

    points: np.ndarray
    normal: np.ndarray
    heading: np.ndarray

    def offset(self, distance):
        return self.points + distance * self.normal

    def straight(self, max_turn_rad_per_m=0.01) -> np.ndarray:
        """``(L,)`` bool: the edge is nearly straight around each point."""
        turn = np.abs(np.angle(np.exp(1j * np.diff(self.heading))))
        step = np.maximum(np.linalg.norm(np.diff(self.points, axis=0), axis=1), 1e-6)
        ok = turn / step < max_turn_rad_per_m
        return np.concatenate([ok, ok[-1:]]) & np.concatenate([ok[:1], ok])


def _lane_polygon(lane: LaneGeometry) -> np.ndarray:
    return np.concatenate([lane.borders[0], lane.borders[1][::-1]])


def _covers(line, points, tolerance=0.3) -> bool:
    """Whether every point lies within ``tolerance`` of a vertex of ``line`` (both ~1 m sampled)."""
    d = np.linalg.norm(points[:, None, :] - line[None, :, :], axis=-1).min(axis=1)
    return bool(np.all(d < 0.5 + tolerance))


def _road_lines(lanes, lane_raster: _Raster):
    """Road edges (outer borders, with outward normals) and lane dividers (polylines)."""
    edges, dividers = [], []
    for lane in lanes:
        for side in (0, 1):
            border = lane.borders[side]
            normal = border - lane.center
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
            outer = ~lane_raster.hits(border + 0.6 * normal)
            for run in true_runs(outer):
                # Opposite lanes that share their asphalt (highway-env's two-way road) share
                # their edges too: keep one.
                if not any(_covers(e.points, border[run]) for e in edges):
                    edges.append(_Edge(border[run], normal[run], lane.heading[run]))
            if lane.border_types[side] in (1, 2):
                dividers.extend(border[run] for run in true_runs(~outer))
    return edges, dividers


class _Placer:
    """Places boxes and polygons where the rasters are free, and remembers them."""

    def __init__(self, lanes: _Raster, drivable: _Raster, occupied: _Raster):
        self.lanes, self.drivable, self.occupied = lanes, drivable, occupied
        self.category, self.footprint, self.height = [], [], []

    def free(self, samples, on_drivable_ok=False) -> bool:
        blocked = self.lanes if on_drivable_ok else self.drivable
        return not (blocked.hits(samples).any() or self.occupied.hits(samples).any())

    def add(self, category: str, polygon, height: float, samples, on_drivable_ok=False) -> bool:
        if not self.free(samples, on_drivable_ok):
            return False
        self.occupied.fill(polygon)
        if category != "parked_car":
            self.category.append(category)
            self.footprint.append(np.asarray(polygon))
            self.height.append(height)
        return True

    def add_box(self, category, box, height, on_drivable_ok=False, margin=0.1) -> bool:
        return self.add(category, geometry.box_corners(box, xp=np), height, _box_samples(box, margin), on_drivable_ok)

    def static_objects(self) -> StaticObjects:
        m = len(self.category)
        footprint = np.zeros((m, _MAX_VERTICES, 2))
        num_vertices = np.zeros((m,), np.int64)
        for i, polygon in enumerate(self.footprint):
            footprint[i, : len(polygon)] = polygon
            footprint[i, len(polygon):] = polygon[-1]
            num_vertices[i] = len(polygon)
        return StaticObjects(np.array(self.category, dtype="<U16"), footprint, num_vertices, np.asarray(self.height, np.float64))


def _along(edge: _Edge, spacing_fn, rng):
    """Indices of edge points spaced along it by ``spacing_fn(rng)`` metres (from a random start)."""
    arc = _arc_length(edge.points)
    s = rng.uniform(0.0, spacing_fn(rng))
    while s < arc[-1]:
        yield int(np.searchsorted(arc, s)), s
        s += spacing_fn(rng)


def build_world(lanes: tuple[LaneGeometry, ...], config: WorldConfig, rng: np.random.Generator,
                junctions: tuple[np.ndarray, ...] = ()) -> World:
    """Map layers and static world for the given lanes (see the module docstring).

    junctions: polygons ``(J_k, 2)`` of junction areas between the lanes (SUMO's junction shapes):
    drivable, kept free like lanes, and not a road edge.
    """
    if not lanes:
        raise ValueError("build_world needs at least one lane near the ego's path")
    all_points = np.concatenate([lane.borders.reshape(-1, 2) for lane in lanes])
    lo, hi = all_points.min(0) - 40.0, all_points.max(0) + 40.0
    lane_raster, drivable, occupied = _Raster(lo, hi), _Raster(lo, hi), _Raster(lo, hi)
    lane_polygons = [_lane_polygon(lane) for lane in lanes] + [np.asarray(j, np.float64) for j in junctions]
    for polygon in lane_polygons:
        lane_raster.fill(polygon)
        drivable.fill(polygon)
    edges, dividers = _road_lines(lanes, lane_raster)

    parking = 2.4 if config.urban else 0.0
    drivable_polygons = list(lane_polygons)
    kerbs = []
    for edge in edges:
        if parking > 0:
            for run in true_runs(edge.straight()):
                strip = np.concatenate([edge.points[run], edge.offset(parking)[run][::-1]])
                drivable_polygons.append(strip)
                drivable.fill(strip)
        kerbs.append(_Edge(edge.offset(parking), edge.normal, edge.heading))
    # The kerb is where the drivable area ends: where a parking strip was not possible (curves),
    # it falls back to the lane border.
    road_edges = []
    for edge, kerb in zip(edges, kerbs):
        on_strip = drivable.hits(edge.offset(parking - 0.3)) if parking > 0 else np.zeros(len(edge.points), bool)
        line = np.where(on_strip[:, None], kerb.points, edge.points)
        road_edges.append(line)
        kerb.points = line

    placer = _Placer(lane_raster, drivable, occupied)
    parked = []
    if config.urban:
        for edge in edges:
            straight = edge.straight()
            for i, _ in _along(edge, lambda r: r.uniform(5.6, 7.0), rng):
                if not straight[i] or rng.uniform() >= config.parking_probability:
                    continue
                length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95)
                center = edge.points[i] + (0.5 * parking) * edge.normal[i]
                yaw = edge.heading[i] + rng.normal(0.0, 0.03)
                box = np.array([center[0], center[1], yaw, length, width, rng.uniform(1.4, 1.8)])
                # Parked cars stand on the parking strip (drivable) but never on a lane.
                if placer.add_box("parked_car", box, box[5], on_drivable_ok=True, margin=0.2):
                    parked.append(box)

    sidewalks = []
    for kerb in kerbs:
        if config.urban:
            for i, _ in _along(kerb, lambda r: r.uniform(20.0, 40.0) / max(config.clutter, 1e-3), rng):
                c = kerb.points[i] + 0.5 * kerb.normal[i]
                placer.add_box("pole", np.array([c[0], c[1], kerb.heading[i], 0.3, 0.3]), rng.uniform(4.0, 8.0))
            for i, _ in _along(kerb, lambda r: r.uniform(8.0, 20.0) / max(config.clutter, 1e-3), rng):
                radius = rng.uniform(0.4, 0.9)
                c = kerb.points[i] + 3.0 * kerb.normal[i]
                samples = _box_samples(np.array([c[0], c[1], 0.0, 2 * radius, 2 * radius]))
                if placer.free(samples):
                    placer.add("vegetation", _octagon(c[0], c[1], radius), rng.uniform(3.0, 9.0), samples)
            _place_buildings(placer, kerb, 4.5, config.building_probability, rng, depth=(8.0, 18.0), height=(4.0, 22.0))
            walk = kerb.offset(1.6)
            clear = ~(drivable.hits(walk) | occupied.hits(walk)
                      | drivable.hits(walk + 0.4 * kerb.normal) | drivable.hits(walk - 0.4 * kerb.normal))
            sidewalks.extend(walk[run] for run in true_runs(clear) if run.stop - run.start >= 5)
        else:
            for i, _ in _along(kerb, lambda r: r.uniform(3.9, 4.3), rng):
                c = kerb.points[i] + 1.0 * kerb.normal[i]
                placer.add_box("barrier", np.array([c[0], c[1], kerb.heading[i], 3.8, 0.3]), 0.8, margin=0.02)
            for i, _ in _along(kerb, lambda r: r.uniform(40.0, 60.0), rng):
                c = kerb.points[i] + 2.5 * kerb.normal[i]
                placer.add_box("pole", np.array([c[0], c[1], kerb.heading[i], 0.3, 0.3]), rng.uniform(6.0, 10.0))
            for i, _ in _along(kerb, lambda r: r.uniform(4.0, 15.0) / max(config.clutter, 1e-3), rng):
                radius = rng.uniform(0.5, 2.0)
                c = kerb.points[i] + rng.uniform(4.0 + radius, 12.0) * kerb.normal[i]
                samples = _box_samples(np.array([c[0], c[1], 0.0, 2 * radius, 2 * radius]))
                if placer.free(samples):
                    placer.add("vegetation", _octagon(c[0], c[1], radius), rng.uniform(1.0, 8.0), samples)
            _place_buildings(placer, kerb, 15.0, 0.3 * config.building_probability, rng, depth=(10.0, 30.0), height=(4.0, 15.0))

    pedestrians = _place_pedestrians(sidewalks, config.pedestrians_per_100m, placer, rng)
    vector_map = VectorMap(
        drivable_area=tuple(drivable_polygons),
        lane_centerlines=tuple(lane.center for lane in lanes),
        lane_headings=tuple(lane.heading for lane in lanes),
        lane_dividers=tuple(dividers),
        road_edges=tuple(road_edges),
    )
    parked_cars = np.asarray(parked, np.float64).reshape(-1, 6)
    return World(vector_map, placer.static_objects(), parked_cars, pedestrians)


def _place_buildings(placer: _Placer, kerb: _Edge, setback, probability, rng, depth, height):
    """Buildings along a kerb: fronts ``setback`` metres out, random lengths and gaps."""
    arc = _arc_length(kerb.points)
    s = rng.uniform(0.0, 10.0)
    while s < arc[-1]:
        length, gap = rng.uniform(8.0, 28.0), rng.uniform(2.0, 8.0)
        i = int(np.searchsorted(arc, min(s + 0.5 * length, arc[-1])))
        i = min(i, len(arc) - 1)
        if rng.uniform() < probability:
            d = rng.uniform(*depth)
            c = kerb.points[i] + (setback + 0.5 * d) * kerb.normal[i]
            box = np.array([c[0], c[1], kerb.heading[i], length, d])
            placer.add_box("building", box, rng.uniform(*height), margin=0.3)
        s += length + gap


def _place_pedestrians(paths, per_100m, placer: _Placer, rng) -> Pedestrians:
    chosen_path, start, speed, size = [], [], [], []
    for p, line in enumerate(paths):
        arc = _arc_length(line)
        count = rng.poisson(per_100m * arc[-1] / 100.0)
        taken = []
        for s in np.sort(rng.uniform(0.0, arc[-1], count)):
            if taken and s - taken[-1] < 1.0:  # at least 1 m apart at spawn
                continue
            walker = Pedestrians((line,), np.zeros(1, np.int64), np.array([s]), np.ones(1),
                                 np.array([[rng.uniform(0.4, 0.6), rng.uniform(0.5, 0.7), rng.uniform(1.5, 1.9)]]))
            # The walking line avoids what was placed from its own kerb; this also catches what
            # other kerbs (facing streets, corners) put on it.
            if not placer.free(_box_samples(walker.boxes_at(0.0)[0], margin=0.05)):
                continue
            taken.append(s)
            chosen_path.append(p)
            start.append(s)
            speed.append(rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.6))
            size.append(walker.size[0])
    return Pedestrians(tuple(paths), np.asarray(chosen_path, np.int64), np.asarray(start), np.asarray(speed),
                       np.asarray(size).reshape(-1, 3))
