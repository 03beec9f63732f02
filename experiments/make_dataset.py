"""Build a sequence dataset from a config (resumable: rerun the same command to continue).

    python -m experiments.make_dataset [--config experiments/configs/quick.py] [--set data.num_train_scenes=100]
        [--num-workers N] [--process-index I --process-count N] [--merge] [--out DIR]

Builds the ``data`` part of the config's ExperimentConfig into ``--out`` (default: the config's
dataset_dir), with ``--num-workers`` processes (default: every core this process may use). On
several machines that share the folder, each runs the same command with its own
``--process-index`` and the same ``--process-count``: each builds a fixed, disjoint set of shards,
and the one that completes the set writes the manifest (or run ``--merge`` once all are done).
The shards have the same bytes whatever the numbers of workers and processes. Prints a line per shard and, at the end, a summary per split: sequences, vehicles
perceived, the dynamic share of them, the simulated detector's IoU / precision against the
annotations, and the disk size.
"""

from __future__ import annotations

import pathlib
import time

from dogm_jax.config import load_experiment
from dogm_jax.data.build import build_dataset, merge_dataset
from dogm_jax.errors import ConfigError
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
    parser.add_argument("--num-workers", type=int, default=common.default_workers(),
                        help="local processes building shards side by side (same bytes as 1; default: the cores "
                             "this process may use, %(default)s)")
    parser.add_argument("--process-index", type=int, default=0, help="this machine's part of the build, 0 .. N-1")
    parser.add_argument("--process-count", type=int, default=1,
                        help="machines sharing the build (each with its own --process-index; default: %(default)s)")
    parser.add_argument("--merge", action="store_true",
                        help="only write the manifest of a build made in parts (every shard must be complete)")
    parser.add_argument("--force", action="store_true",
                        help="rebuild shards (and the manifest) that another config made, instead of refusing")
    args = parser.parse_args(argv)
    experiment = load_experiment(args.config, args.overrides)
    config = experiment.data
    root = pathlib.Path(args.out or experiment.dataset_dir)
    start = time.perf_counter()
    if args.merge:
        manifest = merge_dataset(config, root)
        print("\n".join(summary_lines(manifest, root, time.perf_counter() - start)))
        return
    if args.num_workers < 1:
        raise ConfigError(f"--num-workers must be >= 1, got {args.num_workers}")
    if not 0 <= args.process_index < args.process_count:
        raise ConfigError(f"--process-index must be in 0 .. --process-count - 1, got {args.process_index} of "
                          f"{args.process_count}")
    counts = (config.num_train_scenes, config.num_val_scenes, config.num_test_scenes)
    all_shards = sum(-(-n // config.scenes_per_shard) for n in counts)
    total_shards = len(range(args.process_index, all_shards, args.process_count))
    part = f" (part {args.process_index} of {args.process_count}: {total_shards} shards)" if args.process_count > 1 else ""
    print(f"building {config.name}: {' + '.join(map(str, counts))} train + val + test scenes in {all_shards} shards{part} "
          f"with {args.num_workers} process(es) -> {root}", flush=True)
    done = []

    def progress(line):
        done.append(line)
        elapsed = time.perf_counter() - start
        bar = "#" * (20 * len(done) // max(total_shards, 1))
        print(f"[{bar:<20}] {len(done)}/{total_shards} {elapsed:6.0f} s  {line}", flush=True)

    manifest = build_dataset(config, root, progress=progress, force=args.force, workers=args.num_workers,
                             process_index=args.process_index, process_count=args.process_count)
    if manifest is None:
        print(f"part {args.process_index} of {args.process_count} complete after {time.perf_counter() - start:.0f} s; the "
              "other parts' shards are missing: the last part to finish (or --merge) writes the manifest")
        return
    print("\n".join(summary_lines(manifest, root, time.perf_counter() - start)))


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
