"""Throughput of the dataset build: sequences per minute and where the time goes.

Builds the sequences of ``--scenes`` simulated scenes with a config file's settings and splits
the time into: simulation (traffic, world and every lidar sweep of the scene), filtering (the
jitted DOGM filter over each window's warm-up, input and future frames), rasterisation
(semantics from both sources, targets, map, evaluation masks, resizing) and writing (the shard's
.npy files and checksums). The first window compiles the filter; its compile time is measured
separately (a second run of the same window) and excluded, as is the lidar caster's (compiled
for every object-count bucket before timing).

    python -m benchmarks.build_throughput [--config experiments/configs/quick.py] [--scenes 4]
    python -m benchmarks.build_throughput --workers 1 2 [--scenes 8]

With ``--workers``: the whole build (`build_dataset`, ``--scenes`` training scenes of one shard
each, into a temporary folder) with each number of processes, in the same run; sequences per
minute of wall time, compile included (every spawned worker compiles the filter and the lidar
caster once), and the ratio to the first. The shards' checksums must agree.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import platform
import tempfile
import time

import jax

from benchmarks.sim_throughput import compile_buckets
from dogm_jax.config import load_experiment
from dogm_jax.data import build


def compare_workers(config: build.BuildConfig, scenes: int, workers: list[int]):
    """The build's wall time with each number of processes (a table)."""
    config = dataclasses.replace(config, num_train_scenes=scenes, num_val_scenes=0, num_test_scenes=0, scenes_per_shard=1)
    rows, digests = [], set()
    for count in workers:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            manifest = build.build_dataset(config, tmp, progress=lambda line: None, workers=count)
            seconds = time.perf_counter() - start
        digests.add(tuple(f["sha256"] for shard in manifest["splits"]["train"]["shards"] for f in shard["files"].values()))
        rows.append((count, manifest["splits"]["train"]["sequences"], seconds))
    print(f"# dataset build with 1..n processes: config {config.name}, {scenes} scenes of {config.sim.duration_s:.0f} s "
          f"(one shard each); jax {jax.__version__} on {jax.default_backend()}, {platform.machine()}")
    print("| processes | sequences | wall s | sequences per minute | speed-up |")
    print("|---:|---:|---:|---:|---:|")
    for count, sequences, seconds in rows:
        print(f"| {count} | {sequences} | {seconds:.0f} | {60.0 * sequences / seconds:.1f} | {rows[0][2] / seconds:.2f}x |")
    print(f"\nshards identical across process counts: {len(digests) == 1}")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="experiments/configs/quick.py")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--workers", type=int, nargs="+", default=None, help="compare whole builds with these process counts")
    args = parser.parse_args()
    config = load_experiment(args.config).data
    if args.workers:
        return compare_workers(config, args.scenes, args.workers)
    source = build.make_source(config)
    names = list(source.scene_names())[: args.scenes]
    times = {"simulation": 0.0, "filtering": 0.0, "rasterisation": 0.0, "writing": 0.0}
    samples, compile_s = [], None
    caster_compile_s = compile_buckets(config.sim.lidar)
    for scene_index, name in enumerate(names):
        start = time.perf_counter()
        scene = build.materialize(source.load_scene(name))
        times["simulation"] += time.perf_counter() - start
        for w, first in enumerate(build.window_starts(len(scene), config)):
            key, rng = build.window_key_and_rng(config, scene_index, w)
            start = time.perf_counter()
            filtered = jax.block_until_ready(build.filter_window(scene, first, config, key))
            elapsed = time.perf_counter() - start
            if compile_s is None:
                start = time.perf_counter()
                filtered = jax.block_until_ready(build.filter_window(scene, first, config, key))
                steady = time.perf_counter() - start
                compile_s, elapsed = elapsed - steady, steady
            times["filtering"] += elapsed
            start = time.perf_counter()
            sample, _ = build.build_window(scene, first, config, key, rng, filtered=filtered)
            times["rasterisation"] += time.perf_counter() - start
            samples.append(sample)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        build.write_shard(pathlib.Path(tmp) / "shard-00000", samples, {"count": len(samples)})
        times["writing"] += time.perf_counter() - start
    total = sum(times.values())
    grid, net = config.filter.grid, config.network_grid
    print(f"# dataset build: config {config.name}, {len(names)} scenes of {config.sim.duration_s:.0f} s, "
          f"{len(samples)} sequences; filter grid {grid.rows}x{grid.cols} at {grid.resolution_m} m, "
          f"{config.filter.num_particles} particles, {config.window_frames} filter steps per sequence; network "
          f"grid {net.rows}x{net.cols}; jax {jax.__version__} on {jax.default_backend()}, {platform.machine()}")
    print("| stage | seconds | share | ms per sequence |")
    print("|---|---:|---:|---:|")
    for stage, seconds in times.items():
        print(f"| {stage} | {seconds:.1f} | {seconds / total:.0%} | {1e3 * seconds / len(samples):.0f} |")
    print(f"| total | {total:.1f} | 100% | {1e3 * total / len(samples):.0f} |")
    print(f"\n{60.0 * len(samples) / total:.1f} sequences per minute; compile excluded: filter {compile_s:.1f} s, "
          f"lidar caster {caster_compile_s:.1f} s")


if __name__ == "__main__":
    main()
