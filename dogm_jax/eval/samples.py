"""Sampled futures and calibrated probabilities: how different K sampled futures are, whether one
of them is close to what happened, and whether a predicted probability means what it says.

Sample-set scores (`sample_set_scores`, per sequence and future step; ``K`` samples of
probabilities, binarised at ``p >= 0.5`` where a set of cells is compared):

- best-of-K soft-IoU / IoU@0.5: for each sequence and step the sample whose own soft-IoU (IoU)
  against the ground truth is highest; its counts are then pooled over sequences like the
  paper's metrics (`metrics`), so best-of-1 is the ordinary pooled score.
- diversity: the mean over the ``K (K - 1) / 2`` pairs of samples of ``d = 1 - IoU`` of their
  binarised cells (0 when both are empty: two empty futures are the same future).
- generalised energy distance with ``d``: ``2 E d(S, Y) - E d(S, S') - E d(Y, Y')``; the truth
  ``Y`` is one future, so its last term is 0, and ``E d(S, S')`` is over distinct pairs. It is
  small only when the samples are both close to the truth and as spread as the truth's
  uncertainty; 0 for K copies of the truth.
- spread: the per-cell standard deviation across the K samples, averaged over the grid (the
  number notebook 03 reported), and over the cells where some sample has ``p > 0.1`` (spread
  where there is something to spread, not diluted by empty road).

Calibration (`CalibrationCounts`): per future step, the cells' predicted probabilities in
`NUM_BINS` equal-width bins with the count, the sum of ``p`` and the sum of the binary truth
per bin (pooled, streaming). The reliability diagram is the mean ``p`` against the observed
frequency per bin; the expected calibration error is ``sum_b (n_b / n) |mean p_b - freq_b|``.
Almost every cell is empty road predicted near 0, which makes the plain ECE small for any
sensible model; `expected_calibration_error` with ``min_probability=0.1`` weighs only the bins
from 0.1 up (the cells a model calls possibly occupied), where calibration matters to a user.
`select_recalibration` picks a post-hoc correction of the probabilities on a validation split.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax.eval import metrics

NUM_BINS = 10
SPREAD_SUPPORT = 0.1  # cells where some sample has p above this count for the local spread


class SampleSetScores(NamedTuple):
    """Per-sequence scores of a set of K sampled futures, each ``(B, T)``."""

    best_soft_intersection: jax.Array  # of the sample with the best soft-IoU, per sequence and step
    best_soft_union: jax.Array
    best_true_positive: jax.Array  # IoU@0.5 counts of the sample with the best IoU
    best_iou_denominator: jax.Array  # TP + FP + FN of that sample
    diversity: jax.Array  # mean pairwise 1 - IoU between samples
    truth_distance: jax.Array  # mean 1 - IoU between a sample and the truth
    energy_distance: jax.Array  # 2 E d(S, Y) - E d(S, S')
    spread: jax.Array  # per-cell std across samples, mean over the grid
    local_spread: jax.Array  # ... mean over the cells where some sample has p > SPREAD_SUPPORT


def _binary_distance(a, b):
    """``1 - IoU`` of boolean arrays over their last axis (0 where both are empty)."""
    intersection = jnp.sum(a & b, axis=-1)
    union = jnp.sum(a | b, axis=-1)
    return jnp.where(union > 0, 1.0 - intersection / jnp.maximum(union, 1), 0.0)


@jax.jit
def sample_set_scores(samples, targets) -> SampleSetScores:
    """Scores of ``K`` sampled futures per sequence.

    samples: ``(K, B, T, H, W[, 1])`` probabilities; targets: ``(B, T, H, W[, 1])`` binary.
    """
    k, b, t = samples.shape[:3]
    if targets.shape[:2] != (b, t):
        raise ValueError(f"targets {targets.shape} do not match samples {samples.shape} (K, B, T, ...)")
    p = samples.reshape(k, b, t, -1).astype(jnp.float32)
    y = targets.reshape(b, t, -1).astype(jnp.float32)
    counts = jax.vmap(metrics.sample_counts, in_axes=(0, None))(samples, targets)  # leaves (K, B, T, ...)
    soft = jnp.where(counts.soft_union > 0, counts.soft_intersection / jnp.maximum(counts.soft_union, 1e-12), 0.0)
    k_iou = metrics.IOU_THRESHOLDS.index(0.5)
    tp = counts.exact_true_positive[..., k_iou]
    denominator = tp + counts.exact_false_positive[..., k_iou] + (counts.positives - tp)
    iou = jnp.where(denominator > 0, tp / jnp.maximum(denominator, 1e-12), 0.0)
    pick = lambda values, score: jnp.take_along_axis(values, jnp.argmax(score, axis=0)[None], axis=0)[0]

    occupied = p >= 0.5  # (K, B, T, cells)
    truth = y >= 0.5
    truth_distance = jnp.mean(_binary_distance(occupied, truth[None]), axis=0)
    if k > 1:
        first, second = np.triu_indices(k, 1)
        diversity = jnp.mean(_binary_distance(occupied[first], occupied[second]), axis=0)
    else:
        diversity = jnp.zeros((b, t), jnp.float32)
    std = jnp.std(p, axis=0)  # (B, T, cells)
    support = jnp.any(p > SPREAD_SUPPORT, axis=0)
    local = jnp.sum(std * support, axis=-1) / jnp.maximum(jnp.sum(support, axis=-1), 1)
    return SampleSetScores(
        pick(counts.soft_intersection, soft), pick(counts.soft_union, soft),
        pick(tp, iou), pick(denominator, iou),
        diversity, truth_distance, 2.0 * truth_distance - diversity, jnp.mean(std, axis=-1), local)


def best_of_k(scores: SampleSetScores) -> dict:
    """``{"soft_iou", "iou"}``: ``(T,)`` best-of-K scores pooled over the sequences (leading axis)."""
    pooled = lambda a: np.asarray(a, np.float64).sum(0)
    union, denominator = pooled(scores.best_soft_union), pooled(scores.best_iou_denominator)
    return {"soft_iou": np.where(union > 0, pooled(scores.best_soft_intersection) / np.maximum(union, 1e-12), 0.0),
            "iou": np.where(denominator > 0, pooled(scores.best_true_positive) / np.maximum(denominator, 1e-12), 0.0)}


def summarize_samples(scores: SampleSetScores, where=None) -> dict:
    """Per-step lists (t+0.5 ... t+2.5 s) of the best-of-K scores and the means over sequences of
    the distances and spreads, over the sequences selected by ``where`` (``(N,)`` bool; all by
    default), with ``sequences``: how many."""
    if where is not None:
        where = np.asarray(where, bool)
        scores = SampleSetScores(*(np.asarray(leaf)[where] for leaf in scores))
    n = int(np.asarray(scores.diversity).shape[0])
    as_list = lambda a: [float(v) for v in a]
    mean = lambda a: as_list(np.asarray(a, np.float64).mean(0)) if n else [float("nan")] * np.asarray(a).shape[1]
    best = best_of_k(scores)
    return {"best_soft_iou": as_list(best["soft_iou"]), "best_iou": as_list(best["iou"]),
            "diversity": mean(scores.diversity), "truth_distance": mean(scores.truth_distance),
            "energy_distance": mean(scores.energy_distance), "spread": mean(scores.spread),
            "local_spread": mean(scores.local_spread), "sequences": n}


class CalibrationCounts(NamedTuple):
    """Pooled per-step, per-bin counts ``(T, NUM_BINS)``."""

    cells: jax.Array
    probability_sum: jax.Array
    positive_sum: jax.Array


def empty_calibration(num_steps: int) -> CalibrationCounts:
    z = jnp.zeros((num_steps, NUM_BINS), jnp.float32)
    return CalibrationCounts(z, z, z)


@jax.jit
def update_calibration(counts: CalibrationCounts, probabilities, targets) -> CalibrationCounts:
    """Add a batch. probabilities, targets: ``(B, T, H, W[, 1])``; targets binary."""
    t = probabilities.shape[1]
    p = jnp.moveaxis(probabilities.reshape(probabilities.shape[:2] + (-1,)), 1, 0).reshape(t, -1).astype(jnp.float32)
    y = jnp.moveaxis(targets.reshape(targets.shape[:2] + (-1,)), 1, 0).reshape(t, -1).astype(jnp.float32)
    bins = jnp.clip(jnp.floor(p * NUM_BINS).astype(jnp.int32), 0, NUM_BINS - 1)  # p = 1 in the last bin
    flat = (jnp.arange(t)[:, None] * NUM_BINS + bins).reshape(-1)
    add = lambda values: jnp.zeros((t * NUM_BINS,), jnp.float32).at[flat].add(values.reshape(-1)).reshape(t, NUM_BINS)
    return CalibrationCounts(counts.cells + add(jnp.ones_like(p)), counts.probability_sum + add(p),
                             counts.positive_sum + add(y))


def reliability(counts: CalibrationCounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mean predicted probability, observed frequency, cells)`` per step and bin ``(T, NUM_BINS)``
    (NaN in empty bins)."""
    cells = np.asarray(counts.cells, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.where(cells > 0, np.asarray(counts.probability_sum, np.float64) / cells, np.nan),
                np.where(cells > 0, np.asarray(counts.positive_sum, np.float64) / cells, np.nan), cells)


def expected_calibration_error(counts: CalibrationCounts, min_probability: float = 0.0) -> np.ndarray:
    """``(T,)`` ECE over the bins whose lower edge is at least ``min_probability`` (0: all cells),
    weighted by their cells among those bins; NaN where they hold no cell."""
    if not 0.0 <= min_probability < 1.0:
        raise ValueError(f"min_probability must be in [0, 1), got {min_probability}")
    predicted, observed, cells = reliability(counts)
    kept = np.arange(NUM_BINS) / NUM_BINS >= min_probability - 1e-9
    cells = np.where(kept, cells, 0.0)
    gap = np.where(cells > 0, np.abs(np.nan_to_num(predicted) - np.nan_to_num(observed)), 0.0)
    total = cells.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (cells * gap).sum(-1) / total, np.nan)


def select_recalibration(max_ece, soft_iou, target_ece: float) -> int:
    """The index of the recalibration to use, chosen on a validation split: of the candidates
    whose largest per-step ECE is within ``target_ece``, the one with the highest mean soft-IoU
    (soft-IoU rewards inflated probabilities, ECE penalises them: this keeps as much of the first
    as the second allows); if none is within it, the one with the lowest ECE.

    max_ece, soft_iou: ``(W,)`` per candidate (NaN ECE counts as not within).
    """
    max_ece, soft_iou = np.asarray(max_ece, np.float64), np.asarray(soft_iou, np.float64)
    if max_ece.shape != soft_iou.shape or max_ece.ndim != 1 or not len(max_ece):
        raise ValueError(f"max_ece and soft_iou must be matching non-empty (W,) arrays, got {max_ece.shape} and {soft_iou.shape}")
    within = np.nan_to_num(max_ece, nan=np.inf) <= target_ece
    if within.any():
        return int(np.argmax(np.where(within, soft_iou, -np.inf)))
    return int(np.nanargmin(max_ece))
