"""The paper's loss: lambda_b * BCE(pos_weight) + lambda_k * KL(future || present); and the OGM
baselines' own frame losses (`OGM_OBJECTIVES`, plus PredRNN v2's decoupling term)."""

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


def unweight_probability(probabilities, pos_weight: float):
    """The probability ``p`` of which a ``pos_weight``-weighted BCE's optimum is ``probabilities``.

    Weighted BCE is minimised at ``q = w p / (w p + 1 - p)`` (positives count ``w`` times), so a
    model trained with it reports inflated probabilities (w = 5: a cell occupied one time in ten
    comes out at 0.36). ``p = q / (w - (w - 1) q)`` undoes that, exactly at the optimum and
    monotonically everywhere (the ranking, hence PR-AUC, is unchanged).
    """
    return probabilities / (pos_weight - (pos_weight - 1.0) * probabilities)


def gaussian_kl_per_dim(mu_f, log_sigma_f, mu_p, log_sigma_p):
    """``(D,)`` KL(N(mu_f, sigma_f) || N(mu_p, sigma_p)) of each latent dimension of diagonal
    Gaussians ``(B, D)``, averaged over B."""
    var_f, var_p = jnp.exp(2.0 * log_sigma_f), jnp.exp(2.0 * log_sigma_p)
    kl = log_sigma_p - log_sigma_f - 0.5 + (var_f + (mu_f - mu_p) ** 2) / (2.0 * var_p)
    return jnp.mean(kl, axis=0)


def gaussian_kl(mu_f, log_sigma_f, mu_p, log_sigma_p):
    """KL(N(mu_f, sigma_f) || N(mu_p, sigma_p)) for diagonal Gaussians ``(B, D)``: summed over D,
    averaged over B (FIERY's form, no stop-gradient)."""
    return jnp.sum(gaussian_kl_per_dim(mu_f, log_sigma_f, mu_p, log_sigma_p))


def forecast_loss(outputs: dict, targets, *, pos_weight: float = 5.0, lambda_bce: float = 1.0, lambda_kl: float = 0.005,
                  kl_free_bits: float = 0.0):
    """``(loss, {"bce", "kl"})`` for the model's outputs (see `Forecaster.__call__`) and targets.

    kl_free_bits: "free bits" (Kingma et al. 2016): each latent dimension's batch-mean KL enters
      the loss as ``max(kl_free_bits, KL_d)``, so the optimiser gains nothing by pushing a
      dimension's KL below that many nats: a guard against posterior collapse. 0 = the paper's
      loss. The reported ``kl`` is the plain KL either way.
    """
    bce = weighted_bce(outputs["logits"], targets, pos_weight)
    per_dim = gaussian_kl_per_dim(outputs["future_mu"], outputs["future_log_sigma"], outputs["present_mu"],
                                  outputs["present_log_sigma"])
    penalty = jnp.sum(jnp.maximum(per_dim, kl_free_bits)) if kl_free_bits > 0 else jnp.sum(per_dim)
    return lambda_bce * bce + lambda_kl * penalty, {"bce": bce, "kl": jnp.sum(per_dim)}


def frame_error(probabilities, targets, objective: str):
    """The mean frame loss ``objective`` (mse, l1, l1_l2 of `OGM_OBJECTIVES`) between forecast probabilities and
    (soft) target frames of the same shape; every element weighs the same."""
    error = probabilities - targets.astype(probabilities.dtype)
    if objective == "mse":
        return jnp.mean(error**2)
    if objective == "l1":
        return 0.5 * jnp.mean(jnp.abs(error))
    if objective == "l1_l2":
        return jnp.mean(jnp.abs(error)) + jnp.mean(error**2)
    raise ValueError(f"unknown frame loss {objective!r}; one of mse, l1, l1_l2")


# PredRNN v2: MSE; TAAConvLSTM: PredNet's 0.5 * L1; LMC-Memory: L1 + L2; weighted_bce: the
# forecaster's BCE with positive weight 5 on the soft DOGM (the previous rounds' baselines' loss).
OGM_OBJECTIVES = ("mse", "l1", "l1_l2", "weighted_bce")


def ogm_loss(outputs: dict, future_dogm, *, objective: str, decouple_weight: float = 0.0, pos_weight: float = 5.0):
    """``(loss, {"frame", "decoupling"[, "frame_long"]})`` of an `OGMPredictor`.

    The frame loss ``objective`` of its forecast ``sigmoid(logits)`` ``(B, 5, H, W, 3)`` against
    the filter's future DOGM images (soft targets in [0, 1]), plus ``decouple_weight`` times the
    decoupling term, plus (LMC-Memory in training) the same frame loss of ``logits_long``, the
    forecast recalled from the long sequence (memory alignment's phase 1).
    """
    def frame(logits):
        if objective == "weighted_bce":
            return weighted_bce(logits, future_dogm, pos_weight)
        return frame_error(jax.nn.sigmoid(logits), future_dogm, objective)

    parts = {"frame": frame(outputs["logits"]), "decoupling": outputs["decoupling"]}
    loss = parts["frame"] + decouple_weight * outputs["decoupling"]
    if "logits_long" in outputs:
        parts["frame_long"] = frame(outputs["logits_long"])
        loss = loss + parts["frame_long"]
    return loss, parts


class LossConfig(NamedTuple):
    """The loss weights: BCE positive weight, lambda_b and lambda_k (the paper's 5, 1, 0.005), the
    forecaster's KL free bits per latent dimension (0: the paper's; see `forecast_loss`) and its
    KL warm-up (0: none, the paper's; see `at_step`)."""

    pos_weight: float = 5.0
    lambda_bce: float = 1.0
    lambda_kl: float = 0.005
    kl_free_bits: float = 0.0
    kl_warmup_steps: int = 0

    def at_step(self, step) -> "LossConfig":
        """The weights of optimiser step ``step`` (an int or a traced scalar): KL annealing
        (Bowman et al. 2016) ramps lambda_k linearly from 0 at step 0 to its value at
        ``kl_warmup_steps``, so the decoder learns to use the latent before the KL term can close
        it; afterwards (and with no warm-up) the weights are unchanged."""
        if self.kl_warmup_steps <= 0:
            return self
        ramp = jnp.minimum(1.0, jnp.asarray(step, jnp.float32) / self.kl_warmup_steps)
        return self._replace(lambda_kl=self.lambda_kl * ramp)
