"""Throughput of the simulator: sweeps per second, and where the time goes, per scene type.

For each scene type, ``--scenes`` scenes of ``--duration`` seconds at 10 Hz are simulated with
the default nuScenes-like lidar (32 x 1084 beams), highway-env's scene types and SUMO's. Time
is split into: traffic (highway-env stepping, or SUMO's network build, warm-up and stepping with
the state reads, per recorded frame), world (static world + map, once per scene), annotations (assembling the
frame's boxes and objects) and ray casting (the jitted sweep, including the host <-> device
copies). The caster compiles once per object-count bucket (powers of two); all buckets are
compiled before timing and the compile time is reported separately. Sweeps per second =
frames / (traffic + world + annotations + casting), i.e. what building a dataset sees.

    python -m benchmarks.sim_throughput            # 2 scenes x 20 s per type (~4 minutes)
    python -m benchmarks.sim_throughput --quick    # 1 scene x 5 s per type
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import numpy as np

from dogm_jax.sim import world as world_lib
from dogm_jax.sim.lidar import LidarSpec, cast_scan
from dogm_jax.sim.scene import SimConfig, SimScene, draw_recipe, simulate_any_traffic
from dogm_jax.sim.traffic import ALL_SCENE_TYPES


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(getattr(out, "points", out))
    return out, time.perf_counter() - start


def compile_buckets(lidar) -> float:
    """Compile the caster for every object-count bucket up to 1024; returns seconds."""
    start = time.perf_counter()
    for count in (16, 32, 64, 128, 256, 512, 1024):
        polygons = np.tile(np.array([[[50.0, 0.0], [51.0, 0.0], [51.0, 1.0], [50.0, 1.0]]]), (count, 2, 1))
        jax.block_until_ready(cast_scan(lidar, np.array([0.0, 0.0, 1.8, 0.0]), polygons, np.ones(count),
                                        np.ones(count, bool), jax.random.key(0)))
    return time.perf_counter() - start


def bench_scene(config: SimConfig, seed: int):
    recipe = draw_recipe(config, seed)
    traffic, t_traffic = timed(simulate_any_traffic, recipe.traffic)
    world, t_world = timed(world_lib.build_world, traffic.lanes, recipe.world, np.random.default_rng(seed), traffic.junctions)
    sim = SimScene(f"bench-{seed}", recipe, traffic, world, config.lidar, seed)
    frame_times, annotation_times, objects = [], [], []
    for i in range(len(traffic.times)):
        start = time.perf_counter()
        vehicles, others = sim.vehicles_at(i), sim.objects_at(i)
        annotation_times.append(time.perf_counter() - start)
        _, t_frame = timed(sim.frame, i)
        frame_times.append(t_frame)
        objects.append(len(vehicles) + len(others))
    return t_traffic, t_world, np.asarray(annotation_times), np.asarray(frame_times), np.mean(objects), len(traffic.times)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="1 scene of 5 s per scene type")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--duration", type=float, default=20.0)
    args = parser.parse_args()
    scenes, duration = (1, 5.0) if args.quick else (args.scenes, args.duration)

    print(f"# simulator throughput: {scenes} scene(s) x {duration:.0f} s per type, lidar 32 x 1084 beams, "
          f"jax {jax.__version__} on {jax.default_backend()}, {platform.machine()}, python {platform.python_version()}")
    print("| scene type | objects in range | traffic ms/frame | world s/scene | annotations ms/frame "
          "| ray cast ms/sweep (median) | sweeps/s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    compile_s = compile_buckets(LidarSpec())
    totals = []
    for scene_type in ALL_SCENE_TYPES:
        config = SimConfig(scene_types=(scene_type,), duration_s=duration)
        rows = [bench_scene(config, 1000 + s) for s in range(scenes)]
        frames = sum(r[5] for r in rows)
        traffic_s = sum(r[0] for r in rows)
        world_s = sum(r[1] for r in rows)
        annotation_s = sum(r[2].sum() for r in rows)
        frame_all = np.concatenate([r[3] for r in rows])
        cast = frame_all - np.concatenate([r[2] for r in rows])
        total = traffic_s + world_s + annotation_s + cast.sum()
        totals.append((frames, total))
        print(f"| {scene_type} | {np.mean([r[4] for r in rows]):.0f} | {1e3 * traffic_s / frames:.1f} | {world_s / scenes:.2f} "
              f"| {1e3 * annotation_s / frames:.1f} | {1e3 * np.median(cast):.1f} | {frames / total:.1f} |")
    all_frames = sum(f for f, _ in totals)
    print(f"\nall scene types: {all_frames / sum(t for _, t in totals):.1f} sweeps/s; "
          f"caster compile for 7 object-count buckets {compile_s:.1f} s (excluded)")


if __name__ == "__main__":
    main()
