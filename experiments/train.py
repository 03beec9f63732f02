"""Train a model (resumable: rerun the same command to continue from the last checkpoint).

    python -m experiments.train [--config experiments/configs/quick.py] [--set train.learning_rate=1e-3] [--out DIR]

Several processes (one per GPU, or per machine): every process runs the same command with
``--coordinator-address HOST:PORT --num-processes N --process-id I`` (or the environment variables
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, or ``--cluster auto`` under SLURM),
into the same ``--out`` on a shared file system; only process 0 prints and writes logs and plots.

Builds the config's dataset first if it is not there yet (one process; several processes need it built). Writes into ``--out`` (default
out/train/<config name>): ``config.json`` (the effective config), ``metrics.jsonl`` and
``tensorboard/`` (training and validation scalars), ``training_curves.png`` (losses, validation
IoU / PR-AUC / soft-IoU), ``checkpoints/`` (orbax: the latest ones and the best by validation
loss), and prints a summary at the end. Ctrl-C (or SIGTERM) saves a checkpoint and exits cleanly.
"""

from __future__ import annotations

import pathlib
import sys

from dogm_jax.config import load_experiment
from dogm_jax.data.build import build_dataset
from dogm_jax.errors import ConfigError
from dogm_jax.train.loop import NonFiniteLossError, train
from experiments import common, plots


def main(argv=None):
    parser = common.parser("experiments.train", __doc__)
    parser.add_argument("--out", help="work directory: checkpoints, metrics and plots (default: out/train/<config name>)")
    common.add_process_options(parser)
    args = parser.parse_args(argv)
    config = load_experiment(args.config, args.overrides)  # (a bad config fails before the others are waited for)
    several = common.start_processes(args)
    common.use_compilation_cache()  # a resumed run then starts in seconds
    workdir = pathlib.Path(args.out or f"out/train/{config.data.name}")
    if not (pathlib.Path(config.dataset_dir) / "manifest.json").is_file():
        if several:
            raise ConfigError(f"no dataset at {config.dataset_dir}: build it before a multi-process run "
                              f"(python -m experiments.make_dataset --config {args.config})")
        print(f"no dataset at {config.dataset_dir} yet: building it (resumable) ...", flush=True)
        build_dataset(config.data, config.dataset_dir)
    try:
        result = train(config, workdir)
    except NonFiniteLossError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(1)
    if not common.is_primary():
        return
    figure = plots.save_training_figure(workdir)
    val = result["val"]
    print(f"{result['status']} at step {result['step']}; config in {workdir}/config.json, metrics in "
          f"{workdir}/metrics.jsonl and {workdir}/tensorboard, curves in {figure}")
    if val:
        print("validation (t+0.5 ... t+2.5 s): IoU@0.5 " + " ".join(f"{v:.3f}" for v in val["val_iou"])
              + " | PR-AUC " + " ".join(f"{v:.3f}" for v in val["val_pr_auc"]))


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
