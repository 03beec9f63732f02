"""The main job for now: a simulated scene, its lidar sweeps, and the DOGM the filter makes of them.

    python -m experiments.sim_demo [--scene-type urban] [--seed 0] [--frames 30] [--out out/sim_demo]

Simulates one scene of the built-in world (highway-env traffic, static world, 32-ring lidar),
runs the filter over its first ``--frames`` sweeps on the paper's grid (600 x 600 at 0.1 m, in
the allo-centric frame of the first ego pose) and writes into ``--out``:

- ``frame.png``: bird's-eye view of the last sweep (points by height, boxes, map layers);
- ``overview.png``: that sweep and the DOGM side by side on the grid;
- ``dogm.png``: the four states, the paper's RGB DOGM image and the velocity field;
- ``report.txt``: what was simulated, timings, and how the filter classified moving vehicles,
  parked cars and buildings (share of their observed cells that are dynamic- / static-dominant).
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax
import numpy as np

from dogm_jax import geometry, viz
from dogm_jax.data.frames import boxes_to_frame, filter_input, points_to_frame, world_to_frame
from dogm_jax.filter import FilterParams, dominance_counts, init, run, velocity_field
from dogm_jax.sim.scene import SimConfig, SimSource
from dogm_jax.sim.traffic import ALL_SCENE_TYPES


def classification_report(params, final, last_frame, to_grid) -> list[str]:
    """Share of observed cells of moving vehicles / parked cars / buildings by dominant state."""
    grid = params.grid
    vehicles = last_frame.vehicles
    boxes = boxes_to_frame(to_grid, vehicles.box)
    regions = {
        "moving vehicles (> 3 m/s)": np.asarray(geometry.box_masks(grid, boxes[vehicles.speed > 3.0, :5])).any(0),
        "parked / stopped vehicles": np.asarray(geometry.box_masks(grid, boxes[~vehicles.moving, :5])).any(0),
    }
    buildings = np.zeros(grid.shape, bool)
    objects = last_frame.objects
    for footprint, n, category in zip(objects.footprint, objects.num_vertices, objects.category):
        if category == "building":
            buildings |= np.asarray(geometry.polygon_masks(grid, points_to_frame(to_grid, footprint[:n])[None])[0])
    regions["buildings"] = buildings
    lines = []
    for label, region in regions.items():
        observed, dynamic, static = dominance_counts(final, region)
        if observed:
            lines.append(f"{label}: {observed} observed cells, dynamic-dominant {dynamic / observed:.2f}, "
                         f"static-dominant {static / observed:.2f}")
        else:
            lines.append(f"{label}: none observed")
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.sim_demo", description=__doc__.replace("``", ""),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene-type", default="urban", choices=ALL_SCENE_TYPES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--out", default="out/sim_demo")
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error("--frames must be at least 2")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    config = SimConfig(scene_types=(args.scene_type,), duration_s=0.1 * (args.frames - 1))
    start = time.perf_counter()
    sim = SimSource(1, seed=args.seed, config=config).simulate("sim-0000")
    frames = [sim.frame(i) for i in range(args.frames)]
    sim_s = time.perf_counter() - start
    recipe = sim.recipe
    print(f"simulated {args.frames} sweeps of a {args.scene_type} scene in {sim_s:.1f} s", flush=True)

    params = FilterParams()
    origin = frames[0].ego_pose
    to_grid = world_to_frame(origin)
    seq = filter_input(frames, origin)
    start = time.perf_counter()
    final, _ = run(init(params), seq.points, seq.mask, seq.sensor_poses, seq.dts, params, jax.random.key(args.seed))
    jax.block_until_ready(final)
    filter_s = time.perf_counter() - start
    print(f"filtered them on a {params.grid.rows}x{params.grid.cols} grid with {params.num_particles} particles "
          f"in {filter_s:.1f} s (compile included)", flush=True)

    last = frames[-1]
    viz.save_frame_figure(out / "frame.png", last, sim.world.map,
                          title=f"{args.scene_type} scene (seed {args.seed}), t = {last.timestamp_s:.1f} s")
    viz.save_frame_and_dogm(out / "overview.png", last, sim.world.map, origin, params.grid, final,
                            title=f"{args.scene_type} scene (seed {args.seed}): the sweep and the DOGM after {args.frames} sweeps")
    mean, _ = velocity_field(final, params)
    viz.save_dogm_figure(out / "dogm.png", params.grid, final, velocity=np.asarray(mean),
                         boxes=boxes_to_frame(to_grid, last.vehicles.box),
                         title=f"DOGM after {args.frames} sweeps (grid frame = first ego pose)")
    report = [
        f"scene: {args.scene_type}, seed {args.seed}, density {recipe.traffic.density:.2f}, speed factor "
        f"{recipe.traffic.speed_factor:.2f}, parking {recipe.world.parking_probability:.2f}, traffic draws {recipe.attempts}",
        f"last frame: {int(last.mask.sum())} lidar returns, {len(last.vehicles)} vehicles "
        f"({int(last.vehicles.moving.sum())} moving), {len(last.objects)} other objects",
        f"simulation {sim_s:.1f} s, filter {filter_s:.1f} s for {args.frames} frames "
        f"({params.grid.rows}x{params.grid.cols}, {params.num_particles} particles, compile included)",
        *classification_report(params, final, last, to_grid),
    ]
    (out / "report.txt").write_text("\n".join(report) + "\n")
    print("\n".join(report))
    for name in ("frame.png", "overview.png", "dogm.png", "report.txt"):
        print(f"wrote {out / name}")


def cli():
    main()


if __name__ == "__main__":
    cli()
