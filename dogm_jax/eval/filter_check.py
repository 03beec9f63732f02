"""How well the DOGM filter separates static from dynamic and estimates velocities, per frame.

Runs the filter over a `synthetic.CheckScene` whose truth is known and measures, at every frame:

- static objects (walls, poles, parked cars): of their observed cells (inside the box, occupied
  mass S + D > 0.3), the share with D > 0.5 and the share that is static-dominant (S >= D); the
  cells where the filter holds more free than occupied mass although this very scan measured them
  occupied ("free space inside an object");
- moving vehicles: the share of observed cells that is dynamic-dominant (D > S); the speed of the
  vehicle's D-weighted mean velocity and its error against the truth; the D-weighted mean of
  the per-cell velocity errors; the velocity spread inside the vehicle (D-weighted mean of the
  per-cell standard deviation ``sqrt(var_x + var_y)``). The truth of a cell is the velocity of
  the vehicle's body there, ``v + omega x (p - c)`` (a turning car's inner side and its rear,
  which swings out, move otherwise than its centre: 0.3-0.8 m/s at 0.35 rad/s), and the mean's
  truth is the same D-weighted mean of it (for a straight car both are its velocity).

"Observed for 1 s": a cell's age is the number of consecutive frames it has been observed.
The moving vehicle's figures "after 1 s" and "after 2 s" are read at `observed_for`: that long
after the first frame with any observed cell of it (the issue's "after 2 s of observation"), not
after the scene's first scan. A car that enters the field of view late would otherwise be judged
on fewer frames.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax import geometry
from dogm_jax.filter import FilterParams, dogm, inverse_sensor_model
from dogm_jax.sim import synthetic
from dogm_jax.sim.lidar import LidarSpec

OBSERVED_OCCUPANCY = 0.3
FRAME_DT_S = 0.1  # `check_scene` simulates its scenes at 10 Hz


class FrameCheck(NamedTuple):
    """Per-frame figures, each ``(T,)`` float64 (NaN where nothing was observed)."""

    static_cells: np.ndarray  # observed cells of static objects
    static_dynamic_share: np.ndarray  # of those, D > 0.5
    static_dominant_share: np.ndarray  # of those, S >= D
    parked_static_share_1s: np.ndarray  # parked-car cells observed >= 10 frames: S >= D
    free_inside_measured: np.ndarray  # static-object cells measured occupied (m_O > 0.5) but F > S + D
    moving_cells: np.ndarray  # observed cells of the moving vehicles
    moving_dynamic_share: np.ndarray  # of those, D > S
    speed: np.ndarray  # speed of the D-weighted mean velocity of the (first) moving vehicle
    true_speed: np.ndarray
    mean_velocity_error: np.ndarray  # |mean estimated velocity - its truth (the D-weighted body velocities)|, m/s
    cell_velocity_error: np.ndarray  # D-weighted mean over cells of |cell velocity - the body's velocity there|
    velocity_spread: np.ndarray  # D-weighted mean of the per-cell sqrt(var_x + var_y)


_evidence = jax.jit(inverse_sensor_model)
_velocity = jax.jit(dogm.velocity_field)


def _masks(grid, boxes):
    return np.asarray(geometry.box_masks(grid, jnp.asarray(boxes[:, :5], jnp.float32)))


def check_scene(params: FilterParams, scene: synthetic.CheckScene, *, lidar: LidarSpec = LidarSpec(), seed: int = 0) -> FrameCheck:
    """Simulate ``scene`` (lidar noise from ``seed``), run the filter (seed + 1) and measure it."""
    seq = synthetic.simulate(scene.world, scene.num_frames, FRAME_DT_S, jax.random.key(seed), lidar, ego_velocity=scene.ego_velocity)
    state = dogm.init(params)
    keys = jax.random.split(jax.random.key(seed + 1), scene.num_frames)
    static_ids, moving_ids, parked_ids = (np.asarray(ids, np.int64) for ids in (scene.static_ids, scene.moving_ids, scene.parked_ids))
    age = np.zeros(params.grid.shape, np.int64)
    rows = {name: [] for name in FrameCheck._fields}
    for t in range(scene.num_frames):
        args = (seq.points[t], seq.mask[t], seq.sensor_poses[t])
        state, _ = dogm.step(state, *args, seq.dts[t], params, keys[t])
        evidence, _ = _evidence(*args, params)
        static, dynamic, free = (np.asarray(a) for a in (state.static, state.dynamic, state.free))
        occupied = static + dynamic
        observed = occupied > OBSERVED_OCCUPANCY
        age = np.where(observed, age + 1, 0)
        masks = _masks(params.grid, seq.boxes[t])
        static_region = masks[static_ids].any(0) if len(static_ids) else np.zeros_like(observed)
        parked_region = masks[parked_ids].any(0) if len(parked_ids) else np.zeros_like(observed)
        cells = static_region & observed
        rows["static_cells"].append(cells.sum())
        rows["static_dynamic_share"].append(_share(dynamic[cells] > 0.5))
        rows["static_dominant_share"].append(_share(static[cells] >= dynamic[cells]))
        old = parked_region & observed & (age >= 10)
        rows["parked_static_share_1s"].append(_share(static[old] >= dynamic[old]))
        measured = static_region & (np.asarray(evidence.occupied) > 0.5)
        rows["free_inside_measured"].append(float(np.sum(measured & (free > occupied))))

        car = masks[moving_ids[0]] & observed if len(moving_ids) else np.zeros_like(observed)
        rows["moving_cells"].append(car.sum())
        rows["moving_dynamic_share"].append(_share(dynamic[car] > static[car]))
        truth = synthetic.velocities_at(scene.world, t * FRAME_DT_S)[moving_ids[0]] if len(moving_ids) else np.zeros(2)
        rows["true_speed"].append(float(np.hypot(*truth)))
        mean, cov = (np.asarray(a) for a in _velocity(state, params))
        weight = dynamic[car]
        if weight.sum() > 1e-6:
            cell_truth = body_velocities(params.grid, seq.boxes[t][moving_ids[0]], truth, _yaw_rate(scene.world, moving_ids[0]))[car]
            estimate = (mean[car] * weight[:, None]).sum(0) / weight.sum()
            rows["speed"].append(float(np.hypot(*estimate)))
            rows["mean_velocity_error"].append(float(np.hypot(*(estimate - (cell_truth * weight[:, None]).sum(0) / weight.sum()))))
            per_cell = np.hypot(*(mean[car] - cell_truth).T)
            rows["cell_velocity_error"].append(float((per_cell * weight).sum() / weight.sum()))
            spread = np.sqrt(np.maximum(cov[car][:, 0] + cov[car][:, 2], 0.0))
            rows["velocity_spread"].append(float((spread * weight).sum() / weight.sum()))
        else:
            for name in ("speed", "mean_velocity_error", "cell_velocity_error", "velocity_spread"):
                rows[name].append(np.nan)
    return FrameCheck(**{name: np.asarray(values, np.float64) for name, values in rows.items()})


def observed_for(check: FrameCheck, seconds: float) -> int:
    """The frame at which the (first) moving vehicle has been observed for ``seconds``: its first
    frame with observed cells (``moving_cells > 0``) plus ``seconds`` at 10 Hz. A car observed from
    the first scan on has been observed for 1 s at frame 10. An occlusion afterwards does not
    restart the count."""
    seen = np.flatnonzero(check.moving_cells > 0)
    if seen.size == 0:
        raise ValueError("observed_for: the scene's moving vehicle is never observed; pass a scene whose car enters "
                         "the sensor's field of view (CheckScene.moving_ids)")
    frame = int(seen[0]) + int(round(seconds / FRAME_DT_S))
    if frame >= len(check.moving_cells):
        raise ValueError(f"observed_for: the moving vehicle is first observed at frame {seen[0]}, so {seconds} s of "
                         f"observation need frame {frame}, past the scene's {len(check.moving_cells)} frames; "
                         "simulate a longer scene (CheckScene.num_frames)")
    return frame


def body_velocities(grid, box, velocity, yaw_rate: float) -> np.ndarray:
    """``(H, W, 2)`` the velocity of a rigid body at every cell centre: ``velocity`` ``(2,)`` of
    its centre (``box[:2]``) plus ``yaw_rate x (p - centre)``."""
    x, y = grid.cell_centers(np)
    rx, ry = np.broadcast_arrays(x - box[0], y - box[1])
    return np.stack([velocity[0] - yaw_rate * ry, velocity[1] + yaw_rate * rx], -1)


def _yaw_rate(world: synthetic.BoxWorld, index: int) -> float:
    return 0.0 if world.yaw_rates is None else float(world.yaw_rates[index])


def _share(flags) -> float:
    return float(np.mean(flags)) if flags.size else np.nan
