"""The OGM baselines: predictor shapes and learning, persistence, the filter's forward prediction,
and the evaluation driver on the tiny dataset."""


import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from dogm_jax.data import raster
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval import evaluate as evaluation
from dogm_jax.eval.postprocess import ogm_to_vehicles
from dogm_jax.models import losses
from dogm_jax.models.ogm import KINDS, OGMConfig, OGMPredictor, depth_to_space, space_to_depth
from dogm_jax.train import step as steps

TINY_OGM = dict(grid_size=32, patch=4, hidden=8, num_layers=2, kernel=3, attention_window=2, heads=2, memory_slots=6,
                memory_dim=8)


def test_space_to_depth_round_trip():
    x = jnp.arange(2 * 8 * 8 * 3, dtype=jnp.float32).reshape(2, 8, 8, 3)
    packed = space_to_depth(x, 4)
    assert packed.shape == (2, 2, 2, 48)
    np.testing.assert_array_equal(depth_to_space(packed, 4), x)
    # One patch holds one 4 x 4 block of cells.
    np.testing.assert_array_equal(np.sort(np.asarray(packed[0, 0, 1])), np.sort(np.asarray(x[0, :4, 4:8].reshape(-1))))


@pytest.mark.parametrize("kind", KINDS)
def test_ogm_predictor_shapes_and_causality(kind):
    config = OGMConfig(kind=kind, **TINY_OGM)
    model = OGMPredictor(config, rngs=nnx.Rngs(0))
    frames = jax.random.uniform(jax.random.key(1), (2, 10, 32, 32, 3))
    out = model(frames)
    assert out["logits"].shape == (2, 5, 32, 32, 3)
    assert np.isfinite(np.asarray(out["logits"])).all()
    if kind == "predrnn":
        assert 0.0 <= float(out["decoupling"]) <= 1.0
    # Each sample's forecast depends on its own frames only, and on the last frame.
    changed = frames.at[1, -1].set(0.0)
    new = model(changed)["logits"]
    np.testing.assert_allclose(new[0], out["logits"][0], atol=1e-5)
    assert float(jnp.abs(new[1] - out["logits"][1]).max()) > 1e-4
    # Forecast k depends on the inputs, never on later forecasts: a change of the inputs'
    # first frame reaches every step, and the steps are distinct (a rollout, not one frame copied).
    assert float(jnp.abs(out["logits"][:, 0] - out["logits"][:, -1]).max()) > 1e-5
    if kind == "lmc_memory":
        # Phase 1 reads the targets; the evaluation forecast (phase 2) never does.
        future = jax.random.uniform(jax.random.key(2), (2, 5, 32, 32, 3))
        trained = model(frames, future)
        np.testing.assert_allclose(trained["logits"], out["logits"], atol=1e-5)
        assert float(jnp.abs(trained["logits_long"] - out["logits"]).max()) > 1e-5
        other = model(frames, future.at[0].set(0.0))["logits_long"]
        np.testing.assert_allclose(other[1], trained["logits_long"][1], atol=1e-5)
        with pytest.raises(ValueError, match="target DOGM frames"):
            model(frames, future[:, :3])
    with pytest.raises(ValueError, match="DOGM frames"):
        model(frames[..., :2])


def test_ogm_time_step_channel_tells_inputs_from_forecasts():
    # The recurrence sees the step it takes: the same frames fed as 0.1 s inputs or as 0.5 s
    # steps give different forecasts.
    config = OGMConfig(kind="predrnn", **TINY_OGM)
    model = OGMPredictor(config, rngs=nnx.Rngs(0))
    frames = jax.random.uniform(jax.random.key(1), (1, 10, 32, 32, 3))
    slower = OGMPredictor(dataclasses.replace(config, input_step_s=0.5), rngs=nnx.Rngs(0))
    assert float(jnp.abs(model(frames)["logits"] - slower(frames)["logits"]).max()) > 1e-4


def test_ogm_objectives_match_hand_computations():
    # One cell, two targets: each baseline's published frame loss by hand.
    logits = jnp.asarray([[0.0, 2.0]])  # p = 0.5, 0.8808
    targets = jnp.asarray([[0.1, 1.0]])
    p = 1.0 / (1.0 + np.exp(-np.array([0.0, 2.0])))
    e = p - np.array([0.1, 1.0])
    outputs = {"logits": logits, "decoupling": jnp.asarray(0.3)}
    expect = {"mse": np.mean(e**2) + 0.1 * 0.3, "l1": 0.5 * np.mean(np.abs(e)) + 0.1 * 0.3,
              "l1_l2": np.mean(np.abs(e)) + np.mean(e**2) + 0.1 * 0.3}
    for objective, value in expect.items():
        loss, parts = losses.ogm_loss(outputs, targets, objective=objective, decouple_weight=0.1)
        np.testing.assert_allclose(float(loss), value, rtol=1e-5)
    # The previous rounds' loss, kept for comparison: BCE with positive weight 5 on soft targets.
    bce = -np.mean(5 * np.array([0.1, 1.0]) * np.log(p) + np.array([0.9, 0.0]) * np.log(1 - p))
    np.testing.assert_allclose(float(losses.ogm_loss(outputs, targets, objective="weighted_bce")[0]), bce, rtol=1e-5)
    # LMC-Memory: both phases' frame losses, summed.
    both = {**outputs, "logits_long": jnp.asarray([[2.0, 2.0]])}
    e_long = 1.0 / (1.0 + np.exp(-2.0)) - np.array([0.1, 1.0])
    loss, parts = losses.ogm_loss(both, targets, objective="l1_l2")
    np.testing.assert_allclose(float(parts["frame_long"]), np.mean(np.abs(e_long)) + np.mean(e_long**2), rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(parts["frame"] + parts["frame_long"]), rtol=1e-6)
    # The optimum of each published loss at a soft target y = 0.1 is no larger than y (MSE: y;
    # L1: the median, 0 for a Bernoulli(0.1) cell and 0.1 here): unlike the weighted BCE's
    # 5y / (5y + 1 - y) = 0.36, it cannot lift a faint cell over the retention threshold.
    grid = jnp.linspace(-8.0, 8.0, 4001)[:, None]
    for objective in ("mse", "l1", "l1_l2"):
        values = jax.vmap(lambda x: losses.ogm_loss({"logits": x, "decoupling": 0.0}, jnp.asarray([0.1]),
                                                    objective=objective)[0])(grid)
        best = float(jax.nn.sigmoid(grid[int(jnp.argmin(values)), 0]))
        assert best <= 0.1 + 1e-2, (objective, best)
    values = jax.vmap(lambda x: losses.ogm_loss({"logits": x, "decoupling": 0.0}, jnp.asarray([0.1]),
                                                objective="weighted_bce")[0])(grid)
    np.testing.assert_allclose(float(jax.nn.sigmoid(grid[int(jnp.argmin(values)), 0])), 0.5 / 1.4, atol=5e-3)


def test_ogm_config_rejects_bad_values():
    with pytest.raises(ValueError, match="kind"):
        OGMConfig(kind="lstm")
    with pytest.raises(ValueError, match="divisible by patch"):
        OGMConfig(grid_size=30, patch=4)
    with pytest.raises(ValueError, match="heads"):
        OGMConfig(hidden=10, heads=4)
    with pytest.raises(ValueError, match="objective"):
        OGMConfig(objective="ssim")
    with pytest.raises(ValueError, match="must be even"):
        OGMConfig(kind="lmc_memory", grid_size=12, patch=4)
    assert [OGMConfig(kind=k).frame_objective for k in KINDS] == ["mse", "l1", "l1_l2"]


@pytest.mark.parametrize("kind", KINDS)
def test_ogm_predictor_fits_one_batch(kind):
    # A moving blob: the predictor must learn to continue it (the loss falls well below its start).
    config = OGMConfig(kind=kind, **TINY_OGM)
    frames = np.zeros((2, 15, 32, 32, 3), np.float32)
    frames[..., 0] = 0.5
    for t in range(15):
        frames[:, t, 8:14, 2 + 2 * t : 8 + 2 * t, 1] = 0.9
    future = frames[:, [10, 11, 12, 13, 14]]  # the rollout's 5 steps follow the 10 inputs
    batch = {"x": jnp.asarray(np.concatenate([frames[:, :10], np.zeros_like(frames[:, :10, ..., :1])], -1)),
             "future_dogm": jnp.asarray(future), "index": jnp.arange(2)}
    tx = optax.adam(3e-3)
    graphdef, state = steps.create_state(config, tx, seed=0)
    step = steps.jit_train_step(graphdef, tx, config, steps.LossConfig(pos_weight=1.0))
    losses = []
    for _ in range(60):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    print(f"{kind}: loss {losses[0]:.4f} -> {losses[-1]:.4f}")
    assert losses[-1] < 0.6 * losses[0]


@pytest.mark.slow
def test_persistence_and_evaluation_driver(tiny_dataset):
    root, _ = tiny_dataset
    val = SequenceDataset(root, "val")
    grid = val.network_grid
    predict = evaluation.persistence_predictor(grid)
    batch = next(val.batches(4, shuffle=False, drop_remainder=False, target="all"))
    vehicles = np.asarray(predict(batch)["vehicles"])
    last = batch["x"][:, -1, ..., :3]
    expected = ogm_to_vehicles(np.repeat(last[:, None], 5, 1), batch["drivable"], batch["other"][:, 1:],
                               batch["target_all"][:, 1:], resolution_m=grid.resolution_m)
    np.testing.assert_allclose(vehicles, np.asarray(expected))
    occupied_last = np.clip(last[..., 1] + last[..., 2], 0, 1)
    kept = vehicles > 0
    np.testing.assert_allclose(vehicles[kept], np.broadcast_to(occupied_last[:, None], vehicles.shape)[kept], rtol=1e-6)
    result = evaluation.run_evaluation(val, predict, batch_size=4, target="all")
    assert result["sequences"] == len(val)
    assert len(result["soft_iou"]) == 5 and 0.0 < result["soft_iou_mean"] < 1.0
    assert result["vehicles_dynamic"] + result["vehicles_static"] > 0


def test_filter_forecast_reruns_the_builds_filter_and_moves_on(tiny_dataset):
    root, _ = tiny_dataset
    val = SequenceDataset(root, "val")
    config = evaluation.build_config_of(val)
    # The rerun filter reproduces the stored inputs (same scene, same keys).
    from dogm_jax.data import build

    name, first = val.window(0)
    source = build.make_source(config)
    scene = build.materialize(source.load_scene(name))
    key, _ = build.window_key_and_rng(config, list(source.scene_names()).index(name), 0)
    window = build.filter_window(scene, first, config, key)
    stored = val.raw(0)["dogm"].astype(np.float32) / 255.0
    np.testing.assert_allclose(raster.area_resize(window.inputs, config.network_grid.shape), stored, atol=0.5 / 255 + 1e-6)
    predict = evaluation.filter_forecast_predictor(val, config)
    batch = next(val.batches(1, shuffle=False, target="all"))
    vehicles = np.asarray(predict(batch)["vehicles"])
    assert vehicles.shape == (1, 5) + val.network_grid.shape
    assert np.isfinite(vehicles).all() and vehicles.max() > 0.3
    # It is a forecast: the steps differ (the dynamic mass moves on).
    assert np.abs(vehicles[0, 0] - vehicles[0, 4]).mean() > 1e-4
