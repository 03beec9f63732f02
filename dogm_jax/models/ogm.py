"""OGM -> OGM predictors (the baselines of the paper's Table I) in Flax NNX.

Every kind forecasts DOGM images from DOGM images: input ``(B, 10, H, W, 3)`` [unknown, dynamic,
static] at 0.1 s, output logits ``(B, 5, H, W, 3)`` of the DOGM at t+0.5 ... t+2.5 s. They work on
space-to-depth patches (``patch x patch`` cells become one feature vector, PredRNN's trick for
cheap large grids) and roll out autoregressively: after the 10 input frames each prediction is
fed back as the next input, in training as in evaluation (no teacher forcing, so nothing differs
between the two).

**Time step.** The inputs are 0.1 s apart, the forecasts 0.5 s apart. Each input frame carries
one more channel, the time since the previous frame over the output step (0.2 for the measured
frames, 1.0 for fed-back forecasts), so the recurrence knows which step it is taking and the
weights are not forced to treat a 0.5 s step like a 0.1 s one. The alternative, a rollout at
0.1 s keeping every 5th frame, has no targets for 20 of its 25 steps and costs 2.4x the
recurrent steps per optimiser step.

**Objectives** (`objective`): each baseline is trained with its own published loss on the
filter's future DOGM images (sigmoid of the logits against the soft targets, every channel):

- ``kind="predrnn"``: PredRNN v2 (Wang et al., TPAMI 2022). Stacked spatio-temporal LSTM cells:
  each keeps a temporal memory C (along time, per layer) and a spatio-temporal memory M that
  zig-zags upward through the layers and on to the bottom layer of the next step. Loss: the
  frames' mean squared error plus ``decouple_weight`` (0.1) times the *decoupling loss*, the
  mean |cosine| of the 1x1-projected increments of C and M. Reverse scheduled sampling is not
  needed: the inputs are never replaced by predictions.
- ``kind="taa_convlstm"``: the temporal attention augmented ConvLSTM (Lange et al., 2020): a
  ConvLSTM whose hidden-state path adds multi-head attention over the hidden states of the last
  ``attention_window`` steps (all positions of each; 4 heads, dk = dv = hidden / 4). Loss: its
  PredNet-style extrapolation loss, ``0.5 * mean |y - p|`` over the forecast frames. Left out
  from the original: the PredNet wrapper around the cells (replaced by the same patch embedding
  as PredRNN) and the relative-position logits.
- ``kind="lmc_memory"``: LMC-Memory (Lee et al., CVPR 2021). A ConvLSTM stack whose forecasts
  read a *long-term motion context* from a learned memory (``memory_slots`` vectors): a 3-D conv
  encoder turns difference frames into one query per coarse position (memory query
  decomposition), the read is the softmax-of-cosine-weighted sum of the slots, deconvolved to the
  recurrent grid and gated per channel by a squeeze-and-excitation of ``[c, read]``; the head sees
  ``[h, gated read]``. *Memory alignment learning*: phase 1 queries the memory with the context
  encoder from the long sequence (the inputs followed by the target frames, available only in
  training) and trains the slots; phase 2 queries it with the matching encoder from the inputs
  alone, the slots held fixed (stop-gradient). Loss: L1 + L2 of each phase, summed; the original
  takes one optimiser step per phase, here both phases' gradients go into one step (so the same
  step budget as every other method; two forward passes per step). Evaluation uses phase 2.
  Left out: the original's strided conv encoder / deconv decoder (the patch embedding instead).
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
from dogm_jax.models.layers import ConvLSTMCell, UpConv
from dogm_jax.models.losses import OGM_OBJECTIVES, ogm_loss

KINDS = ("predrnn", "taa_convlstm", "lmc_memory")
OBJECTIVE_OF_KIND = {"predrnn": "mse", "taa_convlstm": "l1", "lmc_memory": "l1_l2"}  # the published ones


@dataclasses.dataclass(frozen=True)
class OGMConfig:
    """An OGM predictor's sizes.

    kind: one of `KINDS`. grid_size: rows = columns of the grids; input_frames / n_future: 10 / 5.
    input_step_s / output_step_s: the time between input frames / between forecasts (0.1 / 0.5 s).
    patch: space-to-depth factor. hidden / num_layers / kernel: the recurrent stack.
    objective: the frame loss, one of ``losses.OGM_OBJECTIVES``; ``"published"`` (the default)
      takes the kind's own (`OBJECTIVE_OF_KIND`).
    decouple_weight: PredRNN v2's decoupling loss weight. attention_window / heads: TAAConvLSTM.
    memory_slots / memory_dim: LMC-Memory's memory (slots of ``memory_dim`` features).
    """

    kind: str = "predrnn"
    grid_size: int = 256
    input_frames: int = 10
    n_future: int = 5
    input_step_s: float = 0.1
    output_step_s: float = 0.5
    patch: int = 4
    hidden: int = 128
    num_layers: int = 4
    kernel: int = 5
    objective: str = "published"
    decouple_weight: float = 0.1
    attention_window: int = 3
    heads: int = 4
    memory_slots: int = 100
    memory_dim: int = 512

    def __post_init__(self):
        check_fields(self, {
            "kind": one_of(*KINDS), "grid_size": integer(1), "input_frames": integer(1), "n_future": integer(1),
            "input_step_s": number(0, lo_open=True), "output_step_s": number(0, lo_open=True),
            "patch": integer(1), "hidden": integer(1), "num_layers": integer(1), "kernel": integer(1),
            "objective": one_of("published", *OGM_OBJECTIVES),
            "decouple_weight": number(0), "attention_window": integer(1), "heads": integer(1),
            "memory_slots": integer(1), "memory_dim": integer(1)})
        if self.grid_size % self.patch:
            raise ConfigError(f"OGMConfig.grid_size {self.grid_size} is not divisible by patch {self.patch}")
        if self.hidden % self.heads:
            raise ConfigError(f"OGMConfig.hidden {self.hidden} must be divisible by heads {self.heads}")
        if self.kind == "lmc_memory" and (self.grid_size // self.patch) % 2:
            raise ConfigError(f"OGMConfig: LMC-Memory queries its memory at half the patch grid; grid_size / patch = "
                              f"{self.grid_size // self.patch} must be even")

    @property
    def frame_objective(self) -> str:
        """The frame loss this config trains with."""
        return OBJECTIVE_OF_KIND[self.kind] if self.objective == "published" else self.objective

    @classmethod
    def paper(cls, kind: str, **changes) -> "OGMConfig":
        """PredRNN v2's published size: 4 layers of 128, 5 x 5 kernels, patches of 4 (LMC-Memory's
        100 slots of 512)."""
        return dataclasses.replace(cls(kind=kind), **changes)

    @classmethod
    def quick(cls, kind: str, **changes) -> "OGMConfig":
        """A CPU size: 64 x 64 grids, 2 layers of 32, 3 x 3 kernels (memory: 32 slots of 64)."""
        return dataclasses.replace(cls(kind=kind, grid_size=64, hidden=32, num_layers=2, kernel=3, memory_slots=32,
                                       memory_dim=64), **changes)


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


class MotionEncoder(nnx.Module):
    """LMC-Memory's motion encoder: difference frames ``(B, T, h, w, C)`` (patch grid) -> one
    query per position of the half-resolution grid ``(B, h / 2, w / 2, dim)`` (3-D convs, then
    the mean over time)."""

    def __init__(self, in_ch: int, width: int, dim: int, *, rngs: nnx.Rngs):
        self.conv1 = nnx.Conv(in_ch, width, (3, 3, 3), strides=(1, 2, 2), padding="SAME", rngs=rngs)
        self.conv2 = nnx.Conv(width, dim, (3, 3, 3), padding="SAME", rngs=rngs)

    def __call__(self, differences):
        return jnp.mean(self.conv2(nnx.relu(self.conv1(differences))), axis=1)


class MotionMemory(nnx.Module):
    """LMC-Memory's long-term motion context memory (slots ``(S, D)``) and its read-out."""

    def __init__(self, in_ch: int, hidden: int, slots: int, dim: int, *, rngs: nnx.Rngs):
        self.context_encoder = MotionEncoder(in_ch, hidden, dim, rngs=rngs)  # phase 1: the long sequence
        self.matching_encoder = MotionEncoder(in_ch, hidden, dim, rngs=rngs)  # phase 2: the inputs alone
        self.slots = nnx.Param(jax.random.normal(rngs.params(), (slots, dim)))
        self.embed = UpConv(dim, hidden, (3, 3), strides=(2, 2), padding="SAME", rngs=rngs)

    def __call__(self, frames, phase: int):
        """frames ``(B, T, h, w, C)`` (patch grid) -> the recalled context ``(B, h, w, hidden)``."""
        encoder = self.context_encoder if phase == 1 else self.matching_encoder
        query = encoder(frames[:, 1:] - frames[:, :-1])  # (B, h/2, w/2, D)
        slots = self.slots[...] if phase == 1 else jax.lax.stop_gradient(self.slots[...])
        # (rsqrt of norm^2 + eps: a query of a region without motion is exactly 0, where the norm's gradient is NaN)
        unit = lambda a: a * jax.lax.rsqrt(jnp.sum(a * a, axis=-1, keepdims=True) + 1e-12)
        address = jax.nn.softmax(jnp.einsum("bhwd,sd->bhws", unit(query), unit(slots)), axis=-1)
        return nnx.relu(self.embed(jnp.einsum("bhws,sd->bhwd", address, slots)))


class ChannelGate(nnx.Module):
    """Squeeze-and-excitation of ``[c, read]``: a per-channel gate in (0, 1) for the memory read."""

    def __init__(self, hidden: int, *, rngs: nnx.Rngs):
        self.squeeze = nnx.Linear(2 * hidden, max(hidden // 8, 4), rngs=rngs)
        self.excite = nnx.Linear(max(hidden // 8, 4), hidden, rngs=rngs)

    def __call__(self, c, read):
        pooled = jnp.mean(jnp.concatenate([c, read], -1), axis=(1, 2))
        return jax.nn.sigmoid(self.excite(nnx.relu(self.squeeze(pooled))))[:, None, None, :]


class OGMPredictor(nnx.Module):
    """See the module docstring. Call with DOGM frames ``(B, input_frames, H, W, 3)``."""

    def __init__(self, config: OGMConfig, *, rngs: nnx.Rngs):
        self.config = c = config
        frame_ch = c.patch * c.patch * 3
        self.embed = nnx.Conv(frame_ch + 1, c.hidden, (1, 1), rngs=rngs)  # + the time-step channel
        if c.kind == "predrnn":
            self.cells = nnx.List([STLSTMCell(c.hidden, c.hidden, c.kernel, rngs=rngs) for _ in range(c.num_layers)])
        elif c.kind == "taa_convlstm":
            self.cells = nnx.List([TAAConvLSTMCell(c.hidden, c.hidden, c.kernel, c.heads, rngs=rngs)
                                   for _ in range(c.num_layers)])
        else:
            self.cells = nnx.List([ConvLSTMCell(c.hidden, c.hidden, kernel=c.kernel, rngs=rngs) for _ in range(c.num_layers)])
            self.memory = MotionMemory(frame_ch, c.hidden, c.memory_slots, c.memory_dim, rngs=rngs)
            self.gate = ChannelGate(c.hidden, rngs=rngs)
        self.head = nnx.Conv(2 * c.hidden if c.kind == "lmc_memory" else c.hidden, frame_ch, (1, 1), rngs=rngs)

    def __call__(self, frames, future=None):
        """Returns ``{"logits": (B, n_future, H, W, 3), "decoupling": ()}`` (decoupling 0 but for
        PredRNN). LMC-Memory with ``future`` (the target frames ``(B, n_future, H, W, 3)``, training
        only) also returns ``"logits_long"``, its phase-1 forecast recalled from the long sequence."""
        c = self.config
        check_shape("OGMPredictor", "frames", frames, (None, c.input_frames, c.grid_size, c.grid_size, 3),
                    "(B, input_frames, H, W, 3) DOGM frames [unknown, dynamic, static]")
        if c.kind != "lmc_memory":
            logits, decoupling = self._rollout(frames, None)
            return {"logits": logits, "decoupling": decoupling}
        patches = lambda x: jax.vmap(lambda f: space_to_depth(f, c.patch), in_axes=1, out_axes=1)(x)
        zero = jnp.zeros((), frames.dtype)
        out = {"logits": self._rollout(frames, self.memory(patches(frames), phase=2))[0], "decoupling": zero}
        if future is not None:
            check_shape("OGMPredictor", "future", future, (frames.shape[0], c.n_future, c.grid_size, c.grid_size, 3),
                        "(B, n_future, H, W, 3) target DOGM frames")
            long = patches(jnp.concatenate([frames, future.astype(frames.dtype)], axis=1))
            out["logits_long"] = self._rollout(frames, self.memory(long, phase=1))[0]
        return out

    def _rollout(self, frames, recalled):
        """The recurrence over the inputs and the fed-back forecasts. recalled: LMC-Memory's
        context ``(B, h, w, hidden)`` (None for the other kinds). Returns ``(logits, decoupling)``."""
        c = self.config
        b = frames.shape[0]
        small = (b, c.grid_size // c.patch, c.grid_size // c.patch, c.hidden)
        zeros = jnp.zeros(small, frames.dtype)
        h, cell_c = [zeros] * c.num_layers, [zeros] * c.num_layers
        m = zeros  # PredRNN's zig-zag memory
        history = [[] for _ in range(c.num_layers)]  # TAA: past hidden states per layer
        decoupling, outputs = [], []
        frame, step = frames[:, 0], c.input_step_s
        # Python loops under jit: 10 + 5 steps unrolled (see the forecaster's encoder).
        for t in range(c.input_frames + c.n_future - 1):
            patches = space_to_depth(frame, c.patch)
            dt = jnp.full(patches.shape[:-1] + (1,), step / c.output_step_s, frame.dtype)
            x = self.embed(jnp.concatenate([patches, dt], -1))
            for layer, cell in enumerate(self.cells):
                if c.kind == "predrnn":
                    h[layer], cell_c[layer], m, d = cell(x, h[layer], cell_c[layer], m)
                    decoupling.append(d)
                elif c.kind == "taa_convlstm":
                    memory = history[layer][-c.attention_window:]
                    h[layer], cell_c[layer] = cell(x, h[layer], cell_c[layer], memory)
                    history[layer].append(h[layer])
                else:
                    h[layer], (_, cell_c[layer]) = cell(x, (h[layer], cell_c[layer]))
                x = h[layer]
            if t + 1 >= c.input_frames:
                if recalled is not None:
                    x = jnp.concatenate([x, recalled * self.gate(cell_c[-1], recalled)], -1)
                logits = depth_to_space(self.head(x), c.patch)
                outputs.append(logits)
                frame, step = jax.nn.sigmoid(logits), c.output_step_s  # fed back: the next input is the forecast
            else:
                frame = frames[:, t + 1]
        decoupling = jnp.mean(jnp.stack(decoupling)) if decoupling else jnp.zeros((), frames.dtype)
        return jnp.stack(outputs, axis=1), decoupling


def _loss(model: OGMPredictor, batch: dict, noise, loss_config, mode: str):
    config = model.config
    frames = batch["x"][..., :3]  # DOGM frames in, the filter's future DOGM out
    # LMC-Memory's phase 1 reads the targets: training only, never in evaluation.
    outputs = model(frames, batch["future_dogm"] if mode == "train" and config.kind == "lmc_memory" else None)
    loss, parts = ogm_loss(outputs, batch["future_dogm"], objective=config.frame_objective,
                           decouple_weight=config.decouple_weight, pos_weight=loss_config.pos_weight)
    return loss, parts, outputs["logits"]


FAMILY = ModelFamily(name="ogm", config_type=OGMConfig, module=OGMPredictor,
                     batch_keys=("x", "future_dogm", "index"), has_latent=False, loss=_loss,
                     vehicles=lambda probabilities, batch, grid: dogm_to_vehicles(probabilities, batch, grid))
