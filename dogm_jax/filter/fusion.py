"""Control over XLA's fusion where it recomputes work: `materialise`.

XLA fuses the elementwise producers of a gather's operand into the gather, so a per-particle
gather ``cell_values[cell]`` of a per-cell expression evaluates the whole expression once per
particle, with a random read of every per-cell array it depends on (in the filter step: the
sensor model, the update, 9 shifted slices of a neighbourhood minimum, ... for each of 2^18
particles: 7.9 ms of a 63 ms step in one kernel, measured with `benchmarks.filter_profile`).
Other consumers do the same where an expression feeds several of them. Neither
``jax.lax.optimization_barrier`` (XLA's CPU pipeline removes it before fusion: the compiled HLO
holds one fusion either way), nor a reduction, a division or a dynamic-update-slice (each fused
into the gather as well; plain sums are handed to YNNPACK, which computes their fused producers
several times slower) stops it. A scatter does: XLA's CPU backend never fuses one into its
consumers, and the scatter's operand is computed into its buffer first. So `materialise` adds
zeros at two places of the array (two, so that XLA cannot turn it into a dynamic-update-slice),
zeros it cannot fold away because they are computed from the array at run time.
"""

from __future__ import annotations

import jax.numpy as jnp


def materialise(x):
    """``x``, computed once into memory: its consumers read it instead of recomputing it.

    Works under `jit`, `vmap` and `lax.scan`; costs a scatter of two elements (in place).

    Args:
      x: a floating-point array, any shape.
    Returns:
      ``x`` bit for bit (NaN, inf and -0 included; subnormals flush to zero, as in all of XLA's
      CPU arithmetic).
    """
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(f"fusion.materialise: x must be a floating-point array, got {x.dtype}")
    flat = x.reshape(-1)
    head = flat[:2]
    # 0 * head carries head's sign, so head + zero is head for -0 too; non-finite heads add +0.
    zero = 0.0 * jnp.where(jnp.isfinite(head), head, 0.0)
    return flat.at[jnp.arange(head.shape[0])].add(zero).reshape(x.shape)
