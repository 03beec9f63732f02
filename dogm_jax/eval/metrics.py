"""The paper's occupancy metrics as streaming accumulators (jit-friendly updates).

All counts are **pooled over the dataset** (summed over every cell of every sample, then the
ratio is taken), per future step; not averaged per sample.

- soft-IoU: ``sum(p * y) / sum(p + y - p * y)`` (p in [0, 1], y binary; 0 where both sums vanish).
- IoU at a threshold: ``TP / (TP + FP + FN)`` with ``p >= threshold`` as positive, counted at
  exactly the thresholds of ``IOU_THRESHOLDS`` (0.5), independent of the PR-AUC thresholds (the
  nearest of those to 0.5 is 0.4949: a forecast of 0.497 is not a positive).
- PR-AUC over 100 linearly spaced thresholds in [0, 1]: the area under the precision-recall
  curve traced by them, step-wise (average precision): ``sum_k (R_k - R_{k+1}) * P_k`` with
  thresholds rising in k and ``R_100 = 0``. (Trapezoids closed at (recall 0, precision 1) would
  give a constant predictor ``(1 + base rate) / 2`` instead of the base rate.) This equals
  scikit-learn's ``average_precision_score`` of the probabilities floored to the thresholds.
- Vehicle retention (`RetentionCounts`): per vehicle perceived in the input (the ego is not
  among the dataset's vehicles), per future step where it is present **and its ground-truth box
  covers at least one cell of the prediction grid** (a vehicle that has left the grid cannot be
  retained by any method, so it is not counted): is any cell with ``p > 0.1`` inside its box
  (cell centre inside)? Pooled over all vehicles of the dataset, separately for dynamic and
  static ones (moving or not at the present frame).

Uncertainty (`bootstrap_interval`): a pooled metric recomputed on sequence sets resampled with
replacement; `sample_counts` / `sample_retention` give the per-sequence counts it resamples
(their sum over sequences is the pooled count). Every metric function here takes counts with
any leading axes (sequences, resamples).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax import geometry
from dogm_jax.grid import GridSpec

NUM_THRESHOLDS = 100
IOU_THRESHOLDS = (0.5,)  # thresholds whose IoU is counted exactly (`iou_at`)


class OccupancyCounts(NamedTuple):
    """Pooled counts per step ``(T,)`` and per threshold ``(T, 100)``."""

    soft_intersection: jax.Array
    soft_union: jax.Array
    true_positive: jax.Array  # (T, NUM_THRESHOLDS)
    false_positive: jax.Array
    positives: jax.Array  # (T,) number of target cells
    exact_true_positive: jax.Array  # (T, len(IOU_THRESHOLDS)): p >= each exact threshold
    exact_false_positive: jax.Array


def thresholds() -> np.ndarray:
    """The 100 thresholds: ``linspace(0, 1, 100)``."""
    return np.linspace(0.0, 1.0, NUM_THRESHOLDS)


def empty_counts(num_steps: int) -> OccupancyCounts:
    """Zero counts for ``num_steps`` future steps (start of a `update_counts` stream)."""
    z = jnp.zeros((num_steps,), jnp.float32)
    zt = jnp.zeros((num_steps, NUM_THRESHOLDS), jnp.float32)
    ze = jnp.zeros((num_steps, len(IOU_THRESHOLDS)), jnp.float32)
    return OccupancyCounts(z, z, zt, zt, z, ze, ze)


@jax.jit
def update_counts(counts: OccupancyCounts, probabilities, targets) -> OccupancyCounts:
    """Add a batch. probabilities, targets: ``(B, T, H, W[, 1])``; targets binary."""
    p = probabilities.reshape(probabilities.shape[:2] + (-1,)).astype(jnp.float32)
    y = targets.reshape(targets.shape[:2] + (-1,)).astype(jnp.float32)
    inter = jnp.sum(p * y, axis=(0, 2))
    union = jnp.sum(p + y - p * y, axis=(0, 2))
    th = jnp.asarray(thresholds(), jnp.float32)
    # Histogram of the probabilities of positive and negative cells over threshold bins; the
    # counts at or above each threshold are then suffix sums (no (cells x thresholds) array).
    bins = jnp.clip(jnp.searchsorted(th, p, side="right") - 1, 0, NUM_THRESHOLDS - 1)  # p >= th[bin]
    steps = jnp.broadcast_to(jnp.arange(p.shape[1])[None, :, None], p.shape)
    flat = (steps * NUM_THRESHOLDS + bins).reshape(-1)
    hist_pos = jnp.zeros((p.shape[1] * NUM_THRESHOLDS,), jnp.float32).at[flat].add(y.reshape(-1))
    hist_neg = jnp.zeros((p.shape[1] * NUM_THRESHOLDS,), jnp.float32).at[flat].add(1.0 - y.reshape(-1))
    suffix = lambda h: jnp.cumsum(h.reshape(p.shape[1], NUM_THRESHOLDS)[:, ::-1], axis=1)[:, ::-1]
    above = p[..., None] >= jnp.asarray(IOU_THRESHOLDS, jnp.float32)  # (B, T, cells, K)
    return OccupancyCounts(
        counts.soft_intersection + inter,
        counts.soft_union + union,
        counts.true_positive + suffix(hist_pos),
        counts.false_positive + suffix(hist_neg),
        counts.positives + jnp.sum(y, axis=(0, 2)),
        counts.exact_true_positive + jnp.sum(above * y[..., None], axis=(0, 2)),
        counts.exact_false_positive + jnp.sum(above * (1.0 - y[..., None]), axis=(0, 2)),
    )


@jax.jit
def sample_counts(probabilities, targets) -> OccupancyCounts:
    """`update_counts` of each sample alone: counts with a leading ``(B,)`` axis."""
    num_steps = probabilities.shape[1]
    return jax.vmap(lambda p, y: update_counts(empty_counts(num_steps), p[None], y[None]))(probabilities, targets)


def accumulate(counts, per_sample):
    """``counts`` plus the sum over the leading ``(B,)`` axis of ``per_sample`` (both
    `OccupancyCounts` or both `RetentionCounts`)."""
    return type(counts)(*(total + part.sum(0) for total, part in zip(counts, per_sample)))


def soft_iou(counts: OccupancyCounts) -> np.ndarray:
    """``(T,)`` pooled soft-IoU."""
    inter, union = np.asarray(counts.soft_intersection), np.asarray(counts.soft_union)
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def iou_at(counts: OccupancyCounts, threshold: float = 0.5) -> np.ndarray:
    """``(T,)`` pooled IoU with ``p >= threshold`` exactly (one of `IOU_THRESHOLDS`)."""
    if threshold not in IOU_THRESHOLDS:
        raise ValueError(f"IoU is counted exactly at {IOU_THRESHOLDS}, not at {threshold}; add it to "
                         "dogm_jax.eval.metrics.IOU_THRESHOLDS")
    k = IOU_THRESHOLDS.index(threshold)
    tp = np.asarray(counts.exact_true_positive)[..., k]
    fp = np.asarray(counts.exact_false_positive)[..., k]
    fn = np.asarray(counts.positives) - tp
    denominator = tp + fp + fn
    return np.where(denominator > 0, tp / np.maximum(denominator, 1e-12), 0.0)


def pr_auc(counts: OccupancyCounts) -> np.ndarray:
    """``(T,)`` area under the precision-recall curve over the 100 thresholds."""
    tp, fp = np.asarray(counts.true_positive, np.float64), np.asarray(counts.false_positive, np.float64)
    positives = np.asarray(counts.positives, np.float64)[..., None]
    recall = np.where(positives > 0, tp / np.maximum(positives, 1e-12), 0.0)
    precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1e-12), 1.0)
    # Thresholds rise along the last axis, so recall falls to 0 beyond the last one.
    recall_next = np.concatenate([recall[..., 1:], np.zeros_like(recall[..., :1])], axis=-1)
    return np.sum((recall - recall_next) * precision, axis=-1)


RETENTION_THRESHOLD = 0.1
DYNAMIC, STATIC = 0, 1  # rows of `RetentionCounts`


class RetentionCounts(NamedTuple):
    """Pooled vehicle counts ``(2, T)``: rows [dynamic, static], per future step."""

    retained: jax.Array  # vehicles with some p > threshold cell inside their box
    total: jax.Array  # vehicles perceived in the input, present at the step, with a box on the grid


def empty_retention(num_steps: int) -> RetentionCounts:
    """Zero vehicle counts ``(2, num_steps)`` (start of a `update_retention` stream)."""
    z = jnp.zeros((2, num_steps), jnp.float32)
    return RetentionCounts(z, z)


@functools.partial(jax.jit, static_argnames=("grid", "threshold"))
def sample_retention(probabilities, boxes, present, perceived, dynamic, *, grid: GridSpec,
                     threshold: float = RETENTION_THRESHOLD) -> RetentionCounts:
    """Each sample's vehicle counts: `RetentionCounts` of ``(B, 2, T)`` (arguments as `update_retention`)."""
    b, t = probabilities.shape[:2]
    hot = probabilities.reshape((b * t,) + grid.shape) > threshold  # (B * T, H, W)
    v = boxes.shape[1]
    flat_boxes = jnp.asarray(boxes, jnp.float32)[..., :5].reshape(-1, 5)  # (B * V * T, 5)
    frame_of_box = (jnp.arange(b)[:, None, None] * t + jnp.arange(t)[None, None, :]).repeat(v, 1).reshape(-1)

    def box_hit(box_and_frame):
        box, frame = box_and_frame
        cells = geometry.box_masks(grid, box[None])[0]
        return jnp.any(cells & hot[frame]), jnp.any(cells)

    # Boxes in chunks of 256 (lax.map): all (B * V * T, H, W) masks at once would not fit at 256 x 256.
    hit, on_grid = jax.lax.map(box_hit, (flat_boxes, frame_of_box), batch_size=256)
    hit, on_grid = hit.reshape(b, v, t), on_grid.reshape(b, v, t)
    counted = (jnp.asarray(present) > 0) & (jnp.asarray(perceived) > 0)[..., None] & on_grid  # (B, V, T)
    is_dynamic = (jnp.asarray(dynamic) > 0)[..., None]
    rows = lambda x: jnp.stack([jnp.sum(x & is_dynamic, axis=1), jnp.sum(x & ~is_dynamic, axis=1)], axis=1).astype(jnp.float32)
    return RetentionCounts(rows(counted & hit), rows(counted))


def update_retention(counts: RetentionCounts, probabilities, boxes, present, perceived, dynamic, *, grid: GridSpec,
                     threshold: float = RETENTION_THRESHOLD) -> RetentionCounts:
    """Add a batch.

    Args:
      probabilities: ``(B, T, H, W[, 1])`` predicted vehicle occupancy on ``grid``.
      boxes: ``(B, V, T, >=5)`` vehicle boxes (grid frame) at the same T steps; present
        ``(B, V, T)``; perceived, dynamic ``(B, V)`` (0/1; padding slots are not perceived).
      grid: the grid of ``probabilities`` (`SequenceDataset.network_grid`).
    """
    return accumulate(counts, sample_retention(probabilities, boxes, present, perceived, dynamic, grid=grid, threshold=threshold))


def retention(counts: RetentionCounts) -> np.ndarray:
    """``(2, T)`` retained fraction, rows [dynamic, static]; NaN where no vehicle was counted."""
    retained, total = np.asarray(counts.retained), np.asarray(counts.total)
    return np.where(total > 0, retained / np.maximum(total, 1.0), np.nan)


def bootstrap_interval(per_sequence, statistic, *, num_resamples: int = 1000, level: float = 0.95, seed: int = 0):
    """``(low, high)``: the central ``level`` interval of ``statistic`` over sequence sets drawn
    with replacement.

    per_sequence: a pytree of per-sequence counts, each leaf with a leading ``(N,)`` axis (e.g.
      `sample_counts` stacked over a split); the pooled counts of a resample are its weighted sum.
    statistic: counts with a leading ``(R,)`` axis -> ``(R,)`` values (NaN ignored).
    """
    leaves = jax.tree_util.tree_leaves(per_sequence)
    n = leaves[0].shape[0]
    rng = np.random.default_rng(seed)
    weights = np.stack([np.bincount(rng.integers(0, n, n), minlength=n) for _ in range(num_resamples)]).astype(np.float64)
    resampled = jax.tree_util.tree_map(lambda a: np.tensordot(weights, np.asarray(a, np.float64), axes=1), per_sequence)
    values = np.asarray(statistic(resampled), np.float64)
    tail = 100.0 * (1.0 - level) / 2.0
    if not np.any(np.isfinite(values)):
        return float("nan"), float("nan")
    low, high = np.nanpercentile(values, [tail, 100.0 - tail])
    return float(low), float(high)
