"""From an occupancy-grid prediction to a vehicle prediction, as the paper does for OGM baselines.

An OGM predictor forecasts every kind of occupancy (walls, parked and moving cars, pedestrians).
To compare it with a vehicle forecaster (Section V-B of the paper) its occupied probability
``static + dynamic`` is kept only where a vehicle could be:

1. on the drivable area;
2. not on cells of other categories (pedestrians, barriers, ... at that time);
3. within ``radius_m`` (2 m) of some annotated vehicle at that time (the ground truth, as in
   the paper: this favours the baseline, it can only remove false positives).

All three masks come with each sequence (`dogm_jax.data.loader.decode`: ``drivable``, ``other``,
and ``target_all``, which also covers the ego box).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

NEAR_VEHICLE_M = 2.0


def disk_offsets(radius_cells: float) -> np.ndarray:
    """``(K, 2)`` integer (row, col) offsets within ``radius_cells`` of the origin (origin included)."""
    r = int(np.floor(radius_cells))
    rows, cols = np.mgrid[-r : r + 1, -r : r + 1]
    inside = rows**2 + cols**2 <= radius_cells**2 + 1e-9
    return np.stack([rows[inside], cols[inside]], -1)


def dilate(mask, radius_cells: float):
    """Cells within ``radius_cells`` (centre to centre) of a True cell of ``mask`` ``(..., H, W)``."""
    mask = jnp.asarray(mask, bool)
    h, w = mask.shape[-2:]
    r = int(np.floor(radius_cells))
    padded = jnp.pad(mask, [(0, 0)] * (mask.ndim - 2) + [(r, r), (r, r)])
    out = jnp.zeros_like(mask)
    for dr, dc in disk_offsets(radius_cells):
        out = out | padded[..., r + dr : r + dr + h, r + dc : r + dc + w]
    return out


def vehicle_rules(drivable, other, vehicles, resolution_m: float, radius_m: float = NEAR_VEHICLE_M) -> dict:
    """The three rules' masks ``{"drivable", "not_other", "near_vehicle"}``, each ``(B, T, H, W)``
    bool (arguments as `ogm_to_vehicles`); a cell is kept where all three hold."""
    drivable = jnp.broadcast_to((jnp.asarray(drivable) > 0)[:, None], jnp.asarray(other).shape)
    near = dilate(jnp.asarray(vehicles) > 0, radius_m / resolution_m)
    return {"drivable": drivable, "not_other": ~(jnp.asarray(other) > 0), "near_vehicle": near}


@functools.partial(jax.jit, static_argnames=("resolution_m", "radius_m"))
def ogm_to_vehicles(dogm, drivable, other, vehicles, resolution_m: float, radius_m: float = NEAR_VEHICLE_M):
    """Vehicle probabilities from predicted DOGM images.

    Args:
      dogm: ``(B, T, H, W, 3)`` predicted [unknown, dynamic, static] at the future steps.
      drivable: ``(B, H, W)`` 0/1; other: ``(B, T, H, W)`` 0/1 cells of other categories;
      vehicles: ``(B, T, H, W)`` 0/1 annotated vehicles (all of them, ego included) at those steps.
      resolution_m: cell size of the grids; radius_m: the distance rule (2 m in the paper).
    Returns:
      ``(B, T, H, W)`` float32: ``static + dynamic`` where all three rules keep the cell, else 0.
    """
    occupied = jnp.clip(dogm[..., 1] + dogm[..., 2], 0.0, 1.0)
    rules = vehicle_rules(drivable, other, vehicles, resolution_m, radius_m)
    keep = rules["drivable"] & rules["not_other"] & rules["near_vehicle"]
    return jnp.where(keep, occupied, 0.0).astype(jnp.float32)


def dogm_to_vehicles(dogm, batch: dict, grid):
    """`ogm_to_vehicles` with the masks of a loader batch; dogm ``(B, 5, h, w, 3)`` at t+0.5 ...;
    ``grid``: the batch's `GridSpec` (its resolution sets the 2 m rule in cells)."""
    return ogm_to_vehicles(dogm, batch["drivable"], batch["other"][:, 1:], batch["target_all"][:, 1:],
                           resolution_m=grid.resolution_m)
