"""The quick CPU experiment on the previous built-in world: highway-env's six scene types (IDM /
MOBIL traffic on its hand-made layouts) instead of SUMO's networks, everything else as the quick
config. The cross-world study (`experiments.cross_world`) trains on both.

    python -m experiments.make_dataset --config experiments/configs/quick_highway_env.py
"""

import dataclasses

from dogm_jax.sim.traffic import SCENE_TYPES
from experiments.configs import quick

ogm_model = quick.ogm_model


def get_config():
    config = quick.get_config()
    sim = dataclasses.replace(config.data.sim, scene_types=tuple(SCENE_TYPES))
    data = dataclasses.replace(config.data, name="quick-highway-env", sim=sim)
    return dataclasses.replace(config, data=data, dataset_dir="out/datasets/quick-highway-env")
