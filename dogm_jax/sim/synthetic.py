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
    """Constant-velocity boxes (numpy).

    boxes: ``(K, 6)`` ``(cx, cy, yaw, length, width, height)`` at t = 0, metres / radians.
    velocities: ``(K, 2)`` m/s in the world.
    """

    boxes: np.ndarray
    velocities: np.ndarray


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
    boxes[:, :2] += world.velocities * t
    return boxes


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
