"""The trainer: read it top to bottom.

`train(config, workdir)` trains any registered model on a built dataset: deterministic batches
from `SequenceDataset.batches`, the jitted step (sharded over a ``("data",)`` mesh when there
are several devices), a progress line with loss and throughput, metrics in ``metrics.jsonl``
and as TensorBoard events (``tensorboard/``, when tensorboardX is installed), validation after
every epoch (loss, IoU at 0.5, PR-AUC, soft-IoU and retention per future step), the effective
config in ``config.json``, and orbax checkpoints (latest N + best by validation loss) that resume
exactly: the state holds step and RNG, the record the data position. The step's metrics stay on
the device between log steps (no host sync per step: JAX dispatches ahead). SIGINT / SIGTERM
finish the current step, save and return; a non-finite loss stops with `NonFiniteLossError`,
keeping the last good checkpoint. Figures of a run: ``experiments/plots.py``.

Several processes (`dogm_jax.train.distributed`, initialized before this is called): the same
function runs on every process. The mesh spans every process's devices, each process reads its
rows of each global batch (``batch_size`` stays the global size), orbax saves one checkpoint
with every process taking part, and only process 0 writes the config, the metrics and the log
lines. A stop signal or the time cap seen by any process stops all of them at the same step.
Each process validates on the whole validation split (the same numbers everywhere: the
checkpoints' ranking must agree). A run resumes on another number of processes as long as the
global ``batch_size`` divides by the number of devices; the data position is counted in global
batches.
"""

from __future__ import annotations

import json
import pathlib
import signal
import time

import jax
import jax.numpy as jnp

from dogm_jax.config import ExperimentConfig, TrainConfig, resume_key, write_config_json
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.errors import ConfigError
from dogm_jax.eval.evaluate import run_evaluation
from dogm_jax.models import family_of
from dogm_jax.models.losses import LossConfig
from dogm_jax.train import distributed
from dogm_jax.train import step as steps
from dogm_jax.train.checkpoint import Checkpointer
from dogm_jax.train.predict import make_eval_fn, trained_predictor


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN / inf loss."""


class _StopSignal:
    """Turns SIGINT / SIGTERM into a flag the loop checks after each step."""

    def __init__(self):
        self.received = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: signals stay with the caller
                pass
        return self

    def _handle(self, signum, frame):
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def evaluate(state, graphdef, dataset: SequenceDataset, config: ExperimentConfig, eval_fn=None) -> dict:
    """Validation over a split: loss, and the paper's metrics per future step (pooled; see
    `dogm_jax.eval.evaluate.summarize`), each key prefixed ``val_``."""
    t = config.train
    predict = trained_predictor(config.model, graphdef, state, dataset.network_grid, _loss_config(t), eval_fn)
    result = run_evaluation(dataset, predict, batch_size=t.batch_size, semantic_source=t.semantic_source,
                            target=t.target)
    return {f"val_{name}": value for name, value in result.items()}


def _loss_config(t: TrainConfig) -> LossConfig:
    return LossConfig(pos_weight=t.pos_weight, lambda_bce=t.lambda_bce, lambda_kl=t.lambda_kl, kl_free_bits=t.kl_free_bits,
                      kl_warmup_steps=t.kl_warmup_steps)


def epoch_budget(t: TrainConfig, steps_per_epoch: int) -> int:
    """How many epochs a run of ``t`` lasts at most: ``t.epochs``, or where that is None as many as
    ``t.max_steps`` needs. Raises `ConfigError` where ``t.epochs`` would end the run before
    ``t.max_steps``: a step budget is what the run is asked to train, never silently cut."""
    if t.epochs is None:
        return -(-t.max_steps // steps_per_epoch)
    if t.max_steps is not None and t.epochs * steps_per_epoch < t.max_steps:
        raise ConfigError(f"train.max_steps is {t.max_steps} but train.epochs {t.epochs} of {steps_per_epoch} steps end the run "
                          f"at step {t.epochs * steps_per_epoch}: set train.epochs=none (as many epochs as the steps "
                          f"need; --train-steps does this) or train.epochs >= {-(-t.max_steps // steps_per_epoch)}")
    return t.epochs


def schedule_steps(t: TrainConfig, steps_per_epoch: int) -> int:
    """The length of the run in optimiser steps: the span of a decaying learning-rate schedule."""
    total = epoch_budget(t, steps_per_epoch) * steps_per_epoch
    return total if t.max_steps is None else min(total, t.max_steps)


def make_tx(t: TrainConfig, total_steps: int = 1):
    """The optimizer of a training config; ``total_steps`` (`schedule_steps`) is the span of a
    decaying schedule (the optimizer state's structure does not depend on it: a restore needs none)."""
    return steps.make_optimizer(t.learning_rate, grad_clip=t.grad_clip, weight_decay=t.weight_decay, schedule=t.schedule,
                                total_steps=total_steps, warmup_steps=t.warmup_steps)


def restore_trained(config: ExperimentConfig, workdir, which: str = "best"):
    """``(graphdef, state, record)`` of a training run's ``best`` (by validation loss) or
    ``latest`` checkpoint (the checkpointer falls back to the newest valid one where no epoch
    finished or the best is damaged). Needs no
    dataset: the optimizer state's structure does not depend on the schedule's length (the
    record keeps ``steps_per_epoch`` for a run that continues training)."""
    t = config.train
    graphdef, state = steps.create_state(config.model, make_tx(t), t.seed)
    checkpointer = Checkpointer(workdir)
    try:
        state, record = checkpointer.restore(_abstract(state), which)
    finally:
        checkpointer.close()
    if resume_key(record["config"]) != config.resume_key():
        raise ConfigError(f"{workdir} holds checkpoints of another config; pass the config they were trained with")
    return graphdef, state, record


def _abstract(state, mesh=None):
    """The restore target of a state: its shapes, dtypes and where the arrays go (replicated over
    ``mesh``, else on this process's first device). Orbax needs the placement: a checkpoint that
    several processes saved does not restore into one process without it."""
    sharding = (steps.NamedSharding(mesh, steps.PartitionSpec()) if mesh is not None
                else jax.sharding.make_single_device_sharding(jax.local_devices()[0]))
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), state)


class MetricsLog:
    """``metrics.jsonl`` (one JSON object per log step / validation) and, with tensorboardX
    installed, TensorBoard scalars of the same values under ``tensorboard/``."""

    def __init__(self, workdir: pathlib.Path, start_step: int, log=print):
        # A run resumed at ``start_step`` drops what an interrupted run logged after it, so no step
        # appears twice (in the JSON lines and in TensorBoard, through its purge_step).
        path = workdir / "metrics.jsonl"
        if path.exists():
            kept = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= start_step]
            path.write_text("".join(line + "\n" for line in kept))
        self._file = open(path, "a")
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            self._board = None
            log("TensorBoard events off (pip install tensorboardX); metrics go to metrics.jsonl")
        else:
            self._board = SummaryWriter(str(workdir / "tensorboard"), purge_step=start_step + 1)

    def write(self, entry: dict):
        self._file.write(json.dumps(entry) + "\n")
        self._file.flush()
        if self._board is not None:
            for name, value in entry.items():
                tag = name if name.startswith("val_") else f"train/{name}"
                if name not in ("step", "epoch") and isinstance(value, (int, float)):
                    self._board.add_scalar(tag, value, entry["step"])
                elif isinstance(value, list):  # per future step t+0.5 ... t+2.5 s
                    for k, v in enumerate(value):
                        self._board.add_scalar(f"{tag}/t+{0.5 * (k + 1):.1f}s", v, entry["step"])
            self._board.flush()

    def close(self):
        self._file.close()
        if self._board is not None:
            self._board.close()


def train(config: ExperimentConfig, workdir, log=print) -> dict:
    """Train (or resume training) in ``workdir``. Returns ``{"status", "step", "epoch", "val"}``."""
    t = config.train
    workdir = pathlib.Path(workdir)
    primary = distributed.is_primary()
    log = log if primary else (lambda line: None)
    if primary:
        workdir.mkdir(parents=True, exist_ok=True)
        write_config_json(config, workdir)
    train_set = SequenceDataset(config.dataset_dir, "train")
    val_set = SequenceDataset(config.dataset_dir, "val")
    for split in (train_set, val_set):  # every shard checked now, not an epoch later
        split.check_all()
    steps_per_epoch = len(train_set) // t.batch_size
    if steps_per_epoch == 0:
        raise ConfigError(f"the train split has {len(train_set)} sequences, fewer than batch_size {t.batch_size}")
    devices, processes = jax.device_count(), jax.process_count()
    if t.batch_size % devices:
        raise ConfigError(f"batch_size {t.batch_size} must be divisible by the {devices} devices"
                          + (f" of the {processes} processes" if processes > 1 else ""))
    epochs, total_steps = epoch_budget(t, steps_per_epoch), schedule_steps(t, steps_per_epoch)
    tx = make_tx(t, total_steps)
    graphdef, state = steps.create_state(config.model, tx, t.seed)
    mesh = steps.data_mesh() if devices > 1 else None
    checkpointer = Checkpointer(workdir, keep_latest=t.keep_checkpoints, log=log)
    record = {"config": config.to_json(), "epoch": 0, "batch": 0}
    if checkpointer.latest_step() is not None:
        state, saved = checkpointer.restore(_abstract(state, mesh))
        if resume_key(saved["config"]) != config.resume_key():
            raise ConfigError(f"{workdir} holds checkpoints of another config; use a new work directory")
        # A decaying schedule spans the budget: training on to another budget would splice two
        # schedules (not the run a fresh start with this budget gives).
        saved_span = saved.get("schedule_steps", (saved["config"]["train"].get("epochs") or 0) * saved.get("steps_per_epoch", 0))
        if t.schedule != "constant" and saved_span != total_steps:
            raise ConfigError(f"{workdir} was trained with a {t.schedule} schedule over {saved_span} steps, this budget "
                              f"spans {total_steps}: train it in a new work directory (or keep its budget)")
        record = saved
        log(f"resumed from step {int(state.step)} (epoch {record['epoch']}, batch {record['batch']})")

    if mesh is not None:
        step_fn = steps.sharded_train_step(graphdef, tx, config.model, mesh, _loss_config(t))
        state = steps.replicate(state, mesh)
        place = lambda b: steps.shard_batch(b, mesh)  # this process's rows -> the global batch
    else:
        step_fn = steps.jit_train_step(graphdef, tx, config.model, _loss_config(t))
        place = lambda b: b
    eval_fn = make_eval_fn(graphdef, config.model, _loss_config(t))
    keys = family_of(config.model).batch_keys
    step = int(state.step)  # tracked on the host from here: reading state.step would wait for the device
    metrics_log = MetricsLog(workdir, step, log) if primary else None
    start_time = time.perf_counter()
    status, val = "finished", None
    first_bad_step = jnp.asarray(-1)  # on the device: the first step whose loss was not finite
    if mesh is not None:
        first_bad_step = steps.replicate(first_bad_step, mesh)  # beside the (global) loss

    def check_finite(epoch):
        bad = int(first_bad_step)
        if bad >= 0:
            raise NonFiniteLossError(
                f"non-finite loss at step {bad} (epoch {epoch}); training stopped. The last good checkpoint is kept "
                f"in {workdir / 'checkpoints'}; lower learning_rate or set grad_clip")

    def save(epoch, batch, metrics=None):
        check_finite(epoch)  # never checkpoint a state that a non-finite loss has touched
        checkpointer.save(state, {"config": config.to_json(), "epoch": epoch, "batch": batch,
                                  "steps_per_epoch": steps_per_epoch, "schedule_steps": total_steps}, metrics)

    if t.max_steps is not None and step >= t.max_steps:  # resumed at (or past) its budget: nothing to train
        checkpointer.close()
        if metrics_log is not None:
            metrics_log.close()
        return {"status": "step budget reached", "step": step, "epoch": record["epoch"], "val": None}
    try:
        with _StopSignal() as stop:
            for epoch in range(record["epoch"], epochs):
                skip = record["batch"] if epoch == record["epoch"] else 0
                window_start, window_samples = time.perf_counter(), 0
                batches = train_set.batches(t.batch_size // processes, seed=t.seed, epoch=epoch, skip=skip,
                                            semantic_source=t.semantic_source, target=t.target, mirror=t.augment_mirror,
                                            process_index=jax.process_index(), process_count=processes)
                for batch_index, batch in enumerate(batches, start=skip):
                    model_batch = place({k: batch[k] for k in keys})
                    state, metrics = step_fn(state, model_batch)
                    step += 1
                    first_bad_step = jnp.where((first_bad_step < 0) & ~jnp.isfinite(metrics["loss"]), step, first_bad_step)
                    window_samples += len(batch["index"]) * processes
                    if step % t.log_every_steps == 0:
                        check_finite(epoch)
                        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                        rate = window_samples / max(time.perf_counter() - window_start, 1e-9)
                        if primary:
                            metrics_log.write({"step": step, "epoch": epoch, **metrics, "samples_per_s": rate})
                        parts = " ".join(f"{k} {v:.4f}" for k, v in metrics.items() if k not in ("loss", "grad_norm"))
                        log(f"epoch {epoch + 1}/{epochs} step {step} loss {metrics['loss']:.4f} ({parts}) {rate:.1f} samples/s")
                        window_start, window_samples = time.perf_counter(), 0
                    steps_done = t.max_steps is not None and step >= t.max_steps
                    # The time limit is a safety cap: its firing is reported (a run cut by it is
                    # not reproducible on another machine).
                    time_up = t.max_seconds is not None and time.perf_counter() - start_time >= t.max_seconds
                    # Every process stops at the same step (the others would wait in the next collective).
                    if distributed.agree_any(bool(stop.received) or time_up) and not (stop.received or time_up):
                        stop.received = "another process (a signal or its time cap)"
                    if steps_done and batch_index + 1 == steps_per_epoch and not (stop.received or time_up):
                        status = "step budget reached"  # at an epoch's end: validated and saved below
                        break
                    if stop.received or steps_done or time_up:
                        save(epoch, batch_index + 1)
                        status = (f"stopped by {stop.received}" if stop.received else
                                  "step budget reached" if steps_done else "time cap reached")
                        log(f"{status}: checkpoint at step {step}")
                        return {"status": status, "step": step, "epoch": epoch, "val": val}
                    if step % t.checkpoint_every_steps == 0 and batch_index + 1 < steps_per_epoch:
                        save(epoch, batch_index + 1)  # (the end of an epoch saves after validation)
                check_finite(epoch)
                # Evaluated from a host copy: the validation batches are not sharded.
                val = evaluate(jax.device_get(state) if devices > 1 else state, graphdef, val_set, config, eval_fn)
                if primary:
                    metrics_log.write({"step": step, "epoch": epoch + 1, **val})
                log(f"epoch {epoch + 1}: val loss {val['val_loss']:.4f}, IoU@0.5 {val['val_iou_mean']:.3f}, "
                    f"PR-AUC {val['val_pr_auc_mean']:.3f}")
                save(epoch + 1, 0, {"val_loss": val["val_loss"]})
                if status == "step budget reached":
                    log(f"{status}: checkpoint at step {step}")
                    return {"status": status, "step": step, "epoch": epoch + 1, "val": val}
        return {"status": status, "step": step, "epoch": epochs, "val": val}
    finally:
        checkpointer.close()
        if metrics_log is not None:
            metrics_log.close()
