"""The paper's Table I and Fig. 6 (the retention curve): the forecaster against OGM-prediction baselines.

    python -m experiments.compare_ogm --config experiments/configs/quick.py [--train-seconds 300 | --train-steps 200]

Methods (all evaluated on every annotated vehicle, ``target="all"``, as in the paper's
comparison): persistence and the DOGM filter's forward prediction (not learned); PredRNN v2,
TAAConvLSTM and LMC-Memory (trained OGM -> OGM on the filter's future DOGM, then post-processed into vehicles:
`dogm_jax.eval.postprocess`); the forecaster with simulated-detector semantics and with
annotation semantics (trained on all annotated vehicles). Writes into
``<out>/compare_ogm/``: ``table1.md`` / ``table1.csv`` (soft-IoU over the 2.5 s horizon,
retention of dynamic and static vehicles at 2.5 s, IoU and PR-AUC; per-step values in the CSV)
and ``fig6_dynamic_retention.png`` (dynamic retention per future step).
"""

from __future__ import annotations

from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval import evaluate as evaluation
from dogm_jax.train.predict import trained_predictor
from experiments import common, plots

METHODS = ("persistence", "filter_forecast", "predrnn", "taa_convlstm", "lmc_memory", "ours_detector_all", "ours_all")
LABELS = {
    "persistence": "Persistence (last DOGM held)",
    "filter_forecast": "DOGM filter forward prediction",
    "predrnn": "PredRNN v2",
    "taa_convlstm": "TAAConvLSTM",
    "lmc_memory": "LMC-Memory",
    "ours_detector_all": "Ours (simulated-detector semantics)",
    "ours_all": "Ours (annotation semantics)",
}
COLUMNS = [
    ("method", "method", ""),
    ("soft_iou_mean", "soft-IoU (0.5-2.5 s)", ".3f"),
    ("soft_iou_mean_ci95", "95 % CI (bootstrap over sequences)", ".3f"),
    ("retention_dynamic_at_2.5s", "dynamic retained @2.5 s", ".3f"),
    ("retention_static_at_2.5s", "static retained @2.5 s", ".3f"),
    ("iou_mean", "IoU@0.5", ".3f"),
    ("pr_auc_mean", "PR-AUC", ".3f"),
]


def method_predictor(setup: common.Setup, method: str, dataset: SequenceDataset, log=print):
    """``(predict, checkpoint, semantic_source, trained)`` of one method of `METHODS` (trained
    first if needed; ``trained`` is None for the methods that are not learned)."""
    if method == "persistence":
        return evaluation.persistence_predictor(dataset.network_grid), "none (not learned)", "annotations", None
    if method == "filter_forecast":
        predict = evaluation.filter_forecast_predictor(dataset, evaluation.build_config_of(dataset))
        return predict, "none (the dataset's filter, rerun)", "annotations", None
    trained = common.train_or_restore(setup, method, log)
    predict = trained_predictor(trained.config.model, trained.graphdef, trained.state, dataset.network_grid)
    return predict, trained.checkpoint, trained.config.train.semantic_source, trained


def method_row(setup: common.Setup, method: str, split: SequenceDataset, log=print) -> dict:
    """Evaluate one method of `METHODS` on ``split`` (training it first if needed)."""
    predict, checkpoint, semantic_source, _ = method_predictor(setup, method, split, log)
    return common.evaluate_row(LABELS[method], predict, split, semantic_source=semantic_source, target="all",
                               batch_size=setup.base.train.batch_size, provenance=common.provenance(setup, checkpoint, split))


def run(setup: common.Setup, methods=METHODS, log=print) -> tuple[list[dict], str]:
    """Rows and markdown of Table I for ``methods``; writes the tables and Fig. 6."""
    common.ensure_dataset(setup, log)
    split = common.report_split(setup)
    rows = [method_row(setup, method, split, log) for method in methods]
    out = setup.out / "compare_ogm"
    title = f"Table I on the simulated world ({setup.name} config, {len(split)} {split.split} sequences)"
    markdown = common.write_tables(out, "table1", rows, COLUMNS, title)
    if common.is_primary():
        plots.save_retention_curve(out / "fig6_dynamic_retention.png", {row["method"]: row["retention_dynamic"] for row in rows},
                                   f"Fig. 6 ({setup.name} config, simulated world)")
    return rows, markdown


def main(argv=None):
    parser = common.experiment_parser("experiments.compare_ogm", __doc__)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    args = parser.parse_args(argv)
    setup = common.setup_from_args(args)
    _, markdown = run(setup, args.methods)
    print(markdown)
    print(f"tables and Fig. 6 in {setup.out / 'compare_ogm'}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
