"""The pooled occupancy metrics against hand computations and a brute-force re-implementation."""

import numpy as np
import pytest

from dogm_jax.eval import metrics


def accumulate(batches):
    counts = metrics.empty_counts(batches[0][0].shape[1])
    for p, y in batches:
        counts = metrics.update_counts(counts, p, y)
    return counts


def test_hand_computed_case():
    # One sample, one step, four cells.
    p = np.array([0.9, 0.6, 0.4, 0.1], np.float32).reshape(1, 1, 2, 2)
    y = np.array([1, 0, 1, 0], np.float32).reshape(1, 1, 2, 2)
    counts = accumulate([(p, y)])
    # soft-IoU = sum(p y) / sum(p + y - p y) = (0.9 + 0.4) / (0.9 + 0.6 + 0.4 + 0.1 + 2 - 1.3)
    assert metrics.soft_iou(counts)[0] == pytest.approx(1.3 / 2.7, rel=1e-6)
    # At 0.5: predicted {0.9, 0.6}; TP 1, FP 1, FN 1 -> IoU 1/3.
    assert metrics.iou_at(counts, 0.5)[0] == pytest.approx(1 / 3, rel=1e-6)


def test_perfect_and_uninformative_predictions():
    rng = np.random.default_rng(0)
    y = (rng.uniform(size=(4, 2, 8, 8)) < 0.3).astype(np.float32)
    perfect = accumulate([(y, y)])
    np.testing.assert_allclose(metrics.pr_auc(perfect), 1.0, atol=1e-6)
    np.testing.assert_allclose(metrics.iou_at(perfect, 0.5), 1.0)
    constant = accumulate([(np.full_like(y, 0.7), y)])
    # A constant prediction: precision = base rate at every recall -> PR-AUC ~ the base rate.
    np.testing.assert_allclose(metrics.pr_auc(constant), y.reshape(4, 2, -1).mean(axis=(0, 2)), atol=0.02)


def brute_force_pr_auc(p, y):
    """Straightforward: for every threshold, count over every cell; then the step-wise area."""
    recalls, precisions = [], []
    for th in np.linspace(0, 1, 100):
        predicted = p >= th
        tp = np.sum(predicted & (y > 0))
        fp = np.sum(predicted & (y == 0))
        recalls.append(tp / y.sum())
        precisions.append(tp / (tp + fp) if tp + fp else 1.0)
    recalls.append(0.0)
    return sum((recalls[i] - recalls[i + 1]) * precisions[i] for i in range(100))


def test_streaming_counts_match_a_brute_force_implementation():
    rng = np.random.default_rng(1)
    y = (rng.uniform(size=(6, 3, 10, 10)) < 0.2).astype(np.float32)
    p = np.clip(0.6 * y + rng.uniform(size=y.shape) * 0.6, 0, 1).astype(np.float32)
    counts = accumulate([(p[:2], y[:2]), (p[2:5], y[2:5]), (p[5:], y[5:])])  # pooled over batches
    for t in range(3):
        assert metrics.pr_auc(counts)[t] == pytest.approx(brute_force_pr_auc(p[:, t], y[:, t]), abs=1e-5)
        predicted = p[:, t] >= metrics.thresholds()[np.argmin(np.abs(metrics.thresholds() - 0.5))]
        tp = np.sum(predicted & (y[:, t] > 0))
        iou = tp / (np.sum(predicted) + np.sum(y[:, t]) - tp)
        assert metrics.iou_at(counts, 0.5)[t] == pytest.approx(iou, rel=1e-6)
        soft = np.sum(p[:, t] * y[:, t]) / np.sum(p[:, t] + y[:, t] - p[:, t] * y[:, t])
        assert metrics.soft_iou(counts)[t] == pytest.approx(soft, rel=1e-5)
