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

Index arrays need it as much (`materialise_index`): XLA's CPU gather is a scalar loop, so an
index computed by a vectorisable expression (a particle's cell from its position, a cell's
azimuth bin by a polynomial) runs that expression inside the loop, once for every gather and
segment sum that reads it. Materialising the particles' cell index, the cells' azimuth bins and
the per-block tables the particles gather (with the edge moments' slice sums, `dogm`) took the
scan of the paper grid's step (`dogm.run`, 2^18 particles) from 34.5 to 28.1 ms per step
(medians of three interleaved runs on a 2-core CPU; the README's performance section).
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


_FLOAT32_EXACT_BITS = 24  # float32 holds every integer below 2^24 exactly


def materialise_index(index, bound: int):
    """`materialise` for an int32 index array with values in ``[0, bound)``.

    The index passes through float32, which holds every integer below 2^24 exactly; above that
    ``bound`` (static), as two float32 halves of its bits (a grid of more than 2^24 cells).
    """
    if not jnp.issubdtype(index.dtype, jnp.integer):
        raise TypeError(f"fusion.materialise_index: index must be an integer array, got {index.dtype}")
    if bound <= 2**_FLOAT32_EXACT_BITS:
        return materialise(index.astype(jnp.float32)).astype(index.dtype)
    shift = 16  # int32 indices: two halves of at most 16 bits each
    halves = jnp.stack([index >> shift, index & ((1 << shift) - 1)]).astype(jnp.float32)
    high, low = materialise(halves).astype(index.dtype)
    return (high << shift) | low
