"""The pooled occupancy metrics against hand computations and a brute-force re-implementation."""

import jax
import numpy as np
import pytest

from dogm_jax.eval import metrics
from dogm_jax.grid import GridSpec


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
        predicted = p[:, t] >= 0.5  # exactly, not the nearest PR-AUC threshold
        tp = np.sum(predicted & (y[:, t] > 0))
        iou = tp / (np.sum(predicted) + np.sum(y[:, t]) - tp)
        assert metrics.iou_at(counts, 0.5)[t] == pytest.approx(iou, rel=1e-6)
        soft = np.sum(p[:, t] * y[:, t]) / np.sum(p[:, t] + y[:, t] - p[:, t] * y[:, t])
        assert metrics.soft_iou(counts)[t] == pytest.approx(soft, rel=1e-5)


def test_pr_auc_equals_scikit_learn_average_precision_of_floored_scores():
    sklearn_metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(3)
    y = (rng.uniform(size=(3, 2, 16, 16)) < 0.2).astype(np.float32)
    p = np.clip(0.5 * y + rng.uniform(size=y.shape) * 0.7, 0.0, 1.0).astype(np.float32)
    counts = accumulate([(p[:2], y[:2]), (p[2:], y[2:])])  # two batches: the counts stream
    th = metrics.thresholds()
    for step in range(2):
        scores = p[:, step].reshape(-1)
        floored = th[np.clip(np.searchsorted(th, scores, side="right") - 1, 0, len(th) - 1)]
        expected = sklearn_metrics.average_precision_score(y[:, step].reshape(-1), floored)
        assert metrics.pr_auc(counts)[step] == pytest.approx(expected, abs=1e-6)


def test_retention_hand_case():
    from dogm_jax.grid import GridSpec

    grid = GridSpec(0.0, 10.0, 0.0, 10.0, 1.0)  # 10 x 10 cells of 1 m; row 0 at x = 9.5, col 0 at y = 9.5
    # Two steps; vehicle 0 dynamic, vehicle 1 static, vehicle 2 not perceived, slot 3 padding.
    boxes = np.zeros((1, 4, 2, 6), np.float32)
    boxes[0, 0, :] = (2.0, 2.0, 0.0, 2.0, 2.0, 1.5)  # cells x, y in {1.5, 2.5}
    boxes[0, 1, :] = (7.0, 7.0, 0.0, 2.0, 2.0, 1.5)
    boxes[0, 2, :] = (5.0, 5.0, 0.0, 2.0, 2.0, 1.5)
    present = np.array([[[1, 1], [1, 0], [1, 1], [0, 0]]], np.uint8)
    perceived = np.array([[1, 1, 0, 0]], np.uint8)
    dynamic = np.array([[1, 0, 1, 0]], np.uint8)
    p = np.zeros((1, 2, 10, 10), np.float32)
    cell = lambda x, y: tuple(int(np.floor(c[0])) for c in grid.cell_of(np.array([[x, y]])))
    row, col = cell(2.5, 1.5)  # inside vehicle 0
    p[0, 0, row, col] = 0.2  # step 0: vehicle 0 retained
    p[0, 1, row, col] = 0.1  # step 1: exactly the threshold: not retained (p > 0.1)
    r7, c7 = cell(7.5, 7.5)
    p[0, :, r7, c7] = 0.9  # vehicle 1 retained at step 0; absent at step 1 (not counted)
    r5, c5 = cell(5.5, 5.5)
    p[0, :, r5, c5] = 0.9  # vehicle 2 is not perceived: never counted
    counts = metrics.update_retention(metrics.empty_retention(2), p, boxes, present, perceived, dynamic, grid=grid)
    np.testing.assert_array_equal(np.asarray(counts.total), [[1, 1], [1, 0]])
    np.testing.assert_array_equal(np.asarray(counts.retained), [[1, 0], [1, 0]])
    fractions = metrics.retention(counts)
    assert fractions[metrics.DYNAMIC].tolist() == [1.0, 0.0]
    assert fractions[metrics.STATIC, 0] == 1.0 and np.isnan(fractions[metrics.STATIC, 1])


def test_ogm_to_vehicles_keeps_only_drivable_non_other_cells_near_vehicles():
    from dogm_jax.eval.postprocess import disk_offsets, ogm_to_vehicles

    assert len(disk_offsets(1.0)) == 5 and len(disk_offsets(2.0)) == 13
    h = w = 9
    dogm = np.zeros((1, 1, h, w, 3), np.float32)
    dogm[..., 1], dogm[..., 2] = 0.3, 0.4  # occupied 0.7 everywhere
    drivable = np.ones((1, h, w), np.float32)
    drivable[0, :, 0] = 0  # column 0 is off the road
    other = np.zeros((1, 1, h, w), np.float32)
    other[0, 0, 4, 3] = 1  # a pedestrian next to the vehicle
    vehicles = np.zeros((1, 1, h, w), np.float32)
    vehicles[0, 0, 4, 4] = 1
    out = np.asarray(ogm_to_vehicles(dogm, drivable, other, vehicles, resolution_m=0.5, radius_m=1.0))
    expected = np.zeros((h, w), bool)
    for dr, dc in disk_offsets(2.0):  # 1 m at 0.5 m cells
        expected[4 + dr, 4 + dc] = True
    expected[4, 3] = False
    np.testing.assert_allclose(out[0, 0], np.where(expected, 0.7, 0.0), rtol=1e-6)
    # Nothing is kept without vehicles; off-road cells are dropped even next to one.
    vehicles[0, 0, 4, 4], vehicles[0, 0, 4, 1] = 0, 1
    out = np.asarray(ogm_to_vehicles(dogm, drivable, other, vehicles, resolution_m=0.5, radius_m=1.0))
    assert out[0, 0, :, 0].max() == 0 and out[0, 0, 4, 1] == pytest.approx(0.7) and out[0, 0, :, 5:].max() == 0


def test_iou_thresholds_exactly_at_one_half():
    # A forecast of 0.497 on every target cell: below 0.5, so nothing is positive (the nearest of
    # the 100 PR-AUC thresholds, 0.4949, used to count it and score IoU 1.0).
    y = np.zeros((1, 1, 4, 4), np.float32)
    y[0, 0, :2] = 1
    counts = metrics.update_counts(metrics.empty_counts(1), np.where(y > 0, 0.497, 0.0).astype(np.float32), y)
    assert metrics.iou_at(counts, 0.5)[0] == 0.0
    counts = metrics.update_counts(metrics.empty_counts(1), np.where(y > 0, 0.5, 0.0).astype(np.float32), y)
    assert metrics.iou_at(counts, 0.5)[0] == 1.0  # p >= 0.5 is positive
    with pytest.raises(ValueError, match="counted exactly at \\(0.5,\\), not at 0.3"):
        metrics.iou_at(counts, 0.3)


def test_retention_counts_only_vehicles_whose_box_is_on_the_grid():
    # An all-ones forecast; one perceived vehicle inside the 60 x 60 m grid and one 80 m ahead:
    # retention 1.0 (it used to be 0.5: the vehicle off the grid counted as lost).
    grid = GridSpec(-10.0, 50.0, -30.0, 30.0, 1.0)
    boxes = np.zeros((1, 2, 1, 6), np.float32)
    boxes[0, 0, 0] = (20.0, 0.0, 0.0, 4.5, 1.9, 1.5)
    boxes[0, 1, 0] = (80.0, 0.0, 0.0, 4.5, 1.9, 1.5)
    present, perceived, dynamic = np.ones((1, 2, 1), np.uint8), np.ones((1, 2), np.uint8), np.ones((1, 2), np.uint8)
    counts = metrics.update_retention(metrics.empty_retention(1), np.ones((1, 1, 60, 60), np.float32), boxes, present,
                                      perceived, dynamic, grid=grid)
    assert np.asarray(counts.total)[metrics.DYNAMIC, 0] == 1
    assert metrics.retention(counts)[metrics.DYNAMIC, 0] == 1.0
    # A box half over the far edge still counts (it covers cells of the grid).
    boxes[0, 1, 0, 0] = 50.5
    counts = metrics.update_retention(metrics.empty_retention(1), np.ones((1, 1, 60, 60), np.float32), boxes, present,
                                      perceived, dynamic, grid=grid)
    assert np.asarray(counts.total)[metrics.DYNAMIC, 0] == 2


def test_per_sequence_counts_sum_to_the_pooled_ones_and_bootstrap_intervals_cover_them():
    rng = np.random.default_rng(3)
    y = (rng.uniform(size=(12, 2, 8, 8)) < 0.2).astype(np.float32)
    p = np.clip(0.5 * y + rng.uniform(size=y.shape) * 0.6, 0, 1).astype(np.float32)
    pooled = metrics.update_counts(metrics.empty_counts(2), p, y)
    per_sequence = jax.device_get(metrics.sample_counts(p, y))
    for a, b in zip(pooled, per_sequence):
        np.testing.assert_allclose(np.asarray(b).sum(0), np.asarray(a), rtol=1e-5)
    statistic = lambda c: metrics.soft_iou(c).mean(-1)
    low, high = metrics.bootstrap_interval(per_sequence, statistic)
    value = float(statistic(pooled))
    assert low < value < high and high - low < 0.2
    # Identical sequences leave no uncertainty; more sequences of the same kind narrow the interval.
    same = jax.tree_util.tree_map(lambda a: np.repeat(np.asarray(a)[:1], 12, axis=0), per_sequence)
    assert metrics.bootstrap_interval(same, statistic)[0] == pytest.approx(metrics.bootstrap_interval(same, statistic)[1])
    more = jax.tree_util.tree_map(lambda a: np.concatenate([np.asarray(a)] * 4), per_sequence)
    low4, high4 = metrics.bootstrap_interval(more, statistic)
    assert high4 - low4 < 0.7 * (high - low)
