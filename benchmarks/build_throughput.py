"""Throughput of the dataset build: sequences per minute and where the time goes.

Builds the sequences of ``--scenes`` simulated scenes with a config file's settings and splits
the time into: simulation (traffic, world and every lidar sweep of the scene), filtering (the
jitted DOGM filter over each window's warm-up, input and future frames), rasterisation
(semantics from both sources, targets, map, evaluation masks, resizing) and writing (the shard's
.npy files and checksums). The first window compiles the filter; its compile time is measured
separately (a second run of the same window) and excluded, as is the lidar caster's (compiled
for every object-count bucket before timing).

    python -m benchmarks.build_throughput [--config experiments/configs/quick.py] [--scenes 4]
"""

from __future__ import annotations

import argparse
import pathlib
import platform
import tempfile
import time

import jax

from benchmarks.sim_throughput import compile_buckets
from dogm_jax.config import load_experiment
from dogm_jax.data import build


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="experiments/configs/quick.py")
    parser.add_argument("--scenes", type=int, default=4)
    args = parser.parse_args()
    config = load_experiment(args.config).data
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
