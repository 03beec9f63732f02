"""The demo's experiment (`experiments.demo`): the quick config with five times its training data.

Data: the quick config's world, grids and 8 s scenes, but 120 training scenes (240 sequences)
instead of 24, the same 8 val / 8 test scenes after them (16 + 16 sequences); built in 18 minutes
on a 2-core CPU with 2 processes and an experiment beside it (about 10 expected alone). Training: the quick model and step budget, every
learned method with the mirror augmentation (`TrainConfig.augment_mirror`).

Why not the quick data: with 48 training sequences the forecaster overfits within ~130 steps
and PredRNN v2 (trained on the dense future DOGM rather than sparse vehicle boxes) leads it
(soft-IoU 0.098 against 0.048, 3 seeds), the opposite of the medium study. The numbers behind
this choice, made on the validation split, are in the README ("The demo's size").
"""

import dataclasses

from dogm_jax.config import ExperimentConfig
from experiments.configs import quick

TRAIN_SCENES = 120


def get_config() -> ExperimentConfig:
    base = quick.get_config()
    # The filter of the demo's README figures (`quick.FILTER_OF_COMMITTED_RESULTS`): the README's
    # demo numbers come from datasets built so.
    data = dataclasses.replace(base.data, name="demo", num_train_scenes=TRAIN_SCENES,
                               filter=base.data.filter.replace(**quick.FILTER_OF_COMMITTED_RESULTS))
    return dataclasses.replace(base, data=data,
                               train=dataclasses.replace(base.train, augment_mirror=True),
                               dataset_dir="out/datasets/demo")


def ogm_model(kind: str):
    return quick.ogm_model(kind)
