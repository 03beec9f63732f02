"""The paper's experiment on real nuScenes (a GPU job; the dataset must be on disk).

    export NUSCENES_DATAROOT=/data/sets/nuscenes     # holds v1.0-trainval/, samples/, sweeps/, maps/
    python -m experiments.make_dataset --config experiments/configs/nuscenes.py
    python -m experiments.compare_ogm --config experiments/configs/nuscenes.py
    python -m experiments.ablation --config experiments/configs/nuscenes.py

``NUSCENES_VERSION=v1.0-mini`` uses the mini version and its mini_train / mini_val splits. The
official train / val lists of v1.0-trainval come from nuscenes-devkit (``pip install --no-deps
nuscenes-devkit``) or from a JSON file named by ``NUSCENES_SPLITS_FILE``. Data as the paper:
the 600 x 600 grid at 0.1 m, 2^18 particles, 256 x 256 network grid, 3.5 s windows.
"""

import os

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.build import BuildConfig
from dogm_jax.data.nuscenes import NuScenesConfig
from dogm_jax.filter import FilterParams
from dogm_jax.models.forecaster import ForecasterConfig
from dogm_jax.models.ogm import OGMConfig


def get_config() -> ExperimentConfig:
    data = data_config()
    return ExperimentConfig(data=data, model=ForecasterConfig.paper(), train=TrainConfig(),
                            dataset_dir=f"out/datasets/{data.name}")


def data_config() -> BuildConfig:
    version = os.environ.get("NUSCENES_VERSION", "v1.0-trainval")
    mini = version == "v1.0-mini"
    return BuildConfig(
        name="nuscenes-mini" if mini else "nuscenes",
        source="nuscenes",
        nuscenes=NuScenesConfig(dataroot=os.environ.get("NUSCENES_DATAROOT", "/data/sets/nuscenes"), version=version,
                                train_split="mini_train" if mini else "train", val_split="mini_val" if mini else "val",
                                splits_file=os.environ.get("NUSCENES_SPLITS_FILE", "")),
        filter=FilterParams(),
        warmup_frames=10,
        network_size=256,
        scenes_per_shard=8,
    )


def ogm_model(kind: str) -> OGMConfig:
    return OGMConfig.paper(kind, grid_size=256)
