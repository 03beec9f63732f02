"""Build a sequence dataset from a config (resumable: rerun the same command to continue).

    python -m experiments.make_dataset [--config experiments/configs/quick.py] [--set data.num_train_scenes=100] [--workers 2] [--out DIR]

Builds the ``data`` part of the config's ExperimentConfig into ``--out`` (default: the config's
dataset_dir). Prints a line per shard and, at the end, a summary per split: sequences, vehicles
perceived, the dynamic share of them, the simulated detector's IoU / precision against the
annotations, and the disk size.
"""

from __future__ import annotations

import pathlib
import time

from dogm_jax.config import load_experiment
from dogm_jax.data.build import build_dataset
from experiments import common


def disk_size(root: pathlib.Path) -> int:
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file())


def summary_lines(manifest: dict, root: pathlib.Path, seconds: float) -> list[str]:
    lines = [f"dataset {manifest['config']['name']} at {root}: {disk_size(root) / 2**20:.1f} MiB, built in {seconds:.0f} s"]
    for split, info in manifest["splits"].items():
        s = info["summary"]
        lines.append(f"  {split}: {len(info['scenes'])} scenes, {s['sequences']} sequences, {s['vehicles_perceived']} "
                     f"vehicles perceived ({s['dynamic_share_of_perceived']:.0%} dynamic), detector semantics IoU "
                     f"{s['detector_iou']:.2f} / precision {s['detector_precision']:.2f}")
    return lines


def main(argv=None):
    parser = common.parser("experiments.make_dataset", __doc__)
    parser.add_argument("--out", help="dataset folder (default: the config's dataset_dir)")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes building shards side by side (same bytes as 1; default: %(default)s)")
    parser.add_argument("--force", action="store_true",
                        help="rebuild shards (and the manifest) that another config made, instead of refusing")
    args = parser.parse_args(argv)
    experiment = load_experiment(args.config, args.overrides)
    config = experiment.data
    root = pathlib.Path(args.out or experiment.dataset_dir)
    counts = (config.num_train_scenes, config.num_val_scenes, config.num_test_scenes)
    total_shards = sum(-(-n // config.scenes_per_shard) for n in counts)
    print(f"building {config.name}: {' + '.join(map(str, counts))} train + val + test scenes in {total_shards} shards "
          f"with {args.workers} process(es) -> {root}", flush=True)
    start = time.perf_counter()
    done = []

    def progress(line):
        done.append(line)
        elapsed = time.perf_counter() - start
        bar = "#" * (20 * len(done) // max(total_shards, 1))
        print(f"[{bar:<20}] {len(done)}/{total_shards} {elapsed:6.0f} s  {line}", flush=True)

    manifest = build_dataset(config, root, progress=progress, force=args.force, workers=args.workers)
    print("\n".join(summary_lines(manifest, root, time.perf_counter() - start)))


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
