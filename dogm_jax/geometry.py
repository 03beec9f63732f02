"""Poses, boxes and the one rasteriser of polygons onto a `GridSpec`.

Conventions:

* An SE(2) pose is ``(x, y, yaw)`` (metres, metres, radians, yaw counter-clockwise from +x).
* An SE(3) transform is a ``(4, 4)`` homogeneous matrix mapping points of a child frame into its
  parent frame: ``p_parent = T[:3, :3] @ p_child + T[:3, 3]``.
* A box is ``(cx, cy, yaw, length, width)``: centre, heading, extent along / across the heading.

Rasterisation has one rule, "a cell is set when its *centre* lies inside the shape", and one
implementation of it, `inside_polygon` (the even-odd crossing test, computed as matplotlib's
``Path.contains_points`` computes it, so vertices and edges that pass exactly through a cell centre
are decided the same way). It serves two callers:

* inside `jit` (metrics): `polygon_masks` / `box_masks`, jax.numpy over the whole grid;
* on the host (dataset build, simulator): `polygon_cells` / `polygons_mask` / `boxes_mask` /
  `polyline_mask`, NumPy float64 over each shape's bounding box (fast for many small shapes).

`se2_to_se3`, `box_corners` and the masks work under `jit` and `vmap`; ``xp=numpy`` variants run
on the host without dispatch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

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


def inside_polygon(x, y, vertices, xp=jnp):
    """Even-odd rule: which points ``(x, y)`` lie inside a simple polygon.

    Args:
      x, y: broadcastable arrays of point coordinates (grid frame, metres).
      vertices: ``(V, 2)`` polygon vertices, either winding, closed implicitly (the last vertex
        connects to the first). A polygon padded by repeating its last vertex is the same polygon
        (a zero-length edge crosses nothing).
      xp: ``jax.numpy`` (traceable; float32) or ``numpy`` (float64, host).
    Returns:
      bool array of the broadcast shape of ``x`` and ``y``.
    """
    vertices = xp.asarray(vertices)
    inside = xp.zeros(xp.broadcast_shapes(xp.shape(x), xp.shape(y)), dtype=bool)
    num = vertices.shape[0]
    for i in range(num):  # V is small and static: unrolled under jit
        x0, y0 = vertices[i - 1, 0], vertices[i - 1, 1]
        x1, y1 = vertices[i, 0], vertices[i, 1]
        above0, above1 = y0 >= y, y1 >= y
        # The edge crosses the point's horizontal line; the cross-multiplied side test avoids a
        # division (and so horizontal edges need no special case).
        side = ((y1 - y) * (x0 - x1) >= (x1 - x) * (y0 - y1)) == above1
        inside = inside ^ ((above0 != above1) & side)
    return inside


def polygon_masks(grid: GridSpec, polygons, valid=None):
    """Rasterise polygons inside `jit`: which cell centres lie inside each polygon.

    Args:
      grid: the grid.
      polygons: ``(K, V, 2)`` vertices in the grid frame (any winding; pad shorter polygons by
        repeating their last vertex).
      valid: optional ``(K,)`` bool; invalid polygons give empty masks.
    Returns:
      ``(K, H, W)`` bool.
    """
    x, y = grid.cell_centers()
    polygons = jnp.asarray(polygons, jnp.float32)
    masks = jax.vmap(lambda vertices: inside_polygon(x, y, vertices))(polygons)
    if valid is not None:
        masks = masks & jnp.asarray(valid, bool)[:, None, None]
    return masks


def box_masks(grid: GridSpec, boxes, valid=None):
    """Rasterise boxes ``(K, >=5)`` inside `jit` -> ``(K, H, W)`` bool (cell centres inside each box)."""
    return polygon_masks(grid, box_corners(boxes), valid)


def polygon_cells(grid: GridSpec, polygon) -> tuple[np.ndarray, np.ndarray]:
    """Host form: ``(rows, cols)`` of the cells whose centres lie inside a simple polygon ``(V, 2)``."""
    polygon = np.asarray(polygon, np.float64)
    row_f, col_f = grid.cell_of(polygon)
    r0, r1 = max(int(np.floor(row_f.min())), 0), min(int(np.ceil(row_f.max())), grid.rows - 1)
    c0, c1 = max(int(np.floor(col_f.min())), 0), min(int(np.ceil(col_f.max())), grid.cols - 1)
    if r0 > r1 or c0 > c1:
        return np.zeros((0,), np.int64), np.zeros((0,), np.int64)
    rows, cols = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
    x = grid.x_max_m - (rows + 0.5) * grid.resolution_m
    y = grid.y_max_m - (cols + 0.5) * grid.resolution_m
    inside = inside_polygon(x, y, polygon, xp=np)
    return rows[inside], cols[inside]


def polygons_mask(grid: GridSpec, polygons) -> np.ndarray:
    """Host form: ``(H, W)`` bool union of polygons (each ``(V, 2)``, grid frame)."""
    mask = np.zeros(grid.shape, bool)
    for polygon in polygons:
        mask[polygon_cells(grid, polygon)] = True
    return mask


def boxes_mask(grid: GridSpec, boxes) -> np.ndarray:
    """Host form: ``(H, W)`` bool union of boxes ``(K, >=5)`` (grid frame)."""
    boxes = np.asarray(boxes, np.float64)
    if boxes.size == 0:
        return np.zeros(grid.shape, bool)
    return polygons_mask(grid, box_corners(boxes.reshape(-1, boxes.shape[-1]), xp=np))


def polyline_mask(grid: GridSpec, lines, width_m: float) -> np.ndarray:
    """Host form: ``(H, W)`` bool: cells within ``width_m / 2`` of any polyline segment (lines ``(L, 2)``)."""
    mask = np.zeros(grid.shape, bool)
    for line in lines:
        for quad in segment_quads(np.asarray(line, np.float64), 0.5 * width_m):
            mask[polygon_cells(grid, quad)] = True
    return mask


def segment_quads(line, half_width) -> np.ndarray:
    """One rectangle ``(4, 2)`` per segment of a polyline ``(L, 2)``, slightly extended to close the joints."""
    d = np.diff(line, axis=0)
    length = np.linalg.norm(d, axis=1)
    keep = length > 1e-9
    a, d, length = line[:-1][keep], d[keep], length[keep]
    u = d / length[:, None]
    n = np.stack([-u[:, 1], u[:, 0]], -1) * half_width
    a = a - u * half_width
    b = a + d + 2 * u * half_width
    return np.stack([a + n, a - n, b - n, b + n], 1)
