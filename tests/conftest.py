"""Shared small configurations: tiny grids and few particles keep every test fast on 2 cores."""

import tempfile

import jax
import numpy as np
import pytest

from dogm_jax.data.build import build_dataset
from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from dogm_jax.sim import synthetic
from dogm_jax.sim.lidar import LidarSpec
from experiments.configs import notebook

# Identical programs compiled by several tests (each builds its own jitted step) are compiled
# once per session: XLA's CPU compile of a train step takes ~10 s.
jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="dogm_jax_test_cache_"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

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


# A dataset small enough to build in seconds (the notebooks' tiny size): 3 short scenes (one
# window each), a 0.5 m filter grid, a 32 x 32 network grid.
TINY = notebook.get_config("tiny").data


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """``(root, manifest)`` of the TINY dataset, built once per test session."""
    root = tmp_path_factory.mktemp("data") / "tiny"
    manifest = build_dataset(TINY, root, progress=lambda line: None)
    return root, manifest
