"""Trained models as predictors for `dogm_jax.eval.evaluate.run_evaluation`.

A predictor maps a loader batch to ``{"vehicles": (B, n_future, h, w), ...}``. The model's family
(`dogm_jax.models.family_of`) says which batch fields the model reads and how its output becomes
vehicle occupancy, so one wrapper serves every model.
"""

from __future__ import annotations

import functools

import jax
from flax import nnx

from dogm_jax.eval.evaluate import Predict
from dogm_jax.grid import GridSpec
from dogm_jax.models import family_of
from dogm_jax.models.losses import LossConfig
from dogm_jax.train import step as steps


def make_eval_fn(graphdef, model_config, loss_config: LossConfig = LossConfig()):
    """The jitted `steps.eval_step`: ``fn(state, model_batch) -> (probabilities, loss parts)``."""
    return jax.jit(functools.partial(steps.eval_step, graphdef=graphdef, model_config=model_config, loss_config=loss_config))


def trained_predictor(model_config, graphdef, state: steps.TrainState, grid: GridSpec,
                      loss_config: LossConfig = LossConfig(), eval_fn=None) -> Predict:
    """A trained model as a predictor (deterministic: the "mean" mode); also reports its ``loss``."""
    family = family_of(model_config)
    eval_fn = eval_fn or make_eval_fn(graphdef, model_config, loss_config)

    def predict(batch):
        probabilities, parts = eval_fn(state, {k: batch[k] for k in family.batch_keys})
        return {"vehicles": family.vehicles(probabilities, batch, grid), "loss": parts["loss"]}

    return predict


def sampled_predictor(model_config, graphdef, state: steps.TrainState, grid: GridSpec, num_samples: int = 10,
                      seed: int = 0) -> Predict:
    """A trained forecaster as a predictor of ``num_samples`` sampled futures: ``{"samples": (K, B,
    n_future, h, w)}``, the latent drawn from the present distribution. Sample ``k`` of a sequence
    uses the noise stream of ``(seed, k, batch["index"])``, so it does not depend on the batching."""
    family = family_of(model_config)
    if not family.has_latent:
        raise ValueError(f"a {family.name} model has no latent to sample; use trained_predictor")
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    key = jax.random.key(seed)

    @jax.jit
    def sample(params, model_batch, k):
        noise = steps.sample_noise(jax.random.fold_in(key, k), model_batch["index"], family.noise_dim(model_config))
        outputs = nnx.merge(graphdef, params)(model_batch["x"], model_batch["map"], mode="sample", noise=noise)
        return jax.nn.sigmoid(outputs["logits"])

    def predict(batch):
        model_batch = {k: batch[k] for k in family.batch_keys}
        return {"samples": jax.numpy.stack([family.vehicles(sample(state.params, model_batch, k), batch, grid)
                                            for k in range(num_samples)])}

    return predict
