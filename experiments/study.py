"""The study that decides the paper's claims: Table I, Table II and the retention curve over seeds.

    python -m experiments.study --config experiments/configs/medium.py --seeds 0 1 2 [--train-steps N] [--num-workers N] [--out DIR] [--evals DIR]

One command, resumable: the dataset (built with ``--num-workers`` processes), every learned model of
every seed (trained by optimiser steps, the same budget for every learned method; its checkpoint
selected by validation loss) and every evaluation (a method on the **test** split for a seed:
its per-sequence counts in ``--evals``, default ``<out>/evals/``) is a unit, skipped when it is
done and still matches its config, budget and dataset (`unit_key`). An evaluation unit needs
nothing of the run that made it, so units made in other sessions or on other machines (copied or
committed into ``--evals``) are reused without their models: the seeds of one report can be
trained in different runs. ``<out>/study.md`` is rewritten after each seed:

- Table I (every annotated vehicle the target) and Table II (perceived vehicles): each metric's
  mean ± std over seeds, and the 95 % bootstrap interval of the seed mean over test sequences
  (the same resampled sequences for every seed: a resample is a test set);
- Fig. 6 (``fig6_dynamic_retention.png``): dynamic retention per future step, mean over seeds;
- one line per claim of the paper (`CLAIMS`) with its verdict on this data: *holds* where every
  difference it needs has a paired bootstrap interval above 0 and every seed agrees, *fails*
  where one has its interval below 0 and every seed against it, *not decided* otherwise, each
  with its margin, interval and the seeds that agree;
- the wall time of each stage.

Selection is on ``val`` only (checkpoints); nothing is chosen on ``test``. Needs a dataset with a
test split (``data.num_test_scenes`` > 0).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time

import numpy as np

from dogm_jax.data.build import sequence_scene_layouts
from dogm_jax.data.loader import DatasetError, SequenceDataset
from dogm_jax.errors import ConfigError
from dogm_jax.eval import evaluate as evaluation
from dogm_jax.eval import metrics
from dogm_jax.sim.traffic import SCENE_LAYOUTS
from dogm_jax.train.predict import trained_predictor
from experiments import ablation, common, compare_ogm, plots

TABLE_I = compare_ogm.METHODS  # target: every annotated vehicle
TABLE_II = ablation.VARIANTS  # target: the perceived vehicles
NOT_LEARNED = ("persistence", "filter_forecast")
BASELINES = ("predrnn", "taa_convlstm", "lmc_memory")
LABELS = {**compare_ogm.LABELS, **ablation.LABELS}
UNIT_FORMAT = 3  # of the evaluation units (2: with the strict retention counts; 3: keyed by the
# budget and every split's shards, compressed, with the checkpoint's validation steps)
# A diagnostic beside the paper's retention (p > 0.1): a forecast that spreads a faint haze over
# the area the post-processing keeps clears 0.1 at every vehicle without locating any.
STRICT_RETENTION = 0.5
STRICT_KEY = "retention_dynamic_at_2.5s_strict"  # its metric

# (metric key, header)
TABLE_I_METRICS = [("soft_iou_mean", "soft-IoU"), ("retention_dynamic_at_2.5s", "dynamic retained @2.5 s"),
                   (STRICT_KEY, "dynamic retained @2.5 s, p > 0.5 (diagnostic)"),
                   ("retention_static_at_2.5s", "static retained @2.5 s"), ("iou_mean", "IoU@0.5"), ("pr_auc_mean", "PR-AUC")]
LAYOUT_METRICS = [("soft_iou_mean", "soft-IoU"), ("retention_dynamic_at_2.5s", "dynamic retained @2.5 s"),
                  (STRICT_KEY, "dynamic retained @2.5 s, p > 0.5 (diagnostic)")]
TABLE_II_METRICS = [("iou_mean", "IoU@0.5"), ("pr_auc_mean", "PR-AUC"), ("soft_iou_mean", "soft-IoU")]


@dataclasses.dataclass(frozen=True)
class Comparison:
    """``better`` beats ``worse`` on ``metric`` in table ``table`` ("I" or "II")."""

    table: str
    better: str
    worse: str
    metric: str


CLAIMS = [
    ("1. the forecaster beats every OGM baseline on soft-IoU (Table I)",
     [Comparison("I", "ours_all", b, "soft_iou_mean") for b in BASELINES]),
    ("2. it retains more dynamic vehicles at 2.5 s (Table I)",
     [Comparison("I", "ours_all", b, "retention_dynamic_at_2.5s") for b in BASELINES]),
    ("2b. (diagnostic, not the paper's rule) it retains more dynamic vehicles at 2.5 s with p > 0.5",
     [Comparison("I", "ours_all", b, STRICT_KEY) for b in BASELINES]),
    ("3. the map helps: DOGM + Map > DOGM (Table II)",
     [Comparison("II", "dogm_map", "dogm", m) for m in ("iou_mean", "pr_auc_mean")]),
    ("4. semantics help most: DOGM + Semantics > DOGM + Map, the full model best (Table II)",
     [Comparison("II", "dogm_semantics", "dogm_map", m) for m in ("iou_mean", "pr_auc_mean")]
     + [Comparison("II", "ours", other, m) for other in ("dogm", "dogm_map", "dogm_semantics") for m in ("iou_mean", "pr_auc_mean")]),
    ("5. detector semantics cost against annotation semantics, but still beat the baselines (Table I)",
     [Comparison("I", "ours_all", "ours_detector_all", "soft_iou_mean")]
     + [Comparison("I", "ours_detector_all", b, "soft_iou_mean") for b in BASELINES]),
]


# ----------------------------------------------------------------------------- evaluation units


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_counts(path: pathlib.Path, per_sequence: tuple, meta: dict):
    """An evaluation unit: per-sequence counts (``.npz``, compressed: occupancy, retention at
    p > 0.1 and at the diagnostic `STRICT_RETENTION`) and then its meta (``.json``, written last:
    a unit without it is incomplete)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    occupancy, retention, strict = per_sequence
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **{f"occupancy.{k}": np.asarray(v) for k, v in occupancy._asdict().items()},
                        **{f"retention.{k}": np.asarray(v) for k, v in retention._asdict().items()},
                        **{f"strict.{k}": np.asarray(v) for k, v in strict._asdict().items()})
    tmp.replace(path.with_suffix(".npz"))
    path.with_suffix(".json").write_text(json.dumps(meta, indent=1))


def load_counts(path: pathlib.Path, key: str, sequences: int) -> tuple | None:
    """The unit's counts if it is complete, of ``key`` and of ``sequences`` sequences; else None."""
    try:
        meta = json.loads(path.with_suffix(".json").read_text())
        with np.load(path.with_suffix(".npz")) as data:
            occupancy = metrics.OccupancyCounts(*(data[f"occupancy.{k}"] for k in metrics.OccupancyCounts._fields))
            retention = metrics.RetentionCounts(*(data[f"retention.{k}"] for k in metrics.RetentionCounts._fields))
            strict = metrics.RetentionCounts(*(data[f"strict.{k}"] for k in metrics.RetentionCounts._fields))
    except (OSError, ValueError, KeyError):
        return None
    if meta.get("key") != key or occupancy.soft_intersection.shape[0] != sequences:
        return None
    return (occupancy, retention, strict), meta


def unit_key(setup: common.Setup, method: str, test: SequenceDataset) -> str | None:
    """What an evaluation unit's numbers depend on: the unit format, the method, the shards'
    checksums (the test split's; for a learned method every split's) and, for a learned method,
    its config and budget (None: not trained to its budget yet, `common.finished_budget`).

    The key names no file of this machine, so a unit is its own record: units copied to another
    ``--evals`` folder (another session, another machine with the same dataset) are reused
    without their models. Where a model's ``trained.json`` is here, it decides; where it is not,
    the unit is valid as the evaluation of a model trained to its budget."""
    splits = test.manifest["splits"]
    if method in NOT_LEARNED:
        return _digest([UNIT_FORMAT, method, splits["test"]["shards"]])
    config = common.variant(setup, method)
    reached = {"max_steps": config.train.max_steps, "epochs": config.train.epochs}
    marker = setup.out / "models" / method / "trained.json"
    if marker.is_file():
        done = json.loads(marker.read_text())
        if not common.finished_budget(done, config.train):
            return None
        if done["status"] == "time cap reached":  # cut short: its numbers are of the step it reached
            reached = {"time cap at step": done["step"]}
    data = {name: split["shards"] for name, split in sorted(splits.items())}
    return _digest([UNIT_FORMAT, method, config.resume_key(), reached, data])


def validation_steps(setup: common.Setup, method: str) -> list[int] | None:
    """``[best, last]``: the step of the lowest validation loss (the checkpoint evaluated) and of
    the last validation of ``method``'s training run (from its ``metrics.jsonl``); None without one."""
    validations = [r for r in plots.read_metrics(setup.out / "models" / method) if "val_loss" in r]
    if not validations:
        return None
    return [min(validations, key=lambda r: r["val_loss"])["step"], validations[-1]["step"]]


def evaluate_unit(setup: common.Setup, table: str, method: str, test: SequenceDataset, evals: pathlib.Path,
                  log=print) -> tuple[tuple, dict]:
    """``(per-sequence counts, meta)`` of ``method`` in ``table`` on the test split (trained
    first if needed); computed once into ``evals``, then read back. The counts:
    ``(OccupancyCounts, RetentionCounts at p > 0.1, RetentionCounts at STRICT_RETENTION)``."""
    seed = "none" if method in NOT_LEARNED else setup.out.name
    path = evals / seed / f"table{table}" / method
    key = unit_key(setup, method, test)
    found = load_counts(path, key, len(test)) if key is not None else None
    if found is not None:
        return found
    if table == "I":
        predict, checkpoint, semantic_source, trained = compare_ogm.method_predictor(setup, method, test, log)
        target = "all"
    else:
        trained = common.train_or_restore(setup, method, log)
        predict = trained_predictor(trained.config.model, trained.graphdef, trained.state, test.network_grid)
        checkpoint, semantic_source, target = trained.checkpoint, "annotations", "perceived"
    key = unit_key(setup, method, test)  # (trained now)
    evaluated_from = time.perf_counter()
    counts, _, extra = evaluation.sequence_counts(test, predict, batch_size=setup.base.train.batch_size,
                                                  semantic_source=semantic_source, target=target,
                                                  extra_retention_thresholds=(STRICT_RETENTION,),
                                                  progress=common.ProgressBar(f"evaluate {method} (table {table}, {seed})"))
    per_sequence = (*counts, extra[STRICT_RETENTION])
    meta = {"key": key, "method": method, "table": table, "seed": seed, "checkpoint": checkpoint,
            "train_seconds": trained.seconds if trained is not None else 0.0,
            "train_status": trained.status if trained is not None else "not learned",
            "validation_steps": validation_steps(setup, method) if method not in NOT_LEARNED else None,
            "eval_seconds": time.perf_counter() - evaluated_from}
    if common.is_primary():
        save_counts(path, per_sequence, meta)
    return per_sequence, meta


# ----------------------------------------------------------------------------- statistics


def headline(name: str, counts: tuple):
    """A headline metric (`evaluation.HEADLINES`, or `STRICT_KEY`: dynamic retention at 2.5 s
    with p > `STRICT_RETENTION`) of a unit's counts with any leading axes."""
    if name == STRICT_KEY:
        return metrics.retention(counts[2])[..., metrics.DYNAMIC, -1]
    return evaluation.HEADLINES[name](counts[0], counts[1])


def seed_values(units: dict, table: str, method: str, seeds, name: str) -> np.ndarray:
    """``(S,)`` the metric of each seed (pooled over the test sequences)."""
    return np.asarray([float(headline(name, evaluation.pool(units[table, method, s]))) for s in seeds])


def seed_mean_interval(per_seed: list[tuple], name: str, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval over test sequences of the metric's mean over seeds."""
    statistic = lambda resampled: np.nanmean(np.stack([headline(name, counts) for counts in resampled]), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return metrics.bootstrap_interval(per_seed, statistic, seed=seed)


def compare(units: dict, seeds, c: Comparison) -> dict:
    """The paired difference ``better - worse`` of ``c.metric``: mean over seeds, its 95 % bootstrap
    interval over test sequences (the same resamples for both methods), the seeds that agree."""
    better = [units[c.table, c.better, s] for s in seeds]
    worse = [units[c.table, c.worse, s] for s in seeds]

    def statistic(resampled):
        a, b = resampled
        return np.nanmean(np.stack([headline(c.metric, x) - headline(c.metric, y) for x, y in zip(a, b)]), axis=0)

    with np.errstate(invalid="ignore", divide="ignore"):
        low, high = metrics.bootstrap_interval((better, worse), statistic)
    per_seed = seed_values(units, c.table, c.better, seeds, c.metric) - seed_values(units, c.table, c.worse, seeds, c.metric)
    # Decided only where the test sequences' interval excludes 0 *and* every seed agrees: the
    # interval alone holds the seeds fixed, and seeds differ (a 240-step model may or may not
    # have crossed p = 0.5 yet).
    verdict = ("holds" if low > 0 and np.all(per_seed > 0) else "fails" if high < 0 and np.all(per_seed < 0)
               else "not decided")
    return {"comparison": c, "margin": float(np.nanmean(per_seed)), "ci95": (low, high),
            "seeds_agreeing": int(np.sum(per_seed > 0)), "seeds": len(seeds), "verdict": verdict}


def claim_verdict(results: list[dict]) -> str:
    if any(r["verdict"] == "fails" for r in results):
        return "FAILS"
    return "HOLDS" if all(r["verdict"] == "holds" for r in results) else "NOT DECIDED"


# ----------------------------------------------------------------------------- report


def unit_of(table: str, method: str, seed):
    return (table, method, "none" if method in NOT_LEARNED else f"seed-{seed}")


def table_lines(units: dict, table: str, methods, metric_columns, seeds) -> list[str]:
    header = "| method | " + " | ".join(f"{h} (mean ± std) | 95 % CI" for _, h in metric_columns) + " |"
    lines = [header, "|---|" + "---:|---:|" * len(metric_columns)]
    for method in methods:
        per_seed = [units[unit_of(table, method, s)] for s in seeds]
        cells = []
        for name, _ in metric_columns:
            values = np.asarray([float(headline(name, evaluation.pool(u))) for u in per_seed])
            low, high = seed_mean_interval(per_seed, name)
            std = f"{np.nanstd(values, ddof=1):.3f}" if len(values) > 1 else "-"
            cells += [f"{np.nanmean(values):.3f} ± {std}", f"[{low:.3f}, {high:.3f}]"]
        lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    return lines


def comparison_line(r: dict, bullet: str) -> str:
    """One `compare` result as a report line: the difference, its interval, the seeds, the verdict."""
    c = r["comparison"]
    return (f"{bullet}{LABELS[c.better]} − {LABELS[c.worse]}, {c.metric}: {r['margin']:+.4f} "
            f"[{r['ci95'][0]:+.4f}, {r['ci95'][1]:+.4f}], {r['seeds_agreeing']}/{r['seeds']} seeds agree: {r['verdict']}")


def _sequences(counts: tuple, keep: np.ndarray) -> tuple:
    """A unit's per-sequence counts restricted to the sequences ``keep`` ``(N,)`` bool marks."""
    return tuple(type(part)(*(np.asarray(leaf)[keep] for leaf in part)) for part in counts)


def layout_lines(units: dict, test: SequenceDataset, seeds) -> list[str]:
    """Table I and claim 1 on the test sequences of each scene layout (simulated data; none for
    recorded data): the forecaster's lead over PredRNN v2 depends on where the traffic is (slow
    and queued at junctions, 20+ m/s on highways), so the pooled table is read with its split's mix."""
    layouts = sequence_scene_layouts(test)
    if layouts is None:
        return []
    lines = ["## Table I by scene layout", ""]
    claim_1 = CLAIMS[0][1]
    for layout in SCENE_LAYOUTS:
        keep = layouts == layout
        if not keep.any():
            continue
        subset = {unit: _sequences(counts, keep) for unit, counts in units.items() if unit[0] == "I"}
        keyed = {("I", m, s): subset[unit_of("I", m, s)] for m in TABLE_I for s in seeds}
        lines += [f"### {layout} ({int(keep.sum())} of {len(layouts)} test sequences)", "",
                  *table_lines(subset, "I", TABLE_I, LAYOUT_METRICS, seeds), "",
                  *[comparison_line(compare(keyed, seeds, c), "- ") for c in claim_1], ""]
    return lines


def checkpoint_lines(metas: dict, seeds) -> list[str]:
    """Which validation chose each learned model's checkpoint (lowest validation loss), of the
    run's last (the units' `validation_steps`): a model whose best is its last was still
    improving when its budget ended, so its numbers are a lower bound on what it can do."""
    learned = [m for m in dict.fromkeys(TABLE_I + TABLE_II) if m not in NOT_LEARNED]
    steps = {(meta["method"], meta["seed"]): meta["validation_steps"] for meta in metas.values()}
    lines = ["| method | " + " | ".join(f"seed {s}: best / last step" for s in seeds) + " |",
             "|---|" + "---:|" * len(seeds)]
    at_last = counted = 0
    for method in learned:
        cells = []
        for seed in seeds:
            best_last = steps.get((method, f"seed-{seed}"))
            if best_last is None:
                cells.append("-")
                continue
            cells.append(f"{best_last[0]} / {best_last[1]}")
            at_last, counted = at_last + (best_last[0] == best_last[1]), counted + 1
        lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    return [f"{at_last} of {counted} models had their lowest validation loss at their last validation (still "
            "improving when the budget ended).", "", *lines]


def write_report(setup: common.Setup, out: pathlib.Path, units: dict, metas: dict, seeds, test: SequenceDataset,
                 stage_seconds: dict) -> str:
    keyed = {(t, m, s): units[unit_of(t, m, s)] for t, methods in (("I", TABLE_I), ("II", TABLE_II))
             for m in methods for s in seeds}
    steps = sorted({common.variant(setup, m).train.max_steps for m in TABLE_I + TABLE_II if m not in NOT_LEARNED},
                   key=str)
    capped = sorted({f"{m['method']} ({m['seed']})" for m in metas.values() if m["train_status"] == "time cap reached"})
    lines = [
        f"# Study: the paper's claims on `{setup.config_path}`", "",
        f"Seeds {list(seeds)}; every learned method trained for {', '.join(map(str, steps))} optimiser steps, its "
        f"checkpoint chosen by validation loss; numbers on the **test split** ({len(test)} sequences of "
        f"{len(test.manifest['splits']['test']['scenes'])} scenes that nothing was chosen on). Each cell: the "
        "metric pooled over the test sequences, mean ± std over seeds, and the 95 % bootstrap interval over test "
        "sequences of the seed mean (1,000 resamples). Simulated data: not comparable with the paper's nuScenes numbers.",
        "", f"Time cap fired for: {', '.join(capped)}." if capped else "No training was cut by a time cap.", "",
        "## Claims", "",
    ]
    for title, comparisons in CLAIMS:
        results = [compare(keyed, seeds, c) for c in comparisons]
        lines.append(f"- **{claim_verdict(results)}** — {title}")
        lines += [comparison_line(r, "  - ") for r in results]
    lines += ["", "## Table I (target: every annotated vehicle)", "",
              *table_lines(units, "I", TABLE_I, TABLE_I_METRICS, seeds), "",
              "![Fig. 6](fig6_dynamic_retention.png)", "",
              "## Table II (target: the vehicles perceived in the input)", "",
              *table_lines(units, "II", TABLE_II, TABLE_II_METRICS, seeds), "",
              *layout_lines(units, test, seeds),
              "## Checkpoints chosen on validation", "", *checkpoint_lines(metas, seeds), "",
              "## Wall time per stage", "",
              "A trained model's time is that of its last training run (one resumed from a checkpoint counts the "
              "steps after it only); a unit computed in another run (another `--evals` folder's) keeps that run's "
              "times.", "", "| stage | seconds |", "|---|---:|",
              *[f"| {stage} | {seconds:.0f} |" for stage, seconds in stage_seconds.items()], ""]
    markdown = "\n".join(lines)
    if not common.is_primary():
        return markdown
    out.mkdir(parents=True, exist_ok=True)  # (a study whose units were all made elsewhere wrote nothing here yet)
    (out / "study.md").write_text(markdown)
    curves = {LABELS[m]: [metrics.retention(evaluation.pool(units[unit_of("I", m, s)])[1])[metrics.DYNAMIC] for s in seeds]
              for m in TABLE_I}
    plots.save_retention_curve(out / "fig6_dynamic_retention.png", curves,
                               f"Fig. 6 ({setup.name}, seeds {list(seeds)}; band: min-max over seeds)")
    return markdown


def run(setup: common.Setup, seeds, workers: int = 1, evals: pathlib.Path | None = None, log=print) -> str:
    """Build, train, evaluate (each step resumable) and write the report; returns its markdown.
    The evaluation units go to ``evals`` (default ``<out>/evals``), where any found valid are
    reused (`unit_key`)."""
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds must be distinct seeds, got {list(seeds)}")
    if setup.base.data.source == "sim" and setup.base.data.num_test_scenes < 1:
        raise ConfigError(f"{setup.config_path}: the study reports on a test split; set data.num_test_scenes > 0")
    out = setup.out
    evals = out / "evals" if evals is None else pathlib.Path(evals)
    start = time.perf_counter()
    common.ensure_dataset(setup, log, workers=workers)
    stage_seconds = {f"dataset ({workers} process{'es' if workers > 1 else ''}; 0 if it was built before)":
                     time.perf_counter() - start}
    try:
        test = SequenceDataset(setup.base.dataset_dir, "test")
    except DatasetError as error:  # a dataset built without a test split
        raise ConfigError(f"{setup.base.dataset_dir} has no test split ({error}); rebuild it with data.num_test_scenes > 0") from None
    units, metas = {}, {}
    for done, seed in enumerate(seeds):
        seed_setup = common.seeded(setup, seed)
        for table, methods in (("I", TABLE_I), ("II", TABLE_II)):
            for method in methods:
                unit = unit_of(table, method, seed)
                if unit in units:
                    continue
                units[unit], metas[unit] = evaluate_unit(seed_setup, table, method, test, evals, log)
                meta = metas[unit]
                for stage, seconds in ((f"train {method} ({meta['seed']})", meta["train_seconds"]),
                                       (f"evaluate {method}, table {table} ({meta['seed']})", meta["eval_seconds"])):
                    stage_seconds[stage] = stage_seconds.get(stage, 0.0) + seconds
        markdown = write_report(setup, out, units, metas, seeds[: done + 1], test, stage_seconds)
        log(f"seed {seed} done ({done + 1}/{len(seeds)}); report: {out / 'study.md'}")
    return markdown


def main(argv=None):
    parser = common.experiment_parser("experiments.study", __doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default: 0 1 2)")
    parser.add_argument("--num-workers", type=int, default=common.default_workers(),
                        help="processes building the dataset (default: the cores this process may use, %(default)s)")
    parser.add_argument("--evals", type=pathlib.Path, default=None,
                        help="folder of the evaluation units, read and written (default: <out>/evals); units "
                             "copied there from another run are reused without their models")
    args = parser.parse_args(argv)
    setup = common.setup_from_args(args)
    if args.out is None:
        setup = dataclasses.replace(setup, out=setup.out / "study")
    print(run(setup, args.seeds, workers=args.num_workers, evals=args.evals))
    print(f"report: {setup.out / 'study.md'}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
