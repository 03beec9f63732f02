"""The paper's sequence shape on the simulated world: 600 x 600 filter grid at 0.1 m, 2^18
particles, 256 x 256 network grid, 20 s scenes (five 3.5 s windows each) and as many scenes as
nuScenes has (700 train / 150 val). Hours on a CPU; meant for a GPU machine:

    python -m experiments.make_dataset --config experiments/configs/paper.py
"""

from dogm_jax.data.build import BuildConfig
from dogm_jax.filter import FilterParams
from dogm_jax.sim.scene import SimConfig


def get_config() -> BuildConfig:
    return BuildConfig(
        name="paper",
        sim=SimConfig(duration_s=20.0),
        num_train_scenes=700,
        num_val_scenes=150,
        seed=0,
        filter=FilterParams(),  # the paper's grid, 2^18 particles
        warmup_frames=10,
        network_size=256,
        scenes_per_shard=8,
    )
