"""Evaluating predictors over a dataset split with the paper's metrics.

A *predictor* is a function ``predict(batch) -> {"vehicles": (B, 5, h, w), ...}``: the vehicle
occupancy probabilities at t+0.5 ... t+2.5 s for a loader batch (`SequenceDataset.batches`),
plus optional scalars (a validation loss) that `run_evaluation` averages over sequences.

Trained models become predictors in `dogm_jax.train.predict.trained_predictor` (this module
knows nothing of models or training). The non-learned ones are here:

- `persistence_predictor`: the last input DOGM frame held for 2.5 s (then post-processed).
- `filter_forecast_predictor`: the DOGM filter's own forward prediction (`filter.forecast`): the
  filter is rerun over the window's frames from the dataset's scene source (same keys as the
  build, so its state is the one the stored inputs came from) and predicts on without
  measurements; post-processed like the OGM predictors.

`run_evaluation` accumulates the pooled metrics (`metrics.OccupancyCounts`,
`metrics.RetentionCounts`) over a split and returns `summarize`'s dict.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax.data import build, raster
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval import metrics
from dogm_jax.eval.postprocess import dogm_to_vehicles
from dogm_jax.filter import forecast
from dogm_jax.grid import GridSpec

Predict = Callable[[dict], dict]


def persistence_predictor(grid: GridSpec, n_future: int = 5) -> Predict:
    """The last input frame's DOGM, unchanged at every future step."""

    def predict(batch):
        last = jnp.asarray(batch["x"][:, -1, ..., :3])
        return {"vehicles": dogm_to_vehicles(jnp.repeat(last[:, None], n_future, axis=1), batch, grid)}

    return predict


def filter_forecast_predictor(dataset: SequenceDataset, config: build.BuildConfig, age: bool = False) -> Predict:
    """The filter's forward prediction from each window's present state (see the module docstring).

    config: the dataset's `BuildConfig` (`build_config_of(dataset)`); its scene source must be
    available (the simulator always is).
    """
    replay = build.WindowReplay(config)
    size = config.network_grid.shape

    def future_dogm(index: int):
        present, dt = replay.present_state(*dataset.window(index))
        images = forecast(present, config.filter, dt=dt, num_steps=config.num_targets - 1, age=age)
        return raster.area_resize(np.asarray(images), size)

    def predict(batch):
        dogm = np.stack([future_dogm(int(i)) for i in batch["index"]])
        return {"vehicles": dogm_to_vehicles(jnp.asarray(dogm), batch, dataset.network_grid)}

    return predict


def build_config_of(dataset: SequenceDataset) -> build.BuildConfig:
    """The `BuildConfig` stored in a dataset's manifest."""
    return build.config_from_json(dataset.manifest["config"])


def sequence_counts(dataset: SequenceDataset, predict: Predict, *, batch_size: int = 8,
                    semantic_source: str = "annotations", target: str = "perceived",
                    extra_retention_thresholds: tuple[float, ...] = (),
                    progress: Callable[[int, int], None] | None = None) -> tuple[tuple, dict, dict]:
    """The metric counts of ``predict`` on every sequence of ``dataset`` (in order).

    Returns ``((OccupancyCounts, RetentionCounts), scalars, extra)``: the counts with a leading
    ``(N,)`` axis, one row per sequence (their sums are the pooled counts; `summarize` and
    `metrics.bootstrap_interval` take them), the predictor's scalars averaged over sequences,
    and ``{threshold: RetentionCounts}`` per sequence at each of ``extra_retention_thresholds``
    (diagnostics beside the paper's p > 0.1).
    progress: called as ``progress(done, total)`` after each batch.
    """
    grid = dataset.network_grid
    per_sequence: list[tuple] = []  # (OccupancyCounts, RetentionCounts) of each batch, a leading (B,) axis
    scalar_sums: dict[str, float] = {}
    done = 0
    for batch in dataset.batches(batch_size, shuffle=False, drop_remainder=False, semantic_source=semantic_source,
                                 target=target):
        out = predict(batch)
        vehicles = out["vehicles"]
        occupancy = metrics.sample_counts(vehicles, batch["y"][:, 1:])
        retention = {t: metrics.sample_retention(vehicles, batch["vehicle_box"][:, :, 1:], batch["vehicle_present"][:, :, 1:],
                                                 batch["vehicle_perceived"], batch["vehicle_dynamic"], grid=grid, threshold=t)
                     for t in dict.fromkeys((metrics.RETENTION_THRESHOLD, *extra_retention_thresholds))}
        vehicle_counts = retention[metrics.RETENTION_THRESHOLD]  # the paper's p > 0.1
        extra = {t: retention[t] for t in extra_retention_thresholds}
        per_sequence.append(jax.device_get((occupancy, vehicle_counts, extra)))
        n = len(batch["index"])
        for name, value in out.items():
            if name != "vehicles":
                scalar_sums[name] = scalar_sums.get(name, 0.0) + float(value) * n
        done += n
        if progress:
            progress(done, len(dataset))
    if not per_sequence:
        raise ValueError(f"{dataset.root} ({dataset.split}) has no sequences to evaluate")
    occupancy, retention, extra = jax.tree_util.tree_map(lambda *parts: np.concatenate(parts), *per_sequence)
    return (occupancy, retention), {name: total / done for name, total in scalar_sums.items()}, extra


def run_evaluation(dataset: SequenceDataset, predict: Predict, *, batch_size: int = 8,
                   semantic_source: str = "annotations", target: str = "perceived",
                   progress: Callable[[int, int], None] | None = None) -> dict:
    """Evaluate ``predict`` over every sequence of ``dataset`` (in order). Returns `summarize`'s dict.

    progress: called as ``progress(done, total)`` after each batch.
    """
    per_sequence, scalars, _ = sequence_counts(dataset, predict, batch_size=batch_size, semantic_source=semantic_source,
                                               target=target, progress=progress)
    return summarize_sequences(per_sequence, scalars)


def pool(per_sequence: tuple) -> tuple:
    """Per-sequence counts (each a counts tuple with a leading ``(N,)`` axis) summed over the sequences."""
    return tuple(type(part)(*(np.asarray(leaf).sum(0) for leaf in part)) for part in per_sequence)


def summarize_sequences(per_sequence: tuple, scalars: dict | None = None) -> dict:
    """`summarize` of per-sequence counts (`sequence_counts`): pooled over the sequences, with the
    bootstrap intervals and per-sequence means."""
    counts, kept = pool(per_sequence)
    return summarize(counts, kept, scalars or {}, int(per_sequence[0][0].shape[0]), per_sequence)


# The headline numbers of a table, each as a function of counts with leading axes.
HEADLINES = {
    "soft_iou_mean": lambda c, k: metrics.soft_iou(c).mean(-1),
    "iou_mean": lambda c, k: metrics.iou_at(c, 0.5).mean(-1),
    "pr_auc_mean": lambda c, k: metrics.pr_auc(c).mean(-1),
    "retention_dynamic_at_2.5s": lambda c, k: metrics.retention(k)[..., metrics.DYNAMIC, -1],
    "retention_static_at_2.5s": lambda c, k: metrics.retention(k)[..., metrics.STATIC, -1],
}


def summarize(counts: metrics.OccupancyCounts, kept: metrics.RetentionCounts, scalars: dict, sequences: int,
              per_sequence: tuple | None = None) -> dict:
    """Per-step lists (t+0.5 ... t+2.5 s) and horizon summaries.

    ``soft_iou`` / ``iou`` (at 0.5) / ``pr_auc`` and their ``*_mean`` over the steps (Table I's
    "over the 2.5 s horizon" is the soft-IoU mean); ``retention_dynamic`` / ``retention_static``
    per step and ``*_at_2.5s``; ``vehicles_dynamic`` / ``vehicles_static``: how many vehicles
    were counted at 2.5 s; ``sequences``; plus the averaged scalars (e.g. ``loss``). With
    ``per_sequence`` (the `run_evaluation` counts of each sequence), each of `HEADLINES` also gets
    ``<name>_ci95``, the 95 % bootstrap interval of the pooled value over sequences (1,000
    resamples, seed 0), and ``<name>_per_sequence``, the mean of the per-sequence values (NaN
    sequences, e.g. without a dynamic vehicle, left out).
    """
    fractions = metrics.retention(kept)
    totals = np.asarray(kept.total)
    soft, iou, auc = metrics.soft_iou(counts), metrics.iou_at(counts, 0.5), metrics.pr_auc(counts)
    as_list = lambda a: [float(v) for v in a]
    return {
        "soft_iou": as_list(soft), "iou": as_list(iou), "pr_auc": as_list(auc),
        "soft_iou_mean": float(soft.mean()), "iou_mean": float(iou.mean()), "pr_auc_mean": float(auc.mean()),
        "retention_dynamic": as_list(fractions[metrics.DYNAMIC]), "retention_static": as_list(fractions[metrics.STATIC]),
        "retention_dynamic_at_2.5s": float(fractions[metrics.DYNAMIC, -1]),
        "retention_static_at_2.5s": float(fractions[metrics.STATIC, -1]),
        "vehicles_dynamic": int(totals[metrics.DYNAMIC, -1]), "vehicles_static": int(totals[metrics.STATIC, -1]),
        "sequences": sequences, **scalars, **(_intervals(per_sequence) if per_sequence is not None else {}),
    }


def _intervals(per_sequence: tuple) -> dict:
    out = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        for name, statistic in HEADLINES.items():
            out[f"{name}_ci95"] = list(metrics.bootstrap_interval(per_sequence, lambda t: statistic(*t)))
            values = np.asarray(statistic(*per_sequence), np.float64)
            out[f"{name}_per_sequence"] = float(np.nanmean(values)) if np.any(np.isfinite(values)) else float("nan")
    return out
