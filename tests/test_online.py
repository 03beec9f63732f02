"""The online function: scan in, DOGM and forecast out, consistent with the offline pieces."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dogm_jax import geometry
from dogm_jax.data import raster
from dogm_jax.data.frames import boxes_to_frame, filter_input, world_to_frame
from dogm_jax.errors import ConfigError
from dogm_jax.filter import dogm
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.sim.scene import SimSource
from dogm_jax.train import step as steps
from dogm_jax.train.loop import make_tx
from dogm_jax.train.online import OnlineForecaster
from experiments.configs import notebook

CONFIG = notebook.get_config("tiny")


@pytest.fixture(scope="module")
def stream():
    """12 scans of the tiny config's first scene, their annotation masks and the map raster."""
    build = CONFIG.data
    scene = SimSource(1, seed=build.seed, config=build.sim).simulate("sim-0000")
    frames = [scene.frame(i) for i in range(12)]
    to_grid = world_to_frame(frames[0].ego_pose)
    masks = [geometry.boxes_mask(build.filter.grid, boxes_to_frame(to_grid, f.vehicles.box)) for f in frames]
    map_image = raster.map_raster(build.network_grid, scene.world.map, to_grid)
    return filter_input(frames, frames[0].ego_pose), masks, map_image


@pytest.fixture(scope="module")
def model():
    return steps.create_state(CONFIG.model, make_tx(CONFIG.train), seed=3)


@pytest.mark.slow
def test_online_step_is_the_filter_the_dataset_frame_and_the_model(stream, model):
    seq, masks, map_image = stream
    graphdef, train_state = model
    build = CONFIG.data
    online = OnlineForecaster(CONFIG, graphdef, train_state.params, map_image)
    state = online.init()
    keys = jax.random.split(jax.random.key(0), len(masks))
    expected_frames = []
    for t, vehicle_mask in enumerate(masks):
        args = (seq.points[t], seq.mask[t], seq.sensor_poses[t], seq.dts[t])
        # The filter part is `dogm.step` from the same state (compared one step at a time: XLA
        # fuses the two programs differently, and rounding differences grow through resampling).
        filter_state, _ = dogm.step(state.filter, *args, build.filter, keys[t])
        state, out = online.step(state, *args, vehicle_mask, keys[t])
        np.testing.assert_allclose(np.asarray(out.dogm), np.asarray(dogm.dogm_image(filter_state)), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(out.dogm), np.asarray(dogm.dogm_image(state.filter)))
        filter_state = state.filter
        # The network frame is what the dataset stores (area-resized, uint8-quantised) and the loader decodes.
        image = np.asarray(dogm.dogm_image(filter_state))
        static, dynamic = np.asarray(filter_state.static), np.asarray(filter_state.dynamic)
        labels = (np.maximum(static, dynamic) > build.occupied_threshold) & vehicle_mask
        size = build.network_grid.shape
        stored = np.concatenate([np.round(raster.area_resize(image, size) * 255) / 255,
                                 np.round(raster.area_resize(labels[..., None].astype(np.float32), size) * 255) / 255], -1)
        expected_frames.append(stored)
        np.testing.assert_allclose(np.asarray(state.frames[-1]), stored, atol=1.5 / 255)
        assert bool(out.ready) == (t + 1 >= build.input_frames)
    # The buffer holds the last input_frames frames in order; the forecast is the model's on it.
    np.testing.assert_allclose(np.asarray(state.frames), np.stack(expected_frames[-build.input_frames:]), atol=1.5 / 255)
    net = nnx.merge(graphdef, train_state.params)
    logits = net(state.frames[None], jnp.asarray(map_image)[None], mode="mean")["logits"]
    np.testing.assert_allclose(np.asarray(out.forecast), np.asarray(jax.nn.sigmoid(logits[0, 1:, ..., 0])), atol=1e-6)
    assert out.forecast.shape == (CONFIG.model.n_future,) + build.network_grid.shape
    assert int(state.count) == len(masks)


def test_online_forecaster_refuses_what_it_cannot_run(stream, model):
    seq, masks, map_image = stream
    graphdef, train_state = model
    with pytest.raises(ValueError, match="map_image"):
        OnlineForecaster(CONFIG, graphdef, train_state.params, map_image[:-1])
    ogm = dataclasses.replace(CONFIG, model=OGMConfig.quick("predrnn", grid_size=32))
    with pytest.raises(ConfigError, match="ForecasterConfig"):
        OnlineForecaster(ogm, graphdef, train_state.params, map_image)
    online = OnlineForecaster(CONFIG, graphdef, train_state.params, map_image)
    with pytest.raises(ValueError, match="vehicle_mask"):
        online.step(online.init(), seq.points[0], seq.mask[0], seq.sensor_poses[0], seq.dts[0], masks[0][:-1], jax.random.key(0))
