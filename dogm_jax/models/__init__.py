"""Forecasting models (Flax NNX): the paper's vehicle forecaster and the OGM -> OGM baselines.

Each model is registered here as a `ModelFamily` (see `dogm_jax.models.family`).
"""

from __future__ import annotations

from dogm_jax.models import forecaster, ogm
from dogm_jax.models.family import ModelFamily, build_model, families, family_of, register

register(forecaster.FAMILY)
register(ogm.FAMILY)

__all__ = ["ModelFamily", "build_model", "families", "family_of", "register"]
