"""The experiment scripts end to end at a tiny size: Table I, Table II, Fig. 4, Fig. 5 and the
demo report are written, with provenance, and trained models are reused, not retrained."""

import csv
import json

import pytest
from conftest import TINY
from test_train import TINY_MODEL

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.errors import ConfigError
from dogm_jax.models.ogm import OGMConfig
from experiments import ablation, common, compare_ogm, demo, figures


@pytest.fixture
def tiny_setup(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    base = ExperimentConfig(data=TINY, model=TINY_MODEL,
                            train=TrainConfig(batch_size=2, epochs=1, learning_rate=1e-3, log_every_steps=1,
                                              checkpoint_every_steps=100),
                            dataset_dir=str(root))
    ogm = lambda kind: OGMConfig(kind=kind, grid_size=32, patch=4, hidden=8, num_layers=1, kernel=3, heads=2, attention_window=2)
    return common.Setup("tests/test_experiments.py (tiny)", base, ogm, tmp_path / "experiments")


def test_compare_ablation_figures_and_report(tiny_setup):
    log = []
    rows, table1 = compare_ogm.run(tiny_setup, log=log.append)
    assert [r["method"] for r in rows] == [compare_ogm.LABELS[m] for m in compare_ogm.METHODS]
    for row in rows:
        assert 0.0 <= row["soft_iou_mean"] <= 1.0 and len(row["retention_dynamic"]) == 5
        assert row["sequences"] == 1 and row["config"] == tiny_setup.config_path
    out = tiny_setup.out / "compare_ogm"
    assert (out / "fig4_dynamic_retention.png").stat().st_size > 10_000
    with open(out / "table1.csv") as f:
        saved = list(csv.DictReader(f))
    assert [r["method"] for r in saved] == [r["method"] for r in rows]
    assert float(saved[0]["soft_iou_mean"]) == pytest.approx(rows[0]["soft_iou_mean"])
    assert json.loads(saved[0]["soft_iou"]) == pytest.approx(rows[0]["soft_iou"])
    # The markdown names every row's checkpoint: learned ones point at their training run.
    assert "models/predrnn/checkpoints" in table1 and "none (not learned)" in table1
    trained_lines = sum("training " in line for line in log)
    assert trained_lines == 4  # predrnn, taa_convlstm, ours_detector_all, ours_all

    rows2, table2 = ablation.run(tiny_setup, log=log.append)
    assert [r["method"] for r in rows2] == list(ablation.LABELS.values())
    assert (tiny_setup.out / "ablation" / "table2.csv").is_file() and "IoU@0.5" in table2
    # Variants differ: the ablation switches reach the model.
    assert len({round(r["pr_auc_mean"], 6) for r in rows2}) > 1

    paths = figures.run(tiny_setup, [0], samples=2, log=log.append)
    assert paths[0].stat().st_size > 10_000
    with pytest.raises(ConfigError, match="not a validation sequence"):
        figures.run(tiny_setup, [5], log=log.append)
    # Rerunning reuses every trained model.
    before = sum("training " in line for line in log)
    compare_ogm.run(tiny_setup, methods=("ours_all",), log=log.append)
    assert sum("training " in line for line in log) == before

    report = demo.report(tiny_setup, table1, paths, {"stage": 1.0})
    text = report.read_text()
    assert "Table I" in text and "fig4_dynamic_retention.png" in text and "fig5_seq0.png" in text


def test_setup_reads_the_config_files_and_rejects_bad_budgets():
    setup = common.load_setup("experiments/configs/quick.py", train_seconds=120)
    assert setup.base.train.max_seconds == 120.0 and setup.name == "quick"
    assert common.variant(setup, "dogm").model.use_map is False
    assert common.variant(setup, "predrnn").model.grid_size == setup.base.model.grid_size
    assert common.variant(setup, "ours_detector_all").train.semantic_source == "detector"
    by_steps = common.load_setup("experiments/configs/quick.py", train_steps=50)
    assert by_steps.base.train.max_steps == 50 and by_steps.base.train.max_seconds is None
    with pytest.raises(ConfigError, match="train-steps"):
        common.load_setup("experiments/configs/quick.py", train_steps=0)
    with pytest.raises(ConfigError, match="train-seconds"):
        common.load_setup("experiments/configs/quick.py", train_seconds=0)
    with pytest.raises(ConfigError, match="not found"):
        common.load_setup("experiments/configs/missing.py")
    with pytest.raises(ValueError, match="unknown variant"):
        common.variant(setup, "transformer")
