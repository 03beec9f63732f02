"""The filter demo: a synthetic street scanned by a nuScenes-like lidar, filtered into a DOGM.

    python -m experiments.filter_demo [--out out/filter_demo] [--frames 40] [--seed 0]

Writes ``dogm.png`` (the four states, the paper's RGB image and the velocity field at the last
frame) and ``report.txt`` (timing and how moving vs parked objects were classified) into ``--out`` and prints their paths. The filter runs on the paper's
600 x 600 grid at 0.1 m with the default `FilterParams`.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax
import numpy as np

from dogm_jax import geometry, viz
from dogm_jax.filter import FilterParams, init, run, velocity_field
from dogm_jax.sim import synthetic


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="out/filter_demo")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ego-speed", type=float, default=5.0, help="m/s along the street")
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error("--frames must be at least 2")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    world = synthetic.street_world(args.seed)
    print(f"simulating {args.frames} lidar sweeps of a street with {len(world.boxes)} objects ...", flush=True)
    seq = synthetic.simulate(world, args.frames, 0.1, jax.random.key(args.seed), ego_velocity=(args.ego_speed, 0.0))
    params = FilterParams()
    start = time.perf_counter()
    final, _ = run(init(params), seq.points, seq.mask, seq.sensor_poses, seq.dts, params, jax.random.key(args.seed + 1))
    jax.block_until_ready(final)
    elapsed = time.perf_counter() - start
    print(f"filtered {args.frames} frames on a {params.grid.rows}x{params.grid.cols} grid with "
          f"{params.num_particles} particles in {elapsed:.1f} s (compile included)", flush=True)

    mean, _ = velocity_field(final, params)
    png = out / "dogm.png"
    viz.save_dogm_figure(png, params.grid, final, velocity=np.asarray(mean), boxes=seq.boxes[-1],
                         title=f"synthetic street, frame {args.frames - 1} (t = {0.1 * (args.frames - 1):.1f} s)")

    # How well did the filter separate the moving cars from the parked ones?
    moving = np.hypot(*world.velocities.T) > 0.1
    report = [f"frames {args.frames}, grid {params.grid.shape}, particles {params.num_particles}, wall time {elapsed:.1f} s"]
    masks = np.asarray(geometry.box_masks(params.grid, seq.boxes[-1][:, :5]))
    static, dynamic = np.asarray(final.static), np.asarray(final.dynamic)
    occupied = static + dynamic > 0.3
    for label, select in (("moving objects", moving), ("static objects", ~moving)):
        cells = masks[select].any(0) & occupied
        if cells.any():
            share = float(np.mean(dynamic[cells] > static[cells]))
            report.append(f"{label}: {cells.sum()} observed cells, dynamic-dominant {share:.2f}")
    (out / "report.txt").write_text("\n".join(report) + "\n")
    print("\n".join(report))
    print(f"wrote {png}")
    print(f"wrote {out / 'report.txt'}")


if __name__ == "__main__":
    main()
