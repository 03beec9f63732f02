"""The OGM baselines: predictor shapes and learning, persistence, the filter's forward prediction,
and the evaluation driver on the tiny dataset."""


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
from dogm_jax.models.ogm import OGMConfig, OGMPredictor, depth_to_space, space_to_depth
from dogm_jax.train import step as steps

TINY_OGM = dict(grid_size=32, patch=4, hidden=8, num_layers=2, kernel=3, attention_window=2, heads=2)


def test_space_to_depth_round_trip():
    x = jnp.arange(2 * 8 * 8 * 3, dtype=jnp.float32).reshape(2, 8, 8, 3)
    packed = space_to_depth(x, 4)
    assert packed.shape == (2, 2, 2, 48)
    np.testing.assert_array_equal(depth_to_space(packed, 4), x)
    # One patch holds one 4 x 4 block of cells.
    np.testing.assert_array_equal(np.sort(np.asarray(packed[0, 0, 1])), np.sort(np.asarray(x[0, :4, 4:8].reshape(-1))))


@pytest.mark.parametrize("kind", ["predrnn", "taa_convlstm"])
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
    with pytest.raises(ValueError, match="DOGM frames"):
        model(frames[..., :2])


def test_ogm_config_rejects_bad_values():
    with pytest.raises(ValueError, match="kind"):
        OGMConfig(kind="lstm")
    with pytest.raises(ValueError, match="divisible by patch"):
        OGMConfig(grid_size=30, patch=4)
    with pytest.raises(ValueError, match="heads"):
        OGMConfig(hidden=10, heads=4)


@pytest.mark.parametrize("kind", ["predrnn", "taa_convlstm"])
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
