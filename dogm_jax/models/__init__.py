"""Forecasting models (Flax NNX): the paper's vehicle forecaster and the OGM -> OGM baselines."""

from __future__ import annotations

from flax import nnx

from dogm_jax.models.forecaster import Forecaster, ForecasterConfig
from dogm_jax.models.ogm import OGMConfig, OGMPredictor

ModelConfig = ForecasterConfig | OGMConfig


def build_model(config: ModelConfig, *, rngs: nnx.Rngs) -> Forecaster | OGMPredictor:
    """The model a config describes (`Forecaster` or `OGMPredictor`)."""
    if isinstance(config, ForecasterConfig):
        return Forecaster(config, rngs=rngs)
    if isinstance(config, OGMConfig):
        return OGMPredictor(config, rngs=rngs)
    raise TypeError(f"no model for a config of type {type(config).__name__}; use ForecasterConfig or OGMConfig")
