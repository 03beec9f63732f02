"""The map raster and area-preserving resizing (host side, NumPy).

Binary shapes go through `dogm_jax.geometry`'s one rasteriser (cell centre inside). Shapes are rasterised
directly at the resolution they are needed at (filter grid or network grid) rather than resampled,
so a box stays a box at any size. Probability images are resized with `area_resize`, which
averages exactly the source area under each output cell (mass is preserved).
"""

from __future__ import annotations

import numpy as np

from dogm_jax import geometry
from dogm_jax.data.frames import points_to_frame
from dogm_jax.grid import GridSpec
from dogm_jax.scene import VectorMap


def direction_code(heading_rad) -> np.ndarray:
    """Lane direction encoding of the map's third channel (see `map_raster`)."""
    fraction = np.mod(np.asarray(heading_rad) + 0.5 * np.pi, 2.0 * np.pi) / (2.0 * np.pi)
    return 0.1 + 0.9 * fraction


def mirrored_direction_code(code) -> np.ndarray:
    """The direction channel of a map mirrored left-right (grid frame y -> -y, so heading
    theta -> -theta): a `direction_code` value maps to the code of the negated heading; 0 (off
    lanes) stays 0. ``code``: any shape, values in {0} and [0.1, 1]."""
    code = np.asarray(code)
    fraction = (code - 0.1) / 0.9  # ((theta + pi/2) mod 2 pi) / 2 pi
    # -theta + pi/2 = pi - (theta + pi/2), so the fraction f becomes (1/2 - f) mod 1.
    mirrored = (0.1 + 0.9 * np.mod(0.5 - fraction, 1.0)).astype(code.dtype)
    return np.where(code > 0, mirrored, code)


def map_raster(grid: GridSpec, vector_map: VectorMap, world_to_grid, line_width_m: float = 0.3,
               lane_half_width_m: float = 1.75) -> np.ndarray:
    """The 3-channel map raster ``(H, W, 3)`` float32 in the grid frame.

    Channels:
      0. drivable area (1 inside a drivable polygon);
      1. lane dividers and road edges (1 within ``max(line_width_m, 1.5 * resolution) / 2`` of them);
      2. lane direction: within ``lane_half_width_m`` of a lane centre line, the direction of travel
         ``theta`` (grid frame: 0 = heading up / ahead, counter-clockwise positive) encoded as
         ``0.1 + 0.9 * ((theta + pi/2) mod 2 pi) / (2 pi)``: ahead 0.325, left 0.55, towards the
         ego (oncoming) 0.775, right 0.1 (just above) / 1.0 (just below): the seam sits on traffic
         crossing to the right, the rarest direction on a straight road. 0 off lanes. Where lanes
         overlap, the last lane in the map wins.

    Args:
      world_to_grid: ``(4, 4)`` world -> grid frame transform.
    """
    raster = np.zeros(grid.shape + (3,), np.float32)
    raster[..., 0] = geometry.polygons_mask(grid, [points_to_frame(world_to_grid, p) for p in vector_map.drivable_area])
    lines = [points_to_frame(world_to_grid, line) for line in (*vector_map.lane_dividers, *vector_map.road_edges)]
    raster[..., 1] = geometry.polyline_mask(grid, lines, max(line_width_m, 1.5 * grid.resolution_m))
    rotation = np.arctan2(world_to_grid[1, 0], world_to_grid[0, 0])
    for line, heading in zip(vector_map.lane_centerlines, vector_map.lane_headings):
        local = points_to_frame(world_to_grid, line)
        if not _near_grid(grid, local, lane_half_width_m):
            continue
        # Per segment: the heading at its start vertex.
        quads = geometry.segment_quads(local, lane_half_width_m)
        codes = direction_code(np.asarray(heading)[:-1][np.linalg.norm(np.diff(local, axis=0), axis=1) > 1e-9] + rotation)
        for quad, code in zip(quads, codes):
            raster[..., 2][geometry.polygon_cells(grid, quad)] = code
    return raster


def junction_near(vector_map: VectorMap, xy, radius_m: float = 20.0, contact_m: float = 1.0,
                  min_angle_deg: float = 30.0) -> bool:
    """Whether lanes of crossing directions meet within ``radius_m`` of the point ``xy`` ``(2,)``.

    A junction is where the centre lines of two different lanes cross: they come within
    ``contact_m`` of each other away from their ends (>= 2 samples in), with headings
    ``min_angle_deg`` to ``180 - min_angle_deg`` apart: crossing and turning lanes at an
    intersection, entries of a roundabout. Parallel lanes, oncoming lanes, a lane joining the next
    at a bend and the shallow merges of freeway ramps do not count. Works on any source's map
    (lane centre lines with headings sampled about every metre).
    """
    xy = np.asarray(xy, np.float64)[:2]
    points, headings, lane = [], [], []
    for k, (line, heading) in enumerate(zip(vector_map.lane_centerlines, vector_map.lane_headings)):
        near = np.linalg.norm(np.asarray(line)[:, :2] - xy, axis=1) <= radius_m
        sample = np.arange(len(line))
        near &= np.minimum(sample, len(line) - 1 - sample) >= 2
        if near.any():
            points.append(np.asarray(line)[near, :2])
            headings.append(np.asarray(heading)[near])
            lane.append(np.full(int(near.sum()), k))
    if len(points) < 2:
        return False
    points, headings, lane = np.concatenate(points), np.concatenate(headings), np.concatenate(lane)
    close = np.linalg.norm(points[:, None] - points[None], axis=-1) <= contact_m
    angle = np.abs(np.angle(np.exp(1j * (headings[:, None] - headings[None]))))
    lo = np.radians(min_angle_deg)
    crossing = close & (lane[:, None] != lane[None]) & (angle >= lo) & (angle <= np.pi - lo)
    return bool(crossing.any())


def _near_grid(grid: GridSpec, points, margin) -> bool:
    return bool(np.any((points[:, 0] > grid.x_min_m - margin) & (points[:, 0] < grid.x_max_m + margin)
                       & (points[:, 1] > grid.y_min_m - margin) & (points[:, 1] < grid.y_max_m + margin)))


def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """``(n_out, n_in)``: fraction of each output cell covered by each input cell (rows sum to 1)."""
    edges_in = np.arange(n_in + 1) / n_in
    edges_out = np.arange(n_out + 1) / n_out
    lo = np.maximum(edges_out[:-1, None], edges_in[None, :-1])
    hi = np.minimum(edges_out[1:, None], edges_in[None, 1:])
    return np.clip(hi - lo, 0.0, None) * n_out


def area_resize(image, size: tuple[int, int]) -> np.ndarray:
    """Area-preserving resize of ``(..., H, W, C)`` to ``(..., h, w, C)`` (float32).

    Each output cell is the mean of the input over its footprint (fractional overlaps weighted
    exactly), so the total of any channel scales by ``(h * w) / (H * W)``, i.e. probability mass
    and vehicle area are preserved in metres.
    """
    image = np.asarray(image, np.float32)
    rows = area_weights(image.shape[-3], size[0]).astype(np.float32)
    cols = area_weights(image.shape[-2], size[1]).astype(np.float32)
    return np.einsum("ih,...hwc,jw->...ijc", rows, image, cols, optimize=True).astype(np.float32)
