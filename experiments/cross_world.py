"""Which built-in world generalises: train the forecaster on each world, evaluate on both.

    python -m experiments.cross_world [--world sumo=experiments/configs/quick.py]
        [--world highway-env=experiments/configs/quick_highway_env.py] [--seeds 0 1 2] [--train-steps 480] [--out DIR]

For every world (a config file: its dataset, model and training) and every seed, the paper's
model ("ours": DOGM + map + annotation semantics, perceived-vehicle targets) is trained for the
same number of steps on that world's train split, and its last checkpoint (no selection on any
validation split) is evaluated on every world's validation split. Writes
``<out>/cross_world.md`` / ``.csv``: soft-IoU, IoU@0.5 and PR-AUC (means over the 5 future
steps), each the mean over seeds with a 95 % t-interval, and the gap between a model's own world
and the other. The traffic statistics of every world's validation split go beside it.
"""

from __future__ import annotations

import argparse
import csv
import pathlib

import numpy as np

from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval.traffic_stats import dataset_step_s, markdown_table, traffic_statistics
from dogm_jax.train.predict import trained_predictor
from experiments import common

DEFAULT_WORLDS = ("sumo=experiments/configs/quick.py", "highway-env=experiments/configs/quick_highway_env.py")
METRICS = (("soft_iou_mean", "soft-IoU"), ("iou_mean", "IoU@0.5"), ("pr_auc_mean", "PR-AUC"))
# Two-sided 95 % Student-t quantiles by degrees of freedom (n - 1).
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def seed_interval(values) -> tuple[float, float]:
    """``(mean, half-width)`` of the 95 % t-interval over seeds (half-width NaN for one seed)."""
    values = np.asarray(values, np.float64)
    if len(values) < 2:
        return float(values.mean()), float("nan")
    t = _T95.get(len(values) - 1, 1.96)
    return float(values.mean()), float(t * values.std(ddof=1) / np.sqrt(len(values)))


def parse_worlds(specs) -> dict[str, str]:
    worlds = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--world wants NAME=CONFIG_FILE, got {spec!r}")
        worlds[name] = path
    return worlds


def run(setups: dict[str, common.Setup], seeds, out: pathlib.Path, log=print) -> str:
    """Train every world's model for every seed (resumable), evaluate on every world; the report's markdown."""
    vals = {}
    for name, setup in setups.items():
        common.ensure_dataset(setup, log)
        vals[name] = SequenceDataset(setup.base.dataset_dir, "val")
    traffic = {name: traffic_statistics(val, dataset_step_s(val)).summary() for name, val in vals.items()}
    scores = {}  # (train world, eval world) -> metric -> per-seed values
    markdown = ""
    for done, seed in enumerate(seeds):  # seed-major: the report after each seed is balanced
        for train_world, setup in setups.items():
            seeded = common.seeded(setup, seed)
            # The last checkpoint of the fixed step budget: nothing is chosen on a split it is scored on.
            trained = common.train_or_restore(seeded, "ours", log, which="latest")
            for eval_world, val in vals.items():
                predict = trained_predictor(trained.config.model, trained.graphdef, trained.state, val.network_grid)
                row = common.evaluate_row(f"{train_world} -> {eval_world}", predict, val, semantic_source="annotations",
                                          target="perceived", batch_size=setup.base.train.batch_size,
                                          provenance=common.provenance(seeded, trained.checkpoint, val))
                cell = scores.setdefault((train_world, eval_world), {key: [] for key, _ in METRICS})
                for key, _ in METRICS:
                    cell[key].append(row[key])
        steps = {setup.base.train.max_steps for setup in setups.values()}
        markdown = write_report(out, scores, vals, traffic, seeds[: done + 1], steps.pop() if len(steps) == 1 else None)
        log(f"seed {seed} done; report in {out / 'cross_world.md'}")
    return markdown


def write_report(out: pathlib.Path, scores: dict, vals: dict, traffic: dict, seeds, train_steps: int | None) -> str:
    fmt = lambda m, h, sign="": f"{m:{sign}.3f} ± {h:.3f}" if h == h else f"{m:{sign}.3f}"
    names = list(vals)
    lines = [f"### Cross-world: trained on a world's train split ({train_steps} steps), evaluated on each validation split",
             "", f"Mean over seeds {list(seeds)} ± the 95 % t-interval half-width; validation sequences: "
             + ", ".join(f"{n} {len(vals[n])}" for n in names) + ".", "",
             "| trained on | evaluated on | " + " | ".join(label for _, label in METRICS) + " |",
             "|---|---|" + "---:|" * len(METRICS)]
    rows = []
    for (train_world, eval_world), cell in scores.items():
        stats = {key: seed_interval(cell[key]) for key, _ in METRICS}
        lines.append(f"| {train_world} | {eval_world} | " + " | ".join(fmt(*stats[key]) for key, _ in METRICS) + " |")
        rows.append({"train_world": train_world, "eval_world": eval_world, "seeds": len(cell[METRICS[0][0]]),
                     **{f"{key}_seeds": " ".join(f"{v:.4f}" for v in cell[key]) for key, _ in METRICS},
                     **{key: stats[key][0] for key, _ in METRICS}, **{f"{key}_ci95_half": stats[key][1] for key, _ in METRICS}})
    lines += ["", "Gap (own world minus the other world), soft-IoU / IoU@0.5 / PR-AUC:", ""]
    for train_world in names:
        for other in names:
            if other != train_world and (train_world, train_world) in scores and (train_world, other) in scores:
                gaps = [np.mean(scores[(train_world, train_world)][key]) - np.mean(scores[(train_world, other)][key]) for key, _ in METRICS]
                lines.append(f"- trained on {train_world}: own {train_world} minus {other}: " + " / ".join(f"{g:+.3f}" for g in gaps))
    lines += ["", "On each validation split, the model trained on that world minus the one trained on the other, "
              "paired by seed (soft-IoU / IoU@0.5 / PR-AUC, mean ± 95 % t half-width):", ""]
    for eval_world in names:
        for other in names:
            if other != eval_world and (eval_world, eval_world) in scores and (other, eval_world) in scores:
                diffs = [seed_interval(np.subtract(scores[(eval_world, eval_world)][key], scores[(other, eval_world)][key]))
                         for key, _ in METRICS]
                lines.append(f"- on {eval_world}: trained on {eval_world} minus trained on {other}: "
                             + " / ".join(fmt(*d, sign="+") for d in diffs))
    lines += ["", "Traffic statistics of the validation splits:", "", markdown_table(traffic)]
    markdown = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "cross_world.md").write_text(markdown)
    with open(out / "cross_world.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return markdown


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.cross_world", description=__doc__.replace("``", ""),
                                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", action="append", default=None, metavar="NAME=CONFIG", help="a world and its config (repeatable)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--train-steps", type=int, default=480, help="training steps per model (default: %(default)s)")
    p.add_argument("--out", default="out/experiments/cross_world")
    args = p.parse_args(argv)
    common.use_compilation_cache()
    out = pathlib.Path(args.out)
    setups = {name: common.load_setup(path, out / name, train_steps=args.train_steps)
              for name, path in parse_worlds(args.world or DEFAULT_WORLDS).items()}
    print(run(setups, args.seeds, out))


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
