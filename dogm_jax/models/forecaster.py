"""The paper's forecaster (Asghar et al., Fig. 1) in Flax NNX, with FIERY's probabilistic future.

    x (B, 10, H, W, 4) ──encoder──┐
    map (B, H, W, 3) ──encoder'───┴─ concat per frame ─► 4 x ConvLSTM (time order) ─► H_t
    H_t ─► present distribution N(mu_p, sigma_p)          (32-d diagonal Gaussians)
    H_t + future targets ─► future distribution N(mu_f, sigma_f)     (training only)
    sample z (future dist. in training; present mean / samples at inference), broadcast over space
    3 stacked spatial GRUs over 5 future steps, all starting from H_t, each + bottleneck blocks
    [H_t, s_1 .. s_5] ─► shared deconvolution decoder ─► vehicle logits (B, 6, H, W, 1)

Switches for the ablation (`ForecasterConfig.use_map`, ``use_semantics``) drop the map encoder or
the semantic input channel. Sizes are config values; `ForecasterConfig.paper` is 256 x 256 and
`ForecasterConfig.quick` a CPU-sized model on 64 x 64.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import nnx

from dogm_jax.checks import check_fields, check_shape, flag, integer, tuple_of
from dogm_jax.errors import ConfigError
from dogm_jax.models.family import ModelFamily
from dogm_jax.models.layers import Bottleneck, ConvLSTMCell, Decoder, DistributionModule, Encoder, SpatialGRU
from dogm_jax.models.losses import forecast_loss

MODES = ("train", "mean", "sample")


@dataclasses.dataclass(frozen=True)
class ForecasterConfig:
    """Model sizes and input switches.

    grid_size: input rows = columns (the network grid). input_frames / n_future: 10 and 5.
    encoder_widths / encoder_strides: the spatial encoders (the map encoder is identical, with its
      own weights); the features are at ``grid_size / prod(strides)``.
    lstm_channels / num_lstm: the ConvLSTM stack. latent_dim: the Gaussians (32 in the paper).
    gru_layers / bottlenecks_per_gru: the future prediction (FIERY: 3 and 3).
    distribution_downsample: bottlenecks before the pooled distribution heads.
    use_map / use_semantics: the ablation switches.
    """

    grid_size: int = 256
    input_frames: int = 10
    n_future: int = 5
    encoder_widths: tuple[int, ...] = (64, 64, 128, 128)
    encoder_strides: tuple[int, ...] = (2, 1, 2, 1)
    lstm_channels: int = 128
    num_lstm: int = 4
    latent_dim: int = 32
    gru_layers: int = 3
    bottlenecks_per_gru: int = 3
    distribution_downsample: int = 3
    use_map: bool = True
    use_semantics: bool = True

    def __post_init__(self):
        check_fields(self, {
            "grid_size": integer(1), "input_frames": integer(1), "n_future": integer(1),
            "encoder_widths": tuple_of(integer(1)), "encoder_strides": tuple_of(integer(1, 2)), "lstm_channels": integer(1),
            "num_lstm": integer(1), "latent_dim": integer(1), "gru_layers": integer(1), "bottlenecks_per_gru": integer(0),
            "distribution_downsample": integer(0), "use_map": flag(), "use_semantics": flag()})
        if len(self.encoder_widths) != len(self.encoder_strides):
            raise ConfigError(f"ForecasterConfig.encoder_widths {self.encoder_widths} and encoder_strides "
                              f"{self.encoder_strides} need one entry per encoder stage each")
        factor = math.prod(self.encoder_strides)
        if self.grid_size % factor:
            raise ConfigError(f"ForecasterConfig.grid_size {self.grid_size} is not divisible by the encoder's "
                              f"downsampling {factor}")
        if (self.grid_size // factor) % (2**self.distribution_downsample):
            raise ConfigError("ForecasterConfig.distribution_downsample halves the feature map too often for grid_size")

    @property
    def input_channels(self) -> int:
        return 4 if self.use_semantics else 3

    @classmethod
    def paper(cls, **changes) -> "ForecasterConfig":
        return dataclasses.replace(cls(), **changes)

    @classmethod
    def quick(cls, **changes) -> "ForecasterConfig":
        base = cls(grid_size=64, encoder_widths=(16, 32), encoder_strides=(2, 2), lstm_channels=32, num_lstm=4,
                   latent_dim=16, gru_layers=2, bottlenecks_per_gru=1, distribution_downsample=2)
        return dataclasses.replace(base, **changes)


class Forecaster(nnx.Module):
    """See the module docstring. Call with ``x (B, T, H, W, 4)``, ``map (B, H, W, 3)``."""

    def __init__(self, config: ForecasterConfig, *, rngs: nnx.Rngs):
        self.config = config
        c = config
        feat = c.encoder_widths[-1]
        self.encoder = Encoder(c.input_channels, c.encoder_widths, c.encoder_strides, rngs=rngs)
        if c.use_map:
            self.map_encoder = Encoder(3, c.encoder_widths, c.encoder_strides, rngs=rngs)
        lstm_in = feat * (2 if c.use_map else 1)
        self.lstms = nnx.List([ConvLSTMCell(lstm_in if i == 0 else c.lstm_channels, c.lstm_channels, rngs=rngs)
                               for i in range(c.num_lstm)])
        h = c.lstm_channels
        self.present = DistributionModule(h, c.latent_dim, num_downsample=c.distribution_downsample, rngs=rngs)
        self.future = DistributionModule(h + c.n_future, c.latent_dim, num_downsample=c.distribution_downsample, rngs=rngs)
        self.grus = nnx.List([SpatialGRU(c.latent_dim if i == 0 else h, h, rngs=rngs) for i in range(c.gru_layers)])
        self.gru_blocks = nnx.List([nnx.List([Bottleneck(h, rngs=rngs) for _ in range(c.bottlenecks_per_gru)])
                                    for _ in range(c.gru_layers)])
        self.decoder = Decoder(h, tuple(reversed(c.encoder_widths)), tuple(reversed(c.encoder_strides)), rngs=rngs)

    def encode(self, x, map_image):
        """``H_t`` ``(B, h, w, lstm_channels)`` from the input frames and the map."""
        c = self.config
        b, t = x.shape[:2]
        if not c.use_semantics:
            x = x[..., :3]
        frames = self.encoder(x.reshape((b * t,) + x.shape[2:]))
        frames = frames.reshape((b, t) + frames.shape[1:])
        if c.use_map:
            m = self.map_encoder(map_image)
            frames = jnp.concatenate([frames, jnp.broadcast_to(m[:, None], frames.shape[:1] + (t,) + m.shape[1:])], -1)
        # Time order through the stack; each layer feeds its hidden sequence to the next. The
        # ten steps are unrolled (a Python loop under jit): on CPU this runs ~2x faster than a
        # `lax.scan` over time, for about the same compile time.
        for lstm in self.lstms:
            frames = lstm.sequence(frames)
        return frames[:, -1]

    def future_distribution(self, present_state, future_targets):
        """(mu, log sigma) of the future distribution from H_t and the targets at t+0.5 ... t+2.5.

        future_targets: ``(B, n_future, H, W, 1)`` binary grids, pooled to the feature size.
        """
        b, n, height, width, _ = future_targets.shape
        fh, fw = present_state.shape[1:3]
        pooled = future_targets[..., 0].reshape(b, n, fh, height // fh, fw, width // fw).mean(axis=(3, 5))
        return self.future(jnp.concatenate([present_state, jnp.moveaxis(pooled, 1, -1)], -1))

    def predict_states(self, present_state, latent):
        """``[H_t, s_1 .. s_n]`` ``(B, 1 + n_future, h, w, C)`` from H_t and a latent ``(B, latent_dim)``."""
        c = self.config
        b, n = present_state.shape[0], c.n_future
        # FIERY: the same sample at every future step
        inputs = jnp.broadcast_to(latent[:, None, None, None, :], (b, n) + present_state.shape[1:3] + (c.latent_dim,))
        for gru, blocks in zip(self.grus, self.gru_blocks):
            # Each GRU layer starts from H_t; its blocks act on each step's state (all n at once).
            y = gru.sequence(inputs, present_state).reshape((b * n,) + present_state.shape[1:])
            for block in blocks:
                y = block(y)
            inputs = y.reshape((b, n) + y.shape[1:])
        return jnp.concatenate([present_state[:, None], inputs], axis=1)

    def decode(self, states):
        """Logits ``(B, T, H, W, 1)`` from states ``(B, T, h, w, C)`` (time folded into the batch)."""
        b, t = states.shape[:2]
        logits = self.decoder(states.reshape((b * t,) + states.shape[2:]))
        return logits.reshape((b, t) + logits.shape[1:])

    def __call__(self, x, map_image, future_targets=None, *, mode: str = "mean", noise=None):
        """Forecast vehicle occupancy.

        Args:
          x: ``(B, 10, H, W, 4)`` DOGM [unknown, dynamic, static] + semantics (the 4th channel is
            ignored when ``use_semantics`` is off). map_image: ``(B, H, W, 3)`` (ignored without map).
          future_targets: ``(B, 1 + n_future, H, W, 1)`` targets (needed for ``mode="train"``; the
            future distribution sees frames 1 ..).
          mode: "train" (sample the future distribution), "mean" (present mean, deterministic),
            "sample" (sample the present distribution).
          noise: ``(B, latent_dim)`` standard normal draws for the sampling modes.
        Returns:
          dict: ``logits`` ``(B, 1 + n_future, H, W, 1)``; ``present_mu``, ``present_log_sigma``
          and (with targets) ``future_mu``, ``future_log_sigma``, each ``(B, latent_dim)``.
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        c, where = self.config, "Forecaster"
        size = (c.grid_size, c.grid_size)
        check_shape(where, "x", x, (None, c.input_frames, *size, 4), "(B, input_frames, H, W, 4): DOGM + semantics")
        check_shape(where, "map_image", map_image, (x.shape[0], *size, 3), "(B, H, W, 3)")
        if future_targets is not None:
            check_shape(where, "future_targets", future_targets, (x.shape[0], 1 + c.n_future, *size, 1), "(B, 1 + n_future, H, W, 1)")
        if noise is not None:
            check_shape(where, "noise", noise, (x.shape[0], c.latent_dim), "(B, latent_dim) standard normals")
        present_state = self.encode(x, map_image)
        mu_p, log_sigma_p = self.present(present_state)
        out = {"present_mu": mu_p, "present_log_sigma": log_sigma_p}
        if future_targets is not None:
            mu_f, log_sigma_f = self.future_distribution(present_state, future_targets[:, 1:])
            out.update(future_mu=mu_f, future_log_sigma=log_sigma_f)
        if mode == "train":
            if future_targets is None or noise is None:
                raise ValueError("mode='train' needs future_targets and noise")
            latent = mu_f + jnp.exp(log_sigma_f) * noise
        elif mode == "sample":
            if noise is None:
                raise ValueError("mode='sample' needs noise")
            latent = mu_p + jnp.exp(log_sigma_p) * noise
        else:
            latent = mu_p
        out["logits"] = self.decode(self.predict_states(present_state, latent))
        return out


def sample_futures(model: Forecaster, x, map_image, key, num_samples: int):
    """``num_samples`` sampled futures: probabilities ``(K, B, 1 + n_future, H, W, 1)``."""
    keys = jax.random.split(key, num_samples)
    return jnp.stack([jax.nn.sigmoid(model(x, map_image, mode="sample",
                                           noise=jax.random.normal(k, (x.shape[0], model.config.latent_dim)))["logits"])
                      for k in keys])


def _loss(model: Forecaster, batch: dict, noise, loss_config, mode: str):
    outputs = model(batch["x"], batch["map"], batch["y"], mode=mode, noise=noise)
    loss, parts = forecast_loss(outputs, batch["y"], pos_weight=loss_config.pos_weight, lambda_bce=loss_config.lambda_bce,
                                lambda_kl=loss_config.lambda_kl, kl_free_bits=loss_config.kl_free_bits)
    return loss, parts, outputs["logits"]


def _vehicles(probabilities, batch: dict, grid):
    return probabilities[:, 1:, ..., 0]  # (B, 1 + n_future, H, W, 1): drop the present


FAMILY = ModelFamily(name="forecaster", config_type=ForecasterConfig, module=Forecaster,
                     batch_keys=("x", "map", "y", "index"), has_latent=True, loss=_loss, vehicles=_vehicles)
