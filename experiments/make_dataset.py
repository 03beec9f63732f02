"""Build a sequence dataset from a config (resumable: rerun the same command to continue).

    python -m experiments.make_dataset --config experiments/configs/quick.py [--out out/datasets/quick]

A config file defines ``get_config()`` returning a `dogm_jax.train.loop.ExperimentConfig` (its
``data`` part is built) or a bare `dogm_jax.data.build.BuildConfig`. Prints a line per
shard and, at the end, a summary per split: sequences, vehicles perceived, the dynamic share of
them, the simulated detector's IoU / precision against the annotations, and the disk size.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import time

from dogm_jax.data.build import BuildConfig, build_dataset


def load_config_module(path):
    """A config file as a module (it defines ``get_config()``, and optionally ``ogm_model(kind)``)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise SystemExit(f"config file {path} not found (configs live in experiments/configs/)")
    spec = importlib.util.spec_from_file_location(f"dataset_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise SystemExit(f"{path} defines no get_config(); it must return a dogm_jax.data.build.BuildConfig")
    return module


def load_experiment(path):
    """``get_config()`` of a config file: an `ExperimentConfig` (or a bare `BuildConfig`)."""
    return load_config_module(path).get_config()


def load_config(path) -> BuildConfig:
    """The dataset part of a config file."""
    return dataset_config(load_experiment(path), path)


def dataset_config(config, path="the config") -> BuildConfig:
    from dogm_jax.train.loop import ExperimentConfig

    if isinstance(config, ExperimentConfig):
        return config.data
    if not isinstance(config, BuildConfig):
        raise SystemExit(f"{path}: get_config() returned {type(config).__name__}, expected ExperimentConfig or BuildConfig")
    return config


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
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="a config file, e.g. experiments/configs/quick.py")
    parser.add_argument("--out", help="dataset folder (default out/datasets/<config name>)")
    args = parser.parse_args(argv)
    experiment = load_experiment(args.config)
    config = dataset_config(experiment, args.config)
    default_dir = getattr(experiment, "dataset_dir", f"out/datasets/{config.name}")
    root = pathlib.Path(args.out or default_dir)
    total_shards = sum(-(-n // config.scenes_per_shard) for n in (config.num_train_scenes, config.num_val_scenes))
    print(f"building {config.name}: {config.num_train_scenes} train + {config.num_val_scenes} val scenes in "
          f"{total_shards} shards -> {root}", flush=True)
    start = time.perf_counter()
    done = []

    def progress(line):
        done.append(line)
        elapsed = time.perf_counter() - start
        bar = "#" * (20 * len(done) // max(total_shards, 1))
        print(f"[{bar:<20}] {len(done)}/{total_shards} {elapsed:6.0f} s  {line}", flush=True)

    manifest = build_dataset(config, root, progress=progress)
    print("\n".join(summary_lines(manifest, root, time.perf_counter() - start)))


if __name__ == "__main__":
    main()
