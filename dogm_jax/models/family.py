"""The model-family interface: what the trainer and the evaluation need to know about a model.

A *family* ties a config class to its module and says, once, everything that differs between
kinds of model: the loader fields its step reads, its loss, how its output becomes vehicle
occupancy (the evaluation's common currency) and whether it draws a latent sample. The trainer
(`dogm_jax.train.step`), the prediction wrapper (`dogm_jax.train.predict`) and the experiments
look the family up by the config's type (`family_of`) and never branch on the model kind.

Every model config is a frozen dataclass with at least ``grid_size``, ``input_frames`` and
``n_future`` (checked against the dataset by `dogm_jax.config.ExperimentConfig`) and, when
``has_latent``, ``latent_dim``.

Adding a model is one file (its config, module and `ModelFamily`) and one `register` call in
`dogm_jax/models/__init__.py`; see ``dogm_jax/ARCHITECTURE.md``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from flax import nnx

from dogm_jax.grid import GridSpec
from dogm_jax.models.losses import LossConfig


@dataclasses.dataclass(frozen=True)
class ModelFamily:
    """One kind of model.

    name: a short label (used in messages).
    config_type: the frozen dataclass that configures it.
    module: the `nnx.Module` class, built as ``module(config, rngs=rngs)``.
    batch_keys: the loader fields (`dogm_jax.data.loader.decode`) its step reads; always ``index``.
    has_latent: whether the step draws ``(B, config.latent_dim)`` standard normals per sample.
    loss: ``loss(model, batch, noise, loss_config, mode) -> (loss, parts, logits)``; ``mode`` is
      "train" (noise drawn) or "mean" (deterministic evaluation, noise None); ``parts`` a dict of
      scalars that the trainer logs.
    vehicles: ``vehicles(probabilities, batch, grid) -> (B, n_future, h, w)`` vehicle occupancy at
      t+0.5 ... from ``sigmoid(logits)`` of the "mean" mode.
    """

    name: str
    config_type: type
    module: type
    batch_keys: tuple[str, ...]
    has_latent: bool
    loss: Callable[[nnx.Module, dict, object, LossConfig, str], tuple]
    vehicles: Callable[[object, dict, GridSpec], object]

    def noise_dim(self, config) -> int:
        """Latent noise per sample the step draws (0 without a latent)."""
        return int(config.latent_dim) if self.has_latent else 0


_FAMILIES: dict[type, ModelFamily] = {}


def register(family: ModelFamily) -> ModelFamily:
    """Make ``family`` known to `family_of` (once per config class)."""
    existing = _FAMILIES.get(family.config_type)
    if existing is not None and existing != family:
        raise ValueError(f"{family.config_type.__name__} is already registered as model family {existing.name!r}")
    _FAMILIES[family.config_type] = family
    return family


def family_of(config) -> ModelFamily:
    """The family of a model config (looked up by its exact type)."""
    try:
        return _FAMILIES[type(config)]
    except KeyError:
        known = ", ".join(sorted(c.__name__ for c in _FAMILIES))
        raise TypeError(f"no model family for a config of type {type(config).__name__}; registered: {known} "
                        "(register yours in dogm_jax/models/__init__.py)") from None


def families() -> tuple[ModelFamily, ...]:
    """Every registered family."""
    return tuple(_FAMILIES.values())


def build_model(config, *, rngs: nnx.Rngs) -> nnx.Module:
    """The module a config describes."""
    return family_of(config).module(config, rngs=rngs)
