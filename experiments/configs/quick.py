"""Quick CPU dataset: 32 simulated scenes of 8 s (2 windows each: 48 train / 16 val sequences),
the paper's 60 x 60 m window filtered at 0.2 m, a 64 x 64 network grid.

Builds in about 3 minutes on a 2-core CPU:

    python -m experiments.make_dataset --config experiments/configs/quick.py
"""

from dogm_jax.data.build import BuildConfig
from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from dogm_jax.sim.scene import SimConfig


def get_config() -> BuildConfig:
    return BuildConfig(
        name="quick",
        sim=SimConfig(duration_s=8.0),
        num_train_scenes=24,
        num_val_scenes=8,
        seed=0,
        # The paper's 60 x 60 m window at 0.2 m instead of 0.1 m: 4x fewer cells to filter.
        filter=FilterParams(grid=GridSpec(-10.0, 50.0, -30.0, 30.0, 0.2), num_particles=2**16,
                            num_birth_particles=2**13),
        network_size=64,
        scenes_per_shard=4,
    )
