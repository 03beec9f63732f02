"""The quick CPU experiment.

Data: 40 simulated scenes of 8 s (2 windows each: 48 train / 16 val / 16 test sequences) of the default world (SUMO
networks; `quick_highway_env.py` is the same on highway-env), the paper's
60 x 60 m window filtered at 0.2 m, a 64 x 64 network grid; builds in about 4 minutes on a
2-core CPU. Model: `ForecasterConfig.quick` (~0.5 M parameters). Training: 60 epochs = 480
optimiser steps (about 10 minutes), by steps so that every machine trains the same model.

    python -m experiments.make_dataset --config experiments/configs/quick.py
    python -m experiments.train --config experiments/configs/quick.py --out out/train/quick
"""

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.build import BuildConfig
from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from dogm_jax.models.forecaster import ForecasterConfig
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.sim.scene import SimConfig

# The filter that the demo's README figures and the medium study's committed units were measured
# with (`demo.py`, `medium.py`): without the edge velocity, added after them, and with the two
# defaults that changed after them, the vacancy's arrival gate (off), the motion memory (0.5 s)
# and the reveal guard (off), and without the face heading, the turning particles, the face
# turn rate, the vacancy's motion gate, the static surface and unseen guards and the edge fits'
# departure pooling (added or made the default after them).
FILTER_OF_COMMITTED_RESULTS = {"edge_velocity": False, "vacancy_arrival_gate": 0.0, "motion_memory_s": 0.5,
                               "reveal_guard": False, "face_heading_concentration": 0.0, "turn_rate_noise_rad_per_sqrt_s": 0.0,
                               "face_turn_rate_std_rad_per_s": 0.0, "edge_turn_gate_rad_per_s": 0.0,
                               "vacancy_motion_gate": 0.0, "static_surface_guard": False, "unseen_guard": False,
                               "edge_departure_pooling": False}


def get_config() -> ExperimentConfig:
    return ExperimentConfig(data=data_config(), model=ForecasterConfig.quick(grid_size=64),
                            train=TrainConfig(batch_size=6, epochs=60, learning_rate=1e-3, grad_clip=5.0,
                                              log_every_steps=8, checkpoint_every_steps=200),
                            dataset_dir="out/datasets/quick")


def data_config() -> BuildConfig:
    return BuildConfig(
        name="quick",
        sim=SimConfig(duration_s=8.0),
        num_train_scenes=24,
        num_val_scenes=8,
        num_test_scenes=8,
        seed=0,
        # The paper's 60 x 60 m window at 0.2 m instead of 0.1 m: 4x fewer cells to filter.
        filter=FilterParams(grid=GridSpec(-10.0, 50.0, -30.0, 30.0, 0.2), num_particles=2**16,
                            num_birth_particles=2**13),
        network_size=64,
        scenes_per_shard=4,
    )


def ogm_model(kind: str) -> OGMConfig:
    """The OGM baselines at the quick size (patches of 4 on the 64 x 64 grid, 2 layers of 32)."""
    return OGMConfig.quick(kind, grid_size=64)
