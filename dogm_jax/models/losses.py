"""The paper's loss: lambda_b * BCE(pos_weight) + lambda_k * KL(future || present); and the same
BCE for the OGM baselines (plus PredRNN v2's decoupling term)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def weighted_bce(logits, targets, pos_weight: float = 5.0):
    """Mean binary cross-entropy with positives weighted by ``pos_weight``.

    ``-(w * y * log sigmoid(x) + (1 - y) * log sigmoid(-x))``, averaged over every element
    (optax's sigmoid BCE has no positive weight).
    """
    targets = targets.astype(logits.dtype)
    return -jnp.mean(pos_weight * targets * jax.nn.log_sigmoid(logits) + (1.0 - targets) * jax.nn.log_sigmoid(-logits))


def gaussian_kl(mu_f, log_sigma_f, mu_p, log_sigma_p):
    """KL(N(mu_f, sigma_f) || N(mu_p, sigma_p)) for diagonal Gaussians ``(B, D)``: summed over D,
    averaged over B (FIERY's form, no stop-gradient)."""
    var_f, var_p = jnp.exp(2.0 * log_sigma_f), jnp.exp(2.0 * log_sigma_p)
    kl = log_sigma_p - log_sigma_f - 0.5 + (var_f + (mu_f - mu_p) ** 2) / (2.0 * var_p)
    return jnp.mean(jnp.sum(kl, axis=-1))


def forecast_loss(outputs: dict, targets, *, pos_weight: float = 5.0, lambda_bce: float = 1.0, lambda_kl: float = 0.005):
    """``(loss, {"bce", "kl"})`` for the model's outputs (see `Forecaster.__call__`) and targets."""
    bce = weighted_bce(outputs["logits"], targets, pos_weight)
    kl = gaussian_kl(outputs["future_mu"], outputs["future_log_sigma"], outputs["present_mu"], outputs["present_log_sigma"])
    return lambda_bce * bce + lambda_kl * kl, {"bce": bce, "kl": kl}


def ogm_loss(outputs: dict, future_dogm, *, pos_weight: float = 5.0, lambda_bce: float = 1.0, decouple_weight: float = 0.0):
    """``(loss, {"bce", "decoupling"})`` of an `OGMPredictor`: the weighted BCE of its logits
    ``(B, 5, H, W, 3)`` against the filter's future DOGM images (soft targets in [0, 1]), plus
    ``decouple_weight`` times the decoupling term."""
    bce = weighted_bce(outputs["logits"], future_dogm, pos_weight)
    return lambda_bce * bce + decouple_weight * outputs["decoupling"], {"bce": bce, "decoupling": outputs["decoupling"]}


class LossConfig(NamedTuple):
    """The loss weights: BCE positive weight, lambda_b and lambda_k (the paper's 5, 1, 0.005)."""

    pos_weight: float = 5.0
    lambda_bce: float = 1.0
    lambda_kl: float = 0.005
