"""How the DOGM filter separates static from dynamic and estimates velocities, over seeds.

    python -m experiments.filter_check [--seeds 0 1 2] [--grids small paper] [--out out/filter_check]
                                       [--turn-rate-noise 0.5] [--face-heading 0] [--face-turn-rate 0]
                                       [--motion-gate 0]

Runs `dogm_jax.eval.filter_check.check_scene` on the check scenes of `dogm_jax.sim.synthetic`
(the ego driving toward a wall past a parked car, a pole and an occluder at 5, 10 and 15 m/s; a car
crossing, receding, oncoming and turning) and prints one Markdown table per grid: per scene the
worst-frame share of static-object cells with D > 0.5, the parked-car cells observed for 1 s that
are static-dominant, the moving car's dynamic-dominant share after 1 s of observation, its mean
and per-cell speed error and the velocity spread after 2 s of observation (`observed_for`); mean
over the seeds with [min, max]. Writes
``filter_check_<grid>.png``: the velocity error and the static cells' D > 0.5 share over time.

Grids: ``small`` = 50 x 30 m at 0.2 m with 2^16 particles (the tests' check grid); ``paper`` =
the paper's 60 x 60 m at 0.1 m with 2^18 particles. The lidar: 32 rings x 1084 azimuths, 60 m.
``--turn-rate-noise``: `FilterParams.turn_rate_noise_rad_per_sqrt_s` (the default 0.25:
coordinated-turn particles; 0: they move straight, and the face turn rate does nothing).
``--face-heading``: `FilterParams.face_heading_concentration` (the default 6; 0: the filter
without the face heading). ``--face-turn-rate``: `FilterParams.face_turn_rate_std_rad_per_s` and
``edge_turn_gate_rad_per_s`` together (the defaults, 1.5 and 0.15, for anything but 0; 0: both off).
``--motion-gate``: `FilterParams.vacancy_motion_gate` (the default 1; 0: the filter without it).
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dogm_jax.eval.filter_check import check_scene, observed_for  # noqa: E402
from dogm_jax.filter import FilterParams  # noqa: E402
from dogm_jax.grid import GridSpec  # noqa: E402
from dogm_jax.sim import synthetic  # noqa: E402
from dogm_jax.sim.lidar import LidarSpec  # noqa: E402

LIDAR = LidarSpec(num_rings=32, num_azimuth=1084, max_range_m=60.0)
GRIDS = {
    "small": FilterParams(grid=GridSpec(-5.0, 45.0, -15.0, 15.0, 0.2), num_particles=2**16, num_birth_particles=2**13,
                          max_range_m=60.0),
    "paper": FilterParams(max_range_m=60.0),
}
SCENES = {
    "ego 5 m/s toward a wall, past parked car / pole / occluder; car crossing 7 m/s": lambda: synthetic.approach_scene(5.0, 3.0),
    "same, ego 10 m/s": lambda: synthetic.approach_scene(10.0, 3.0),
    "same, ego 15 m/s (static objects only: the crossing car is beyond the grid)": lambda: synthetic.approach_scene(15.0, 3.0),
    "crossing 7 m/s, static ego": lambda: synthetic.vehicle_scene("crossing", 7.0, 0.0),
    "crossing 7 m/s, ego 5 m/s": lambda: synthetic.vehicle_scene("crossing", 7.0, 5.0),
    "receding 5 m/s, static ego": lambda: synthetic.vehicle_scene("away", 5.0, 0.0),
    "receding 8 m/s, static ego": lambda: synthetic.vehicle_scene("away", 8.0, 0.0),
    "receding 12 m/s, ego 5 m/s": lambda: synthetic.vehicle_scene("away", 12.0, 5.0),
    "oncoming 10 m/s, ego 5 m/s": lambda: synthetic.vehicle_scene("toward", 10.0, 5.0),
    "turning 7 m/s (0.35 rad/s), static ego": lambda: synthetic.vehicle_scene("turning", 7.0, 0.0),
}
MIN_STATIC_CELLS = 20  # frames with fewer observed static-object cells are not counted


def _when_observed(result, values, seconds: float) -> float:
    """``values`` at `observed_for` ``seconds``; NaN where the scene's moving car is never observed
    (a check of the static objects only)."""
    return values[observed_for(result, seconds)] if np.any(result.moving_cells > 0) else np.nan


def summarise(results) -> dict[str, tuple[float, float, float]]:
    """Per figure: (mean, min, max) over the seeds' results (NaN for a figure no seed has)."""
    rows = {
        "static D>0.5 (worst frame)": [np.nanmax(np.where(r.static_cells >= MIN_STATIC_CELLS, r.static_dynamic_share, np.nan), initial=0.0)
                                       for r in results],
        "parked S>=D after 1 s": [np.nanmin(r.parked_static_share_1s) for r in results],
        "moving D>S after 1 s observed": [_when_observed(r, r.moving_dynamic_share, 1.0) for r in results],
        "speed error after 2 s observed": [_when_observed(r, r.mean_velocity_error, 2.0) for r in results],
        "per-cell error after 2 s observed": [_when_observed(r, r.cell_velocity_error, 2.0) for r in results],
        "spread after 2 s observed": [_when_observed(r, r.velocity_spread, 2.0) for r in results],
    }
    return {k: (float(np.nanmean(v)), float(np.nanmin(v)), float(np.nanmax(v))) if np.any(np.isfinite(v)) else (np.nan,) * 3
            for k, v in rows.items()}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.filter_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--grids", nargs="+", default=["small", "paper"], choices=sorted(GRIDS))
    p.add_argument("--out", default="out/filter_check")
    defaults = FilterParams()
    p.add_argument("--turn-rate-noise", type=float, default=defaults.turn_rate_noise_rad_per_sqrt_s,
                   help="FilterParams.turn_rate_noise_rad_per_sqrt_s (default %(default)s; 0: straight particles)")
    p.add_argument("--face-heading", type=float, default=defaults.face_heading_concentration,
                   help="FilterParams.face_heading_concentration (default %(default)s; 0: off)")
    p.add_argument("--face-turn-rate", choices=["on", "0"], default="on",
                   help="the face turn rate and the edge velocity's turn gate at their defaults (on) or off (0)")
    p.add_argument("--motion-gate", type=float, default=defaults.vacancy_motion_gate,
                   help="FilterParams.vacancy_motion_gate (default %(default)s; 0: off)")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for grid_name in args.grids:
        params = GRIDS[grid_name].replace(turn_rate_noise_rad_per_sqrt_s=args.turn_rate_noise,
                                          face_heading_concentration=args.face_heading, vacancy_motion_gate=args.motion_gate)
        if args.face_turn_rate == "0":
            params = params.replace(face_turn_rate_std_rad_per_s=0.0, edge_turn_gate_rad_per_s=0.0)
        g = params.grid
        print(f"\n### {grid_name}: {g.rows} x {g.cols} cells at {g.resolution_m} m, {params.num_particles} particles; "
              f"turn-rate noise {args.turn_rate_noise} rad/s/sqrt(s); face heading {args.face_heading}; face turn rate "
              f"{params.face_turn_rate_std_rad_per_s} rad/s, edge turn gate {params.edge_turn_gate_rad_per_s} rad/s; "
              f"vacancy motion gate {params.vacancy_motion_gate}; seeds {args.seeds}; "
              f"mean [min, max]\n", flush=True)
        all_results = {name: [check_scene(params, make(), lidar=LIDAR, seed=s) for s in args.seeds] for name, make in SCENES.items()}
        columns = list(summarise(next(iter(all_results.values()))).keys())
        print("| scene | " + " | ".join(columns) + " |")
        print("|---|" + "---:|" * len(columns))
        for name, results in all_results.items():
            cells = [f"{m:.3f} [{lo:.3f}, {hi:.3f}]" if not np.isnan(m) else "–" for m, lo, hi in summarise(results).values()]
            print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
        save_curves(out / f"filter_check_{grid_name}.png", all_results, grid_name)
        print(f"\nwrote {out / f'filter_check_{grid_name}.png'}")


def save_curves(path, all_results, grid_name):
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name, results in all_results.items():
        t = 0.1 * np.arange(len(results[0].mean_velocity_error))
        if not np.all(np.isnan(results[0].true_speed)) and results[0].true_speed.max() > 0:
            top.plot(t, np.nanmean([r.mean_velocity_error for r in results], 0), label=name)
        share = [np.where(r.static_cells >= MIN_STATIC_CELLS, r.static_dynamic_share, np.nan) for r in results]
        bottom.plot(t, np.nanmean(share, 0), label=name)
    top.set_ylabel("speed error of the moving car (m/s)")
    top.set_ylim(0, 6)
    top.axhline(0.5, color="k", lw=0.5, ls="--")
    bottom.set_ylabel("static-object cells with D > 0.5")
    bottom.axhline(0.01, color="k", lw=0.5, ls="--")
    bottom.set_xlabel("time since the first scan (s)")
    top.legend(fontsize=6)
    top.set_title(f"DOGM filter checks ({grid_name} grid), mean over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cli():
    main()


if __name__ == "__main__":
    cli()
