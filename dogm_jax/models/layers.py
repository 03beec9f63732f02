"""Building blocks of the forecaster (Flax NNX), all channels-last ``(B, H, W, C)``.

Normalisation is GroupNorm throughout: it keeps no running statistics, so a data-parallel step
needs no cross-device synchronisation of them and train / eval behave the same. (FIERY uses
BatchNorm; GroupNorm is the choice that makes the step exactly batch-size and sharding
independent.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx


def _groups(channels: int) -> int:
    """Largest group count <= 8 that divides ``channels``."""
    for g in (8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1


class ConvNormAct(nnx.Module):
    """conv (k x k, stride) -> GroupNorm -> activation."""

    def __init__(self, in_ch: int, out_ch: int, *, kernel: int = 3, stride: int = 1, act=nnx.relu, rngs: nnx.Rngs):
        self.conv = nnx.Conv(in_ch, out_ch, (kernel, kernel), strides=(stride, stride), padding="SAME", use_bias=False, rngs=rngs)
        self.norm = nnx.GroupNorm(out_ch, num_groups=_groups(out_ch), rngs=rngs)
        self.act = act

    def __call__(self, x):
        return self.act(self.norm(self.conv(x)))


class Bottleneck(nnx.Module):
    """FIERY's residual bottleneck: 1x1 C -> C/2, 3x3 (stride 2 if downsampling), 1x1 -> out.

    The skip is the identity, or (when downsampling or changing width) max-pool 2 (if
    downsampling) -> 1x1 conv -> GroupNorm.
    """

    def __init__(self, in_ch: int, out_ch: int | None = None, *, downsample: bool = False, rngs: nnx.Rngs):
        out_ch = out_ch or in_ch
        mid = max(in_ch // 2, 1)
        self.downsample = downsample
        self.reduce = ConvNormAct(in_ch, mid, kernel=1, rngs=rngs)
        self.spatial = ConvNormAct(mid, mid, kernel=3, stride=2 if downsample else 1, rngs=rngs)
        self.expand = ConvNormAct(mid, out_ch, kernel=1, rngs=rngs)
        self.has_projection = downsample or out_ch != in_ch
        if self.has_projection:
            self.project = nnx.Conv(in_ch, out_ch, (1, 1), use_bias=False, rngs=rngs)
            self.project_norm = nnx.GroupNorm(out_ch, num_groups=_groups(out_ch), rngs=rngs)

    def __call__(self, x):
        y = self.expand(self.spatial(self.reduce(x)))
        skip = x
        if self.has_projection:
            if self.downsample:
                skip = nnx.max_pool(skip, (2, 2), strides=(2, 2), padding="SAME")
            skip = self.project_norm(self.project(skip))
        return y + skip


class Encoder(nnx.Module):
    """Spatial encoder: 3x3 convs, each stride 1 or 2, GroupNorm + ELU.

    ``widths`` and ``strides`` list the layers; the output is at ``1 / prod(strides)`` resolution.
    """

    def __init__(self, in_ch: int, widths: tuple[int, ...], strides: tuple[int, ...], *, rngs: nnx.Rngs):
        if len(widths) != len(strides) or not widths:
            raise ValueError(f"Encoder needs as many widths as strides (>= 1), got {widths} and {strides}")
        chans = (in_ch,) + tuple(widths)
        self.layers = nnx.List([ConvNormAct(chans[i], chans[i + 1], stride=s, act=nnx.elu, rngs=rngs) for i, s in enumerate(strides)])

    def __call__(self, x):
        for layer in self.layers:
            x = layer(x)
        return x


_CHANNELS_LAST = ("NHWC", "HWIO", "NHWC")
# Sub-pixel phases of a 3-tap, stride-2, "SAME" transposed convolution, per axis: output 2i reads
# input i - 1 with tap 0 and input i with tap 2; output 2i + 1 reads input i with tap 1. Row a
# lists, for the window (input i - 1, input i), the kernel tap that each reads (3: a zero tap).
_PHASE_TAPS = ((0, 2), (3, 1))


def conv_transpose_stride2(x, kernel):
    """``lax.conv_transpose(x, kernel, (2, 2), "SAME")`` of a 3 x 3 kernel, as one stride-1 conv.

    x ``(B, H, W, Cin)``, kernel ``(3, 3, Cin, Cout)`` -> ``(B, 2H, 2W, Cout)``. The four output
    phases (row parity, column parity) are each a 2 x 2 conv of ``x``: one conv with ``4 Cout``
    outputs, then depth-to-space. The same numbers (up to float rounding), but its kernel
    gradient is a dense conv: XLA's CPU backend computes the gradient of a base-dilated conv
    (the transposed conv's own form) with a slow generic loop, 17 % of the quick forecaster's
    train step (`benchmarks.train_throughput`).
    """
    b, h, w, cin = x.shape
    cout = kernel.shape[-1]
    padded = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))  # (4, 4, Cin, Cout), row / column 3 zero
    taps = jnp.asarray(_PHASE_TAPS)  # (phase, window offset)
    # phases[u, v, :, a, b, :] = padded[taps[a, u], taps[b, v]]
    phases = padded[taps.T[:, None, :, None], taps.T[None, :, None, :]]  # (2, 2, 2, 2, Cin, Cout): u, v, a, b
    phases = jnp.moveaxis(phases, (2, 3), (3, 4)).reshape(2, 2, cin, 4 * cout)
    y = jax.lax.conv_general_dilated(x, phases.astype(x.dtype), (1, 1), ((1, 0), (1, 0)), dimension_numbers=_CHANNELS_LAST)
    y = y.reshape(b, h, w, 2, 2, cout).transpose(0, 1, 3, 2, 4, 5)
    return y.reshape(b, 2 * h, 2 * w, cout)


class UpConv(nnx.ConvTranspose):
    """`nnx.ConvTranspose` (same parameters, same numbers) that computes the 3 x 3, stride-2,
    "SAME" case by `conv_transpose_stride2`; any other case as `nnx.ConvTranspose`."""

    def __call__(self, inputs):
        if (tuple(self.kernel_size), _pair(self.strides), self.padding, self.transpose_kernel, self.mask,
                _pair(self.kernel_dilation), inputs.ndim) != ((3, 3), (2, 2), "SAME", False, None, (1, 1), 4):
            return super().__call__(inputs)
        y = conv_transpose_stride2(inputs, self.kernel[...])
        return y if self.bias is None else y + self.bias[...]


def _pair(value) -> tuple[int, int]:
    if value is None:
        return (1, 1)
    return (value, value) if isinstance(value, int) else tuple(value)


class Decoder(nnx.Module):
    """Frame decoder: transposed 3x3 convs mirroring the encoder's strides, then a 1x1 to logits."""

    def __init__(self, in_ch: int, widths: tuple[int, ...], strides: tuple[int, ...], out_ch: int = 1, *, rngs: nnx.Rngs):
        chans = (in_ch,) + tuple(widths)
        self.layers = nnx.List()
        for i, s in enumerate(strides):
            self.layers.append(UpConv(chans[i], chans[i + 1], (3, 3), strides=(s, s), padding="SAME", use_bias=False, rngs=rngs))
            self.layers.append(nnx.GroupNorm(chans[i + 1], num_groups=_groups(chans[i + 1]), rngs=rngs))
        self.head = nnx.Conv(chans[-1], out_ch, (1, 1), rngs=rngs)

    def __call__(self, x):
        for i in range(0, len(self.layers), 2):
            x = nnx.elu(self.layers[i + 1](self.layers[i](x)))
        return self.head(x)


class ConvLSTMCell(nnx.Module):
    """ConvLSTM (Shi et al. 2015): gates from a 3x3 conv of ``[x, h]``; state ``(h, c)``."""

    def __init__(self, in_ch: int, hidden: int, *, kernel: int = 3, rngs: nnx.Rngs):
        self.hidden = hidden
        self.gates = nnx.Conv(in_ch + hidden, 4 * hidden, (kernel, kernel), padding="SAME", rngs=rngs)

    def initial_state(self, x):
        shape = x.shape[:-1] + (self.hidden,)
        return jnp.zeros(shape, x.dtype), jnp.zeros(shape, x.dtype)

    def __call__(self, x, state):
        h, c = state
        return self._update(self.gates(jnp.concatenate([x, h], -1)), c)

    def sequence(self, frames):
        """The hidden states ``(B, T, H, W, hidden)`` over ``frames`` ``(B, T, H, W, in_ch)`` from the
        zero state: the same numbers as stepping `__call__` (up to float rounding).

        The gate conv is linear, ``conv([x, h]) = conv_x(x) + conv_h(h)``: the inputs' share is one
        conv over all ``T`` frames (a ``T`` times larger batch, which XLA's CPU convs run faster
        per frame) and only the hidden share stays in the recurrence (none at step 0, h = 0).
        """
        b, t = frames.shape[:2]
        kernel, bias = self.gates.kernel[...], self.gates.bias[...]
        in_ch = kernel.shape[2] - self.hidden
        flat = frames.reshape((b * t,) + frames.shape[2:])
        from_inputs = jax.lax.conv_general_dilated(flat, kernel[:, :, :in_ch], (1, 1), "SAME", dimension_numbers=_CHANNELS_LAST) + bias
        from_inputs = from_inputs.reshape((b, t) + from_inputs.shape[1:])
        h, c = self.initial_state(frames[:, 0])
        hidden = []
        for i in range(t):  # unrolled: on CPU ~2x faster than a lax.scan (`Forecaster.encode`)
            gates = from_inputs[:, i]
            if i:
                gates = gates + jax.lax.conv_general_dilated(h, kernel[:, :, in_ch:], (1, 1), "SAME", dimension_numbers=_CHANNELS_LAST)
            h, (_, c) = self._update(gates, c)
            hidden.append(h)
        return jnp.stack(hidden, axis=1)

    @staticmethod
    def _update(gates, c):
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)  # +1: forget-gate bias
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return h, (h, c)


class SpatialGRU(nnx.Module):
    """FIERY's convolutional GRU.

    z, r = sigmoid(conv3x3([x, h])); candidate = ReLU(GN(conv3x3([x, (1 - r) * h]))) (no bias);
    h' = (1 - z) * h + z * candidate.
    """

    def __init__(self, in_ch: int, hidden: int, *, rngs: nnx.Rngs):
        self.update_reset = nnx.Conv(in_ch + hidden, 2 * hidden, (3, 3), padding="SAME", rngs=rngs)
        self.candidate = nnx.Conv(in_ch + hidden, hidden, (3, 3), padding="SAME", use_bias=False, rngs=rngs)
        self.norm = nnx.GroupNorm(hidden, num_groups=_groups(hidden), rngs=rngs)

    def __call__(self, x, h):
        z, r = jnp.split(jax.nn.sigmoid(self.update_reset(jnp.concatenate([x, h], -1))), 2, axis=-1)
        candidate = nnx.relu(self.norm(self.candidate(jnp.concatenate([x, (1.0 - r) * h], -1))))
        return (1.0 - z) * h + z * candidate

    def sequence(self, inputs, h):
        """The hidden states ``(B, T, H, W, hidden)`` over ``inputs`` ``(B, T, H, W, in_ch)`` from
        ``h`` ``(B, H, W, hidden)``: the same numbers as stepping `__call__` (up to float rounding).
        As `ConvLSTMCell.sequence`, the inputs' share of both convs is one conv over all ``T``."""
        b, t = inputs.shape[:2]
        flat = inputs.reshape((b * t,) + inputs.shape[2:])
        in_ch = flat.shape[-1]
        update_kernel, candidate_kernel = self.update_reset.kernel[...], self.candidate.kernel[...]

        def conv(x, kernel):
            return jax.lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=_CHANNELS_LAST)

        update_from_inputs = (conv(flat, update_kernel[:, :, :in_ch]) + self.update_reset.bias[...]).reshape((b, t) + h.shape[1:-1] + (-1,))
        candidate_from_inputs = conv(flat, candidate_kernel[:, :, :in_ch]).reshape((b, t) + h.shape[1:])
        hidden = []
        for i in range(t):
            z, r = jnp.split(jax.nn.sigmoid(update_from_inputs[:, i] + conv(h, update_kernel[:, :, in_ch:])), 2, axis=-1)
            candidate = nnx.relu(self.norm(candidate_from_inputs[:, i] + conv((1.0 - r) * h, candidate_kernel[:, :, in_ch:])))
            h = (1.0 - z) * h + z * candidate
            hidden.append(h)
        return jnp.stack(hidden, axis=1)


class DistributionModule(nnx.Module):
    """FIERY's distribution head: downsampling bottlenecks, global average pool, 1x1 -> (mu, log sigma).

    Returns ``(mu, log_sigma)``, each ``(B, latent_dim)``; log sigma is clamped to
    ``[min_log_sigma, max_log_sigma]``.
    """

    def __init__(self, in_ch: int, latent_dim: int, *, num_downsample: int = 2, min_log_sigma: float = -5.0,
                 max_log_sigma: float = 5.0, rngs: nnx.Rngs):
        chans = [in_ch]
        for _ in range(num_downsample):
            chans.append(max(chans[-1] // 2, 8))
        self.blocks = nnx.List([Bottleneck(chans[i], chans[i + 1], downsample=True, rngs=rngs) for i in range(num_downsample)])
        self.head = nnx.Conv(chans[-1], 2 * latent_dim, (1, 1), rngs=rngs)
        self.latent_dim = latent_dim
        self.min_log_sigma, self.max_log_sigma = min_log_sigma, max_log_sigma

    def __call__(self, x):
        for block in self.blocks:
            x = block(x)
        x = self.head(jnp.mean(x, axis=(1, 2), keepdims=True))[:, 0, 0]
        mu, log_sigma = jnp.split(x, 2, axis=-1)
        return mu, jnp.clip(log_sigma, self.min_log_sigma, self.max_log_sigma)
