"""Synthetic scan sequences of constant-velocity boxes: the filter's tests, demo and benchmark.

The world frame of these scenes *is* the grid frame (the ego starts at the origin heading +x),
so the sensor pose handed to the filter is the sensor's world pose.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from dogm_jax import geometry
from dogm_jax.sim.lidar import LidarSpec, cast_scan


class BoxWorld(NamedTuple):
    """Boxes moving at constant speed along straight lines or circular arcs (numpy).

    boxes: ``(K, 6)`` ``(cx, cy, yaw, length, width, height)`` at t = 0, metres / radians.
    velocities: ``(K, 2)`` m/s in the world at t = 0.
    yaw_rates: ``(K,)`` rad/s or None (all 0): a box with a yaw rate turns its velocity and its
      heading at that rate (constant speed on a circle, like a car through a bend).
    """

    boxes: np.ndarray
    velocities: np.ndarray
    yaw_rates: np.ndarray | None = None


class ScanSequence(NamedTuple):
    """Filter input for T frames (numpy)."""

    points: np.ndarray  # (T, P, 3) float32, sensor frame
    mask: np.ndarray  # (T, P) bool
    sensor_poses: np.ndarray  # (T, 4, 4) float32, sensor -> grid frame
    dts: np.ndarray  # (T,) float32 seconds since the previous frame (0 for the first)
    boxes: np.ndarray  # (T, K, 6) boxes at each frame


def boxes_at(world: BoxWorld, t: float) -> np.ndarray:
    """Boxes ``(K, 6)`` at time ``t`` seconds."""
    boxes = world.boxes.copy()
    rates = np.zeros(len(boxes)) if world.yaw_rates is None else np.asarray(world.yaw_rates, np.float64)
    turning = np.abs(rates) > 1e-9
    straight = world.velocities * t
    # On a circle: the velocity turns by rate * t; the displacement integrates it.
    vx, vy = (world.velocities[:, i].astype(np.float64) for i in range(2))
    safe = np.where(turning, rates, 1.0)
    s, c = np.sin(safe * t), np.cos(safe * t)
    arc = np.stack([(vx * s - vy * (1 - c)) / safe, (vy * s + vx * (1 - c)) / safe], -1)
    boxes[:, :2] += np.where(turning[:, None], arc, straight).astype(boxes.dtype)
    boxes[:, 2] += (rates * t).astype(boxes.dtype)
    return boxes


def velocities_at(world: BoxWorld, t: float) -> np.ndarray:
    """World velocities ``(K, 2)`` m/s at time ``t`` seconds."""
    rates = np.zeros(len(world.boxes)) if world.yaw_rates is None else np.asarray(world.yaw_rates, np.float64)
    s, c = np.sin(rates * t), np.cos(rates * t)
    vx, vy = world.velocities[:, 0], world.velocities[:, 1]
    return np.stack([vx * c - vy * s, vx * s + vy * c], -1).astype(np.float32)


def simulate(
    world: BoxWorld,
    num_frames: int,
    dt: float,
    key,
    spec: LidarSpec = LidarSpec(),
    ego_velocity=(0.0, 0.0),
    sensor_height_m: float = 1.8,
) -> ScanSequence:
    """Scan a `BoxWorld` from an ego moving at constant velocity from the origin (heading +x).

    Returns a `ScanSequence` of ``num_frames`` frames ``dt`` seconds apart.
    """
    if num_frames < 1 or dt <= 0:
        raise ValueError(f"simulate needs num_frames >= 1 and dt > 0, got {num_frames}, {dt}")
    keys = jax.random.split(key, num_frames)
    valid = np.ones((world.boxes.shape[0],), bool)
    points, masks, poses, all_boxes = [], [], [], []
    for i in range(num_frames):
        t = i * dt
        boxes = boxes_at(world, t)
        footprints = np.asarray(geometry.box_corners(boxes[:, :5]))
        ego_xy = np.asarray(ego_velocity, np.float64) * t
        sensor = np.array([ego_xy[0], ego_xy[1], sensor_height_m, 0.0], np.float32)
        pts, msk = cast_scan(spec, sensor, footprints, boxes[:, 5], valid, keys[i])
        pose = np.eye(4, dtype=np.float32)
        pose[:3, 3] = sensor[:3]
        points.append(np.asarray(pts))
        masks.append(np.asarray(msk))
        poses.append(pose)
        all_boxes.append(boxes)
    dts = np.full((num_frames,), dt, np.float32)
    dts[0] = 0.0
    return ScanSequence(np.stack(points), np.stack(masks), np.stack(poses), dts, np.stack(all_boxes))


def street_world(seed: int = 0) -> BoxWorld:
    """A street scene for the demo: building walls both sides, parked cars, traffic both ways.

    The road runs along +x; ``seed`` varies the parked cars and the traffic speeds.
    """
    rng = np.random.default_rng(seed)
    boxes, velocities = [], []

    def add(cx, cy, yaw, length, width, height, vx=0.0, vy=0.0):
        boxes.append([cx, cy, yaw, length, width, height])
        velocities.append([vx, vy])

    # Building walls with gaps (side streets), 9 m left and right of the road centre.
    for side in (1.0, -1.0):
        x = -15.0
        while x < 70.0:
            length = rng.uniform(8.0, 20.0)
            add(x + length / 2, side * 10.0, 0.0, length, 1.0, rng.uniform(4.0, 12.0))
            x += length + rng.uniform(2.0, 6.0)
    # Parked cars along both kerbs.
    for side in (1.0, -1.0):
        x = -8.0
        while x < 60.0:
            if rng.uniform() < 0.7:
                add(x, side * 6.5, 0.0, rng.uniform(4.0, 4.8), 1.9, 1.5)
            x += rng.uniform(5.5, 8.0)
    # Poles on the sidewalk.
    for x in np.arange(-5.0, 60.0, 15.0):
        add(x + rng.uniform(-1, 1), 8.0, 0.0, 0.3, 0.3, 4.0)
    # Traffic: same direction as the ego (lane y = -1.75) and oncoming (lane y = +1.75).
    add(18.0, -1.75, 0.0, 4.5, 1.9, 1.6, vx=rng.uniform(6.0, 9.0))
    add(40.0, 1.75, np.pi, 4.5, 1.9, 1.6, vx=-rng.uniform(7.0, 10.0))
    add(60.0, 1.75, np.pi, 4.8, 2.0, 1.8, vx=-rng.uniform(6.0, 9.0))
    return BoxWorld(np.asarray(boxes, np.float32), np.asarray(velocities, np.float32))


class CheckScene(NamedTuple):
    """A scene with known truth for checking the filter (see `approach_scene`).

    world: the boxes; ego_velocity: ``(2,)`` m/s of the ego (from the origin, heading +x);
    num_frames: frames at 10 Hz; static_ids / moving_ids: indices into ``world.boxes`` of the
    objects that never move and of the vehicles that do; parked_ids: the parked cars among the
    static ones.
    """

    world: BoxWorld
    ego_velocity: tuple[float, float]
    num_frames: int
    static_ids: tuple[int, ...]
    moving_ids: tuple[int, ...]
    parked_ids: tuple[int, ...]


def approach_scene(ego_speed_mps: float = 5.0, duration_s: float = 4.0, crossing_speed_mps: float = 7.0) -> CheckScene:
    """The ego drives toward a wall, past a parked car, a pole and an occluder, while a car crosses.

    The conditions that make a filter turn static objects dynamic: the ego moves, so every static
    cell's azimuth and range change each scan; the occluder's shadow sweeps across the side wall
    and the end of the far wall; the parked car's roof and the pole are first seen at close
    range. Positions scale with the distance the ego covers (``ego_speed_mps * duration_s``); the
    ego stops 12 m before the wall at the end. The crossing car passes 6 m in front of the ego's
    final position, from left to right, into a side street (a gap in the side wall).
    """
    travel = ego_speed_mps * duration_s
    boxes, velocities = [], []

    def add(cx, cy, yaw, length, width, height, vx=0.0, vy=0.0):
        boxes.append([cx, cy, yaw, length, width, height])
        velocities.append([vx, vy])
        return len(boxes) - 1

    wall = add(travel + 12.3, 0.0, 0.0, 0.6, 24.0, 3.0)
    # The side wall has a 6 m gap (a side street) where the crossing car leaves the road.
    gap_start, gap_end = travel + 3.0, travel + 9.0
    side_wall = add(0.5 * gap_start, -9.3, 0.0, gap_start, 0.6, 3.0)
    side_wall_end = add(0.5 * (gap_end + travel + 12.0), -9.3, 0.0, travel + 12.0 - gap_end, 0.6, 3.0)
    parked = add(0.5 * travel + 8.0, 3.4, 0.0, 4.5, 1.9, 1.5)
    pole = add(0.4 * travel + 10.0, -3.0, 0.0, 0.3, 0.3, 4.0)
    occluder = add(0.3 * travel + 9.0, -5.8, 0.0, 2.0, 2.0, 2.5)
    crossing = add(travel + 6.0, crossing_speed_mps * duration_s * 0.5, -np.pi / 2, 4.5, 1.9, 1.6, 0.0, -crossing_speed_mps)
    world = BoxWorld(np.asarray(boxes, np.float32), np.asarray(velocities, np.float32))
    return CheckScene(world, (ego_speed_mps, 0.0), int(round(duration_s * 10)) + 1,
                      (wall, side_wall, side_wall_end, parked, pole, occluder), (crossing,), (parked,))


def vehicle_scene(kind: str, speed_mps: float, ego_speed_mps: float = 0.0, duration_s: float = 3.0) -> CheckScene:
    """One moving car and a parked one, for the velocity checks.

    ``kind``: "crossing" (12 m ahead of the ego's start, left to right), "away" (ahead in the
    ego's lane's neighbour, driving away), "toward" (oncoming in the next lane) or "turning"
    (a left turn across the field at 0.35 rad/s).
    """
    boxes, velocities, rates = [], [], []

    def add(cx, cy, yaw, length, width, height, vx=0.0, vy=0.0, rate=0.0):
        boxes.append([cx, cy, yaw, length, width, height])
        velocities.append([vx, vy])
        rates.append(rate)
        return len(boxes) - 1

    travel = ego_speed_mps * duration_s
    if kind == "crossing":
        car = add(12.0 + 0.5 * travel, speed_mps * duration_s * 0.5, -np.pi / 2, 4.5, 1.9, 1.6, 0.0, -speed_mps)
    elif kind == "away":
        car = add(8.0, -3.5, 0.0, 4.5, 1.9, 1.6, speed_mps, 0.0)
    elif kind == "toward":
        car = add(8.0 + (speed_mps + ego_speed_mps) * duration_s, 3.5, np.pi, 4.5, 1.9, 1.6, -speed_mps, 0.0)
    elif kind == "turning":
        car = add(8.0, -6.0, 0.0, 4.5, 1.9, 1.6, speed_mps, 0.0, rate=0.35)
    else:
        raise ValueError(f"vehicle_scene: kind must be 'crossing', 'away', 'toward' or 'turning', got {kind!r}")
    parked = add(6.0 + 0.5 * travel, 7.0, 0.0, 4.5, 1.9, 1.5)
    world = BoxWorld(np.asarray(boxes, np.float32), np.asarray(velocities, np.float32), np.asarray(rates, np.float32))
    return CheckScene(world, (ego_speed_mps, 0.0), int(round(duration_s * 10)) + 1, (parked,), (car,), (parked,))
