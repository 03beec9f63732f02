"""The paper's experiment on the simulated world. Data: the paper's sequence shape: 600 x 600 filter grid at 0.1 m, 2^18
particles, 256 x 256 network grid, 20 s scenes (five 3.5 s windows each) and as many scenes as
nuScenes has (700 train / 150 val). Model and training: the paper's. Hours on a CPU; meant for
a GPU machine:

    python -m experiments.make_dataset --config experiments/configs/paper.py
    python -m experiments.train --config experiments/configs/paper.py --out out/train/paper
"""

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.build import BuildConfig
from dogm_jax.filter import FilterParams
from dogm_jax.models.forecaster import ForecasterConfig
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.sim.scene import SimConfig


def get_config() -> ExperimentConfig:
    # The paper's training: Adam 2e-4, batch 6, 85 epochs, lambda_b 1, lambda_k 0.005, pos weight 5.
    return ExperimentConfig(data=data_config(), model=ForecasterConfig.paper(), train=TrainConfig(),
                            dataset_dir="out/datasets/paper")


def data_config() -> BuildConfig:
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


def ogm_model(kind: str) -> OGMConfig:
    """The baselines at PredRNN v2's published size (4 layers of 128, 5 x 5 kernels, patches of 4)."""
    return OGMConfig.paper(kind, grid_size=256)
