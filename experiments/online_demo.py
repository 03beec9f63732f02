"""Stream a simulated scene through the online function: one scan in, the DOGM and a forecast out.

    python -m experiments.online_demo [--config experiments/configs/quick.py] [--workdir DIR]
                                      [--scene-type urban] [--frames 40] [--out out/online]

Each lidar sweep goes through `dogm_jax.train.online.OnlineForecaster.step` (one jitted
function: filter step, network frame, rolling buffer, forecast). ``--workdir`` is a trained
model of the config (``python -m experiments.train --config ... --out DIR``); without it the
model has its initial (untrained) weights, which times the pipeline but forecasts nothing useful.
Writes ``online.gif`` (the DOGM with the true boxes, and the forecast as a time-coded image) and
``latency.txt`` (per-scan latency: median, 90th percentile, max; compile time separate).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402

from dogm_jax import geometry, viz  # noqa: E402
from dogm_jax.data import raster  # noqa: E402
from dogm_jax.data.frames import boxes_to_frame, filter_input, world_to_frame  # noqa: E402
from dogm_jax.sim.scene import SimSource  # noqa: E402
from dogm_jax.sim.traffic import ALL_SCENE_TYPES  # noqa: E402
from dogm_jax.train import step as steps  # noqa: E402
from dogm_jax.train.loop import make_tx, restore_trained  # noqa: E402
from dogm_jax.train.online import OnlineForecaster  # noqa: E402
from experiments import common  # noqa: E402


def latency_report(seconds: list[float], compile_s: float) -> str:
    ms = 1e3 * np.asarray(seconds)
    return (f"per scan (after the first): median {np.median(ms):.1f} ms, 90th percentile {np.percentile(ms, 90):.1f} ms, "
            f"max {ms.max():.1f} ms over {len(ms)} scans; first scan (compile) {compile_s:.1f} s")


def main(argv=None):
    p = common.parser("experiments.online_demo", __doc__)
    p.add_argument("--workdir", default=None, help="a trained model of the config (default: untrained weights)")
    p.add_argument("--scene-type", default="urban", choices=ALL_SCENE_TYPES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--out", default="out/online")
    args = p.parse_args(argv)
    if args.frames < 2:
        p.error("--frames must be at least 2")
    common.use_compilation_cache()
    config = common.load_setup(args.config, overrides=args.overrides).base
    build = config.data
    if args.workdir:
        graphdef, state, _ = restore_trained(config, args.workdir, "best")
        weights = f"trained ({args.workdir}, step {int(state.step)})"
    else:
        graphdef, state = steps.create_state(config.model, make_tx(config.train), config.train.seed)
        weights = "untrained (initial weights: the forecast is not meaningful, the latency is)"

    sim = SimSource(1, seed=args.seed, config=dataclasses.replace(
        build.sim, scene_types=(args.scene_type,), duration_s=0.1 * (args.frames - 1)))
    scene = sim.simulate("sim-0000")
    frames = [scene.frame(i) for i in range(args.frames)]
    origin = frames[0].ego_pose
    to_grid = world_to_frame(origin)
    seq = filter_input(frames, origin)
    grid, net = build.filter.grid, build.network_grid
    map_image = raster.map_raster(net, scene.world.map, to_grid)
    online = OnlineForecaster(config, graphdef, state.params, map_image)

    online_state = online.init()
    keys = jax.random.split(jax.random.key(args.seed), args.frames)
    seconds, shown = [], []
    compile_s = 0.0
    for t, frame in enumerate(frames):
        boxes = boxes_to_frame(to_grid, frame.vehicles.box)
        vehicle_mask = geometry.boxes_mask(grid, boxes)  # annotation semantics, as in training
        start = time.perf_counter()
        online_state, out = online.step(online_state, seq.points[t], seq.mask[t], seq.sensor_poses[t], seq.dts[t],
                                        vehicle_mask, keys[t])
        jax.block_until_ready(out)
        elapsed = time.perf_counter() - start
        if t == 0:
            compile_s = elapsed
        else:
            seconds.append(elapsed)
        shown.append((np.asarray(out.dogm), np.asarray(out.forecast), bool(out.ready), boxes, frame.timestamp_s))

    out_dir = pathlib.Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = "\n".join([
        f"online demo: {args.scene_type} scene, seed {args.seed}, {args.frames} scans; model {weights}",
        f"filter grid {grid.rows}x{grid.cols} at {grid.resolution_m} m, {build.filter.num_particles} particles; "
        f"network grid {net.rows}x{net.cols}; jax {jax.__version__} on {jax.devices()[0].platform}",
        latency_report(seconds, compile_s),
    ])
    (out_dir / "latency.txt").write_text(report + "\n")
    print(report)
    save_animation(out_dir / "online.gif", grid, net, map_image, shown)
    print(f"wrote {out_dir / 'online.gif'} and {out_dir / 'latency.txt'}")


def save_animation(path, grid, net, map_image, shown):
    """A GIF: per scan, the DOGM (true boxes outlined) and the forecast (cells with p >= 0.5,
    coloured by the earliest target time)."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 4.6))

    def draw(index):
        image, forecast, ready, boxes, timestamp = shown[index]
        for ax in (left, right):
            ax.clear()
        left.imshow(np.clip(image, 0, 1), extent=grid.extent_imshow())
        viz.plot_boxes(left, boxes)
        left.set_xlim(*grid.extent_imshow()[:2])
        left.set_ylim(*grid.extent_imshow()[2:])
        left.set_title(f"DOGM [R unknown, G dynamic, B static], t = {timestamp:.1f} s", fontsize=9)
        right.imshow(viz.time_coded_image(forecast >= 0.5, map_image), extent=net.extent_imshow())
        right.set_title("forecast p >= 0.5, +0.5 s (dark) ... +2.5 s (bright)" if ready else
                        "forecast (buffer filling)", fontsize=9)
        for ax in (left, right):
            ax.set_xlabel("right (m)")
            ax.set_ylabel("ahead (m)")
        return []

    anim = animation.FuncAnimation(fig, draw, frames=len(shown), blit=False)
    anim.save(path, writer=animation.PillowWriter(fps=5), dpi=70)
    plt.close(fig)


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
