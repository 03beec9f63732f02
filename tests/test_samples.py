"""Scores of sampled futures and calibration (`dogm_jax.eval.samples`) against hand computations."""

import numpy as np
import pytest

from dogm_jax.eval import metrics, samples

T, H, W = 2, 8, 8


def cells(*indices, value=1.0):
    """A ``(T, H, W)`` grid with ``value`` at the flat cell ``indices`` at every step."""
    grid = np.zeros((T, H * W), np.float32)
    grid[:, list(indices)] = value
    return grid.reshape(T, H, W)


def test_best_of_k_of_identical_samples_is_the_single_samples_score():
    rng = np.random.default_rng(0)
    targets = (rng.random((3, T, H, W)) < 0.2).astype(np.float32)
    one = rng.random((3, T, H, W)).astype(np.float32)
    pooled = metrics.accumulate(metrics.empty_counts(T), metrics.sample_counts(one, targets))
    scores = samples.sample_set_scores(np.stack([one] * 4), targets)
    best = samples.best_of_k(scores)
    np.testing.assert_allclose(best["soft_iou"], metrics.soft_iou(pooled), rtol=1e-6)
    np.testing.assert_allclose(best["iou"], metrics.iou_at(pooled, 0.5), rtol=1e-6)
    np.testing.assert_array_equal(scores.diversity, 0.0)
    np.testing.assert_allclose(scores.spread, 0.0, atol=1e-7)
    # Best of one sample is the ordinary pooled score too.
    np.testing.assert_allclose(samples.best_of_k(samples.sample_set_scores(one[None], targets))["soft_iou"],
                               metrics.soft_iou(pooled), rtol=1e-6)


def test_best_of_k_picks_the_sample_that_matches_each_sequence():
    truth = np.stack([cells(1, 2), cells(40)])
    first = np.stack([cells(1, 2), cells(7)])  # right for sequence 0 only
    second = np.stack([cells(9), cells(40)])  # right for sequence 1 only
    scores = samples.sample_set_scores(np.stack([first, second]), truth)
    np.testing.assert_allclose(samples.best_of_k(scores)["iou"], 1.0)
    np.testing.assert_allclose(samples.best_of_k(scores)["soft_iou"], 1.0)
    mean_forecast = metrics.accumulate(metrics.empty_counts(T), metrics.sample_counts((first + second) / 2, truth))
    assert np.all(metrics.soft_iou(mean_forecast) < 0.6)


def test_energy_distance_and_diversity_by_hand():
    truth = cells(3)[None]
    same = np.stack([truth, truth, truth])
    scores = samples.sample_set_scores(same, truth)
    np.testing.assert_array_equal(scores.energy_distance, 0.0)  # the truth against itself
    np.testing.assert_array_equal(scores.truth_distance, 0.0)
    # {A, B} disjoint, truth A: E d(S, Y) = 1/2, E d(S, S') = 1 -> 2 * 1/2 - 1 = 0.
    two = samples.sample_set_scores(np.stack([cells(3)[None], cells(5)[None]]), truth)
    np.testing.assert_allclose(two.truth_distance, 0.5)
    np.testing.assert_allclose(two.diversity, 1.0)
    np.testing.assert_allclose(two.energy_distance, 0.0)
    # Both samples wrong and identical: 2 * 1 - 0.
    wrong = samples.sample_set_scores(np.stack([cells(5)[None], cells(5)[None]]), truth)
    np.testing.assert_allclose(wrong.energy_distance, 2.0)
    # Half-overlapping samples {3, 4} and {4, 5}: IoU 1/3, d = 2/3.
    half = samples.sample_set_scores(np.stack([cells(3, 4)[None], cells(4, 5)[None]]), truth)
    np.testing.assert_allclose(half.diversity, 2.0 / 3.0, rtol=1e-6)
    # Two empty samples are the same future.
    empty = samples.sample_set_scores(np.zeros((2, 1, T, H, W), np.float32), truth)
    np.testing.assert_array_equal(empty.diversity, 0.0)


def test_spread_over_the_grid_and_where_samples_have_mass():
    a, b = cells(0, 1), cells(1, 2)
    scores = samples.sample_set_scores(np.stack([a[None], b[None]]), a[None])
    # Cells 0 and 2 differ (std 0.5), cell 1 agrees: 1.0 / 64 over the grid, 1.0 / 3 over the support.
    np.testing.assert_allclose(scores.spread, 1.0 / (H * W), rtol=1e-6)
    np.testing.assert_allclose(scores.local_spread, 1.0 / 3.0, rtol=1e-6)
    summary = samples.summarize_samples(scores, where=np.array([True]))
    assert summary["sequences"] == 1 and len(summary["diversity"]) == T
    assert samples.summarize_samples(scores, where=np.array([False]))["sequences"] == 0


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError, match="do not match"):
        samples.sample_set_scores(np.zeros((2, 3, T, H, W)), np.zeros((2, T, H, W)))


def test_calibrated_predictor_has_near_zero_ece():
    rng = np.random.default_rng(1)
    p = rng.random((16, T, 64, 64)).astype(np.float32)
    y = (rng.random(p.shape) < p).astype(np.float32)  # occupied with exactly the predicted probability
    counts = samples.update_calibration(samples.empty_calibration(T), p, y)
    ece = samples.expected_calibration_error(counts)
    assert np.all(ece < 0.01), ece
    predicted, observed, n = samples.reliability(counts)
    assert n.sum() == p.size and np.all(np.abs(predicted - observed) < 0.02)
    # Overconfident: the same truth, probabilities pushed towards 0 and 1.
    sharp = np.clip((p - 0.5) * 3 + 0.5, 0, 1)
    worse = samples.expected_calibration_error(samples.update_calibration(samples.empty_calibration(T), sharp, y))
    assert np.all(worse > 0.1)


def test_constant_predictor_ece_by_hand():
    y = np.zeros((4, T, H, W), np.float32)
    y[:, 0, :2] = 1.0  # step 0: 16 of 64 cells per sample occupied (rate 0.25); step 1: none
    p = np.full(y.shape, 0.7, np.float32)
    counts = samples.update_calibration(samples.empty_calibration(T), p, y)
    np.testing.assert_allclose(samples.expected_calibration_error(counts), [0.45, 0.7], atol=1e-5)  # float32 sums
    predicted, observed, n = samples.reliability(counts)
    assert n[0, 7] == 4 * H * W and np.isnan(predicted[0, 0]) and observed[0, 7] == pytest.approx(0.25)
    # Only the bins from 0.8 up: none hold a cell.
    assert np.all(np.isnan(samples.expected_calibration_error(counts, min_probability=0.8)))
    np.testing.assert_allclose(samples.expected_calibration_error(counts, min_probability=0.1), [0.45, 0.7], atol=1e-5)  # float32 sums
    # Probability 1 falls in the last bin.
    ones = samples.update_calibration(samples.empty_calibration(T), np.ones_like(p), y)
    assert samples.reliability(ones)[2][0, -1] == 4 * H * W
    with pytest.raises(ValueError, match="min_probability"):
        samples.expected_calibration_error(counts, min_probability=1.0)


def test_recalibration_keeps_the_most_soft_iou_within_the_target_ece():
    max_ece = [0.06, 0.045, 0.03, 0.01]  # candidates: no correction ... the full undo
    soft_iou = [0.050, 0.048, 0.044, 0.037]
    assert samples.select_recalibration(max_ece, soft_iou, 0.05) == 1
    assert samples.select_recalibration(max_ece, soft_iou, 0.07) == 0
    assert samples.select_recalibration(max_ece, soft_iou, 0.001) == 3  # none within: the lowest ECE
    assert samples.select_recalibration([np.nan, 0.04], [0.9, 0.1], 0.05) == 1  # NaN is not within
    with pytest.raises(ValueError, match="matching"):
        samples.select_recalibration([0.1], [0.1, 0.2], 0.05)


def test_sampled_futures_do_not_depend_on_the_batching(tiny_dataset):
    import optax
    from test_train import TINY_MODEL

    from dogm_jax.data.loader import SequenceDataset
    from dogm_jax.models.ogm import OGMConfig
    from dogm_jax.train import step as steps
    from dogm_jax.train.predict import sampled_predictor

    root, _ = tiny_dataset
    train = SequenceDataset(root, "train")
    graphdef, state = steps.create_state(TINY_MODEL, optax.adam(1e-3), seed=0)
    predict = sampled_predictor(TINY_MODEL, graphdef, state, train.network_grid, num_samples=3, seed=0)
    together = next(train.batches(2, shuffle=False))
    alone = next(train.batches(1, shuffle=False, skip=1))  # the second sequence by itself
    both, second = predict(together)["samples"], predict(alone)["samples"]
    assert both.shape == (3, 2, 5) + train.network_grid.shape
    np.testing.assert_allclose(both[:, 1], second[:, 0], atol=1e-5)  # convolutions round by batch size
    assert float(np.abs(both[0] - both[1]).max()) > 0  # the latent reaches the output
    with pytest.raises(ValueError, match="no latent"):
        sampled_predictor(OGMConfig(kind="predrnn", grid_size=32, patch=4, hidden=8, num_layers=1, kernel=3),
                          graphdef, state, train.network_grid)


def two_futures(branch: int, size: int = 32):
    """``(6, size, size, 1)``: a 4 x 4 vehicle leaving the centre upwards (0) or downwards (1)."""
    y = np.zeros((6, size, size, 1), np.float32)
    for t in range(6):
        row = size // 2 - 2 + (-1 if branch == 0 else 1) * 2 * t
        y[t, row:row + 4, size // 2 - 2:size // 2 + 2] = 1
    return y


@pytest.mark.slow
def test_samples_cover_both_futures_of_a_toy_world_with_two():
    """One past, two equally likely futures: the samples of a forecaster trained with KL free bits
    go both ways. (With the paper's loss, at 300 steps, the latent stays unused, KL ~0.04 nats,
    and every sample draws both futures at p ~0.8: posterior collapse; see the README.)"""
    import optax
    from test_train import TINY_MODEL

    from dogm_jax.grid import GridSpec
    from dogm_jax.models.losses import LossConfig
    from dogm_jax.train import step as steps
    from dogm_jax.train.predict import sampled_predictor

    size, batch_size = TINY_MODEL.grid_size, 8
    past = np.zeros((10, size, size, 4), np.float32)
    past[:, 14:18, 14:18, 1] = past[:, 14:18, 14:18, 3] = 1.0  # dynamic vehicle cells, semantics: vehicle
    road = np.zeros((size, size, 3), np.float32)
    rng = np.random.default_rng(0)
    tx = optax.adam(3e-3)
    graphdef, state = steps.create_state(TINY_MODEL, tx, seed=0)
    train_step = steps.jit_train_step(graphdef, tx, TINY_MODEL, LossConfig(kl_free_bits=0.25))
    for i in range(300):
        branches = rng.integers(0, 2, batch_size)
        state, _ = train_step(state, {"x": np.stack([past] * batch_size), "map": np.stack([road] * batch_size),
                                      "y": np.stack([two_futures(b, size) for b in branches]),
                                      "index": np.arange(batch_size) + i * batch_size})
    predict = sampled_predictor(TINY_MODEL, graphdef, state, GridSpec(0.0, 16.0, 0.0, 16.0, 0.5), num_samples=20, seed=1)
    sampled = np.asarray(predict({"x": past[None], "map": road[None], "y": two_futures(0, size)[None],
                                  "index": np.array([0])})["samples"])  # (K, 1, 5, H, W)
    final = sampled[:, 0, -1]  # at 2.5 s
    up, down = final[:, 4:8, 14:18].mean((1, 2)), final[:, 24:28, 14:18].mean((1, 2))
    print("up", np.round(up, 2), "down", np.round(down, 2))
    assert np.sum(up > down + 0.2) >= 3 and np.sum(down > up + 0.2) >= 3
    scores = samples.sample_set_scores(sampled, two_futures(0, size)[None, 1:])
    assert float(scores.diversity[0, -1]) > 0.1
