"""From a scene's world frame to a sequence's grid frame (NumPy, at the data boundary).

A sequence's grid frame is the ego pose at its first input frame (x ahead, y left); the filter's
`GridSpec` is laid out in it. These helpers move poses, boxes and polygons into it, and turn a
`Scene` segment into the filter's input arrays.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from dogm_jax.scene import Frame


def world_to_frame(origin_pose) -> np.ndarray:
    """``(4, 4)`` world -> frame transform for a frame whose origin pose (frame -> world) is given."""
    return np.linalg.inv(np.asarray(origin_pose, np.float64))


def boxes_to_frame(transform, boxes) -> np.ndarray:
    """Boxes ``(K, 6)`` ``(cx, cy, yaw, l, w, h)`` through a ``(4, 4)`` transform (yaw about z)."""
    transform, boxes = np.asarray(transform, np.float64), np.asarray(boxes, np.float64).reshape(-1, 6)
    xy = boxes[:, :2] @ transform[:2, :2].T + transform[:2, 3]
    yaw = np.angle(np.exp(1j * (boxes[:, 2] + np.arctan2(transform[1, 0], transform[0, 0]))))
    return np.concatenate([xy, yaw[:, None], boxes[:, 3:]], axis=1)


def points_to_frame(transform, xy) -> np.ndarray:
    """2D points or polygons ``(..., 2)`` through a ``(4, 4)`` transform."""
    transform = np.asarray(transform, np.float64)
    return np.asarray(xy, np.float64) @ transform[:2, :2].T + transform[:2, 3]


class FilterInput(NamedTuple):
    """A segment of frames as the filter's `run` takes it (float32 / bool NumPy)."""

    points: np.ndarray  # (T, P, 3) sensor frame, padded to P
    mask: np.ndarray  # (T, P)
    sensor_poses: np.ndarray  # (T, 4, 4) sensor -> grid frame
    dts: np.ndarray  # (T,) seconds since the previous frame (0 for the first)


def filter_input(frames: Sequence[Frame], origin_pose, num_points: int | None = None) -> FilterInput:
    """Stack frames for the filter in the grid frame of ``origin_pose``.

    Args:
      frames: T frames in time order.
      origin_pose: ``(4, 4)`` frame -> world pose of the grid frame (usually an ego pose).
      num_points: pad (or refuse) to this many points per frame; default: the largest frame.
    Raises:
      ValueError: if a frame has more points than ``num_points`` (they would be dropped).
    """
    if not frames:
        raise ValueError("filter_input needs at least one frame")
    sizes = [len(f.points) for f in frames]
    num_points = max(sizes) if num_points is None else num_points
    if max(sizes) > num_points:
        raise ValueError(f"a frame has {max(sizes)} points but num_points={num_points}; raise num_points")
    to_frame = world_to_frame(origin_pose)
    points = np.zeros((len(frames), num_points, 3), np.float32)
    mask = np.zeros((len(frames), num_points), bool)
    for t, f in enumerate(frames):
        points[t, : len(f.points)] = f.points
        mask[t, : len(f.points)] = f.mask
    poses = np.stack([to_frame @ f.sensor_pose for f in frames]).astype(np.float32)
    times = np.array([f.timestamp_s for f in frames])
    dts = np.concatenate([[0.0], np.diff(times)]).astype(np.float32)
    return FilterInput(points, mask, poses, dts)
