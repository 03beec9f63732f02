"""Inverse sensor model: a 3D point cloud -> per-cell occupancy evidence.

The evidence is a Dempster-Shafer mass per cell over {free, occupied} with the rest on "unknown":
``occupied + free <= 1``. It is built in polar coordinates around the sensor:

1. Points go from the sensor frame into the grid frame. Invalid points (masked, NaN/inf, outside
   ``[min_range_m, max_range_m]``) are dropped and counted. Points at or below
   ``ground_max_height_m`` are ground returns; points above ``obstacle_max_height_m`` are ignored;
   the rest are obstacle hits.
2. Per azimuth bin: ``r_hit`` = nearest obstacle hit; ``r_reach`` = how far the beams provably
   travelled: ``r_hit`` where there is a hit, else the farthest ground return (else
   ``max_range_m`` if ``no_return_is_free``, else 0).
3. Per cell at range ``r`` in bin ``b``, with ``g = exp(-(r - r_hit)^2 / (2 sigma^2))``:
   occupied mass ``occupied_mass * g``; free mass ``free(r) * (1 - g)`` if ``r < r_reach``
   (``free(r)`` linear from ``free_mass_near`` to ``free_mass_far`` at ``max_range_m``); behind the
   hit and beyond range the cell stays unknown.
4. Every obstacle point also marks its own cell occupied (``occupied_mass``), so objects are as
   sharp as the points, whatever the azimuth bin width.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dogm_jax.filter import fusion
from dogm_jax.filter.params import FilterParams


class Evidence(NamedTuple):
    """Measurement masses per cell, each ``(H, W)`` float32, ``occupied + free <= 1``."""

    occupied: jax.Array
    free: jax.Array


class SensorDiagnostics(NamedTuple):
    """What happened to the points of one scan (int32 scalars)."""

    points_used: jax.Array  # valid, in range: ground + obstacle
    points_obstacle: jax.Array
    points_ground: jax.Array
    points_above: jax.Array  # above obstacle_max_height_m, ignored
    points_nonfinite: jax.Array  # NaN/inf coordinates (of those the mask kept)
    points_out_of_range: jax.Array  # outside [min_range_m, max_range_m]
    points_obstacle_outside_grid: jax.Array  # obstacle hits outside the grid (still occlude)
    pose_invalid: jax.Array  # 1 if the sensor pose was non-finite (scan dropped)


def classify_points(points, mask, sensor_pose, params: FilterParams):
    """Move points into the grid frame and sort them into ground / obstacle / dropped.

    Args:
      points: ``(N, 3)`` float, sensor frame, metres (padded; padding is masked out).
      mask: ``(N,)`` bool, True for real points.
      sensor_pose: ``(4, 4)`` sensor -> grid frame transform.
      params: filter parameters.
    Returns:
      ``(xyz, rng, is_ground, is_obstacle, sensor_xy, diagnostics)``: grid-frame points
      ``(N, 3)`` (zeros where invalid), horizontal range ``(N,)``, two ``(N,)`` bool masks,
      sensor position ``(2,)`` and a `SensorDiagnostics` (its outside-grid count filled in later).
    """
    points = jnp.asarray(points, jnp.float32)
    sensor_pose = jnp.asarray(sensor_pose, jnp.float32)
    finite_pose = jnp.all(jnp.isfinite(sensor_pose))
    candidate = jnp.where(finite_pose, sensor_pose, jnp.eye(4, dtype=jnp.float32))
    rotation = candidate[:3, :3]
    # A rigid transform: orthonormal rotation (not scaled, sheared or mirrored), last row [0, 0, 0, 1].
    rigid = (jnp.all(jnp.abs(rotation @ rotation.T - jnp.eye(3)) < 1e-3) & (jnp.linalg.det(rotation) > 0)
             & jnp.all(jnp.abs(candidate[3] - jnp.array([0.0, 0.0, 0.0, 1.0])) < 1e-6))
    pose_ok = finite_pose & rigid
    pose = jnp.where(pose_ok, candidate, jnp.eye(4, dtype=jnp.float32))
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    kept = mask & pose_ok
    valid = kept & finite
    # The rigid transform as sums of products, not a (P, 3) x (3, 3) matrix product: XLA's CPU
    # backend hands that to YNNPACK, which took ~0.9 ms for it; elementwise it fuses with the rest.
    kept_points = jnp.where(valid[:, None], points, 0.0)
    xyz = sum(kept_points[:, j, None] * pose[None, :3, j] for j in range(3)) + pose[:3, 3]
    sensor_xy = pose[:2, 3]
    rng = jnp.hypot(xyz[:, 0] - sensor_xy[0], xyz[:, 1] - sensor_xy[1])
    in_range = (rng >= params.min_range_m) & (rng <= params.max_range_m)
    used = valid & in_range
    is_ground = used & (xyz[:, 2] <= params.ground_max_height_m)
    is_above = used & (xyz[:, 2] > params.obstacle_max_height_m)
    is_obstacle = used & ~is_ground & ~is_above
    count = lambda m: jnp.sum(m, dtype=jnp.int32)
    diagnostics = SensorDiagnostics(
        points_used=count(is_ground | is_obstacle),
        points_obstacle=count(is_obstacle),
        points_ground=count(is_ground),
        points_above=count(is_above),
        points_nonfinite=count(kept & ~finite),
        points_out_of_range=count(valid & ~in_range),
        points_obstacle_outside_grid=jnp.int32(0),
        pose_invalid=(~pose_ok).astype(jnp.int32),
    )
    return xyz, rng, is_ground, is_obstacle, sensor_xy, diagnostics


# Minimax coefficients of atan(z) / z in z^2 on [0, 1] (odd polynomial, degree 11).
_ATAN_COEFFICIENTS = (0.99997726, -0.33262347, 0.19354346, -0.11643287, 0.05265332, -0.01172120)


def azimuth(dx, dy, xp=jnp):
    """``atan2(dy, dx)`` in ``[-pi, pi]`` within 2e-6 rad, by an octant reduction and a polynomial.

    XLA's CPU ``atan2`` is a scalar call per element: over the 360,000 cells of the paper's grid
    it cost ~8 ms of each filter step on a 2-core CPU; this costs ~0.5 ms (all multiplies and
    adds). ``xp=numpy`` computes the same in NumPy (the reference filter), float32 like JAX.
    """
    f32 = xp.float32
    ax, ay = xp.abs(dx).astype(f32), xp.abs(dy).astype(f32)
    z = xp.minimum(ax, ay) / xp.maximum(xp.maximum(ax, ay), f32(1e-30))
    z2 = z * z
    poly = f32(_ATAN_COEFFICIENTS[-1])
    for c in _ATAN_COEFFICIENTS[-2::-1]:
        poly = f32(c) + z2 * poly
    angle = z * poly
    angle = xp.where(ay > ax, f32(xp.pi / 2) - angle, angle)
    angle = xp.where(dx < 0, f32(xp.pi) - angle, angle)
    return xp.where(dy < 0, -angle, angle)


def azimuth_bin(dx, dy, num_bins: int, xp=jnp):
    """Azimuth bin in ``[0, num_bins)`` of direction ``(dx, dy)`` (any matching shapes)."""
    b = xp.floor((azimuth(dx, dy, xp) + xp.float32(xp.pi)) * xp.float32(num_bins / (2.0 * xp.pi))).astype(xp.int32)
    return xp.clip(b, 0, num_bins - 1)


def neighbourhood_min(values):
    """``(H, W)`` minimum over each cell's 3 x 3 neighbourhood (outside the grid ignored).

    Nine shifted slices of a padded copy, which XLA fuses into one pass; its CPU
    ``reduce_window`` took ~2 ms for this on 600 x 600 cells, the slices ~0.7 ms.
    """
    rows, cols = values.shape
    padded = jnp.pad(values, 1, constant_values=jnp.inf)
    out = values
    for di in range(3):
        for dj in range(3):
            out = jnp.minimum(out, padded[di:di + rows, dj:dj + cols])
    return out


def inverse_sensor_model(points, mask, sensor_pose, params: FilterParams):
    """Occupancy evidence of one scan.

    Args:
      points: ``(N, 3)`` float32 points in the sensor frame (padded to a static N).
      mask: ``(N,)`` bool validity of the points.
      sensor_pose: ``(4, 4)`` sensor -> grid frame transform.
      params: `FilterParams`.
    Returns:
      ``(Evidence, SensorDiagnostics)``; the evidence arrays are ``(H, W)`` float32.
    """
    grid = params.grid
    num_bins = params.num_azimuth_bins
    xyz, rng, is_ground, is_obstacle, sensor_xy, diag = classify_points(points, mask, sensor_pose, params)

    point_bin = azimuth_bin(xyz[:, 0] - sensor_xy[0], xyz[:, 1] - sensor_xy[1], num_bins)
    inf = jnp.float32(jnp.inf)
    r_hit = jax.ops.segment_min(jnp.where(is_obstacle, rng, inf), point_bin, num_bins)
    r_ground = jax.ops.segment_max(jnp.where(is_ground, rng, 0.0), point_bin, num_bins)
    has_hit = r_hit < inf
    no_return_reach = params.max_range_m if params.no_return_is_free else 0.0
    has_ground = r_ground > 0.0
    r_reach = jnp.where(has_hit, r_hit, jnp.where(has_ground, r_ground, no_return_reach))
    # A cell is free only as far as the beams of its bin's neighbours reached too: a cell beside
    # an object's edge is crossed by the beams that miss the object, but the object may cover
    # part of it, so it is hit in some scans and not in others as the ego moves; calling it
    # free in between would make a static edge flicker like a moving one.
    r_reach = jnp.minimum(r_reach, jnp.minimum(jnp.roll(r_reach, 1), jnp.roll(r_reach, -1)))

    cx, cy = grid.cell_centers()
    dx, dy = cx - sensor_xy[0], cy - sensor_xy[1]
    cell_range = jnp.hypot(dx, dy)  # (H, W)
    # The cells' bins and the (bins, 3) table, both materialised before the one gather: XLA's CPU
    # gather is a scalar loop, and fused into it the polynomial azimuth and the table's
    # producers ran inside that loop (6.5 ms of a step; now a vectorised pass, ~1 ms, and a plain gather, ~1.7).
    cell_bin = fusion.materialise_index(azimuth_bin(dx, dy, num_bins), num_bins)
    bin_table = fusion.materialise(jnp.stack([jnp.where(has_hit, r_hit, 0.0), has_hit.astype(jnp.float32), r_reach], -1))
    cell_hit, cell_has_hit, cell_reach = jnp.moveaxis(fusion.materialise(bin_table[cell_bin]), -1, 0)
    cell_has_hit = cell_has_hit > 0.5

    in_range = cell_range <= params.max_range_m
    z = (cell_range - cell_hit) / params.hit_range_std_m
    g = jnp.where(cell_has_hit & in_range, jnp.exp(-0.5 * z * z), 0.0)
    frac = jnp.clip(cell_range / params.max_range_m, 0.0, 1.0)
    free_at_range = params.free_mass_near + (params.free_mass_far - params.free_mass_near) * frac
    traversed = (cell_range < cell_reach) & in_range
    free = jnp.where(traversed, free_at_range * (1.0 - g), 0.0)
    occupied = params.occupied_mass * g

    # Splat the obstacle points into their own cells.
    flat, inside = grid.flat_index(xyz[:, :2])
    hit_range = jax.ops.segment_min(jnp.where(is_obstacle & inside, rng, inf), flat, grid.num_cells).reshape(grid.shape)
    occupied = jnp.where(hit_range < inf, params.occupied_mass, occupied)
    # No free evidence beside a hit at the same range or nearer: a cell that an object only
    # partly covers is hit in some scans and not in others as the ego moves, and calling it
    # free in between would make a static edge flicker like a moving one. (Cells in front of
    # a hit, nearer the sensor, stay free: that is where a receding object's face just was.)
    near_hit_range = neighbourhood_min(hit_range)
    beside_hit = near_hit_range < cell_range + 0.5 * grid.resolution_m
    free = jnp.where(beside_hit, 0.0, jnp.minimum(free, 1.0 - occupied))

    diag = diag._replace(points_obstacle_outside_grid=jnp.sum(is_obstacle & ~inside, dtype=jnp.int32))
    # Materialised: each of the step's many consumers of the evidence would recompute it (`fusion`).
    evidence = fusion.materialise(jnp.stack([occupied, free]).astype(jnp.float32))
    return Evidence(occupied=evidence[0], free=evidence[1]), diag
