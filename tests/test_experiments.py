"""The experiment scripts end to end at a tiny size: the study over 2 seeds (resumed, a damaged
unit recomputed), Table I, Table II, Fig. 4 and Fig. 6 and the demo report are written, with
provenance, and trained models are reused, not retrained."""

import csv
import dataclasses
import json
import os
import shutil
import signal

import numpy as np
import pytest
from conftest import TINY
from test_train import TINY_MODEL

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.errors import ConfigError, TrainingStopped
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.sim.traffic import SCENE_LAYOUTS
from experiments import ablation, common, compare_ogm, demo, figures, futures, postprocess_figure, study


@pytest.fixture
def tiny_setup(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    base = ExperimentConfig(data=TINY, model=TINY_MODEL,
                            train=TrainConfig(batch_size=2, epochs=1, learning_rate=1e-3, log_every_steps=1,
                                              checkpoint_every_steps=100),
                            dataset_dir=str(root))
    ogm = lambda kind: OGMConfig(kind=kind, grid_size=32, patch=4, hidden=8, num_layers=1, kernel=3, heads=2, attention_window=2,
                                 memory_slots=4, memory_dim=8)
    return common.Setup("tests/test_experiments.py (tiny)", base, ogm, tmp_path / "experiments")


@pytest.mark.slow
def test_study_then_tables_figures_and_report(tiny_setup, tmp_path):
    # The study at 2 seeds trains every learned method of Tables I and II per seed and scores
    # them on the test split; the single-seed scripts then reuse seed 0's models.
    log = []
    markdown = study.run(tiny_setup, [0, 1], log=log.append)
    learned = [m for m in study.TABLE_I + study.TABLE_II if m not in study.NOT_LEARNED]
    assert sum("training " in line for line in log) == 2 * len(learned)
    for title, _ in study.CLAIMS:
        assert title in markdown
    verdicts = [line for line in markdown.splitlines() if line.startswith("- **")]
    assert len(verdicts) == len(study.CLAIMS) and all(v.split("**")[1] in ("HOLDS", "FAILS", "NOT DECIDED") for v in verdicts)
    assert "test split** (1 sequences" in markdown and "No training was cut by a time cap." in markdown
    # One validation per model (1 epoch): each model's best is its last, which the report says.
    assert f"{2 * len(learned)} of {2 * len(learned)} models had their lowest validation loss at their last" in markdown
    assert "| PredRNN v2 | 1 / 1 | 1 / 1 |" in markdown
    assert (tiny_setup.out / "fig6_dynamic_retention.png").stat().st_size > 10_000
    units = sorted(p.relative_to(tiny_setup.out / "evals") for p in (tiny_setup.out / "evals").rglob("*.json"))
    assert len(units) == 2 + 2 * len(learned)  # the methods that are not learned once, not per seed
    # Resuming: nothing is retrained or re-evaluated, and the report is the same (but for the
    # wall times: a recomputed unit takes its own).
    numbers = lambda text: text.split("## Wall time per stage")[0]
    written = lambda: {p: p.stat().st_mtime_ns for p in (tiny_setup.out / "evals").rglob("*.json")}
    before = written()
    log.clear()
    assert numbers(study.run(tiny_setup, [0, 1], log=log.append)) == numbers(markdown)
    assert not any("training " in line for line in log) and written() == before
    # A damaged unit is recomputed (and only it).
    damaged = tiny_setup.out / "evals" / "seed-1" / "tableII" / "dogm.npz"
    damaged.write_bytes(b"broken")
    assert numbers(study.run(tiny_setup, [0, 1], log=log.append)) == numbers(markdown)
    assert not any("training " in line for line in log)
    assert [p for p, t in written().items() if t != before[p]] == [damaged.with_suffix(".json")]
    with pytest.raises(ConfigError, match="distinct"):
        study.run(tiny_setup, [0, 0])
    # The units are their own record: copied to another run's --evals (another session, with the
    # same dataset but none of the models), they are reused, not retrained, and give the same
    # report, checkpoint table included.
    elsewhere = dataclasses.replace(tiny_setup, out=tmp_path / "another-session")
    copied = tmp_path / "committed-units"
    shutil.copytree(tiny_setup.out / "evals", copied)
    log.clear()
    assert numbers(study.run(elsewhere, [0, 1], evals=copied, log=log.append)) == numbers(markdown)
    assert not any("training " in line for line in log) and not any(elsewhere.out.rglob("trained.json"))

    seed0 = common.seeded(tiny_setup, 0)
    log.clear()
    rows, table1 = compare_ogm.run(seed0, log=log.append)
    assert not any("training " in line for line in log)  # seed 0's models, reused
    assert [r["method"] for r in rows] == [compare_ogm.LABELS[m] for m in compare_ogm.METHODS]
    for row in rows:
        assert 0.0 <= row["soft_iou_mean"] <= 1.0 and len(row["retention_dynamic"]) == 5
        assert row["sequences"] == 1 and row["config"] == tiny_setup.config_path and "(test, 1 sequences)" in row["dataset"]
    out = seed0.out / "compare_ogm"
    assert (out / "fig6_dynamic_retention.png").stat().st_size > 10_000
    with open(out / "table1.csv") as f:
        saved = list(csv.DictReader(f))
    assert [r["method"] for r in saved] == [r["method"] for r in rows]
    assert float(saved[0]["soft_iou_mean"]) == pytest.approx(rows[0]["soft_iou_mean"])
    assert json.loads(saved[0]["soft_iou"]) == pytest.approx(rows[0]["soft_iou"])
    # The markdown names every row's checkpoint: learned ones point at their training run.
    assert "models/predrnn/checkpoints" in table1 and "none (not learned)" in table1
    # The study's unit of the same model on the same split holds the same numbers.
    unit = np.load(tiny_setup.out / "evals" / "seed-0" / "tableI" / "ours_all.npz")
    ours = rows[compare_ogm.METHODS.index("ours_all")]
    np.testing.assert_allclose(unit["occupancy.soft_intersection"].sum(0) / unit["occupancy.soft_union"].sum(0),
                               ours["soft_iou"], rtol=1e-5)

    rows2, table2 = ablation.run(seed0, log=log.append)
    assert [r["method"] for r in rows2] == list(ablation.LABELS.values())
    assert (seed0.out / "ablation" / "table2.csv").is_file() and "IoU@0.5" in table2
    # Variants differ: the ablation switches reach the model.
    assert len({round(r["pr_auc_mean"], 6) for r in rows2}) > 1

    paths = figures.run(seed0, [0], samples=2, log=log.append)
    assert paths[0].stat().st_size > 10_000
    with pytest.raises(ConfigError, match="not a test sequence"):
        figures.run(seed0, [5], log=log.append)
    assert not any("training " in line for line in log)

    diversity, calibration, headlines = futures.run(seed0, num_samples=3, log=log.append)
    assert not any("training " in line for line in log)
    assert "best of 3 IoU@0.5" in diversity and "(1 sequences)" in diversity and "PredRNN v2" in calibration
    saved_rows = json.loads((seed0.out / "futures" / "calibration.json").read_text())
    recalibration = saved_rows[len(futures.CALIBRATED) - 1]
    # The recalibration was chosen on val among the candidates, up to the full undo (pos_weight 5).
    assert recalibration["weights"][0] == 1.0 and recalibration["weights"][-1] == 5.0
    assert recalibration["weight"] in recalibration["weights"] and len(recalibration["val_max_ece"]) == len(recalibration["weights"])
    assert headlines["ours_all"]["recalibration_weight"] == recalibration["weight"]
    ours = [f"Ours (the paper's loss), {name.format(k=3, w=recalibration['weight'])}" for name in futures.CALIBRATED.values()]
    assert [r["method"] for r in saved_rows] == ours + [compare_ogm.LABELS[m] for m in futures.BASELINES]
    # The test sequence's scene layout is known (a simulated dataset): it is one of the groups.
    assert sum(f"**{layout}** (1 sequences)" in diversity for layout in SCENE_LAYOUTS) == 1
    assert all(0.0 <= e <= 1.0 for r in saved_rows for e in r["ece"])
    assert (seed0.out / "futures" / "reliability.png").stat().st_size > 10_000
    assert 0.0 <= headlines["ours_all"]["best_iou_2.5s"] <= 1.0
    assert "± " in futures.seeds_markdown({0: headlines, 1: headlines}, 3, "t")

    fig5 = postprocess_figure.run(seed0, "predrnn", step=2, log=log.append)
    assert fig5.stat().st_size > 10_000 and not any("training " in line for line in log)
    with pytest.raises(ConfigError, match="step"):
        postprocess_figure.run(seed0, step=6)

    report = demo.report(seed0, table1, paths, {"stage": 1.0})
    text = report.read_text()
    assert "Table I" in text and "fig6_dynamic_retention.png" in text and "fig4_seq0.png" in text
    assert "Scene layouts of the" in text and "intersection / roundabout" in text  # the mix a table is read with


def test_setup_reads_the_config_files_and_rejects_bad_budgets():
    setup = common.load_setup("experiments/configs/quick.py", train_seconds=120)
    assert setup.base.train.max_seconds == 120.0 and setup.name == "quick"
    assert setup.base.train.max_steps is None and setup.base.train.epochs == 60  # by steps: 60 epochs of 8
    assert common.load_setup("experiments/configs/medium.py").base.data.num_test_scenes == 40
    # The demo's: the quick experiment on five times the training scenes, every learned method mirrored.
    demo_setup = common.load_setup(str(demo.DEMO_CONFIG))
    assert demo_setup.config_path == str(demo.DEMO_CONFIG)
    # (the filter of the README's demo figures: without the edge velocity, the vacancy's arrival gate
    # off and the motion memory at 0.5 s)
    from experiments.configs import quick
    assert demo_setup.base.data == dataclasses.replace(setup.base.data, name="demo", num_train_scenes=120,
                                                       filter=setup.base.data.filter.replace(**quick.FILTER_OF_COMMITTED_RESULTS))
    assert demo_setup.base.data.filter.motion_memory_s == 0.5 and demo_setup.base.data.filter.vacancy_arrival_gate == 0.0
    assert demo_setup.base.train == dataclasses.replace(setup.base.train, augment_mirror=True, max_seconds=None)
    assert demo_setup.base.model == setup.base.model and demo_setup.ogm_model("predrnn") == setup.ogm_model("predrnn")
    assert common.experiment_parser("x", "", default_config=demo.DEMO_CONFIG).parse_args([]).config == str(demo.DEMO_CONFIG)
    assert common.variant(setup, "dogm").model.use_map is False
    assert common.variant(setup, "ours_all_large_latent").model.latent_dim == common.LARGE_LATENT_FACTOR * setup.base.model.latent_dim
    warmup = common.variant(setup, "ours_all_kl_warmup")
    assert warmup.train.kl_warmup_steps == common.KL_WARMUP_STEPS and warmup.train.target == "all" and warmup.model == setup.base.model
    assert common.variant(setup, "predrnn").model.grid_size == setup.base.model.grid_size
    assert common.variant(setup, "ours_detector_all").train.semantic_source == "detector"
    by_steps = common.load_setup("experiments/configs/quick.py", train_steps=50, train_seconds=300)
    assert by_steps.base.train.max_steps == 50 and by_steps.base.train.max_seconds == 300.0  # steps, and a cap
    # The steps are the budget, over as many epochs as they need: the medium config's 3 epochs
    # of 80 steps once cut --train-steps 480 to 240 steps without a word.
    assert by_steps.base.train.epochs is None
    assert common.load_setup("experiments/configs/medium.py", train_steps=480).base.train.epochs is None
    with pytest.raises(ConfigError, match="train-steps"):
        common.load_setup("experiments/configs/quick.py", train_steps=0)
    with pytest.raises(ConfigError, match="train-seconds"):
        common.load_setup("experiments/configs/quick.py", train_seconds=0)
    with pytest.raises(ConfigError, match="not found"):
        common.load_setup("experiments/configs/missing.py")
    with pytest.raises(ValueError, match="unknown variant"):
        common.variant(setup, "transformer")


@pytest.mark.slow
def test_a_training_stopped_by_a_signal_is_not_a_trained_model(tiny_setup):
    train_config = dataclasses.replace(tiny_setup.base.train, epochs=None, max_steps=3)
    setup = dataclasses.replace(tiny_setup, base=dataclasses.replace(tiny_setup.base, train=train_config))

    def log(line):
        if " step 1 loss" in line:
            os.kill(os.getpid(), signal.SIGTERM)

    # A study stopped with SIGTERM once marked the model trained at the step it stopped and
    # evaluated it; now the command stops, and the rerun trains the model on to its budget.
    with pytest.raises(TrainingStopped, match="dogm stopped by SIGTERM at step 1 .*rerun the same command to resume"):
        common.train_or_restore(setup, "dogm", log=log)
    assert not (setup.out / "models" / "dogm" / "trained.json").exists()
    lines = []
    trained = common.train_or_restore(setup, "dogm", log=lines.append)
    assert trained.trained_steps == 3 and trained.status == "step budget reached"
    assert any("resumed from step 1" in line for line in lines)
    assert common.train_or_restore(setup, "dogm", log=lines.append).trained_steps == 3  # marked: restored
    assert sum("training dogm" in line for line in lines) == 1


@pytest.mark.parametrize("status, step, finished", [
    ("step budget reached", 3, True),
    ("time cap reached", 2, True),  # cut by the cap (reported), not trained on at every rerun
    ("stopped by SIGTERM", 1, False),  # a marker an earlier version wrote: trained on
    ("finished", 2, False),  # its epochs ran out short of the steps (before epochs could be None): trained on
])
def test_a_trained_marker_counts_only_for_its_budget_reached(status, step, finished):
    t = TrainConfig(epochs=None, max_steps=3)
    assert common.finished_budget({"status": status, "step": step, "max_steps": 3}, t) is finished
    assert common.finished_budget({"status": "step budget reached", "step": 2, "max_steps": 2}, t) is False  # a smaller budget


def test_the_filter_check_summarises_a_scene_without_an_observed_moving_car():
    """`experiments.filter_check.summarise`: the moving car's figures are NaN where no seed observed
    it (the approach scene at 15 m/s, whose crossing car is beyond the grid), the static objects'
    are the worst frame over the frames with enough static cells, and a car observed from frame 2
    is read 10 and 20 frames later."""
    from dogm_jax.eval.filter_check import FrameCheck
    from experiments.filter_check import summarise
    frames = 30
    flat = lambda value: np.full(frames, value, np.float64)
    static_share = flat(0.002)
    static_share[5] = 0.04  # counted
    static_cells = flat(50.0)
    static_cells[6] = 3.0  # too few static cells: not counted
    static_share[6] = 0.5
    common_fields = dict(static_cells=static_cells, static_dynamic_share=static_share, static_dominant_share=flat(0.99),
                         parked_static_share_1s=flat(0.97), free_inside_measured=flat(0.0))
    unseen = FrameCheck(**common_fields, moving_cells=flat(0.0), moving_dynamic_share=flat(np.nan), speed=flat(np.nan),
                        true_speed=flat(np.nan), mean_velocity_error=flat(np.nan), cell_velocity_error=flat(np.nan),
                        velocity_spread=flat(np.nan))
    figures = summarise([unseen, unseen])
    assert figures["static D>0.5 (worst frame)"] == pytest.approx((0.04, 0.04, 0.04))
    assert figures["parked S>=D after 1 s"] == pytest.approx((0.97, 0.97, 0.97))
    assert all(np.isnan(figures[k]).all() for k in ("moving D>S after 1 s observed", "speed error after 2 s observed",
                                                    "per-cell error after 2 s observed", "spread after 2 s observed"))
    moving_cells = flat(30.0)
    moving_cells[:2] = 0.0
    error = np.arange(frames, dtype=np.float64)
    seen = unseen._replace(moving_cells=moving_cells, moving_dynamic_share=error / 100, mean_velocity_error=error,
                           cell_velocity_error=error, velocity_spread=error)
    figures = summarise([seen, unseen])
    assert figures["moving D>S after 1 s observed"] == pytest.approx((0.12, 0.12, 0.12))
    assert figures["speed error after 2 s observed"] == pytest.approx((22.0, 22.0, 22.0))
