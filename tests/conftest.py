"""Shared small configurations: tiny grids and few particles keep every test fast on 2 cores."""

import jax
import numpy as np
import pytest

from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from dogm_jax.sim import synthetic
from dogm_jax.sim.lidar import LidarSpec

# 30 m x 30 m at 0.2 m (150 x 150), sensor at the origin, 5 m behind the grid's far... near edge.
SMALL_GRID = GridSpec(-5.0, 25.0, -15.0, 15.0, 0.2)
SMALL_LIDAR = LidarSpec(num_rings=16, num_azimuth=400, max_range_m=40.0, range_noise_std_m=0.02, dropout=0.0)


@pytest.fixture(scope="session")
def small_params():
    return FilterParams(
        grid=SMALL_GRID,
        num_particles=2**14,
        num_birth_particles=2**12,
        num_azimuth_bins=360,
        max_range_m=40.0,
    )


@pytest.fixture(scope="session")
def simulate_small():
    """``simulate_small(world, num_frames)`` -> ScanSequence at 10 Hz from a static ego (cached)."""
    cache = {}

    def run(world: synthetic.BoxWorld, num_frames: int, seed: int = 0):
        key = (world.boxes.tobytes(), world.velocities.tobytes(), num_frames, seed)
        if key not in cache:
            cache[key] = synthetic.simulate(world, num_frames, 0.1, jax.random.key(seed), SMALL_LIDAR)
        return cache[key]

    return run


def box_world(*boxes):
    """BoxWorld from tuples ``(cx, cy, yaw, length, width, height, vx, vy)``."""
    arr = np.asarray(boxes, np.float32)
    return synthetic.BoxWorld(arr[:, :6], arr[:, 6:8])
