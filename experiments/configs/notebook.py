"""The research notebooks' experiment, at three sizes (``notebooks/*.ipynb`` read it).

    from experiments.configs.notebook import get_config
    config = get_config("small")       # "tiny" (what the test suite runs), "small", "large"

tiny: 4 short scenes (train 2, val 1, test 1), a 0.5 m filter grid, a 32 x 32 network grid, a tiny model, a few steps;
seconds; its dataset and runs go to ``<root>/tiny/``. small: the quick config's dataset (shared
with the quick-config experiments at ``out/datasets/quick``: built once, about 3 minutes) and model, 160
training steps (about 3 minutes); large: the same with the quick config's 480 steps. Their
runs go to ``<root>/<size>/``.
"""

import dataclasses

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.build import BuildConfig
from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from dogm_jax.models.forecaster import ForecasterConfig
from dogm_jax.sim.lidar import LidarSpec
from dogm_jax.sim.scene import SimConfig
from experiments.configs import quick

SIZES = ("tiny", "small", "large")


def get_config(size: str = "small", root: str = "out/notebooks") -> ExperimentConfig:
    if size not in SIZES:
        raise ValueError(f"size must be one of {SIZES}, got {size!r}")
    dataset_dir = f"{root}/{size}/dataset"
    if size == "tiny":
        data = BuildConfig(
            name="notebook-tiny",
            sim=SimConfig(scene_types=("urban", "intersection"), duration_s=4.0, lidar=LidarSpec(num_rings=16, num_azimuth=500)),
            num_train_scenes=2, num_val_scenes=1, num_test_scenes=1, seed=7,
            filter=FilterParams(grid=GridSpec(-10.0, 50.0, -30.0, 30.0, 0.5), num_particles=2**13,
                                num_birth_particles=2**11, num_azimuth_bins=360),
            warmup_frames=5, network_size=32, scenes_per_shard=1)
        model = ForecasterConfig.quick(grid_size=32, encoder_widths=(8, 16), lstm_channels=16, num_lstm=2, latent_dim=8,
                                       gru_layers=1, bottlenecks_per_gru=1, distribution_downsample=1)
        train = TrainConfig(batch_size=2, epochs=2, learning_rate=1e-3, log_every_steps=1, checkpoint_every_steps=100)
        return ExperimentConfig(data=data, model=model, train=train, dataset_dir=dataset_dir)
    base = quick.get_config()
    return base if size == "large" else dataclasses.replace(base, train=dataclasses.replace(base.train, max_steps=160))
