"""A spinning 3D lidar ray-cast against a ground plane and object prisms (jitted JAX).

Objects are prisms: a convex footprint polygon (counter-clockwise or clockwise) extruded from the
ground (z = 0) to a height. Every beam is intersected with the ground plane, every vertical face
and every roof; the nearest hit wins, so occlusion is real. The computation is vectorised over
beams x polygon edges.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class LidarSpec:
    """Beam pattern and noise of the lidar (defaults: nuScenes-like LIDAR_TOP, ~34.7k beams).

    Attributes:
      num_rings: number of elevation rings.
      elevation_min_deg / elevation_max_deg: elevation of the lowest / highest ring.
      num_azimuth: azimuth steps per revolution.
      max_range_m: beams return nothing beyond this range (3D distance).
      range_noise_std_m: Gaussian noise on the measured range.
      dropout: probability that a beam returns nothing.
    """

    num_rings: int = 32
    elevation_min_deg: float = -30.0
    elevation_max_deg: float = 10.0
    num_azimuth: int = 1084
    max_range_m: float = 70.0
    range_noise_std_m: float = 0.02
    dropout: float = 0.02

    def __post_init__(self):
        if self.num_rings < 1 or self.num_azimuth < 1:
            raise ValueError("LidarSpec.num_rings and num_azimuth must be >= 1")
        if not self.elevation_min_deg <= self.elevation_max_deg:
            raise ValueError("LidarSpec.elevation_min_deg must not exceed elevation_max_deg")
        if not (-90.0 < self.elevation_min_deg and self.elevation_max_deg < 90.0):
            raise ValueError("LidarSpec elevations must lie strictly between -90 and 90 degrees")
        if self.max_range_m <= 0 or self.range_noise_std_m < 0:
            raise ValueError("LidarSpec.max_range_m must be > 0 and range_noise_std_m >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LidarSpec.dropout must be in [0, 1), got {self.dropout}")

    @property
    def num_beams(self) -> int:
        return self.num_rings * self.num_azimuth

    def beam_angles(self):
        """``(elevation, azimuth)`` of every beam, each ``(num_beams,)`` radians (sensor frame)."""
        elevation = np.deg2rad(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.num_rings))
        # Half-step offset: no beam lies exactly on the +-pi seam.
        azimuth = (np.arange(self.num_azimuth) + 0.5) * (2.0 * math.pi / self.num_azimuth) - math.pi
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        return el.reshape(-1).astype(np.float32), az.reshape(-1).astype(np.float32)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


@jax.jit
def _nearest_hit(origin, direction, polygons, heights, valid):
    """Nearest hit distance along each beam (inf where none).

    Args:
      origin: ``(3,)`` sensor position in the world.
      direction: ``(B, 3)`` unit beam directions in the world.
      polygons: ``(K, V, 2)`` footprints; heights ``(K,)``; valid ``(K,)`` bool.
    Returns:
      ``(B,)`` float32 3D distance.
    """
    ox, oy, oz = origin[0], origin[1], origin[2]
    dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
    horizontal = jnp.maximum(jnp.hypot(dx, dy), 1e-9)
    ux, uy = dx / horizontal, dy / horizontal  # horizontal unit direction
    slope = dz / horizontal  # dz per metre of horizontal travel
    inf = jnp.float32(jnp.inf)

    t_ground = jnp.where(dz < 0, -oz / jnp.where(dz < 0, dz, -1.0), inf)

    a = polygons  # (K, V, 2)
    e = jnp.roll(polygons, -1, axis=1) - a
    # 2D ray (o + s u) against segment (a + lam e): s = cross(a - o, e) / cross(u, e).
    rel_x, rel_y = a[..., 0] - ox, a[..., 1] - oy  # (K, V)
    denom = _cross(ux[:, None, None], uy[:, None, None], e[None, ..., 0], e[None, ..., 1])  # (B, K, V)
    safe = jnp.where(jnp.abs(denom) > 1e-9, denom, 1.0)
    s = _cross(rel_x, rel_y, e[..., 0], e[..., 1])[None] / safe
    lam = _cross(rel_x[None], rel_y[None], ux[:, None, None], uy[:, None, None]) / safe
    z = oz + s * slope[:, None, None]
    h = heights[None, :, None]
    wall_ok = (jnp.abs(denom) > 1e-9) & (s > 0) & (lam >= 0) & (lam <= 1) & (z >= 0) & (z <= h) & valid[None, :, None]
    s_wall = jnp.min(jnp.where(wall_ok, s, inf), axis=(1, 2))

    # Roofs: the beam crosses z = height at horizontal distance s_roof; inside the footprint?
    sloped = jnp.abs(slope[:, None]) > 1e-9
    s_roof = jnp.where(sloped, (heights[None, :] - oz) / jnp.where(sloped, slope[:, None], 1.0), -1.0)  # (B, K)
    px = ox + s_roof * ux[:, None]
    py = oy + s_roof * uy[:, None]
    area2 = jnp.sum(_cross(a[..., 0], a[..., 1], jnp.roll(a, -1, 1)[..., 0], jnp.roll(a, -1, 1)[..., 1]), axis=1)
    orient = jnp.where(area2 >= 0, 1.0, -1.0)  # (K,)
    side = _cross(e[None, ..., 0], e[None, ..., 1], px[..., None] - a[None, ..., 0], py[..., None] - a[None, ..., 1])
    inside = jnp.all(side * orient[None, :, None] >= 0, axis=-1) & (jnp.abs(area2) > 0)[None]
    roof_ok = inside & (s_roof > 0) & valid[None, :]
    s_roof = jnp.min(jnp.where(roof_ok, s_roof, inf), axis=1)
    # Horizontal distance -> distance along the (unit) beam.
    return jnp.minimum(t_ground, jnp.minimum(s_wall, s_roof) / horizontal)


def cast_scan(spec: LidarSpec, sensor_pose, polygons, heights, valid, key):
    """Simulate one lidar sweep.

    Args:
      spec: the lidar.
      sensor_pose: ``(4,)`` ``(x, y, z, yaw)`` of the sensor in the world (z = mount height above
        the ground plane); the sensor frame is level (no roll / pitch).
      polygons: ``(K, V, 2)`` object footprints in the world; heights: ``(K,)`` metres;
      valid: ``(K,)`` bool (padding objects are invalid).
      key: PRNG key for range noise and dropout.
    Returns:
      ``(points, mask)``: ``(num_beams, 3)`` float32 points in the sensor frame (zeros where no
      return) and ``(num_beams,)`` bool.
    """
    elevation, azimuth = spec.beam_angles()
    polygons, heights, valid = np.asarray(polygons), np.asarray(heights), np.asarray(valid)
    if polygons.shape[0] == 0:  # no objects: one invalid placeholder keeps the shapes non-empty
        polygons, heights, valid = np.zeros((1, 4, 2)), np.zeros((1,)), np.zeros((1,), bool)
    return _cast(
        jnp.asarray(elevation), jnp.asarray(azimuth), jnp.asarray(sensor_pose, jnp.float32),
        jnp.asarray(polygons, jnp.float32), jnp.asarray(heights, jnp.float32), jnp.asarray(valid, bool),
        key, spec.max_range_m, spec.range_noise_std_m, spec.dropout,
    )


@jax.jit
def _cast(elevation, azimuth, sensor_pose, polygons, heights, valid, key, max_range, noise_std, dropout):
    x, y, z, yaw = sensor_pose[0], sensor_pose[1], sensor_pose[2], sensor_pose[3]
    local = jnp.stack(
        [jnp.cos(elevation) * jnp.cos(azimuth), jnp.cos(elevation) * jnp.sin(azimuth), jnp.sin(elevation)], -1
    )
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    world = jnp.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], -1)
    t = _nearest_hit(jnp.stack([x, y, z]), world, polygons, heights, valid)
    k_noise, k_drop = jax.random.split(key)
    t_meas = t + noise_std * jax.random.normal(k_noise, t.shape)
    mask = (t <= max_range) & (jax.random.uniform(k_drop, t.shape) >= dropout) & (t_meas > 0)
    points = jnp.where(mask[:, None], local * t_meas[:, None], 0.0)
    return points.astype(jnp.float32), mask
