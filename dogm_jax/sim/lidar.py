"""A spinning 3D lidar ray-cast against a ground plane and object prisms (jitted JAX).

Objects are prisms: a convex footprint polygon (counter-clockwise or clockwise) extruded from the
ground (z = 0) to a height. Every beam is intersected with the ground plane, every vertical face
and every roof; the nearest hit wins, so occlusion is real. The computation is vectorised over
beams x polygon edges (factored: azimuths x edges, then rings x azimuths x objects).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax.checks import check_fields, integer, number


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
        elevation = number(-90.0, 90.0, lo_open=True, hi_open=True)
        check_fields(self, {"num_rings": integer(1), "elevation_min_deg": elevation, "elevation_max_deg": elevation,
                            "num_azimuth": integer(1), "max_range_m": number(0, lo_open=True), "range_noise_std_m": number(0),
                            "dropout": number(0, 1, hi_open=True)})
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
        """``(elevation (R,), azimuth (A,))`` radians in the sensor frame.

        Beam ``r * A + a`` of a scan is ring ``r`` (lowest first) at azimuth ``a``.
        """
        elevation = np.deg2rad(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.num_rings))
        # Half-step offset: no beam lies exactly on the +-pi seam.
        azimuth = (np.arange(self.num_azimuth) + 0.5) * (2.0 * math.pi / self.num_azimuth) - math.pi
        return elevation.astype(np.float32), azimuth.astype(np.float32)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _footprint_intervals(origin_xy, ux, uy, polygons, valid):
    """Where each horizontal ray crosses each convex footprint.

    Args:
      origin_xy: ``(2,)`` sensor position; ux, uy: ``(A,)`` horizontal unit directions.
      polygons: ``(K, V, 2)`` convex footprints (either orientation); valid: ``(K,)`` bool.
    Returns:
      ``(s_in, s_out)``, each ``(A, K)``: horizontal distances of entry and exit (``inf`` where
      the ray misses, or where the sensor is inside the footprint: such objects are ignored).
    """
    a = polygons
    e = jnp.roll(polygons, -1, axis=1) - a
    rel_x, rel_y = a[..., 0] - origin_xy[0], a[..., 1] - origin_xy[1]  # (K, V)
    # Ray (o + s u) against edge (a + lam e): s = cross(a - o, e) / cross(u, e).
    denom = _cross(ux[:, None, None], uy[:, None, None], e[None, ..., 0], e[None, ..., 1])  # (A, K, V)
    ok = jnp.abs(denom) > 1e-9
    safe = jnp.where(ok, denom, 1.0)
    s = _cross(rel_x, rel_y, e[..., 0], e[..., 1])[None] / safe
    lam = _cross(rel_x[None], rel_y[None], ux[:, None, None], uy[:, None, None]) / safe
    hit = ok & (lam >= -1e-6) & (lam <= 1.0 + 1e-6)
    inf = jnp.float32(jnp.inf)
    s_in = jnp.min(jnp.where(hit, s, inf), axis=-1)
    s_out = jnp.max(jnp.where(hit, s, -inf), axis=-1)
    usable = valid[None, :] & (s_in > 0) & (s_out >= s_in)
    return jnp.where(usable, s_in, inf), jnp.where(usable, s_out, inf)


@jax.jit
def _nearest_hit(origin, elevation, azimuth_world, polygons, heights, valid):
    """Nearest hit distance of every beam (inf where none).

    A spinning lidar's beams share their azimuth across rings, so each horizontal ray is
    intersected with the footprints once (azimuths x objects x edges) and each ring only decides
    at which height it meets the entry face, or whether it comes down on the roof (rings x
    azimuths x objects): the same prism geometry as casting every beam against every edge, at a
    fraction of the work.

    Args:
      origin: ``(3,)`` sensor position in the world.
      elevation: ``(R,)`` ring elevations; azimuth_world: ``(A,)`` beam azimuths in the world.
      polygons: ``(K, V, 2)`` convex footprints; heights ``(K,)``; valid ``(K,)`` bool.
    Returns:
      ``(R, A)`` float32 3D distances.
    """
    oz = origin[2]
    ux, uy = jnp.cos(azimuth_world), jnp.sin(azimuth_world)
    s_in, s_out = _footprint_intervals(origin[:2], ux, uy, polygons, valid)  # (A, K)
    # Per (azimuth, object), the rings that hit it form an interval of slopes tan(elevation):
    # the entry face spans [-oz, h - oz] / s_in; a descending beam above the face at entry still
    # lands on the roof if it gets down to h before the exit, i.e. down to slope (h - oz) / s_out.
    rise = (heights - oz)[None, :]  # (1, K)
    hit_any = jnp.isfinite(s_in)
    s_in_safe = jnp.where(hit_any, s_in, 1.0)
    wall_low = jnp.where(hit_any, -oz / s_in_safe, jnp.inf)
    wall_high = rise / s_in_safe
    roof_low = jnp.minimum(rise / jnp.where(hit_any, s_out, 1.0), 0.0)
    high = jnp.maximum(wall_high, roof_low)
    slope = jnp.tan(elevation)  # (R,)
    inv_slope = 1.0 / jnp.where(slope < 0, slope, -1.0)

    def nearest_for_ring(ring_slope, ring_inv_slope):  # -> (A,)
        inside = (ring_slope >= wall_low) & (ring_slope <= high)
        distance = jnp.where(ring_slope <= wall_high, s_in, rise * ring_inv_slope)
        return jnp.min(jnp.where(inside, distance, jnp.inf), axis=-1)

    # One ring at a time keeps the working set at (A, K) (in cache) instead of (R, A, K).
    s_object = jax.lax.map(lambda args: nearest_for_ring(*args), (slope, inv_slope))  # (R, A)
    s_ground = jnp.where(slope < 0, -oz * inv_slope, jnp.inf)[:, None]
    return jnp.minimum(s_object, s_ground) / jnp.cos(elevation)[:, None]


def cast_scan(spec: LidarSpec, sensor_pose, polygons, heights, valid, key):
    """Simulate one lidar sweep.

    Args:
      spec: the lidar.
      sensor_pose: ``(4,)`` ``(x, y, z, yaw)`` of the sensor in the world (z = mount height above
        the ground plane); the sensor frame is level (no roll / pitch).
      polygons: ``(K, V, 2)`` convex object footprints in the world (a footprint that contains
        the sensor is ignored); heights: ``(K,)`` metres; valid: ``(K,)`` bool (padding objects
        are invalid).
      key: PRNG key for range noise and dropout.
    Returns:
      ``(points, mask)``: ``(num_beams, 3)`` float32 points in the sensor frame (zeros where no
      return) and ``(num_beams,)`` bool; beams ordered as in `LidarSpec.beam_angles`.
    """
    elevation, azimuth = spec.beam_angles()
    sensor_pose = np.asarray(sensor_pose, np.float64)
    polygons = np.asarray(polygons, np.float64)
    if polygons.size == 0:
        polygons = np.zeros((0, 4, 2))
    if polygons.ndim != 3 or polygons.shape[-1] != 2:
        raise ValueError(f"cast_scan: polygons must be (K, V, 2) footprints, got shape {polygons.shape}")
    heights, valid = np.asarray(heights, np.float32).reshape(-1), np.asarray(valid, bool).reshape(-1)
    if not (polygons.shape[0] == heights.shape[0] == valid.shape[0]):
        raise ValueError(f"cast_scan: polygons {polygons.shape}, heights {heights.shape} and valid {valid.shape} "
                         "must describe the same number of objects")
    # Objects wholly beyond the lidar's range cannot be hit: drop them before casting.
    centred64 = polygons - sensor_pose[None, None, :2]
    centre = centred64.mean(axis=1)
    radius = np.linalg.norm(centred64 - centre[:, None], axis=-1).max(axis=1, initial=0.0)
    reachable = valid & (np.linalg.norm(centre, axis=-1) - radius <= spec.max_range_m)
    centred64, heights = centred64[reachable], heights[reachable]
    # Pad the object count to a power of two (>= 16) so that scenes of similar size share one
    # compiled program; compute in sensor-centred coordinates so float32 keeps millimetres far
    # from the world origin.
    k = centred64.shape[0]
    padded = max(16, 1 << max(k - 1, 0).bit_length())
    centred = np.zeros((padded,) + polygons.shape[1:], np.float32)
    centred[:k] = centred64
    pad_heights = np.zeros((padded,), np.float32)
    pad_heights[:k] = heights
    pad_valid = np.zeros((padded,), bool)
    pad_valid[:k] = True
    local_pose = np.array([0.0, 0.0, sensor_pose[2], sensor_pose[3]], np.float32)
    return _cast(
        jnp.asarray(elevation), jnp.asarray(azimuth), jnp.asarray(local_pose), jnp.asarray(centred),
        jnp.asarray(pad_heights), jnp.asarray(pad_valid), key, spec.max_range_m, spec.range_noise_std_m, spec.dropout,
    )


@jax.jit
def _cast(elevation, azimuth, sensor_pose, polygons, heights, valid, key, max_range, noise_std, dropout):
    x, y, z, yaw = sensor_pose[0], sensor_pose[1], sensor_pose[2], sensor_pose[3]
    t = _nearest_hit(jnp.stack([x, y, z]), elevation, azimuth + yaw, polygons, heights, valid).reshape(-1)
    el, az = jnp.meshgrid(elevation, azimuth, indexing="ij")
    el, az = el.reshape(-1), az.reshape(-1)
    local = jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)], -1)
    k_noise, k_drop = jax.random.split(key)
    t_meas = t + noise_std * jax.random.normal(k_noise, t.shape)
    mask = (t <= max_range) & (jax.random.uniform(k_drop, t.shape) >= dropout) & (t_meas > 0)
    points = jnp.where(mask[:, None], local * t_meas[:, None], 0.0)
    return points.astype(jnp.float32), mask
