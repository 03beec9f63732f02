"""OGM -> OGM predictors (the baselines of the paper's Table I) in Flax NNX.

Both forecast DOGM images from DOGM images: input ``(B, 10, H, W, 3)`` [unknown, dynamic, static]
at 0.1 s, output logits ``(B, 5, H, W, 3)`` of the DOGM at t+0.5 ... t+2.5 s. They work on
space-to-depth patches (``patch x patch`` cells become one feature vector, PredRNN's trick for
cheap large grids) and roll out autoregressively: after the 10 input frames each prediction is
fed back as the next input, in training as in evaluation (no teacher forcing, so nothing differs
between the two).

- ``kind="predrnn"``: PredRNN v2 (Wang et al., TPAMI 2022). Stacked spatio-temporal LSTM cells:
  each keeps a temporal memory C (along time, per layer) and a spatio-temporal memory M that
  zig-zags upward through the layers and on to the bottom layer of the next step. The
  *decoupling loss* keeps the increments of C and M apart (mean |cosine| of their 1x1-projected
  increments, weight 0.1). Reverse scheduled sampling is not needed here: the inputs are never
  replaced by predictions.
- ``kind="taa_convlstm"``: the temporal attention augmented ConvLSTM (Lange et al., 2020): a
  ConvLSTM whose hidden-state path adds multi-head attention over the hidden states of the last
  ``attention_window`` steps (all positions of each; 4 heads, dk = dv = hidden / 4). Left out
  from the original: the PredNet wrapper around the cells (replaced by the same patch embedding
  as PredRNN) and the relative-position logits.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from dogm_jax.checks import check_fields, check_shape, integer, number, one_of
from dogm_jax.errors import ConfigError
from dogm_jax.eval.postprocess import dogm_to_vehicles
from dogm_jax.models.family import ModelFamily
from dogm_jax.models.losses import ogm_loss

KINDS = ("predrnn", "taa_convlstm")


@dataclasses.dataclass(frozen=True)
class OGMConfig:
    """An OGM predictor's sizes.

    kind: one of `KINDS`. grid_size: rows = columns of the grids; input_frames / n_future: 10 / 5.
    patch: space-to-depth factor. hidden / num_layers / kernel: the recurrent stack.
    decouple_weight: PredRNN v2's decoupling loss weight. attention_window / heads: TAAConvLSTM.
    """

    kind: str = "predrnn"
    grid_size: int = 256
    input_frames: int = 10
    n_future: int = 5
    patch: int = 4
    hidden: int = 128
    num_layers: int = 4
    kernel: int = 5
    decouple_weight: float = 0.1
    attention_window: int = 3
    heads: int = 4

    def __post_init__(self):
        check_fields(self, {
            "kind": one_of(*KINDS), "grid_size": integer(1), "input_frames": integer(1), "n_future": integer(1),
            "patch": integer(1), "hidden": integer(1), "num_layers": integer(1), "kernel": integer(1),
            "decouple_weight": number(0), "attention_window": integer(1), "heads": integer(1)})
        if self.grid_size % self.patch:
            raise ConfigError(f"OGMConfig.grid_size {self.grid_size} is not divisible by patch {self.patch}")
        if self.hidden % self.heads:
            raise ConfigError(f"OGMConfig.hidden {self.hidden} must be divisible by heads {self.heads}")

    @classmethod
    def paper(cls, kind: str, **changes) -> "OGMConfig":
        """PredRNN v2's published size: 4 layers of 128, 5 x 5 kernels, patches of 4."""
        return dataclasses.replace(cls(kind=kind), **changes)

    @classmethod
    def quick(cls, kind: str, **changes) -> "OGMConfig":
        """A CPU size: 64 x 64 grids, 2 layers of 32, 3 x 3 kernels."""
        return dataclasses.replace(cls(kind=kind, grid_size=64, hidden=32, num_layers=2, kernel=3), **changes)


def space_to_depth(x, patch: int):
    """``(B, H, W, C)`` -> ``(B, H / p, W / p, p * p * C)``."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // patch, patch, w // patch, patch, c)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, h // patch, w // patch, patch * patch * c)


def depth_to_space(x, patch: int):
    """Inverse of `space_to_depth`."""
    b, h, w, c = x.shape
    channels = c // (patch * patch)
    x = x.reshape(b, h, w, patch, patch, channels)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, h * patch, w * patch, channels)


def _cosine_magnitude(a, b):
    """Mean over positions of |cos(a, b)| along channels (PredRNN v2's decoupling term)."""
    dot = jnp.sum(a * b, axis=-1)
    norm = jnp.sqrt(jnp.sum(a * a, axis=-1) * jnp.sum(b * b, axis=-1)) + 1e-6
    return jnp.mean(jnp.abs(dot / norm))


class STLSTMCell(nnx.Module):
    """PredRNN v2's spatio-temporal LSTM cell; state ``(h, c)`` plus the zig-zag memory ``m``."""

    def __init__(self, in_ch: int, hidden: int, kernel: int, *, rngs: nnx.Rngs):
        conv = lambda i, o, k=kernel, bias=True: nnx.Conv(i, o, (k, k), padding="SAME", use_bias=bias, rngs=rngs)
        self.hidden = hidden
        self.conv_x = conv(in_ch, 7 * hidden)
        self.conv_h = conv(hidden, 4 * hidden, bias=False)
        self.conv_m = conv(hidden, 3 * hidden, bias=False)
        self.conv_o = conv(2 * hidden, hidden, bias=False)
        self.conv_last = conv(2 * hidden, hidden, k=1, bias=False)
        self.decouple = conv(hidden, hidden, k=1, bias=False)  # shared projection of both increments

    def __call__(self, x, h, c, m):
        """Returns ``(h, c, m, decoupling)`` (the last a scalar)."""
        xi, xf, xg, xi_m, xf_m, xg_m, xo = jnp.split(self.conv_x(x), 7, axis=-1)
        hi, hf, hg, ho = jnp.split(self.conv_h(h), 4, axis=-1)
        mi, mf, mg = jnp.split(self.conv_m(m), 3, axis=-1)
        delta_c = jax.nn.sigmoid(xi + hi) * jnp.tanh(xg + hg)
        c = jax.nn.sigmoid(xf + hf + 1.0) * c + delta_c
        delta_m = jax.nn.sigmoid(xi_m + mi) * jnp.tanh(xg_m + mg)
        m = jax.nn.sigmoid(xf_m + mf + 1.0) * m + delta_m
        cm = jnp.concatenate([c, m], -1)
        h = jax.nn.sigmoid(xo + ho + self.conv_o(cm)) * jnp.tanh(self.conv_last(cm))
        return h, c, m, _cosine_magnitude(self.decouple(delta_c), self.decouple(delta_m))


class TAAConvLSTMCell(nnx.Module):
    """ConvLSTM whose h-path adds multi-head attention over the last hidden states.

    Queries come from every position of ``h_{t-1}``; keys and values from every position of the
    hidden states in ``memory`` (a list of up to ``attention_window`` ``(B, h, w, C)`` arrays;
    empty at the first step, when the read is zero).
    """

    def __init__(self, in_ch: int, hidden: int, kernel: int, heads: int, *, rngs: nnx.Rngs):
        self.hidden, self.heads = hidden, heads
        self.gates = nnx.Conv(in_ch + hidden, 4 * hidden, (kernel, kernel), padding="SAME", rngs=rngs)
        self.qkv = nnx.Conv(hidden, 3 * hidden, (1, 1), use_bias=False, rngs=rngs)
        self.attention_out = nnx.Conv(hidden, 4 * hidden, (1, 1), use_bias=False, rngs=rngs)

    def attend(self, h, memory: list):
        """``(B, h, w, C)`` attention read of ``memory`` for the queries of ``h``."""
        if not memory:
            return jnp.zeros_like(h)
        b, height, width, c = h.shape
        d = c // self.heads
        q = jnp.split(self.qkv(h), 3, axis=-1)[0].reshape(b, height * width, self.heads, d)
        _, k, v = jnp.split(self.qkv(jnp.concatenate(memory, axis=1)), 3, axis=-1)  # past states side by side
        k = k.reshape(b, len(memory) * height * width, self.heads, d)
        v = v.reshape(b, len(memory) * height * width, self.heads, d)
        weights = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) / jnp.sqrt(jnp.float32(d)), axis=-1)
        return jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, height, width, c)

    def __call__(self, x, h, c, memory: list):
        """Returns ``(h, c)``."""
        gates = self.gates(jnp.concatenate([x, h], -1)) + self.attention_out(self.attend(h, memory))
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        return jax.nn.sigmoid(o) * jnp.tanh(c), c


class OGMPredictor(nnx.Module):
    """See the module docstring. Call with DOGM frames ``(B, input_frames, H, W, 3)``."""

    def __init__(self, config: OGMConfig, *, rngs: nnx.Rngs):
        self.config = c = config
        patch_ch = c.patch * c.patch * 3
        self.embed = nnx.Conv(patch_ch, c.hidden, (1, 1), rngs=rngs)
        if c.kind == "predrnn":
            self.cells = nnx.List([STLSTMCell(c.hidden, c.hidden, c.kernel, rngs=rngs) for _ in range(c.num_layers)])
        else:
            self.cells = nnx.List([TAAConvLSTMCell(c.hidden, c.hidden, c.kernel, c.heads, rngs=rngs)
                                   for _ in range(c.num_layers)])
        self.head = nnx.Conv(c.hidden, patch_ch, (1, 1), rngs=rngs)

    def __call__(self, frames):
        """Returns ``{"logits": (B, n_future, H, W, 3), "decoupling": ()}`` (decoupling 0 for TAA)."""
        c = self.config
        check_shape("OGMPredictor", "frames", frames, (None, c.input_frames, c.grid_size, c.grid_size, 3),
                    "(B, input_frames, H, W, 3) DOGM frames [unknown, dynamic, static]")
        b = frames.shape[0]
        small = (b, c.grid_size // c.patch, c.grid_size // c.patch, c.hidden)
        zeros = jnp.zeros(small, frames.dtype)
        h, cell_c = [zeros] * c.num_layers, [zeros] * c.num_layers
        m = zeros  # PredRNN's zig-zag memory
        history = [[] for _ in range(c.num_layers)]  # TAA: past hidden states per layer
        decoupling, outputs = [], []
        frame = frames[:, 0]
        # Python loops under jit: 10 + 5 steps unrolled (see the forecaster's encoder).
        for t in range(c.input_frames + c.n_future - 1):
            x = self.embed(space_to_depth(frame, c.patch))
            for layer, cell in enumerate(self.cells):
                if c.kind == "predrnn":
                    h[layer], cell_c[layer], m, d = cell(x, h[layer], cell_c[layer], m)
                    decoupling.append(d)
                else:
                    memory = history[layer][-c.attention_window:]
                    h[layer], cell_c[layer] = cell(x, h[layer], cell_c[layer], memory)
                    history[layer].append(h[layer])
                x = h[layer]
            if t + 1 >= c.input_frames:
                logits = depth_to_space(self.head(x), c.patch)
                outputs.append(logits)
                frame = jax.nn.sigmoid(logits)  # fed back: the next input is the prediction
            else:
                frame = frames[:, t + 1]
        decoupling = jnp.mean(jnp.stack(decoupling)) if decoupling else jnp.zeros((), frames.dtype)
        return {"logits": jnp.stack(outputs, axis=1), "decoupling": decoupling}


def _loss(model: OGMPredictor, batch: dict, noise, loss_config, mode: str):
    outputs = model(batch["x"][..., :3])  # DOGM frames in, the filter's future DOGM out
    loss, parts = ogm_loss(outputs, batch["future_dogm"], pos_weight=loss_config.pos_weight,
                           lambda_bce=loss_config.lambda_bce, decouple_weight=model.config.decouple_weight)
    return loss, parts, outputs["logits"]


FAMILY = ModelFamily(name="ogm", config_type=OGMConfig, module=OGMPredictor,
                     batch_keys=("x", "future_dogm", "index"), has_latent=False, loss=_loss,
                     vehicles=lambda probabilities, batch, grid: dogm_to_vehicles(probabilities, batch, grid))
