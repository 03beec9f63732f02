"""Poses, boxes and rasterisation of polygons onto a `GridSpec`.

Conventions:

* An SE(2) pose is ``(x, y, yaw)`` (metres, metres, radians, yaw counter-clockwise from +x).
* An SE(3) transform is a ``(4, 4)`` homogeneous matrix mapping points of a child frame into its
  parent frame: ``p_parent = T[:3, :3] @ p_child + T[:3, 3]``.
* A box is ``(cx, cy, yaw, length, width)``: centre, heading, extent along / across the heading.

All functions are pure jax.numpy and work under `jit` and `vmap`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dogm_jax.grid import GridSpec


def se2_to_se3(pose2, z=0.0, xp=jnp):
    """``(3,)`` SE(2) pose ``(x, y, yaw)`` at height ``z`` -> ``(4, 4)`` transform (rotation about z).

    ``xp=numpy`` computes in NumPy (float64, for host-side poses).
    """
    pose2 = xp.asarray(pose2)
    x, y, yaw = pose2[0], pose2[1], pose2[2]
    c, s = xp.cos(yaw), xp.sin(yaw)
    zero, one = xp.zeros_like(c), xp.ones_like(c)
    z = xp.asarray(z, dtype=c.dtype)
    return xp.stack(
        [
            xp.stack([c, -s, zero, x]),
            xp.stack([s, c, zero, y]),
            xp.stack([zero, zero, one, z]),
            xp.stack([zero, zero, zero, one]),
        ]
    )


def invert_se3(transform):
    """Inverse of a ``(4, 4)`` rigid transform."""
    rotation, translation = transform[:3, :3], transform[:3, 3]
    inv_rot = rotation.T
    top = jnp.concatenate([inv_rot, (-inv_rot @ translation)[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=transform.dtype)], axis=0)


def transform_points(transform, points):
    """Apply a ``(4, 4)`` transform to ``(N, 3)`` points -> ``(N, 3)``."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def relative_pose2(frame_pose2, pose2):
    """Express SE(2) poses ``(..., 3)`` in the frame of ``frame_pose2`` ``(3,)`` -> ``(..., 3)``.

    Used to put world poses into a sequence's allo-centric grid frame.
    """
    fx, fy, fyaw = frame_pose2[0], frame_pose2[1], frame_pose2[2]
    c, s = jnp.cos(fyaw), jnp.sin(fyaw)
    dx, dy = pose2[..., 0] - fx, pose2[..., 1] - fy
    yaw = jnp.arctan2(jnp.sin(pose2[..., 2] - fyaw), jnp.cos(pose2[..., 2] - fyaw))
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, yaw], axis=-1)


def box_corners(boxes, xp=jnp):
    """Corners of boxes ``(..., >=5)`` ``(cx, cy, yaw, length, width, ...)`` -> ``(..., 4, 2)``.

    Corners are counter-clockwise: front-left, rear-left, rear-right, front-right, i.e.
    ``(+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2), (+l/2, -w/2)`` in the box frame.
    ``xp=numpy`` computes in NumPy (float64, no dispatch: for host-side loops).
    """
    boxes = xp.asarray(boxes)
    cx, cy, yaw, length, width = (boxes[..., i] for i in range(5))
    half = xp.stack(
        [
            xp.stack([length, width], -1),
            xp.stack([-length, width], -1),
            xp.stack([-length, -width], -1),
            xp.stack([length, -width], -1),
        ],
        axis=-2,
    ) * 0.5
    c, s = xp.cos(yaw)[..., None], xp.sin(yaw)[..., None]
    x = cx[..., None] + c * half[..., 0] - s * half[..., 1]
    y = cy[..., None] + s * half[..., 0] + c * half[..., 1]
    return xp.stack([x, y], axis=-1)


def convex_polygon_masks(grid: GridSpec, polygons, valid=None):
    """Rasterise convex polygons: which cell centres lie inside each polygon.

    Args:
      grid: the grid.
      polygons: ``(K, V, 2)`` vertices in the grid frame, counter-clockwise or clockwise (each
        polygon consistently). Polygons with fewer vertices may repeat their last vertex.
      valid: optional ``(K,)`` bool; invalid polygons give empty masks.
    Returns:
      ``(K, H, W)`` bool.
    """
    x, y = grid.cell_centers()
    polygons = jnp.asarray(polygons, jnp.float32)
    start = polygons
    end = jnp.roll(polygons, -1, axis=1)
    edge = end - start  # (K, V, 2)
    # Signed area decides orientation, so both windings work.
    area2 = jnp.sum(start[..., 0] * end[..., 1] - end[..., 0] * start[..., 1], axis=1)  # (K,)
    orient = jnp.where(area2 >= 0, 1.0, -1.0)[:, None, None, None]
    # cross(edge, p - start) >= 0 for every edge <=> inside (for CCW); degenerate edges give 0.
    cross = (
        edge[..., 0, None, None] * (y[None, None] - start[..., 1, None, None])
        - edge[..., 1, None, None] * (x[None, None] - start[..., 0, None, None])
    )  # (K, V, H, W)
    inside = jnp.all(cross * orient >= 0.0, axis=1) & (jnp.abs(area2) > 0)[:, None, None]
    if valid is not None:
        inside = inside & jnp.asarray(valid, bool)[:, None, None]
    return inside


def box_masks(grid: GridSpec, boxes, valid=None):
    """Rasterise boxes ``(K, 5)`` -> ``(K, H, W)`` bool (cell centres inside each box)."""
    return convex_polygon_masks(grid, box_corners(boxes), valid)


def polygon_mask(grid: GridSpec, vertices, valid=None):
    """Rasterise one simple polygon (convex or not) by the even-odd rule.

    Args:
      grid: the grid.
      vertices: ``(V, 2)`` vertices in the grid frame (closed implicitly: last connects to first).
      valid: optional ``(V,)`` bool: a padded polygon marks its padding vertices invalid; an edge
        is used only when both its vertices are valid, and the last valid vertex closes the ring.
    Returns:
      ``(H, W)`` bool.
    Memory is ``O(H * W)``: the edges are scanned one at a time.
    """
    x, y = grid.cell_centers()
    vertices = jnp.asarray(vertices, jnp.float32)
    num = vertices.shape[0]
    valid = jnp.ones((num,), dtype=bool) if valid is None else jnp.asarray(valid, bool)
    # Closing vertex for each vertex: the next valid one, wrapping to the first valid one.
    idx = jnp.arange(num)
    first_valid = jnp.argmax(valid)
    next_idx = jnp.where((idx + 1 < num) & jnp.roll(valid, -1), idx + 1, first_valid)

    def crossing(parity, i):
        a, b = vertices[i], vertices[next_idx[i]]
        use = valid[i]
        straddles = (a[1] > y) != (b[1] > y)
        # x of the edge at the cell's y; safe division where the edge is horizontal.
        dy = jnp.where(b[1] == a[1], 1.0, b[1] - a[1])
        x_at = a[0] + (y - a[1]) * (b[0] - a[0]) / dy
        hit = use & straddles & (x < x_at)
        return parity ^ hit, None

    parity, _ = jax.lax.scan(crossing, jnp.zeros(grid.shape, dtype=bool), idx)
    return parity
