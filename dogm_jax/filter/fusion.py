"""Keeping XLA's CPU backend from fusing a computation into a gather (and so repeating it).

XLA fuses the elementwise producers of a gather's operand into the gather: each gathered element
then recomputes the chain at its index, in a scalar loop. Where the chain is long (the per-cell
factors of a step, behind a per-particle gather) that costs several milliseconds per filter
step. ``jax.lax.optimization_barrier`` does not stop it here: XLA's CPU pipeline expands the
barriers before fusion (jax 0.10 - 0.12), so they are no-ops. A scatter is never fused into its
consumers, so writing the array through one materialises it once (~0.5 ms per 360,000 floats).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _copy_through_scatter(x):
    flat = x.reshape(-1)
    every = jnp.arange(flat.shape[0], dtype=jnp.int32)
    return jnp.zeros_like(flat).at[every].set(flat, indices_are_sorted=True, unique_indices=True).reshape(x.shape)


@jax.custom_batching.custom_vmap
def materialize(x: jax.Array) -> jax.Array:
    """``x`` unchanged (any shape and dtype), computed once into memory before its consumers."""
    return _copy_through_scatter(x)


@materialize.def_vmap
def _materialize_batched(axis_size, in_batched, x):
    # The batch is copied as one flat array: vmap's batched scatter would put the batch axis
    # innermost and transpose (~4 ms per 600 x 600 grid at batch 8).
    return _copy_through_scatter(x), in_batched[0]
