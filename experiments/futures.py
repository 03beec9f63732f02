"""Probabilistic futures: are K sampled futures different, does one of them match what happened,
and are the predicted probabilities calibrated? (`dogm_jax.eval.samples`)

    python -m experiments.futures --config experiments/configs/quick.py [--samples 10] [--train-steps 240]

Uses the forecaster trained on all annotated vehicles (``ours_all``, shared with
`experiments.demo` / `compare_ogm`: run after the demo, nothing is trained again; ``--variants``
adds the fixes compared for posterior collapse: ``ours_all_free_bits`` (KL free bits),
``ours_all_kl_warmup`` (KL annealing), ``ours_all_large_latent`` (4x the latent dimensions); see
`experiments.common.variant`) and the baselines of ``--baselines`` (default: persistence, the
filter's forward prediction, PredRNN v2), on the split the tables report on (test where the
dataset has one; checkpoints and the recalibration are chosen on val). Writes into
``<out>/futures/``:

- ``diversity.md`` / ``.json``: per future step, the mean forecast's soft-IoU and IoU@0.5 beside
  the best of K samples', the samples' mean pairwise 1 - IoU, their generalised energy distance
  to the truth and their spread, for all sequences, split by whether the ego is at a junction
  (``at_junction``: lanes of crossing directions within 20 m) and, on the simulated world, by
  the scene's layout (intersections and roundabouts against highways and through roads,
  `dogm_jax.sim.traffic.scene_layout`): where the future branches and where it does not;
- ``calibration.md`` / ``.json``: expected calibration error per step of every method (the
  forecaster's mean forecast and the average of its K samples, each as trained and with the
  BCE's positive weight undone, `dogm_jax.models.losses.unweight_probability`; the mean forecast
  recalibrated with the partial correction ``unweight_probability(q, w')`` whose ``w'`` is
  chosen on val (`choose_recalibration`); the baselines after the paper's post-processing), over
  all cells and over the cells predicted at p >= 0.1;
- ``reliability.png``: the reliability diagrams at t+0.5 s and t+2.5 s.

With ``--seeds 0 1 2`` it does so for the models of each seed (``<out>/seed-<s>/``, where
`experiments.study` trains) and writes ``<out>/futures.md``: each variant's headline numbers
(`headline`) as mean ± std over the seeds.
"""

from __future__ import annotations

import json

import jax
import numpy as np

from dogm_jax.data.build import sequence_scene_layouts
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.errors import ConfigError
from dogm_jax.eval import metrics, samples
from dogm_jax.models.losses import unweight_probability
from dogm_jax.sim.traffic import SCENE_LAYOUTS
from dogm_jax.train.predict import sampled_predictor, trained_predictor
from experiments import common, compare_ogm, plots, study

BASELINES = ("persistence", "filter_forecast", "predrnn")
# The forecaster's probabilities whose calibration is measured: the mean forecast and the average
# of the samples, as trained and with the BCE's positive weight undone (`unweight_probability`).
# The mean forecast recalibrated with the correction chosen on val (`choose_recalibration`).
CALIBRATED = {"mean": "mean forecast", "sample_average": "average of {k} samples",
              "mean_unweighted": "mean forecast, positive weight undone",
              "sample_average_unweighted": "average of {k} samples, positive weight undone",
              "mean_recalibrated": "mean forecast, recalibrated on val (w' = {w:g})"}
STEPS = ("0.5 s", "1.0 s", "1.5 s", "2.0 s", "2.5 s")
# Candidate corrections w' of `unweight_probability(q, w')` (1: none; the BCE's positive weight:
# the full undo) and the ECE the one chosen on val must reach: the issue's goal (0.05) less a
# margin for the difference between val and test.
RECALIBRATION_WEIGHTS = (1.0, 1.1, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 4.0)
TARGET_ECE = 0.05
SELECTION_MARGIN = 0.01


def choose_recalibration(predict, val: SequenceDataset, batch_size: int, pos_weight: float, semantic_source: str) -> dict:
    """On ``val``: the mean forecast's largest per-step ECE and mean soft-IoU after each candidate
    correction ``unweight_probability(q, w')`` (`RECALIBRATION_WEIGHTS` up to ``pos_weight``, and
    ``pos_weight`` itself), and the chosen ``w'`` (`samples.select_recalibration` at ECE <=
    ``TARGET_ECE - SELECTION_MARGIN``). predict: the model's mean-forecast predictor."""
    weights = sorted({w for w in RECALIBRATION_WEIGHTS if w <= pos_weight} | {float(pos_weight)})
    num_steps = len(STEPS)
    calibration = [samples.empty_calibration(num_steps) for _ in weights]
    counts = [metrics.empty_counts(num_steps) for _ in weights]
    for batch in val.batches(batch_size, shuffle=False, drop_remainder=False, semantic_source=semantic_source, target="all"):
        mean, truth = predict(batch)["vehicles"], batch["y"][:, 1:]
        for i, w in enumerate(weights):
            corrected = unweight_probability(mean, w)
            calibration[i] = samples.update_calibration(calibration[i], corrected, truth)
            counts[i] = metrics.update_counts(counts[i], corrected, truth)
    max_ece = [float(np.nanmax(samples.expected_calibration_error(c))) for c in calibration]
    soft_iou = [float(np.mean(metrics.soft_iou(c))) for c in counts]
    chosen = samples.select_recalibration(max_ece, soft_iou, TARGET_ECE - SELECTION_MARGIN)
    return {"weights": weights, "val_max_ece": max_ece, "val_soft_iou": soft_iou, "weight": weights[chosen]}


def forecaster_scores(setup: common.Setup, variant: str, split, num_samples: int, seed: int, log=print) -> dict:
    """A forecaster variant's per-sequence counts and sample-set scores, and the calibration counts
    of its mean forecast and of the average of its samples, over ``split``."""
    trained = common.train_or_restore(setup, variant, log)
    grid = split.network_grid
    mean_predict = trained_predictor(trained.config.model, trained.graphdef, trained.state, grid)
    sample_predict = sampled_predictor(trained.config.model, trained.graphdef, trained.state, grid, num_samples, seed)
    num_steps = len(STEPS)
    mean_counts, unweighted_counts, recalibrated_counts, scores, junction = [], [], [], [], []
    calibration = {kind: samples.empty_calibration(num_steps) for kind in CALIBRATED}
    pos_weight = trained.config.train.pos_weight
    recalibration = choose_recalibration(mean_predict, SequenceDataset(setup.base.dataset_dir, "val"), setup.base.train.batch_size,
                                         pos_weight, trained.config.train.semantic_source)
    progress = common.ProgressBar(f"sample {num_samples} futures")
    done = 0
    for batch in split.batches(setup.base.train.batch_size, shuffle=False, drop_remainder=False,
                               semantic_source=trained.config.train.semantic_source, target="all"):
        truth = batch["y"][:, 1:]
        mean = mean_predict(batch)["vehicles"]
        sampled = sample_predict(batch)["samples"]
        unweighted = unweight_probability(mean, pos_weight)
        recalibrated = unweight_probability(mean, recalibration["weight"])
        mean_counts.append(jax.device_get(metrics.sample_counts(mean, truth)))
        unweighted_counts.append(jax.device_get(metrics.sample_counts(unweighted, truth)))
        recalibrated_counts.append(jax.device_get(metrics.sample_counts(recalibrated, truth)))
        scores.append(jax.device_get(samples.sample_set_scores(sampled, truth)))
        junction.append(np.asarray(batch["at_junction"]).reshape(-1) > 0)
        probabilities = {"mean": mean, "sample_average": sampled.mean(0), "mean_unweighted": unweighted,
                         "sample_average_unweighted": unweight_probability(sampled, pos_weight).mean(0),
                         "mean_recalibrated": recalibrated}
        calibration = {kind: samples.update_calibration(calibration[kind], probabilities[kind], truth) for kind in CALIBRATED}
        done += len(batch["index"])
        progress(done, len(split))
    stack = lambda parts: jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves), *parts)
    return {"trained": trained, "mean_counts": stack(mean_counts), "unweighted_counts": stack(unweighted_counts),
            "recalibrated_counts": stack(recalibrated_counts), "scores": stack(scores),
            "at_junction": np.concatenate(junction), "calibration": calibration, "recalibration": recalibration}


def baseline_calibration(setup: common.Setup, method: str, split, log=print) -> samples.CalibrationCounts:
    """The calibration counts of a baseline (`compare_ogm.METHODS`) over ``split``."""
    predict, _, semantic_source, _ = compare_ogm.method_predictor(setup, method, split, log)
    counts = samples.empty_calibration(len(STEPS))
    progress = common.ProgressBar(f"calibration {method}")
    done = 0
    for batch in split.batches(setup.base.train.batch_size, shuffle=False, drop_remainder=False,
                               semantic_source=semantic_source, target="all"):
        counts = samples.update_calibration(counts, predict(batch)["vehicles"], batch["y"][:, 1:])
        done += len(batch["index"])
        progress(done, len(split))
    return counts


def diversity_rows(result: dict, layouts=None) -> list[dict]:
    """One row per sequence group (all, at a junction, elsewhere, and each `SCENE_LAYOUTS` entry
    where the scene layouts are known: ``layouts``, ``(N,)`` str per sequence of the split, or
    None): the mean forecast's pooled scores beside `samples.summarize_samples`."""
    junction = result["at_junction"]
    groups = [("all", np.ones_like(junction)), ("at a junction", junction), ("elsewhere", ~junction)]
    if layouts is not None:
        groups += [(layout, layouts == layout) for layout in SCENE_LAYOUTS]
    pooled = lambda counts, where: type(counts)(*(np.asarray(leaf)[where].sum(0) for leaf in counts))
    rows = []
    for group, where in groups:
        summary = samples.summarize_samples(result["scores"], where)
        if summary["sequences"]:
            mean = pooled(result["mean_counts"], where)
            summary.update(mean_soft_iou=[float(v) for v in metrics.soft_iou(mean)],
                           mean_iou=[float(v) for v in metrics.iou_at(mean, 0.5)],
                           unweighted_soft_iou=float(np.mean(metrics.soft_iou(pooled(result["unweighted_counts"], where)))),
                           recalibrated_soft_iou=float(np.mean(metrics.soft_iou(pooled(result["recalibrated_counts"], where)))))
        rows.append({"group": group, **summary})
    return rows


def group_ratio(rows: list[dict], key: str, numerator: str, denominator: str) -> float:
    """``key`` at 2.5 s of group ``numerator`` over group ``denominator`` (NaN where either group
    is empty or absent, or the denominator is 0)."""
    by_group = {row["group"]: row for row in rows}
    top, bottom = by_group.get(numerator), by_group.get(denominator)
    if not top or not bottom or not top["sequences"] or not bottom["sequences"] or not bottom[key][-1] > 0:
        return float("nan")
    return top[key][-1] / bottom[key][-1]


def calibration_row(label: str, counts: samples.CalibrationCounts) -> dict:
    predicted, observed, cells = samples.reliability(counts)
    return {"method": label, "ece": samples.expected_calibration_error(counts).tolist(),
            "ece_from_0.1": samples.expected_calibration_error(counts, min_probability=0.1).tolist(),
            "reliability_predicted": predicted.tolist(), "reliability_observed": observed.tolist(),
            "reliability_cells": cells.tolist()}


def _cells(values, fmt=".3f") -> str:
    return " | ".join(common._format(float(v), fmt) for v in values)


def diversity_markdown(rows: list[dict], num_samples: int, title: str) -> str:
    header = "| quantity | " + " | ".join(STEPS) + " |\n|---|" + "---:|" * len(STEPS)
    quantities = [("mean_soft_iou", "mean forecast soft-IoU"), ("best_soft_iou", f"best of {num_samples} soft-IoU"),
                  ("mean_iou", "mean forecast IoU@0.5"), ("best_iou", f"best of {num_samples} IoU@0.5"),
                  ("diversity", "diversity (pairwise 1 - IoU)"), ("energy_distance", "energy distance (1 - IoU)"),
                  ("spread", "spread (std, whole grid)"), ("local_spread", "spread (std, cells with p > 0.1)")]
    lines = [f"### {title}", ""]
    for row in rows:
        lines += [f"**{row['group']}** ({row['sequences']} sequences)", ""]
        if not row["sequences"]:
            lines += ["(none)", ""]
            continue
        lines += [header, *[f"| {label} | {_cells(row[key], '.4f' if 'spread' in key else '.3f')} |"
                            for key, label in quantities], ""]
        gain = (row["best_iou"][-1] - row["mean_iou"][-1]) / max(row["mean_iou"][-1], 1e-12)
        lines += [f"Best of {num_samples} IoU@0.5 at 2.5 s against the mean forecast's: {100 * gain:+.1f} %.", ""]
    for numerator, denominator in (("at a junction", "elsewhere"), SCENE_LAYOUTS):
        ratios = [group_ratio(rows, key, numerator, denominator) for key in ("diversity", "spread", "local_spread")]
        if np.isfinite(ratios).any():
            lines += [f"At 2.5 s, {numerator} over {denominator}: diversity {common._format(ratios[0], '.2f')}, "
                      f"spread {common._format(ratios[1], '.2f')} (whole grid), {common._format(ratios[2], '.2f')} "
                      "(cells with p > 0.1).", ""]
    return "\n".join(lines)


def calibration_markdown(rows: list[dict], title: str) -> str:
    header = "| method | " + " | ".join(STEPS) + " |\n|---|" + "---:|" * len(STEPS)
    lines = [f"### {title}", "", "Expected calibration error, all cells (10 bins):", "", header,
             *[f"| {row['method']} | {_cells(row['ece'])} |" for row in rows], "",
             "Expected calibration error of the cells predicted at p >= 0.1:", "", header,
             *[f"| {row['method']} | {_cells(row['ece_from_0.1'])} |" for row in rows], ""]
    return "\n".join(lines)


VARIANTS = ("ours_all", "ours_all_free_bits", "ours_all_kl_warmup", "ours_all_large_latent")
VARIANT_LABELS = {"ours_all": "Ours (the paper's loss)", "ours_all_free_bits": f"Ours, KL free bits {common.FREE_BITS}",
                  "ours_all_kl_warmup": f"Ours, KL warm-up over {common.KL_WARMUP_STEPS} steps",
                  "ours_all_large_latent": f"Ours, {common.LARGE_LATENT_FACTOR}x latent dimensions"}


def headline(rows: list[dict], calibration: list[dict]) -> dict:
    """The numbers the goals are about, for one variant and seed: at 2.5 s the best-of-K IoU gain
    over the mean forecast (%), the diversity at a junction over elsewhere and the spread at
    intersections and roundabouts over highways, and the largest ECE over the steps (mean
    forecast and sample average, as trained, with the weight undone and recalibrated on val; all
    cells and from p >= 0.1). calibration: the rows of `CALIBRATED`, in its order."""
    every = {row["group"]: row for row in rows}["all"]
    mean, average, mean_unweighted, _, recalibrated = calibration
    return {"mean_iou_2.5s": every["mean_iou"][-1], "best_iou_2.5s": every["best_iou"][-1],
            "best_gain_percent": 100 * (every["best_iou"][-1] - every["mean_iou"][-1]) / max(every["mean_iou"][-1], 1e-12),
            "mean_soft_iou": float(np.mean(every["mean_soft_iou"])), "diversity_2.5s": every["diversity"][-1],
            "energy_distance_2.5s": every["energy_distance"][-1],
            "junction_diversity_ratio": group_ratio(rows, "diversity", "at a junction", "elsewhere"),
            "layout_spread_ratio": group_ratio(rows, "local_spread", *SCENE_LAYOUTS),
            "layout_diversity_ratio": group_ratio(rows, "diversity", *SCENE_LAYOUTS),
            "max_ece_mean": float(np.nanmax(mean["ece"])), "max_ece_from_0.1_mean": float(np.nanmax(mean["ece_from_0.1"])),
            "max_ece_samples": float(np.nanmax(average["ece"])),
            "max_ece_from_0.1_samples": float(np.nanmax(average["ece_from_0.1"])),
            "unweighted_soft_iou": every["unweighted_soft_iou"],
            "max_ece_unweighted": float(np.nanmax(mean_unweighted["ece"])),
            "max_ece_from_0.1_unweighted": float(np.nanmax(mean_unweighted["ece_from_0.1"])),
            "recalibration_weight": recalibrated["weight"], "recalibrated_soft_iou": every["recalibrated_soft_iou"],
            "max_ece_recalibrated": float(np.nanmax(recalibrated["ece"])),
            "max_ece_from_0.1_recalibrated": float(np.nanmax(recalibrated["ece_from_0.1"]))}


def run(setup: common.Setup, num_samples: int = 10, baselines=BASELINES, variants=("ours_all",), seed: int = 0,
        log=print, not_learned: dict | None = None) -> tuple[str, str, dict]:
    """The diversity and calibration tables (markdown) of the forecaster ``variants`` and of
    ``baselines``, and each variant's `headline`. not_learned: a dict the calibration rows of the
    baselines that are not learned go into, and are taken from when there (the same for every
    training seed: pass one dict to the runs of several seeds)."""
    common.ensure_dataset(setup, log)
    split = common.report_split(setup)
    where = f"{setup.name} config, {len(split)} {split.split} sequences"
    layouts = sequence_scene_layouts(split)  # a property of the split: found once for every variant
    diversity_md, calibration, rows_of, headlines, drawn = [], [], {}, {}, []
    for variant in variants:
        result = forecaster_scores(setup, variant, split, num_samples, seed, log)
        label = VARIANT_LABELS.get(variant, variant)
        rows_of[variant] = diversity_rows(result, layouts)
        diversity_md.append(diversity_markdown(rows_of[variant], num_samples,
                                               f"Sampled futures: {label} ({where}, model {result['trained'].checkpoint})"))
        weight = result["recalibration"]["weight"]
        mine = [calibration_row(f"{label}, {name.format(k=num_samples, w=weight)}", result["calibration"][kind])
                for kind, name in CALIBRATED.items()]
        mine[-1].update(result["recalibration"])  # the candidates' val scores and the chosen weight
        headlines[variant] = headline(rows_of[variant], mine)
        calibration += mine
        if variant == variants[0]:  # its mean forecast's curves (the samples' averages lie on them)
            drawn += [row for kind, row in zip(CALIBRATED, mine) if kind.startswith("mean")]
    not_learned = {} if not_learned is None else not_learned
    for method in baselines:
        row = not_learned.get(method)
        if row is None:
            row = calibration_row(compare_ogm.LABELS[method], baseline_calibration(setup, method, split, log))
            if method in study.NOT_LEARNED:  # the same for every training seed
                not_learned[method] = row
        calibration.append(row)
        drawn.append(row)
    diversity_md = "\n".join(diversity_md)
    calibration_md = calibration_markdown(calibration, f"Calibration ({where})")
    out = setup.out / "futures"
    if common.is_primary():
        out.mkdir(parents=True, exist_ok=True)
        (out / "diversity.md").write_text(diversity_md)
        (out / "diversity.json").write_text(json.dumps({"rows": rows_of, "headlines": headlines}, indent=1))
        (out / "calibration.md").write_text(calibration_md)
        (out / "calibration.json").write_text(json.dumps(calibration, indent=1))
        plots.save_reliability_diagram(out / "reliability.png", drawn, steps=(0, len(STEPS) - 1),
                                       step_labels=STEPS, title=f"Reliability ({setup.name} config, {split.split})")
    return diversity_md, calibration_md, headlines


HEADLINE_COLUMNS = [("mean_soft_iou", "mean forecast soft-IoU", ".3f"), ("mean_iou_2.5s", "mean IoU@0.5 @2.5 s", ".3f"),
                    ("best_iou_2.5s", "best-of-K IoU@0.5 @2.5 s", ".3f"), ("best_gain_percent", "gain %", ".1f"),
                    ("diversity_2.5s", "diversity @2.5 s", ".3f"), ("energy_distance_2.5s", "energy distance @2.5 s", ".3f"),
                    ("junction_diversity_ratio", "diversity junction / elsewhere", ".2f"),
                    ("layout_spread_ratio", "spread p>0.1 intersection / highway", ".2f"),
                    ("layout_diversity_ratio", "diversity intersection / highway", ".2f"),
                    ("max_ece_mean", "max ECE (mean)", ".4f"), ("max_ece_from_0.1_mean", "max ECE p>=0.1 (mean)", ".3f"),
                    ("max_ece_samples", "max ECE (samples)", ".4f"),
                    ("max_ece_from_0.1_samples", "max ECE p>=0.1 (samples)", ".3f"),
                    ("unweighted_soft_iou", "soft-IoU, weight undone", ".3f"),
                    ("max_ece_unweighted", "max ECE, weight undone", ".4f"),
                    ("max_ece_from_0.1_unweighted", "max ECE p>=0.1, weight undone", ".3f"),
                    ("recalibration_weight", "w' chosen on val", ".2f"), ("recalibrated_soft_iou", "soft-IoU, recalibrated", ".3f"),
                    ("max_ece_recalibrated", "max ECE, recalibrated", ".4f"),
                    ("max_ece_from_0.1_recalibrated", "max ECE p>=0.1, recalibrated", ".3f")]


def seeds_markdown(per_seed: dict[int, dict], num_samples: int, title: str) -> str:
    """Each variant's `headline` numbers: mean ± std over the seeds (NaN seeds left out)."""
    seeds = sorted(per_seed)
    variants = list(per_seed[seeds[0]])
    header = "| variant | " + " | ".join(h for _, h, _ in HEADLINE_COLUMNS) + " |"
    lines = [f"### {title}", "", f"K = {num_samples} samples; mean ± std over seeds {', '.join(map(str, seeds))}.", "",
             header, "|---|" + "---:|" * len(HEADLINE_COLUMNS)]
    for variant in variants:
        cells = []
        for key, _, fmt in HEADLINE_COLUMNS:
            values = np.asarray([per_seed[s][variant][key] for s in seeds], np.float64)
            values = values[np.isfinite(values)]
            cells.append(f"{format(values.mean(), fmt)} ± {format(values.std(), fmt)}" if len(values) else "n/a")
        lines.append(f"| {VARIANT_LABELS.get(variant, variant)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = common.experiment_parser("experiments.futures", __doc__)
    parser.add_argument("--samples", type=int, default=10, help="sampled futures per sequence (K)")
    parser.add_argument("--variants", nargs="+", default=["ours_all"], choices=VARIANTS)
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="training seeds: the models of <out>/seed-<s>/ (the study's); default: <out>'s own (the demo's)")
    parser.add_argument("--baselines", nargs="*", default=list(BASELINES), choices=[m for m in compare_ogm.METHODS
                                                                                  if not m.startswith("ours")])
    args = parser.parse_args(argv)
    if args.samples < 1:
        raise ConfigError(f"--samples must be >= 1, got {args.samples}")
    if args.seeds is not None and len(set(args.seeds)) != len(args.seeds):
        raise ConfigError(f"--seeds must be distinct, got {args.seeds}")
    setup = common.setup_from_args(args)
    common.ensure_dataset(setup, workers=common.default_workers())
    if args.seeds is None:
        diversity_md, calibration_md, _ = run(setup, args.samples, args.baselines, args.variants)
        print(diversity_md)
        print(calibration_md)
        print(f"tables and the reliability diagram in {setup.out / 'futures'}")
        return
    per_seed, not_learned = {}, {}
    for seed in args.seeds:
        _, _, per_seed[seed] = run(common.seeded(setup, seed), args.samples, args.baselines, args.variants,
                                   not_learned=not_learned)
    markdown = seeds_markdown(per_seed, args.samples, f"Sampled futures and calibration over seeds ({setup.name} config)")
    if common.is_primary():
        (setup.out / "futures.md").write_text(markdown)
    print(markdown)
    print(f"per seed: {setup.out}/seed-<s>/futures/; over seeds: {setup.out / 'futures.md'}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
