"""The train and eval steps as pure functions, and their single-device / pmap / sharded forms.

`train_step(state, batch, *, graphdef, tx, config, axis_name=None)` is a pure function of the
`TrainState` and a batch. With ``axis_name`` it averages gradients and metrics with
`lax.pmean` over that axis, so the same function runs

(a) on one device under `jax.jit` (`jit_train_step`),
(b) under `jax.pmap` over local devices, the batch split on a leading device axis
    (`pmap_train_step`),
(c) under `jax.jit` with the batch sharded over a ``("data",)`` `Mesh` (`sharded_train_step`,
    the default with more than one device): XLA inserts the all-reduce; no axis name.

All three give the same parameters for the same global batch (tested with 2 forced CPU
devices): the loss is a mean over the global batch, the model has no batch statistics
(GroupNorm), and each sample's latent noise is drawn from the step key folded with the sample's
``index`` (its position in the dataset), not from its position in a device's shard.

Several processes (`dogm_jax.train.distributed`): after ``jax.distributed.initialize`` the mesh is
over ``jax.devices()`` (every process's), each process reads its own rows of every global batch
(``SequenceDataset.batches(process_index=jax.process_index(), process_count=jax.process_count())``)
and `shard_batch` assembles the global array from them; the same sharded step then runs
unchanged, XLA's all-reduce crossing processes.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dogm_jax.models import build_model, family_of
from dogm_jax.models.losses import LossConfig


class TrainState(NamedTuple):
    """Everything training carries from step to step (a pytree; checkpointed whole)."""

    params: nnx.State
    opt_state: optax.OptState
    step: jax.Array  # () int32
    rng: jax.Array  # (2,) uint32 raw key data (checkpointable)


def make_optimizer(learning_rate: float, *, grad_clip: float | None = None, weight_decay: float = 0.0,
                   schedule: str = "constant", total_steps: int = 1, warmup_steps: int = 0) -> optax.GradientTransformation:
    """Adam (AdamW with ``weight_decay``), optional global-norm clipping and a schedule."""
    if schedule == "constant":
        lr = learning_rate if warmup_steps == 0 else optax.linear_schedule(0.0, learning_rate, warmup_steps)
    elif schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(warmup_steps, 0), max(total_steps, warmup_steps + 1))
    else:
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    adam = optax.adamw(lr, weight_decay=weight_decay) if weight_decay > 0 else optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(grad_clip), adam) if grad_clip else adam


def create_state(model_config, tx: optax.GradientTransformation, seed: int):
    """``(graphdef, TrainState)``: a freshly initialised model (from ``seed``) and optimizer."""
    params_key, train_key = jax.random.split(jax.random.key(seed))
    model = build_model(model_config, rngs=nnx.Rngs(params=params_key))
    graphdef, params = nnx.split(model, nnx.Param)
    state = TrainState(params, tx.init(params), jnp.zeros((), jnp.int32), jax.random.key_data(train_key))
    return graphdef, state


def sample_noise(key, index, latent_dim: int):
    """``(B, latent_dim)`` standard normals, one stream per sample ``index`` (sharding-independent)."""
    return jax.vmap(lambda i: jax.random.normal(jax.random.fold_in(key, i), (latent_dim,)))(index)


def _loss(params, graphdef, batch, noise, model_config, loss_config: LossConfig, mode: str):
    loss, parts, logits = family_of(model_config).loss(nnx.merge(graphdef, params), batch, noise, loss_config, mode)
    return loss, (parts, logits)


def train_step(state: TrainState, batch: dict, *, graphdef, tx, model_config, loss_config: LossConfig = LossConfig(),
               axis_name=None):
    """One optimisation step. batch: the model family's ``batch_keys`` (see the loader);
    ``model_config``: the model's config (its `dogm_jax.models.ModelFamily` gives the loss and
    whether latent noise is drawn).

    Returns ``(new_state, metrics)`` with ``loss``, the loss parts (forecaster: ``bce``, ``kl``;
    OGM predictor: ``bce``, ``decoupling``) and ``grad_norm`` (scalars).
    """
    key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
    noise = sample_noise(key, batch["index"], family_of(model_config).noise_dim(model_config))
    (loss, (parts, _)), grads = jax.value_and_grad(_loss, has_aux=True)(state.params, graphdef, batch, noise, model_config,
                                                                          loss_config.at_step(state.step), "train")
    metrics = {"loss": loss, **parts}
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name)
        metrics = jax.lax.pmean(metrics, axis_name)
    metrics["grad_norm"] = optax.tree.norm(grads)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return TrainState(params, opt_state, state.step + 1, state.rng), metrics


def eval_step(state: TrainState, batch: dict, *, graphdef, model_config, loss_config: LossConfig = LossConfig()):
    """Deterministic evaluation: the present distribution's mean.

    Returns ``(probabilities, {"loss", parts})``: a forecaster's ``(B, 6, H, W, 1)`` vehicle
    probabilities (loss: BCE of the mean forecast + lambda_k KL(future || present)), an OGM
    predictor's ``(B, 5, H, W, 3)`` DOGM images.
    """
    loss, (parts, logits) = _loss(state.params, graphdef, batch, None, model_config, loss_config, "mean")
    return jax.nn.sigmoid(logits), {"loss": loss, **parts}


def jit_train_step(graphdef, tx, model_config, loss_config: LossConfig = LossConfig()):
    """(a) Single device: ``step(state, batch) -> (state, metrics)``."""
    step = functools.partial(train_step, graphdef=graphdef, tx=tx, model_config=model_config, loss_config=loss_config)
    return jax.jit(step, donate_argnums=0)


def pmap_train_step(graphdef, tx, model_config, loss_config: LossConfig = LossConfig(), axis_name: str = "data"):
    """(b) pmap: state replicated with a leading device axis, batch ``(devices, B / devices, ...)``."""
    step = functools.partial(train_step, graphdef=graphdef, tx=tx, model_config=model_config, loss_config=loss_config,
                             axis_name=axis_name)
    return jax.pmap(step, axis_name=axis_name)


def data_mesh(devices=None) -> Mesh:
    """A 1-D ``("data",)`` mesh over ``devices`` (default: all devices)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


def sharded_train_step(graphdef, tx, model_config, mesh: Mesh, loss_config: LossConfig = LossConfig()):
    """(c) jit over a data mesh: ``step(state, batch)`` with the state replicated and the batch
    sharded on its leading axis (use `shard_batch` / `replicate`)."""
    step = functools.partial(train_step, graphdef=graphdef, tx=tx, model_config=model_config, loss_config=loss_config)
    replicated = NamedSharding(mesh, PartitionSpec())
    return jax.jit(step, out_shardings=(replicated, replicated), donate_argnums=0)


def replicate(tree, mesh: Mesh):
    """Put a pytree (the `TrainState`) on every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def shard_batch(batch: dict, mesh: Mesh):
    """The global batch on the mesh, split along the leading (batch) axis, from this process's rows
    of it (one process: the whole batch). Every process passes its ``(B / processes, ...)`` rows;
    the global batch is them stacked in process order."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return jax.tree.map(lambda rows: jax.make_array_from_process_local_data(sharding, np.asarray(rows)), batch)
