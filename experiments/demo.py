"""The whole pipeline on the simulated world in one command (the README's main job).

    python -m experiments.demo [--config experiments/configs/demo.py] [--set FIELD=VALUE] [--train-steps 480] [--out DIR]

simulate (the built-in traffic world, lidar) -> filter (the DOGM of every sweep) -> dataset
(sequences of the config: at the default `experiments/configs/demo.py`, 136 scenes, 240
training sequences, built by 2 processes) -> train the forecaster and PredRNN v2, each for the
same number of optimiser steps (``DEMO_STEPS``: the same models on every machine for a seed) ->
evaluate them with persistence and the filter's own forward prediction on the test split
(Table I's metrics, Fig. 6) -> Fig. 4-like panels -> ``<out>/demo/report.md``, whose path is
printed at the end. About 30 minutes on a 2-core CPU at the defaults (a third of it the dataset);
``--config experiments/configs/quick.py`` is the same on a fifth of the training data (a
smaller dataset to build; there the forecaster overfits: README, "The demo's size"). Bigger:
``--train-steps`` (per model), or ``--config experiments/configs/paper.py`` (a GPU job); every
step is resumable and reuses what is already built or trained under ``--out``. The study over seeds that decides the paper's claims is `experiments.study`.
"""

from __future__ import annotations

import json
import os
import pathlib
import platform
import time

import jax
import numpy as np

from dogm_jax.data.build import sequence_scene_layouts
from dogm_jax.sim.traffic import SCENE_LAYOUTS
from experiments import ablation, common, compare_ogm, figures

DEMO_METHODS = ("persistence", "filter_forecast", "predrnn", "ours_all")
# Optimiser steps per model (12 epochs of the demo config's 240 training sequences): the study's
# budget. At 240 PredRNN v2's checkpoint was still a faint haze that the post-processing turned
# into soft-IoU and retention, and the demo's verdict was the budget's, not the methods'.
DEMO_STEPS = 480
DEMO_CONFIG = common.DEFAULT_CONFIG.parent / "demo.py"


def layout_line(split) -> str:
    """How the split's sequences divide between the scene layouts: the forecaster's soft-IoU
    depends on it (it leads PredRNN v2 at intersections and roundabouts, where traffic is slow,
    and trails it on highways; README, "The demo's size"), so a table is read with it."""
    layouts = sequence_scene_layouts(split)
    if layouts is None:
        return f"The {split.split} split is recorded data (no scene layouts)."
    return (f"Scene layouts of the {split.split} split: " +
            ", ".join(f"{int(np.sum(layouts == layout))} of {len(layouts)} sequences {layout}" for layout in SCENE_LAYOUTS) + ".")


def report(setup: common.Setup, table: str, figure_paths: list[pathlib.Path], timings: dict) -> pathlib.Path:
    out = setup.out / "demo"
    out.mkdir(parents=True, exist_ok=True)
    manifest = json.loads((pathlib.Path(setup.base.dataset_dir) / "manifest.json").read_text())
    relative = lambda p: os.path.relpath(p, out)
    lines = [
        "# dogm_jax demo report", "",
        f"Config `{setup.config_path}` (dataset `{setup.base.dataset_dir}`), run on {platform.node()} "
        f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, JAX {jax.__version__} on "
        f"{jax.default_backend()}). Simulated data: these numbers are not comparable with the paper's nuScenes ones.", "",
        "## Time per stage", "", "| stage | seconds |", "|---|---:|",
        *[f"| {stage} | {seconds:.0f} |" for stage, seconds in timings.items()], "",
        "## Dataset", "", "| split | sequences | vehicles perceived | dynamic share | detector IoU / precision |",
        "|---|---:|---:|---:|---:|",
        *[f"| {split} | {s['summary']['sequences']} | {s['summary']['vehicles_perceived']} | "
          f"{s['summary']['dynamic_share_of_perceived']:.2f} | {s['summary']['detector_iou']:.2f} / "
          f"{s['summary']['detector_precision']:.2f} |" for split, s in manifest["splits"].items()], "",
        layout_line(common.report_split(setup)), "",
        "## Forecasts against OGM baselines", "",
        "Soft-IoU averaged over t+0.5 ... t+2.5 s; retention: the share of vehicles perceived in the input that "
        "have some predicted cell (p > 0.1) inside their box at 2.5 s, of those whose box is on the grid then; IoU@0.5: p >= 0.5. "
        "All annotated vehicles are the target.", "",
        table,
        f"![dynamic retention per step]({relative(setup.out / 'compare_ogm' / 'fig6_dynamic_retention.png')})", "",
        "## Example forecasts", "",
        *[f"![{path.stem}]({relative(path)})" for path in figure_paths], "",
        "## Training curves", "",
        *[f"- {name}: {relative(setup.out / 'models' / name / 'training_curves.png')}" for name in DEMO_METHODS
          if (setup.out / "models" / name / "training_curves.png").is_file()], "",
        "More: `python -m experiments.compare_ogm` (adds TAAConvLSTM and the detector-semantics model), "
        f"`python -m experiments.ablation` ({', '.join(ablation.LABELS.values())}).",
    ]
    path = out / "report.md"
    if common.is_primary():
        path.write_text("\n".join(lines) + "\n")
    return path


def main(argv=None):
    args = common.experiment_parser("experiments.demo", __doc__, train_steps=DEMO_STEPS, default_config=DEMO_CONFIG).parse_args(argv)
    setup = common.setup_from_args(args)
    timings, start = {}, time.perf_counter()
    common.ensure_dataset(setup, workers=common.default_workers())
    timings["simulate + filter + dataset"] = time.perf_counter() - start
    start = time.perf_counter()
    _, table = compare_ogm.run(setup, DEMO_METHODS)
    timings["train (2 models) + evaluate (4 methods)"] = time.perf_counter() - start
    start = time.perf_counter()
    figure_paths = figures.run(setup, None, samples=3)
    timings["figures"] = time.perf_counter() - start
    path = report(setup, table, figure_paths, timings)
    print(table)
    print(f"report: {path}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
