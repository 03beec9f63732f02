"""Every field of every config class is checked at construction: each is tried with a value its
rule rejects (and the numeric ones with a string), and the error names the class and the field."""

import dataclasses

import pytest

from dogm_jax.checks import FIELD_RULES
from dogm_jax.config import ExperimentConfig, TrainConfig, load_experiment
from dogm_jax.data.build import BuildConfig
from dogm_jax.data.nuscenes import NuScenesConfig
from dogm_jax.data.semantics import DetectorConfig
from dogm_jax.errors import ConfigError
from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from dogm_jax.models.forecaster import ForecasterConfig
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.sim.lidar import LidarSpec
from dogm_jax.sim.scene import SimConfig
from dogm_jax.sim.traffic import TrafficConfig
from dogm_jax.sim.world import WorldConfig
from experiments import common

VALID = {
    GridSpec: GridSpec(), FilterParams: FilterParams(), LidarSpec: LidarSpec(), TrafficConfig: TrafficConfig(),
    WorldConfig: WorldConfig(), SimConfig: SimConfig(), DetectorConfig: DetectorConfig(), NuScenesConfig: NuScenesConfig(),
    BuildConfig: BuildConfig(), ForecasterConfig: ForecasterConfig(), OGMConfig: OGMConfig(), TrainConfig: TrainConfig(),
    ExperimentConfig: load_experiment(common.DEFAULT_CONFIG),
}
CASES = [(cls, name) for cls in VALID for name in (f.name for f in dataclasses.fields(cls))]


def test_every_config_class_has_a_rule_for_every_field():
    for cls in VALID:
        assert set(FIELD_RULES[cls]) == {f.name for f in dataclasses.fields(cls)}, cls.__name__
    assert len(CASES) > 100


@pytest.mark.parametrize("cls, field", CASES, ids=[f"{c.__name__}.{n}" for c, n in CASES])
def test_a_bad_value_of_each_field_is_rejected_naming_it(cls, field):
    rule = FIELD_RULES[cls][field]
    with pytest.raises(ConfigError, match=f"{cls.__name__}.{field} must be"):
        dataclasses.replace(VALID[cls], **{field: rule.bad})
    if "number" in rule.describe or "integer" in rule.describe:
        with pytest.raises(ConfigError, match=f"{cls.__name__}.{field} must be"):
            dataclasses.replace(VALID[cls], **{field: "1.0"})  # a string where a number is expected


@pytest.mark.parametrize("changes, message", [
    (dict(grad_clip=-1.0), "TrainConfig.grad_clip must be None or a finite number > 0"),  # was gradient ascent
    (dict(warmup_steps=-5), "TrainConfig.warmup_steps must be an integer >= 0"),  # was a learning rate of 0
    (dict(weight_decay=-0.1), "TrainConfig.weight_decay must be a finite number >= 0"),  # was ignored
    (dict(learning_rate=float("inf")), "TrainConfig.learning_rate must be a finite number > 0"),
    (dict(schedule="linear"), "TrainConfig.schedule must be one of"),
    (dict(semantic_source="lidar"), "TrainConfig.semantic_source must be one of"),
])
def test_the_probed_training_configs_are_rejected(changes, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**changes)


def test_the_probed_sim_and_model_configs_are_rejected():
    with pytest.raises(ConfigError, match="SimConfig.duration_s must be a finite number > 0"):
        SimConfig(duration_s=-5)
    with pytest.raises(ConfigError, match="SimConfig.parking_range must be a \\(low, high\\) tuple"):
        SimConfig(parking_range=(0.5, 1.5))
    with pytest.raises(ConfigError, match="ForecasterConfig.grid_size must be an integer >= 1"):
        ForecasterConfig(grid_size=0)
    with pytest.raises(ConfigError, match="TrainConfig.learning_rate must be a finite number > 0, got '1e-3'"):
        TrainConfig(learning_rate="1e-3")
