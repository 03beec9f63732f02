"""Train the forecaster (resumable: rerun the same command to continue from the last checkpoint).

    python -m experiments.train --config experiments/configs/quick.py --workdir out/train/quick

Builds the config's dataset first if it is not there yet. Writes into ``--workdir``:
``metrics.jsonl`` (one JSON object per log step / validation), ``loss_curve.png``,
``checkpoints/latest`` and ``checkpoints/best`` (orbax), and prints a summary at the end.
Ctrl-C (or SIGTERM) saves a checkpoint and exits cleanly.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import jax

from dogm_jax.data.build import build_dataset
from dogm_jax.train.loop import ExperimentConfig, NonFiniteLossError, train
from experiments.make_dataset import load_experiment


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="a config file, e.g. experiments/configs/quick.py")
    parser.add_argument("--workdir", required=True, help="checkpoints, metrics and plots go here")
    args = parser.parse_args(argv)
    # Reuse compiled steps across runs (a resumed run then starts in seconds).
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(pathlib.Path("out/jax_cache").absolute()))
    config = load_experiment(args.config)
    if not isinstance(config, ExperimentConfig):
        raise SystemExit(f"{args.config}: get_config() must return an ExperimentConfig to train")
    if not (pathlib.Path(config.dataset_dir) / "manifest.json").is_file():
        print(f"no dataset at {config.dataset_dir} yet: building it (resumable) ...", flush=True)
        build_dataset(config.data, config.dataset_dir)
    try:
        result = train(config, args.workdir)
    except NonFiniteLossError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(1)
    val = result["val"]
    print(f"{result['status']} at step {result['step']}; metrics in {args.workdir}/metrics.jsonl, "
          f"curve in {args.workdir}/loss_curve.png")
    if val:
        print("validation (t+0.5 ... t+2.5 s): IoU@0.5 " + " ".join(f"{v:.3f}" for v in val["val_iou"])
              + " | PR-AUC " + " ".join(f"{v:.3f}" for v in val["val_pr_auc"]))


if __name__ == "__main__":
    main()
