"""The trainer: read it top to bottom.

`train(config, workdir)` trains the forecaster on a built dataset: deterministic batches from
`SequenceDataset.batches`, the jitted step (sharded over a ``("data",)`` mesh when there are
several devices), a progress line with loss and throughput, JSON-lines metrics
(``metrics.jsonl``), validation after every epoch (loss, IoU at 0.5 and PR-AUC per future step),
a loss-curve PNG, and orbax checkpoints (latest N + best by validation loss) that resume
exactly: the state holds step and RNG, the record the data position. SIGINT / SIGTERM finish the
current step, save and return; a non-finite loss stops with `NonFiniteLossError`, keeping the
last good checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import signal
import time

import jax

from dogm_jax.data.build import BuildConfig, config_from_json
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval import evaluate as evaluation
from dogm_jax.models import ModelConfig
from dogm_jax.train import step as steps
from dogm_jax.train.checkpoint import Checkpointer


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping (paper: Adam 2e-4, batch 6, 85 epochs, lambda_b 1, lambda_k 0.005,
    BCE positive weight 5).

    max_steps / max_seconds: stop (with a checkpoint) after this many steps in total / seconds in
    this run, whichever comes first; None = no limit.
    """

    batch_size: int = 6
    epochs: int = 85
    learning_rate: float = 2e-4
    schedule: str = "constant"
    warmup_steps: int = 0
    grad_clip: float | None = None
    weight_decay: float = 0.0
    pos_weight: float = 5.0
    lambda_bce: float = 1.0
    lambda_kl: float = 0.005
    semantic_source: str = "annotations"
    target: str = "perceived"
    seed: int = 0
    log_every_steps: int = 10
    checkpoint_every_steps: int = 500
    keep_checkpoints: int = 3
    max_steps: int | None = None
    max_seconds: float | None = None

    def __post_init__(self):
        for name in ("batch_size", "epochs", "log_every_steps", "checkpoint_every_steps", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1")
        if not self.learning_rate > 0:
            raise ValueError("TrainConfig.learning_rate must be > 0")
        if self.pos_weight <= 0 or self.lambda_bce < 0 or self.lambda_kl < 0:
            raise ValueError("TrainConfig.pos_weight must be > 0 and the loss weights >= 0")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: the dataset it builds / reads, the model and its training.

    dataset_dir: where the dataset of ``data`` lives (relative paths: to the working directory).
    """

    data: BuildConfig
    model: ModelConfig
    train: TrainConfig
    dataset_dir: str

    def __post_init__(self):
        if self.model.grid_size != self.data.network_size:
            raise ValueError(f"ExperimentConfig: model.grid_size {self.model.grid_size} differs from the dataset's "
                             f"network_size {self.data.network_size}")
        if self.model.n_future != self.data.num_targets - 1 or self.model.input_frames != self.data.input_frames:
            raise ValueError("ExperimentConfig: the model's input_frames / n_future must match the dataset's windows")

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self), sort_keys=True, default=str))

    def resume_key(self) -> dict:
        """The parts of the config a checkpoint must match to be resumed (see `resume_key`)."""
        return resume_key(self.to_json())


_BOOKKEEPING = ("max_steps", "max_seconds", "log_every_steps", "checkpoint_every_steps", "keep_checkpoints")


def resume_key(config_json: dict) -> dict:
    """An `ExperimentConfig.to_json` without the run budget and bookkeeping (max_steps,
    max_seconds, logging and checkpoint cadence): what a resumed run must share."""
    # The data part goes through `config_from_json`, so a checkpoint written before a BuildConfig
    # field was added still matches (the field takes its default).
    data = json.loads(config_from_json(config_json["data"]).to_json())
    return dict(config_json, data=data, train={k: v for k, v in config_json["train"].items() if k not in _BOOKKEEPING})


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
    predict = evaluation.trained_predictor(config.model, graphdef, state, dataset.network_grid, _loss_config(t), eval_fn)
    result = evaluation.run_evaluation(dataset, predict, batch_size=t.batch_size, semantic_source=t.semantic_source,
                                       target=t.target, n_future=config.model.n_future)
    return {f"val_{name}": value for name, value in result.items()}


def _loss_config(t: TrainConfig) -> steps.LossConfig:
    return steps.LossConfig(pos_weight=t.pos_weight, lambda_bce=t.lambda_bce, lambda_kl=t.lambda_kl)


def make_tx(t: TrainConfig, steps_per_epoch: int):
    """The optimizer of a training config."""
    return steps.make_optimizer(t.learning_rate, grad_clip=t.grad_clip, weight_decay=t.weight_decay, schedule=t.schedule,
                                total_steps=t.epochs * steps_per_epoch, warmup_steps=t.warmup_steps)


def restore_trained(config: ExperimentConfig, workdir, which: str = "best"):
    """``(graphdef, state, record)`` of a training run's ``best`` (by validation loss) or
    ``latest`` checkpoint; ``best`` falls back to ``latest`` if no epoch finished."""
    t = config.train
    steps_per_epoch = max(len(SequenceDataset(config.dataset_dir, "train", verify=False)) // t.batch_size, 1)
    graphdef, state = steps.create_state(config.model, make_tx(t, steps_per_epoch), t.seed)
    checkpointer = Checkpointer(workdir)
    try:
        if which == "best" and checkpointer.best.best_step() is None:
            which = "latest"
        state, record = checkpointer.restore(jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), state), which)
    finally:
        checkpointer.close()
    if resume_key(record["config"]) != config.resume_key():
        raise ValueError(f"{workdir} holds checkpoints of another config")
    return graphdef, state, record


def save_loss_curve(workdir: pathlib.Path):
    """``loss_curve.png`` from ``metrics.jsonl``: training loss per step, validation loss per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train = [(r["step"], r["loss"]) for r in records if "loss" in r]
    val = [(r["step"], r["val_loss"]) for r in records if "val_loss" in r]
    fig, ax = plt.subplots(figsize=(7, 4))
    if train:
        ax.plot(*zip(*train), label="train loss", linewidth=0.8)
    if val:
        ax.plot(*zip(*val), "o-", label="validation loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (BCE + 0.005 KL)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(workdir / "loss_curve.png", dpi=100)
    plt.close(fig)


def train(config: ExperimentConfig, workdir, log=print) -> dict:
    """Train (or resume training) in ``workdir``. Returns ``{"status", "step", "epoch", "val"}``."""
    t = config.train
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    train_set = SequenceDataset(config.dataset_dir, "train")
    val_set = SequenceDataset(config.dataset_dir, "val")
    steps_per_epoch = len(train_set) // t.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"the train split has {len(train_set)} sequences, fewer than batch_size {t.batch_size}")
    tx = make_tx(t, steps_per_epoch)
    graphdef, state = steps.create_state(config.model, tx, t.seed)
    checkpointer = Checkpointer(workdir, max_to_keep=t.keep_checkpoints)
    record = {"config": config.to_json(), "epoch": 0, "batch": 0}
    if checkpointer.latest_step() is not None:
        state, saved = checkpointer.restore(jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), state))
        if resume_key(saved["config"]) != config.resume_key():
            raise ValueError(f"{workdir} holds checkpoints of another config; use a new --workdir")
        record = saved
        log(f"resumed from step {int(state.step)} (epoch {record['epoch']}, batch {record['batch']})")

    devices = jax.device_count()
    if devices > 1:
        if t.batch_size % devices:
            raise ValueError(f"batch_size {t.batch_size} must be divisible by the {devices} devices")
        mesh = steps.data_mesh()
        step_fn = steps.sharded_train_step(graphdef, tx, config.model.latent_dim, mesh, _loss_config(t))
        state = steps.replicate(state, mesh)
        place = lambda b: steps.shard_batch(b, mesh)
    else:
        step_fn = steps.jit_train_step(graphdef, tx, config.model.latent_dim, _loss_config(t))
        place = lambda b: b
    eval_fn = evaluation.make_eval_fn(graphdef, _loss_config(t))
    keys = steps.batch_keys(config.model)
    metrics_file = open(workdir / "metrics.jsonl", "a")
    write = lambda entry: (metrics_file.write(json.dumps(entry) + "\n"), metrics_file.flush())
    start_time = time.perf_counter()
    status, val = "finished", None

    def save(epoch, batch, metrics=None):
        checkpointer.save(state, {"config": config.to_json(), "epoch": epoch, "batch": batch}, metrics)

    try:
        with _StopSignal() as stop:
            for epoch in range(record["epoch"], t.epochs):
                skip = record["batch"] if epoch == record["epoch"] else 0
                window_start, window_samples = time.perf_counter(), 0
                batches = train_set.batches(t.batch_size, seed=t.seed, epoch=epoch, skip=skip,
                                            semantic_source=t.semantic_source, target=t.target)
                for batch_index, batch in enumerate(batches, start=skip):
                    model_batch = place({k: batch[k] for k in keys})
                    state, metrics = step_fn(state, model_batch)
                    metrics = {k: float(v) for k, v in metrics.items()}
                    step = int(state.step)
                    if not math.isfinite(metrics["loss"]):
                        raise NonFiniteLossError(
                            f"non-finite loss {metrics['loss']} at step {step} (epoch {epoch}); training stopped. The last "
                            f"good checkpoint is kept in {workdir / 'checkpoints'}; lower learning_rate or set grad_clip")
                    window_samples += len(batch["index"])
                    if step % t.log_every_steps == 0:
                        rate = window_samples / max(time.perf_counter() - window_start, 1e-9)
                        write({"step": step, "epoch": epoch, **metrics, "samples_per_s": rate})
                        parts = " ".join(f"{k} {v:.4f}" for k, v in metrics.items() if k not in ("loss", "grad_norm"))
                        log(f"epoch {epoch + 1}/{t.epochs} step {step} loss {metrics['loss']:.4f} ({parts}) {rate:.1f} samples/s")
                        window_start, window_samples = time.perf_counter(), 0
                    out_of_budget = (t.max_steps is not None and step >= t.max_steps) or (
                        t.max_seconds is not None and time.perf_counter() - start_time >= t.max_seconds)
                    if stop.received or out_of_budget:
                        save(epoch, batch_index + 1)
                        status = f"stopped by {stop.received}" if stop.received else "budget reached"
                        log(f"{status}: checkpoint at step {step}")
                        return {"status": status, "step": step, "epoch": epoch, "val": val}
                    if step % t.checkpoint_every_steps == 0 and batch_index + 1 < steps_per_epoch:
                        save(epoch, batch_index + 1)  # (the end of an epoch saves after validation)
                # Evaluated from a host copy: the validation batches are not sharded.
                val = evaluate(jax.device_get(state) if devices > 1 else state, graphdef, val_set, config, eval_fn)
                write({"step": int(state.step), "epoch": epoch + 1, **val})
                log(f"epoch {epoch + 1}: val loss {val['val_loss']:.4f}, IoU@0.5 {val['val_iou_mean']:.3f}, "
                    f"PR-AUC {val['val_pr_auc_mean']:.3f}")
                save(epoch + 1, 0, {"val_loss": val["val_loss"]})
                save_loss_curve(workdir)
        return {"status": status, "step": int(state.step), "epoch": t.epochs, "val": val}
    finally:
        checkpointer.close()
        metrics_file.close()
