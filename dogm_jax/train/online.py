"""Online use: one lidar scan in, the updated DOGM and a 2.5 s vehicle forecast out.

`OnlineForecaster.step` is one jitted function: the DOGM filter step, the model-input frame of
that scan (the DOGM area-resized to the network grid plus the vehicle semantics, quantised to
1/255 as the dataset stores them), a rolling buffer of the last ``input_frames`` such frames in
the state, and the trained forecaster's mean forecast from that buffer. The filter runs in one
fixed grid frame (as a dataset window does): the caller hands it sensor poses in that frame.

    online = OnlineForecaster(config, graphdef, train_state.params, map_image)
    state = online.init()
    for scan in stream:
        state, out = online.step(state, points, mask, sensor_pose, dt, vehicle_mask, key)
        out.dogm      # (H, W, 3) [unknown, dynamic, static] on the filter grid
        out.forecast  # (n_future, h, w) vehicle probabilities at t+0.5 ... t+2.5 s
        out.ready     # the buffer holds input_frames scans (before, the oldest frames are empty)
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from dogm_jax.checks import check_shape
from dogm_jax.config import ExperimentConfig
from dogm_jax.data import raster
from dogm_jax.data.build import BuildConfig
from dogm_jax.errors import ConfigError
from dogm_jax.filter import FilterState, StepDiagnostics, dogm
from dogm_jax.models.forecaster import ForecasterConfig


class OnlineState(NamedTuple):
    """What the online function carries from scan to scan."""

    filter: FilterState
    frames: jax.Array  # (input_frames, h, w, 4) model-input frames, oldest first
    count: jax.Array  # () int32 scans seen


class OnlineOutput(NamedTuple):
    """What one scan gives."""

    dogm: jax.Array  # (H, W, 3) [unknown, dynamic, static] on the filter grid
    forecast: jax.Array  # (n_future, h, w) vehicle probabilities at the target times after now
    ready: jax.Array  # () bool: the buffer is full (input_frames scans seen)
    diagnostics: StepDiagnostics


def _quantise(values):
    """As the dataset stores images (uint8 of round(255 p)) and the loader decodes them."""
    return jnp.round(jnp.clip(values, 0.0, 1.0) * 255.0) / 255.0


def network_frame(build: BuildConfig, filter_state: FilterState, vehicle_mask):
    """``(h, w, 4)`` the model-input frame of a filter state: DOGM + semantics, as the dataset builds it.

    ``vehicle_mask``: ``(H, W)`` bool, where the semantic source says vehicle (filter grid).
    """
    h, w = build.network_grid.shape
    rows = jnp.asarray(raster.area_weights(build.filter.grid.rows, h), jnp.float32)
    cols = jnp.asarray(raster.area_weights(build.filter.grid.cols, w), jnp.float32)
    resize = lambda image: jnp.einsum("ih,hwc,jw->ijc", rows, image, cols)
    static, dynamic = filter_state.static, filter_state.dynamic
    if build.semantic_rule == "static_or_dynamic":
        occupied = jnp.maximum(static, dynamic) > build.occupied_threshold
    else:
        occupied = static + dynamic > build.occupied_threshold
    labels = (occupied & vehicle_mask).astype(jnp.float32)[..., None]
    return jnp.concatenate([_quantise(resize(dogm.dogm_image(filter_state))), _quantise(resize(labels))], -1)


def _online_step(model_params, map_image, state: OnlineState, points, mask, sensor_pose, dt, vehicle_mask, key, *,
                 graphdef, build: BuildConfig):
    filter_state, diagnostics = dogm.step(state.filter, points, mask, sensor_pose, dt, build.filter, key)
    frame = network_frame(build, filter_state, vehicle_mask)
    frames = jnp.concatenate([state.frames[1:], frame[None]], 0)
    model = nnx.merge(graphdef, model_params)
    logits = model(frames[None], map_image[None], mode="mean")["logits"]  # (1, 1 + n_future, h, w, 1)
    forecast = jax.nn.sigmoid(logits[0, 1:, ..., 0])
    count = state.count + 1
    output = OnlineOutput(dogm.dogm_image(filter_state), forecast, count >= frames.shape[0], diagnostics)
    return OnlineState(filter_state, frames, count), output


class OnlineForecaster:
    """A trained forecaster and its dataset's filter, as one scan -> (DOGM, forecast) function.

    Args:
      config: the experiment the model was trained in (its ``data`` says the filter, the network
        grid and the semantics; its ``model`` must be a `ForecasterConfig`).
      graphdef, model_params: the model (e.g. from `dogm_jax.train.loop.restore_trained`: the
        graphdef and ``state.params``).
      map_image: ``(h, w, 3)`` the map raster at the network grid in the filter's grid frame
        (`dogm_jax.data.raster.map_raster`), zeros if the model does not use the map.
    """

    def __init__(self, config: ExperimentConfig, graphdef, model_params, map_image):
        if not isinstance(config.model, ForecasterConfig):
            raise ConfigError(f"OnlineForecaster needs a ForecasterConfig model, got {type(config.model).__name__}")
        self.build = config.data
        h, w = self.build.network_grid.shape
        check_shape("OnlineForecaster", "map_image", map_image, (h, w, 3), "the map raster at the network grid")
        self.model_params = model_params
        self.map_image = jnp.asarray(map_image, jnp.float32)
        self._step = jax.jit(functools.partial(_online_step, graphdef=graphdef, build=self.build))

    def init(self) -> OnlineState:
        """An empty state: all-unknown grids, an all-zero frame buffer."""
        h, w = self.build.network_grid.shape
        frames = jnp.zeros((self.build.input_frames, h, w, 4), jnp.float32)
        return OnlineState(dogm.init(self.build.filter), frames, jnp.zeros((), jnp.int32))

    def step(self, state: OnlineState, points, mask, sensor_pose, dt, vehicle_mask, key):
        """One scan: ``points`` ``(P, 3)`` sensor frame (padded to a fixed P), ``mask`` ``(P,)`` bool,
        ``sensor_pose`` ``(4, 4)`` sensor -> grid frame, ``dt`` seconds since the previous scan,
        ``vehicle_mask`` ``(H, W)`` bool on the filter grid, ``key`` a PRNG key.
        Returns ``(new_state, OnlineOutput)``."""
        check_shape("OnlineForecaster.step", "vehicle_mask", vehicle_mask, self.build.filter.grid.shape,
                    "where the semantic source says vehicle, on the filter grid")
        return self._step(self.model_params, self.map_image, state, points, mask, sensor_pose, dt,
                          jnp.asarray(vehicle_mask, bool), key)
