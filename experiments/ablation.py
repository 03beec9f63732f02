"""The paper's Table II: what the map and the semantics add (DOGM, +Map, +Semantics, +both).

    python -m experiments.ablation --config experiments/configs/quick.py [--train-seconds 300 | --train-steps 200]

Four forecasters, identical but for their inputs, trained and evaluated on the vehicles
perceived in the input (the dataset's default target) with annotation semantics. Writes
``<out>/ablation/table2.md`` / ``table2.csv``: IoU at 0.5 and PR-AUC averaged over the five
future steps (per-step values and the soft-IoU in the CSV).
"""

from __future__ import annotations

from dogm_jax.train.predict import trained_predictor
from experiments import common

VARIANTS = ("dogm", "dogm_map", "dogm_semantics", "ours")
LABELS = {"dogm": "DOGM", "dogm_map": "DOGM + Map", "dogm_semantics": "DOGM + Semantics", "ours": "DOGM + Map + Semantics"}
COLUMNS = [("method", "input", ""), ("iou_mean", "IoU@0.5", ".3f"), ("iou_mean_ci95", "95 % CI", ".3f"),
           ("pr_auc_mean", "PR-AUC", ".3f"), ("pr_auc_mean_ci95", "95 % CI", ".3f"),
           ("soft_iou_mean", "soft-IoU", ".3f")]


def run(setup: common.Setup, variants=VARIANTS, log=print) -> tuple[list[dict], str]:
    common.ensure_dataset(setup, log)
    split = common.report_split(setup)
    rows = []
    for name in variants:
        trained = common.train_or_restore(setup, name, log)
        predict = trained_predictor(trained.config.model, trained.graphdef, trained.state, split.network_grid)
        rows.append(common.evaluate_row(LABELS[name], predict, split, semantic_source="annotations", target="perceived",
                                        batch_size=setup.base.train.batch_size,
                                        provenance=common.provenance(setup, trained.checkpoint, split)))
    title = f"Table II on the simulated world ({setup.name} config, {len(split)} {split.split} sequences)"
    return rows, common.write_tables(setup.out / "ablation", "table2", rows, COLUMNS, title)


def main(argv=None):
    setup = common.setup_from_args(common.experiment_parser("experiments.ablation", __doc__).parse_args(argv))
    _, markdown = run(setup)
    print(markdown)
    print(f"tables in {setup.out / 'ablation'}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
