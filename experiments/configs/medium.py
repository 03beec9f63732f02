"""The medium study size: ten times the quick config's sequences, a test split, the same models.

Data: 240 simulated scenes of 12 s of the default world (the quick config's scene types),
3 windows each: 480 train / 120 val / 120 test sequences (the quick config: 48 / 16 / 16);
everything else as the quick config (60 x 60 m at 0.2 m, 64 x 64 network grid). Build it with
both cores: ``python -m experiments.make_dataset --config experiments/configs/medium.py --num-workers 2``.
Training: 480 optimiser steps per model (6 epochs of 80 steps), the same for every learned
method; checkpoints chosen by validation loss. At 240 steps (the budget until 2026-12-18)
PredRNN v2's checkpoint was still a faint haze that the post-processing scored well, and the
study's verdicts on claims 1 and 2 were the budget's (README, "The study").

    python -m experiments.study --config experiments/configs/medium.py --seeds 0 1 2
"""

import dataclasses

from experiments.configs import quick

ogm_model = quick.ogm_model


def get_config():
    config = quick.get_config()
    # The filter of the study (`quick.FILTER_OF_COMMITTED_RESULTS`): the committed units of
    # experiments/results/medium were computed on datasets built so, and stay valid only so.
    data = dataclasses.replace(config.data, name="medium", sim=dataclasses.replace(config.data.sim, duration_s=12.0),
                               num_train_scenes=160, num_val_scenes=40, num_test_scenes=40,
                               filter=config.data.filter.replace(**quick.FILTER_OF_COMMITTED_RESULTS))
    train = dataclasses.replace(config.train, epochs=6, max_steps=480, checkpoint_every_steps=200)
    return dataclasses.replace(config, data=data, train=train, dataset_dir="out/datasets/medium")

