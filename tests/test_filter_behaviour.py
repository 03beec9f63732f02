"""The filter's behaviour on scenes with known truth: walls, a crossing car, a parked car."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_world

from dogm_jax import geometry
from dogm_jax.eval.filter_check import check_scene, observed_for
from dogm_jax.filter import FilterParams, forecast, init, run, velocity_field
from dogm_jax.grid import GridSpec
from dogm_jax.sim import synthetic
from dogm_jax.sim.lidar import LidarSpec

FREE, STATIC, DYNAMIC, UNKNOWN = range(4)


def dominant(state):
    """(H, W) index of the largest of the four masses."""
    return np.asarray(jnp.argmax(jnp.stack([state.free, state.static, state.dynamic, state.unknown]), axis=0))


def run_scene(params, seq, seed=1):
    final, out = run(init(params), seq.points, seq.mask, seq.sensor_poses, seq.dts, params, jax.random.key(seed))
    return final, out


def test_static_wall_becomes_static_with_free_space_before_and_unknown_behind(small_params, simulate_small):
    grid = small_params.grid
    # A 0.6 m thick, 3 m high wall across the field 15 m ahead, y in [-10, 10].
    seq = simulate_small(box_world((15.3, 0.0, 0.0, 0.6, 20.0, 3.0, 0.0, 0.0)), 10)
    final, _ = run_scene(small_params, seq)
    dom = dominant(final)
    x, y = (np.asarray(a) for a in grid.cell_centers())
    lateral = np.abs(y) < 8.0
    # The sensor sees the wall's front face, x in [15.0, 15.2]: 1-2 cells.
    wall = (x > 14.95) & (x < 15.2) & lateral
    between = (x > 3.0) & (x < 14.0) & lateral
    behind = (x > 16.5) & (x < 24.0) & (np.abs(y) < 6.0)
    frac = lambda region, state: float(np.mean(dom[region] == state))
    wall_static, between_free, behind_unknown = frac(wall, STATIC), frac(between, FREE), frac(behind, UNKNOWN)
    print(f"wall static-dominant {wall_static:.3f}, free before {between_free:.3f}, unknown behind {behind_unknown:.3f}")
    assert wall_static > 0.9
    assert between_free > 0.95
    assert behind_unknown > 0.95


def observed_car_cells(params, box, static, dynamic):
    """Cells inside ``box`` ``(6,)`` with occupied mass > 0.3, and the static, dynamic masses there."""
    inside = np.asarray(geometry.box_masks(params.grid, jnp.asarray(box[None, :5]))[0])
    static, dynamic = np.asarray(static), np.asarray(dynamic)
    cells = inside & (static + dynamic > 0.3)
    return cells, static[cells], dynamic[cells]


def velocity_error(params, final, cells, truth):
    mean, _ = velocity_field(final, params)
    weights = np.asarray(final.dynamic)[cells]
    estimate = (np.asarray(mean)[cells] * weights[:, None]).sum(0) / weights.sum()
    return estimate, float(np.hypot(*(estimate - np.asarray(truth))))


# "Dynamic-dominant" here: of the occupied mass, the dynamic part is the larger (D > S). Unknown
# and free compete with occupancy itself near a car's edges, which is not what is tested here.
# Dynamic dominance is checked after 10 frames; the velocity after `velocity_frames`.
@pytest.mark.parametrize(
    "name, car, velocity, min_dynamic, velocity_frames",
    [
        # Driving away along the road: rear face perpendicular to the motion.
        ("away 5 m/s", (8.0, -2.0, 0.0, 4.5, 1.9, 1.6), (5.0, 0.0), 0.6, 10),
        # 0.56 measured with this 16-ring lidar (0.84 before issue 15): the inside of a receding
        # car is born dynamic only once the free space behind it has shown the motion.
        ("away 8 m/s", (8.0, -2.0, 0.0, 4.5, 1.9, 1.6), (8.0, 0.0), 0.5, 10),
        # Crossing 12 m ahead, long side to the sensor: the visible face slides along itself (the
        # aperture problem), so only its two ends tell the speed. After 1 s every speed that
        # keeps a particle on the 4.5 m face (about 3.5-12.5 m/s) is still nearly as likely;
        # measured error with seeds 1-5: 2.0-2.2 m/s after 10 frames, 1.0-1.1 after 20
        # (the estimate is low: newborn mass at the leading end carries the
        # zero-mean velocity prior until the particles that kept up replace it).
        ("crossing 8 m/s", (12.0, 7.0, -np.pi / 2, 4.5, 1.9, 1.6), (0.0, -8.0), 0.8, 20),
    ],
)
def test_moving_car_becomes_dynamic_with_its_velocity(small_params, simulate_small, name, car, velocity, min_dynamic, velocity_frames):
    seq = simulate_small(box_world(car + velocity), velocity_frames)
    final, out = run_scene(small_params, seq)
    image_10 = np.asarray(out.image[9])  # channels [unknown, dynamic, static]
    cells_10, static_10, dynamic_10 = observed_car_cells(small_params, seq.boxes[9][0], image_10[..., 2], image_10[..., 1])
    dynamic_fraction = float(np.mean(dynamic_10 > static_10))
    cells, _, _ = observed_car_cells(small_params, seq.boxes[-1][0], final.static, final.dynamic)
    estimate, error = velocity_error(small_params, final, cells, velocity)
    print(f"{name}: {cells_10.sum()} observed cells at frame 10, dynamic-dominant {dynamic_fraction:.2f}; "
          f"velocity after {velocity_frames} frames {estimate.round(2)} (error {error:.2f} m/s)")
    assert cells_10.sum() >= 15 and cells.sum() >= 15
    assert dynamic_fraction > min_dynamic
    assert error < 1.5


def test_parked_car_becomes_static(small_params, simulate_small):
    seq = simulate_small(box_world((12.0, 3.0, 0.0, 4.5, 1.9, 1.6, 0.0, 0.0)), 10)
    final, _ = run_scene(small_params, seq)
    cells, static, dynamic = observed_car_cells(small_params, seq.boxes[-1][0], final.static, final.dynamic)
    static_fraction = float(np.mean(static > dynamic))
    print(f"parked car: {cells.sum()} observed cells, static-dominant {static_fraction:.2f}")
    assert cells.sum() >= 15
    assert static_fraction > 0.9


def test_forecast_moves_the_dynamic_mass_at_its_velocity_and_keeps_static_mass(small_params, simulate_small):
    # A car driving away at 5 m/s and a parked car; after 10 frames, forecast 1 s (2 x 0.5 s).
    world = box_world((8.0, -2.0, 0.0, 4.5, 1.9, 1.6, 5.0, 0.0), (12.0, 5.0, 0.0, 4.5, 1.9, 1.6, 0.0, 0.0))
    seq = simulate_small(world, 10)
    final, _ = run_scene(small_params, seq)
    images = np.asarray(forecast(final, small_params, dt=0.5, num_steps=2))
    noisy = np.asarray(forecast(final, small_params, dt=0.5, num_steps=2, key=jax.random.key(3)))
    assert images.shape == (2,) + small_params.grid.shape + (3,)
    x, y = (np.asarray(a) for a in small_params.grid.cell_centers())
    lane = np.abs(y + 2.0) < 2.0

    def dynamic_centroid_x(dynamic):
        weights = np.where(lane, dynamic, 0.0)
        return float((weights * x).sum() / weights.sum())

    now = dynamic_centroid_x(np.asarray(final.dynamic))
    later = dynamic_centroid_x(images[1, ..., 1])
    print(f"dynamic mass centroid x: {now:.2f} m now, {later:.2f} m forecast at +1 s")
    assert abs((later - now) - 5.0) < 1.0
    assert abs((dynamic_centroid_x(noisy[1, ..., 1]) - now) - 5.0) < 1.0  # process noise spreads, does not shift
    parked = np.asarray(geometry.box_masks(small_params.grid, jnp.asarray(seq.boxes[-1][1:2, :5]))[0])
    assert np.sum(images[1, ..., 2][parked]) > 0.9 * np.sum(np.asarray(final.static)[parked])
    # Without measurements nothing is born: the dynamic mass does not grow.
    assert float(np.sum(images[1, ..., 1])) <= float(np.sum(final.dynamic)) * 1.01


# The conditions that turned static objects dynamic (issue 15): a moving ego, an occluder whose
# shadow sweeps a wall, a parked car, a pole and a roof first seen at close range; and vehicles
# crossing, receding, approaching and turning while the ego drives. A 50 x 30 m grid at 0.2 m, a
# 32-ring lidar with roofs on the cars, 2^16 particles (measured with seed 0, see the README).
CHECK_GRID = GridSpec(-5.0, 45.0, -15.0, 15.0, 0.2)
CHECK_LIDAR = LidarSpec(num_rings=32, num_azimuth=1084, max_range_m=60.0)


# The velocity figures are means over these seeds: a particle filter's path is chaotic, so one
# seed's error after 2 s moves by up to +-0.3 m/s with float32 rounding (another jax version, a
# changed fusion); the mean of six moves far less (of three, up to +-0.2).
SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def check_params():
    return FilterParams(grid=CHECK_GRID, num_particles=2**16, num_birth_particles=2**13, num_azimuth_bins=720, max_range_m=60.0)


@pytest.mark.parametrize("ego_speed", [5.0, 10.0, 15.0])
def test_static_objects_stay_static_while_the_ego_drives_past_them(check_params, ego_speed):
    result = check_scene(check_params, synthetic.approach_scene(ego_speed, 3.0), lidar=CHECK_LIDAR, seed=0)
    counted = result.static_cells >= 20
    worst = float(np.nanmax(result.static_dynamic_share[counted]))
    parked = float(np.nanmin(result.parked_static_share_1s))
    print(f"ego {ego_speed} m/s: static-object cells with D > 0.5, worst frame {worst:.3f}; parked car cells observed "
          f">= 1 s static-dominant {parked:.2f}; free-dominant cells measured occupied {result.free_inside_measured.max():.0f}")
    # 0.000 / 0.000 / 0.000 measured at 5 / 10 / 15 m/s (0.007 / 0.003 / 0.038, the parked car
    # 0.95 static-dominant at 15 m/s, without the static surface and unseen guards; 0.003 / 0.003
    # without the vacancy's motion gate too, 0.003 / 0.014 without the reveal guard as well;
    # 0.043 / 0.026 before the vacancy check and motion evidence)
    assert worst < 0.01
    assert parked >= 0.95
    assert result.free_inside_measured.max() == 0


def test_a_surface_revealed_beside_cells_just_seen_free_stays_static(check_params):
    """Passing an occluder, a 10 m/s ego sees the cells beyond its back face free from the face's
    own plane, then the face from behind: its returns fall on both sides of the cell boundary it
    lies on, into the cells just seen free. Counted as arrivals, they made motion evidence and
    the face, revealed out of unknown space, was born dynamic (9 of its 29 cells D 0.8, a frame
    with 1.4 % of the static-object cells D > 0.5); the reveal guard (`dogm.arrival_cells`) does
    not count arrivals beside a surface the scan reveals. Seed 0, worst frame: 0.003 with it,
    0.015 without (jax 0.10.2; 0.014 under 0.12.1)."""
    scene = synthetic.approach_scene(10.0, 3.0)
    worst = {}
    for guard in (True, False):
        result = check_scene(check_params.replace(reveal_guard=guard), scene, lidar=CHECK_LIDAR, seed=0)
        worst[guard] = float(np.nanmax(result.static_dynamic_share[result.static_cells >= 20]))
    print(f"approach scene, ego 10 m/s: static-object cells with D > 0.5, worst frame {worst[True]:.3f} with the reveal "
          f"guard, {worst[False]:.3f} without")
    assert worst[True] < 0.01 <= worst[False]


@pytest.mark.slow
@pytest.mark.parametrize("guard, seeds", [("unseen_guard", (0, 1, 2)), ("static_surface_guard", (0, 3, 5))])
def test_the_motion_evidence_guards_keep_a_parked_car_passed_at_15_mps_static(check_params, guard, seeds):
    """A 15 m/s ego passing the approach scene's parked car at 2.5 m makes one stray conflicting
    cell beside it: the cell behind its rear face seen free past the corner once the face turned
    out of sight (frame 19; `dogm.departure_cells`), or, on some seeds, the cell beside its side
    face at the front corner, which the face's returns reach by turns, seen occupied again
    (frame 21-22; `dogm.arrival_cells`). Either saturates the block's motion evidence, and the
    car's roof, coming into view out of unknown space beside it, is born dynamic. Worst frame's
    static-object cells with D > 0.5 (small grid, jax 0.10.2): 0.000 on every seed with both
    guards; without the unseen guard 0.024 / 0.028 / 0.032 (seeds 0-2), without the static
    surface guard 0.015 / 0.020 / 0.022 (seeds 0, 3, 5), without both 0.028-0.038."""
    scene = synthetic.approach_scene(15.0, 3.0)
    worst = {}
    for on in (True, False):
        results = [check_scene(check_params.replace(**{guard: on}), scene, lidar=CHECK_LIDAR, seed=seed) for seed in seeds]
        worst[on] = [float(np.nanmax(r.static_dynamic_share[r.static_cells >= 20], initial=0.0)) for r in results]
    print(f"approach scene, ego 15 m/s (seeds {seeds}): static-object cells with D > 0.5, worst frame {worst[True]} with "
          f"the {guard}, {worst[False]} without")
    assert max(worst[True]) < 0.01 <= min(worst[False])


# The targets (speed error < 0.5 m/s and per cell < 1 m/s after 2 s of observation;
# >= 90 % of the cells dynamic-dominant after 1 s of it), each car's where it is met (every car
# here since the face turn rate). "Of observation": from the car's
# first observed frame (`filter_check.observed_for`): the crossing car beside a moving ego enters
# at frame 2, the oncoming one at frame 6; the others are seen from the first scan. The error's
# truth is the body's velocity at each cell (`filter_check`: a turning car's inner side and rear
# move otherwise than its centre). Measured with the edge fits' departure pooling (seeds 0-5, jax
# 0.10.2; error / per-cell error after 2 s in m/s, dynamic-dominant share after 1 s): away at
# 5 m/s 0.42 / 0.43, 1.00 (0.70 / 0.70 without the pooling); away at 12 m/s 0.14 / 0.32, 1.00;
# toward 0.48 / 0.49, 1.00; turning 0.21 / 0.56, 1.00; crossing beside a moving ego 0.17 / 0.29,
# 0.97; crossing seen by a static ego 0.20 / 0.38, 1.00; the approach scene's crossing car 0.35 /
# 0.48, 1.00 with a 5 m/s ego and 0.16 / 0.51, 1.00 with a 10 m/s one. With the motion evidence's
# static surface and unseen guards, before the pooling: away 0.12 / 0.32, 1.00; toward 0.48 / 0.49, 1.00; turning 0.21 / 0.56, 1.00;
# crossing beside a moving ego 0.15 / 0.28, 0.97; crossing seen by a static ego 0.17 / 0.36, 1.00;
# the approach scene's crossing car 0.38 / 0.51, 1.00 with a 5 m/s ego (seeds 6-11: 0.30, 0.26
# without the guards) and 0.15 / 0.53, 1.00 with a 10 m/s one. Before the guards, with the
# vacancy's motion gate (the same figures): away 0.12 / 0.32,
# 1.00; toward 0.50 (0.498) / 0.51, 1.00; turning 0.21 / 0.56, 1.00; crossing beside a moving ego
# 0.16 / 0.29, 0.97; crossing seen by a static ego 0.17 / 0.36, 1.00; the approach scene's crossing
# car 0.31 / 0.42, 1.00 with a 5 m/s ego and 0.24 / 0.51, 1.00 with a 10 m/s one (0.85 dynamic-
# dominant without the gate; jax 0.12.1: toward 0.41, the approach scenes 0.41 and 0.23). With the
# face turn rate, before the motion gate: away 0.13 / 0.32, 1.00;
# toward 0.47 / 0.48, 1.00; turning 0.21 / 0.57, 1.00; crossing beside a moving ego 0.15 / 0.31,
# 0.97; crossing seen by a static ego 0.13 / 0.31, 1.00; the approach scene's crossing car 0.23 /
# 0.33, 0.93. With straight particles and the face heading (the filter before it): away 0.15 / 0.32, 1.00;
# toward 0.44 / 0.45, 1.00; turning 0.64 / 0.82, 1.00; crossing beside a moving ego 0.19 / 0.33,
# 0.97; crossing seen by a static ego 0.13 / 0.31, 1.00; the approach scene's crossing car 0.27 /
# 0.38, 0.93. Read from the first scan instead, as before 2026-12-24 (late): toward 0.37 / 0.37;
# crossing beside a moving ego 0.14 / 0.54, 0.89. Without the face heading (the filter before,
# the same truth): turning 1.54; against the centre's velocity, as measured before (jax 0.10.2 /
# 0.12.1): away 0.08 / 0.39 (0.06 / 0.40); toward 0.39 / 0.56; turning 1.78 / 1.89 (1.82 / 1.93);
# crossing beside a moving ego 0.47 / 0.61, 0.85 (0.51 / 0.62, 0.84); seen by a static ego 0.27 /
# 0.43; the approach scene 0.78 / 0.96, 0.92 (0.74 / 0.90, 0.92). Earlier versions: the README.
@pytest.mark.parametrize(
    "name, scene, min_dynamic_1s, max_error_2s, max_cell_error_2s",
    [
        ("away 5 m/s", synthetic.vehicle_scene("away", 5.0, 0.0), 0.9, 0.5, 1.0),
        ("away 12 m/s, ego 5 m/s", synthetic.vehicle_scene("away", 12.0, 5.0), 0.9, 0.5, 1.0),
        ("toward 10 m/s, ego 5 m/s", synthetic.vehicle_scene("toward", 10.0, 5.0), 0.9, 0.5, 1.0),
        ("turning 7 m/s", synthetic.vehicle_scene("turning", 7.0, 0.0), 0.9, 0.5, 1.0),
        ("crossing 7 m/s, ego 5 m/s", synthetic.vehicle_scene("crossing", 7.0, 5.0), 0.9, 0.5, 1.0),
        ("crossing 7 m/s, static ego", synthetic.vehicle_scene("crossing", 7.0, 0.0), 0.9, 0.5, 1.0),
        ("approach 5 m/s: its crossing car", synthetic.approach_scene(5.0, 3.0), 0.9, 0.5, 1.0),
        ("approach 10 m/s: its crossing car", synthetic.approach_scene(10.0, 3.0), 0.9, 0.5, 1.0),
    ],
)
def test_moving_vehicles_become_dynamic_and_their_velocity_converges(check_params, name, scene, min_dynamic_1s, max_error_2s,
                                                                     max_cell_error_2s):
    _assert_the_moving_car_converges(check_params, name, scene, SEEDS, min_dynamic_1s, max_error_2s, max_cell_error_2s)


def _assert_the_moving_car_converges(params, name, scene, seeds, min_dynamic_1s, max_error_2s, max_cell_error_2s):
    """Run ``scene`` over ``seeds``, print the moving car's figures (means over the seeds, read
    after 1 s / 2 s of observation) and assert them, and static objects below 1 % D > 0.5."""
    results = [check_scene(params, scene, lidar=CHECK_LIDAR, seed=seed) for seed in seeds]
    at_1s, at_2s = ([observed_for(r, seconds) for r in results] for seconds in (1.0, 2.0))
    dynamic_1s = np.mean([r.moving_dynamic_share[t] for r, t in zip(results, at_1s)])
    error_2s = np.mean([r.mean_velocity_error[t] for r, t in zip(results, at_2s)])
    cell_error_2s = np.mean([r.cell_velocity_error[t] for r, t in zip(results, at_2s)])
    static_dynamic = max(np.nanmax(r.static_dynamic_share[r.static_cells >= 20], initial=0.0) for r in results)
    print(f"{name} (seeds {tuple(seeds)}; first observed at frame {observed_for(results[0], 0.0)}): dynamic-dominant after 1 s "
          f"observed {dynamic_1s:.2f}; error after 2 s observed: mean {error_2s:.2f} (per seed "
          f"{[round(float(r.mean_velocity_error[t]), 2) for r, t in zip(results, at_2s)]}), per cell {cell_error_2s:.2f} m/s; "
          f"spread {np.mean([r.velocity_spread[t] for r, t in zip(results, at_2s)]):.2f} m/s; static-object cells with D > 0.5 "
          f"{static_dynamic:.3f}")
    assert dynamic_1s >= min_dynamic_1s
    assert error_2s < max_error_2s
    assert cell_error_2s < max_cell_error_2s
    assert static_dynamic < 0.01


@pytest.mark.slow
def test_the_vacancy_arrival_gate_keeps_a_sliding_side_face_dynamic(check_params):
    """A crossing car's side face slides along itself: every cell along it stays measured occupied
    while its dynamic mass moves on. Without the gate that mass returned as static (vacated) or
    was re-born mostly static (unknown, once the block's motion evidence had decayed behind the
    car's front), and the face turned static from its rear; the cells' own arrival out of free
    space, while they stay occupied, now lets the next part of the car take its place. The car's
    cells dynamic-dominant after 1 s, seeds 0-5: 1.00 / 0.99 with it, 0.75 / 0.77 without (jax
    0.10.2 / 0.12.1; 0.85 / 0.86 with the gate's first version, 1 s and beta from the motion
    evidence alone). Static objects never fill out of free space: the static tests above run
    with it. Measured without the face heading, the filter the gate was made in: with it (the
    default) its particles keep the face's mass moving with the face, and the share is 0.97
    without the gate, 1.00 with it. (And with straight-moving particles, as then, and without the
    vacancy's motion gate, made after it, which covers much of the same case by the motion
    evidence: with it on, 0.90 without the arrival gate and 1.00 with it.)"""
    scene = synthetic.vehicle_scene("crossing", 7.0, 0.0)
    on_params = check_params.replace(face_heading_concentration=0.0, turn_rate_noise_rad_per_sqrt_s=0.0, vacancy_motion_gate=0.0)
    off_params = on_params.replace(vacancy_arrival_gate=0.0)
    on, off = ([check_scene(p, scene, lidar=CHECK_LIDAR, seed=seed) for seed in SEEDS] for p in (on_params, off_params))
    share_on, share_off = (np.mean([r.moving_dynamic_share[10] for r in rs]) for rs in (on, off))
    print(f"crossing 7 m/s, static ego (seeds {SEEDS}): dynamic-dominant after 1 s {share_on:.2f} with the gate, "
          f"{share_off:.2f} without")
    assert share_on >= share_off + 0.15


@pytest.mark.slow
def test_the_vacancy_motion_gate_keeps_a_side_face_out_of_a_shadow_dynamic(check_params):
    """Driving at 10 m/s toward the approach scene's wall, the ego sees the crossing car for two
    scans from the first one, then loses it behind the parked car, and sees it come out of that
    shadow front first: its near side face comes out of unknown space, with no arrivals. Those
    cells are born dynamic (motion evidence from the car's front), but once their mass moved on
    with the car, the vacated mass re-observed occupied returned as static and the face turned
    static from its rear (the vacancy's arrival gate needs arrivals). The motion gate lets the
    next part of the car take that mass's place where it was most of the cell's occupancy and
    there is motion nearby. The car's cells dynamic-dominant after 1 s, seeds 0-5, jax 0.10.2:
    1.00 with it, 0.85 without (0.86 with the static surface and unseen guards); the static
    objects stay below 1 % D > 0.5 in every frame."""
    scene = synthetic.approach_scene(10.0, 3.0)
    on, off = ([check_scene(p, scene, lidar=CHECK_LIDAR, seed=seed) for seed in SEEDS]
               for p in (check_params, check_params.replace(vacancy_motion_gate=0.0)))
    share_on, share_off = (np.mean([r.moving_dynamic_share[observed_for(r, 1.0)] for r in rs]) for rs in (on, off))
    static_on = max(np.nanmax(r.static_dynamic_share[r.static_cells >= 20], initial=0.0) for r in on)
    print(f"approach scene, ego 10 m/s (seeds {SEEDS}): its crossing car dynamic-dominant after 1 s {share_on:.2f} with "
          f"the motion gate, {share_off:.2f} without; static-object cells with D > 0.5, worst frame {static_on:.3f}")
    assert share_on >= share_off + 0.08
    assert static_on < 0.01


def _one_step_with_and_without(scene, on_params, off_params, num_frames=16):
    """From the state after 15 frames of ``scene`` (simulated for ``num_frames``: the lidar noise of
    each frame depends on it) filtered with ``off_params``, one step with each
    params on the same random numbers; asserts that the grids and event ages are equal (a
    likelihood only moves the velocity distribution inside each cell). Returns ``(seq, on, off)``."""
    from dogm_jax.filter import draw_step_noise, step_with_noise
    seq = synthetic.simulate(scene.world, num_frames, 0.1, jax.random.key(0), CHECK_LIDAR, ego_velocity=scene.ego_velocity)
    state, _ = run(init(off_params), seq.points[:15], seq.mask[:15], seq.sensor_poses[:15], seq.dts[:15], off_params, jax.random.key(1))
    args = (seq.points[15], seq.mask[15], seq.sensor_poses[15], seq.dts[15])
    noise = draw_step_noise(jax.random.key(2), on_params)
    on, _ = jax.jit(step_with_noise)(state, *args, on_params, noise)
    off, _ = jax.jit(step_with_noise)(state, *args, off_params, noise)
    for name in ("free", "static", "dynamic", "unknown", "edge_age"):
        assert np.array_equal(np.asarray(getattr(on, name)), np.asarray(getattr(off, name))), name
    return seq, on, off


@pytest.mark.slow
def test_the_edge_likelihood_moves_velocities_inside_cells_and_keeps_every_mass(check_params):
    """One step from the same state and random numbers, with and without the edge likelihood
    (`dogm.edge_likelihood`): the grids and the event ages are the same (only the velocity
    distribution inside each cell moves), and the particles on a crossing car are closer to its
    velocity with it. Two seconds on, the car's speed error is far smaller with it. Measured
    without the face heading, the filter the likelihood was made in: with it (the default) the
    face heading already sorts the particles of this axis-aligned car (the one-step errors are
    equal to 1e-4 m/s; over six seeds the README's figures). With straight-moving particles, as then."""
    scene = synthetic.vehicle_scene("crossing", 7.0, 0.0)
    on_params = check_params.replace(face_heading_concentration=0.0, turn_rate_noise_rad_per_sqrt_s=0.0)
    off_params = on_params.replace(edge_likelihood_std=0.0)
    seq, on, off = _one_step_with_and_without(scene, on_params, off_params, num_frames=21)
    box = seq.boxes[15][scene.moving_ids[0]]
    truth = np.asarray(synthetic.velocities_at(scene.world, 1.5))[scene.moving_ids[0], :2]

    def error_on_the_car(particles):
        inside = np.asarray(geometry.box_masks(CHECK_GRID, jnp.asarray(box[None, :5], jnp.float32))[0]).reshape(-1)
        cell = np.asarray(CHECK_GRID.flat_index(jnp.stack([particles.x, particles.y], -1))[0])
        on_car = inside[cell] & (np.asarray(particles.weight) > 0)
        v = np.stack([np.asarray(particles.vx), np.asarray(particles.vy)], -1)[on_car]
        return float(np.mean(np.hypot(*(v - truth).T))), int(on_car.sum())

    (error_on, n_on), (error_off, n_off) = error_on_the_car(on.particles), error_on_the_car(off.particles)
    print(f"particles on the crossing car after 1.6 s: mean |v - truth| {error_on:.2f} m/s with the edge likelihood "
          f"({n_on} particles), {error_off:.2f} without ({n_off})")
    assert min(n_on, n_off) > 100
    assert error_on < error_off
    with_it, without = (np.mean([check_scene(p, scene, lidar=CHECK_LIDAR, seed=seed).mean_velocity_error[20] for seed in SEEDS])
                        for p in (on_params, off_params))
    print(f"speed error after 2 s (seeds {SEEDS}): {with_it:.2f} m/s with it, {without:.2f} without")
    assert with_it < 0.75 * without


@pytest.mark.parametrize("grid", [CHECK_GRID, GridSpec.paper()], ids=["0.2 m", "0.1 m"])
def test_face_orientation_recovers_a_box_heading_modulo_90_degrees(grid):
    """A car's outline at a given yaw, rasterised: the faces' orientation in the blocks along its
    side and around its corner is the yaw modulo 90 degrees (the grid's rows run along -x and its
    columns along -y: a mirrored frame would give -yaw), and a disc, with faces at every angle,
    has little coherence (what it has is the staircase of its rasterised outline, along the grid's
    axes). Measured: errors at most 3.5 / 2.1 degrees (0.2 / 0.1 m cells), coherence 0.54-1.00;
    the disc 0.26 / 0.13."""
    from dogm_jax.filter.dogm import face_orientation, motion_blocks
    params = FilterParams(grid=grid)
    b, _, wc = motion_blocks(params)
    errors, coherences = [], []
    for yaw_deg in (0.0, 12.0, 27.0, 41.0, -20.0, 63.0):
        yaw = np.radians(yaw_deg)
        box = jnp.asarray([[10.0, 2.0, yaw, 4.5, 1.9]], jnp.float32)
        occupied = geometry.box_masks(grid, box)[0].astype(jnp.float32)
        face = np.asarray(face_orientation(occupied, params))
        # the blocks at the side's middle (1 m to its left) and at the front corner
        for along, across in ((0.0, 0.95), (2.25, 0.95)):
            x = 10.0 + along * np.cos(yaw) - across * np.sin(yaw)
            y = 2.0 + along * np.sin(yaw) + across * np.cos(yaw)
            row_f, col_f = grid.cell_of(np.asarray([x, y]))
            re, im = face[int(row_f) // b, int(col_f) // b]
            error = np.degrees((np.arctan2(im, re) / 4 - yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)
            errors.append(abs(error))
            coherences.append(np.hypot(re, im))
            assert abs(error) < 4.0 and np.hypot(re, im) > 0.5, (yaw_deg, along, error, np.hypot(re, im))
    xx, yy = grid.cell_centers(np)
    disc = ((xx - 10.0) ** 2 + (yy - 2.0) ** 2 < 1.5**2).astype(np.float32)
    row_f, col_f = grid.cell_of(np.asarray([10.0, 2.0]))
    re, im = np.asarray(face_orientation(jnp.asarray(disc), params))[int(row_f) // b, int(col_f) // b]
    print(f"{grid.resolution_m} m cells: heading error at most {max(errors):.1f} degrees, coherence "
          f"{min(coherences):.2f}-{max(coherences):.2f}; a disc's coherence {np.hypot(re, im):.2f}")
    assert np.hypot(re, im) < 0.35


@pytest.mark.parametrize("grid", [CHECK_GRID, GridSpec.paper()], ids=["0.2 m", "0.1 m"])
def test_face_turn_rate_measures_a_box_turning_and_not_one_sliding(grid):
    """`dogm.face_turn_rate` of a rasterised car outline at six yaws: turned by 0.35 rad/s over
    0.1 s about its centre, the valid blocks under it measure that rate on average; moved 0.7 m
    along its axis instead, about 0; a step of 0 s measures nothing; the NumPy twin agrees. One
    block's rate is noisy (the staircase of a rasterised outline changes as it turns: measured
    -0.2 to +0.9 rad/s per block on 0.2 m cells, per-yaw means 0.08-0.83), which is why the
    likelihood's std is 1.5 rad/s. Measured: means over the yaws 0.36 / 0.30 rad/s turned, +0.03 /
    -0.01 slid (0.2 / 0.1 m cells)."""
    from dogm_jax.filter import reference
    from dogm_jax.filter.dogm import _block_max, face_turn_rate
    params = FilterParams(grid=grid)
    dt, omega = 0.1, 0.35

    def outline(x, y, heading):
        return geometry.box_masks(grid, jnp.asarray([[x, y, heading, 4.5, 1.9]], jnp.float32))[0].astype(jnp.float32)

    means = {"turned": [], "slid": []}
    for yaw in np.radians([0.0, 12.0, 27.0, 41.0, -20.0, 63.0]):
        before = outline(10.0, 2.0, yaw)
        under = np.asarray(_block_max(before, params)) > 0
        cases = {"turned": outline(10.0, 2.0, yaw + omega * dt),
                 "slid": outline(10.0 + 0.7 * np.cos(yaw), 2.0 + 0.7 * np.sin(yaw), yaw)}
        for name, after in cases.items():
            rate, valid = (np.asarray(a) for a in face_turn_rate(before, after, jnp.float32(dt), params))
            twin_rate, twin_valid = reference.face_turn_rate(np.asarray(before), np.asarray(after), np.float32(dt), params)
            np.testing.assert_array_equal(twin_valid, valid)
            np.testing.assert_allclose(twin_rate, rate, atol=1e-4)
            assert np.all(rate[~valid] == 0) and np.all(np.abs(rate) < 1.0)
            measured = under & valid
            assert measured.sum() >= 2, (np.degrees(yaw), name)
            means[name].append(float(rate[measured].mean()))
        rate, valid = face_turn_rate(before, cases["turned"], jnp.float32(0.0), params)
        assert not np.any(np.asarray(valid)) and not np.any(np.asarray(rate))
    turned, slid = np.mean(means["turned"]), np.mean(means["slid"])
    print(f"{grid.resolution_m} m cells: turned at {omega} rad/s, measured {turned:.2f} (per yaw "
          f"{[round(m, 2) for m in means['turned']]}); slid, measured {slid:+.2f}")
    assert abs(turned - omega) < 0.1
    assert abs(slid) < 0.1


def test_the_check_measures_velocities_against_the_body_velocity_at_each_cell():
    """`filter_check.body_velocities`: a straight car's cells all move at its velocity; a turning
    one's at ``v + omega x (p - c)``: its left side slower in a left turn, its front swinging left."""
    from dogm_jax.eval.filter_check import body_velocities
    box = np.asarray([10.0, 2.0, 0.0, 4.5, 1.9], np.float32)
    straight = body_velocities(CHECK_GRID, box, np.asarray([7.0, 0.0]), 0.0)
    np.testing.assert_allclose(straight, np.broadcast_to([7.0, 0.0], straight.shape))
    turning = body_velocities(CHECK_GRID, box, np.asarray([7.0, 0.0]), 0.35)
    x, y = CHECK_GRID.cell_centers(np)
    for px, py, expected in ((10.1, 3.1, (7.0 - 0.35 * 1.0, 0.35 * 0.0)), (12.1, 2.1, (7.0 - 0.35 * 0.0, 0.35 * 2.0))):
        row, col = int(np.argmin(np.abs(x[:, 0] - px))), int(np.argmin(np.abs(y[0] - py)))
        rx, ry = x[row, 0] - 10.0, y[0, col] - 2.0
        np.testing.assert_allclose(turning[row, col], [7.0 - 0.35 * ry, 0.35 * rx], rtol=1e-5)
        np.testing.assert_allclose(turning[row, col], expected, atol=0.04)


def test_the_check_reads_a_late_car_after_its_own_seconds_of_observation():
    """`filter_check.observed_for`: 1 s of observation is 10 frames after the car's first observed
    frame, however late it enters, and an occlusion afterwards does not restart the count. A car
    never observed, or observed too late for the scene, is an error that says so."""
    from dogm_jax.eval.filter_check import FrameCheck

    def check(moving_cells):
        cells = np.asarray(moving_cells, np.float64)
        return FrameCheck(**{name: np.zeros_like(cells) for name in FrameCheck._fields})._replace(moving_cells=cells)

    late = check([0] * 6 + [3] * 4 + [0] * 3 + [9] * 18)  # enters at frame 6, hidden at frames 10-12
    assert observed_for(late, 0.0) == 6
    assert observed_for(late, 1.0) == 16
    assert observed_for(late, 2.0) == 26
    assert observed_for(check([5] * 31), 2.0) == 20
    with pytest.raises(ValueError, match="never observed"):
        observed_for(check([0] * 31), 1.0)
    with pytest.raises(ValueError, match="past the scene's 31 frames"):
        observed_for(late, 2.5)


def test_face_heading_likelihood_keeps_headings_along_or_across_the_faces():
    """1 for a heading along the faces, across them or backwards, ``exp(-2 kappa c)`` at 45
    degrees off, and 1 for particles too slow to have a heading; the NumPy twin agrees."""
    from dogm_jax.filter import reference
    from dogm_jax.filter.dogm import Particles, face_heading_likelihood
    params = FilterParams(face_heading_concentration=6.0)
    psi, coherence = np.radians(20.0), 0.7
    headings = psi + np.radians([0.0, 90.0, 180.0, -90.0, 45.0, 10.0, 0.0])
    speeds = np.asarray([7.0, 7.0, 7.0, 7.0, 7.0, 7.0, 0.5])
    vx, vy = (speeds * np.cos(headings)).astype(np.float32), (speeds * np.sin(headings)).astype(np.float32)
    orientation = jnp.asarray([[[coherence * np.cos(4 * psi), coherence * np.sin(4 * psi)]]], jnp.float32)
    n = len(vx)
    particles = Particles(jnp.zeros(n), jnp.zeros(n), jnp.asarray(vx), jnp.asarray(vy), jnp.zeros(n), jnp.ones(n))
    likelihood = np.asarray(face_heading_likelihood(particles, jnp.zeros(n, jnp.int32), orientation, params))
    expected = np.exp(6.0 * coherence * (np.cos(4 * (headings - psi)) - 1))
    expected[-1] = 1.0
    np.testing.assert_allclose(likelihood, expected, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(likelihood[:4], 1.0, rtol=1e-5)
    assert likelihood[4] == pytest.approx(np.exp(-2 * 6.0 * coherence), rel=1e-4)
    twin = reference.face_heading_likelihood(vx, vy, np.repeat(np.asarray(orientation).reshape(1, 2), n, 0), params)
    np.testing.assert_allclose(twin, likelihood, rtol=1e-5)


@pytest.mark.slow
def test_the_face_heading_moves_velocities_inside_cells_and_tracks_a_turning_car(check_params):
    """One step with and without the face heading from the same state and random numbers: the
    grids and event ages are equal (it only reweights particles inside their cells). Over seeds
    0-5 the turning car's error after 2 s is far below the straight particles' lag without it
    (1.54 m/s against the body's velocity, 1.57 with the vacancy's motion gate: the occupancy
    confirms every heading that keeps a particle on the car's body,
    and nothing else measured the heading). With straight-moving particles, the filter it was
    made in (the face turn rate needs turning ones)."""
    scene = synthetic.vehicle_scene("turning", 7.0, 0.0)
    on_params = check_params.replace(turn_rate_noise_rad_per_sqrt_s=0.0)
    off_params = on_params.replace(face_heading_concentration=0.0)
    _, on, off = _one_step_with_and_without(scene, on_params, off_params)
    assert not np.array_equal(np.asarray(on.particles.vx), np.asarray(off.particles.vx))
    with_it, without = ([check_scene(p, scene, lidar=CHECK_LIDAR, seed=seed) for seed in SEEDS] for p in (on_params, off_params))
    error, error_off = (np.mean([r.mean_velocity_error[20] for r in rs]) for rs in (with_it, without))
    cell_error = np.mean([r.cell_velocity_error[20] for r in with_it])
    print(f"turning 7 m/s (seeds {SEEDS}): error after 2 s {error:.2f} m/s with the face heading (per cell {cell_error:.2f}), "
          f"{error_off:.2f} without")
    assert error < 0.6 * error_off
    assert cell_error < 1.0


def test_a_turn_rate_state_tracks_a_turning_car(check_params):
    """With coordinated-turn particles (each turns its velocity at a rate of its own, a random
    walk) the turning car's velocity lags the turn far less than with straight-moving ones
    (1.54 m/s after 2 s without the face heading, 0.64 with it: the test above), and with the edge
    likelihood picking the right turn rates it meets the issue's targets. Measured with seeds
    0-5 against the body's velocity at each cell: 0.43 m/s, per cell 0.75 (jax 0.10.2; against
    the centre's velocity, as measured before: 0.41 / 0.77, and 0.40 / 0.78 with jax 0.12.1);
    asserted below 0.6 / 1.0. Without the face heading: with it the turning particles do worse
    (0.78 / 0.97): it pulls every heading onto the body's axis, while a turning body's ends move
    across it (the README). Alone it costs the straight cars (README); the default uses turning
    particles with the face heading and the face turn rate (the target test above)."""
    params = check_params.replace(turn_rate_noise_rad_per_sqrt_s=0.5, face_heading_concentration=0.0,
                                  face_turn_rate_std_rad_per_s=0.0, edge_turn_gate_rad_per_s=0.0)
    results = [check_scene(params, synthetic.vehicle_scene("turning", 7.0, 0.0), lidar=CHECK_LIDAR, seed=seed) for seed in SEEDS]
    at_1s, at_2s = ([observed_for(r, seconds) for r in results] for seconds in (1.0, 2.0))
    dynamic_1s = np.mean([r.moving_dynamic_share[t] for r, t in zip(results, at_1s)])
    error_2s = np.mean([r.mean_velocity_error[t] for r, t in zip(results, at_2s)])
    cell_error_2s = np.mean([r.cell_velocity_error[t] for r, t in zip(results, at_2s)])
    print(f"turning 7 m/s, turn-rate noise 0.5 rad/s/sqrt(s) (seeds {SEEDS}): dynamic-dominant after 1 s observed "
          f"{dynamic_1s:.2f}; error after 2 s observed: mean {error_2s:.2f}, per cell {cell_error_2s:.2f} m/s; "
          f"spread {np.mean([r.velocity_spread[t] for r, t in zip(results, at_2s)]):.2f} m/s")
    assert dynamic_1s >= 0.9
    assert error_2s < 0.6
    assert cell_error_2s < 1.0


def _edge_ages(params, velocity, now_s=1.0, length_m=4.0, width_m=2.0):
    """``(2, H, W)`` event ages of a ``length x width`` box that has moved at ``velocity`` (m/s,
    grid frame) from the grid centre for ``now_s`` seconds, seen as a 10 Hz filter sees it: a cell
    *arrives* when the box first covers it, *departs* when the box last covered it (ages from
    `dogm.edge_events`' point of view; cells covered at the start never arrived)."""
    grid = params.grid
    x, y = (np.broadcast_to(c, grid.shape) for c in grid.cell_centers(np))
    centre0 = np.array([(grid.x_min_m + grid.x_max_m) / 2, (grid.y_min_m + grid.y_max_m) / 2])
    direction = np.asarray(velocity) / np.linalg.norm(velocity)
    normal = np.array([-direction[1], direction[0]])
    ages = np.full((2,) + grid.shape, 1e3, np.float32)
    covered_before = None
    for k in range(int(round(now_s * 10)) + 1):
        t = k / 10
        centre = centre0 + np.asarray(velocity) * t
        along = (x - centre[0]) * direction[0] + (y - centre[1]) * direction[1]
        across = (x - centre[0]) * normal[0] + (y - centre[1]) * normal[1]
        covered = (np.abs(along) <= length_m / 2) & (np.abs(across) <= width_m / 2)
        if covered_before is not None:
            ages[0][covered & ~covered_before] = now_s - t
            ages[1][covered_before & ~covered] = now_s - t
        covered_before = covered
    return ages


# Measured: median / 90th-percentile error 0.10 / 0.10 m/s along a grid axis, 0.39 / 0.79 on the
# diagonal (the fronts' cell steps; 0.69 / 1.41 before the departure pooling). Not asserted: at 10.4 m/s ((-10, 3)) the median error is 3.3
# m/s: a front crossing a 1 m block in one 10 Hz scan leaves one event time there (README).
@pytest.mark.parametrize("velocity, max_median, max_p90", [((7.0, 0.0), 0.5, 0.5), ((0.0, -7.0), 0.5, 0.5), ((4.0, 4.0), 0.6, 1.2)])
def test_edge_velocity_recovers_the_velocity_of_moving_edges(velocity, max_median, max_p90):
    """The edge timing of a moving box gives its velocity where its edges passed, in any
    direction (front, rear and sides have different normals), and nothing where no edge moved."""
    from dogm_jax.filter import dogm, reference
    params = FilterParams(grid=GridSpec(-15.0, 15.0, -15.0, 15.0, 0.2), num_particles=2**10, num_birth_particles=2**8)
    ages = _edge_ages(params, velocity)
    v, valid = (np.asarray(a) for a in jax.jit(dogm.edge_velocity)(jnp.asarray(ages), params))
    errors = np.hypot(*(v[valid] - np.asarray(velocity)).T)
    print(f"velocity {velocity}: {valid.sum()} valid blocks, median error {np.median(errors):.2f} m/s, 90th pct "
          f"{np.percentile(errors, 90):.2f}")
    assert valid.sum() >= 4
    assert np.median(errors) < max_median and np.percentile(errors, 90) < max_p90
    # Blocks far from every event (3 blocks and more) have no edge velocity.
    b, hc, wc = dogm.motion_blocks(params)
    recent = (ages < params.edge_window_s).any(0)
    near = np.asarray(jax.lax.reduce_window(jnp.asarray(dogm._block_max(recent.astype(np.float32), params)), 0.0,
                                            jax.lax.max, (5, 5), (1, 1), "SAME")) > 0
    assert not valid[~near].any()
    # The NumPy twin computes the same (up to a validity tie broken the other way in float32; see
    # test_jax_step_matches_the_numpy_reference_on_the_same_random_numbers).
    v_ref, valid_ref = reference.edge_velocity(ages, params)
    assert np.mean(valid_ref != valid) <= 0.02
    both = valid & valid_ref
    assert np.allclose(v_ref[both], v[both], atol=1e-3)


def _departure_rows(params, speed_mps, phase_m, now_s=1.0, width_m=2.0):
    """``(2, H, W)`` event ages of a rear face receding along x at ``speed_mps`` as the filter
    records it (`dogm.edge_events`): one row of departures per 10 Hz scan, two cells behind the
    face (no return within a cell), the face starting ``phase_m`` past the grid's x = 0."""
    grid = params.grid
    x, y = (np.broadcast_to(c, grid.shape) for c in grid.cell_centers(np))
    ages = np.full((2,) + grid.shape, 1e3, np.float32)
    for k in range(int(round(now_s * 10)) + 1):
        row = np.abs(x - (phase_m + speed_mps * k / 10 - 2.25 * grid.resolution_m)) <= grid.resolution_m / 2
        ages[1][row & (np.abs(y) <= width_m / 2)] = now_s - k / 10
    return ages


@pytest.mark.parametrize("resolution_m", [0.1, 0.2])
def test_the_edge_velocity_of_a_receding_rear_face_seen_as_one_row_of_departures_per_scan(resolution_m):
    """A rear face receding at 5 m/s leaves one row of departures per scan, 0.5 m apart (traced
    on the check's receding car), and a 1 m block's plane fit holds two of them. On the 0.2 m
    grid the rows fall 2 or 3 cells apart by the phase, and the block's own fit, stretched by its
    ridge (a quarter cell^2, 0.01 m^2), read 4.88 / 6.38 m/s, 5.48 on average: the overestimate
    behind the 0.2 m grid's receding 5 m/s car (the README). Fitted together with the agreeing
    neighbours (`dogm._pool_agreeing_blocks`), which hold the other scans' rows: 4.88 / 5.16 m/s,
    4.99 on average; on the paper's 0.1 m grid 4.91 at every phase (5.06 by each block alone)."""
    from dogm_jax.filter import dogm, reference
    params = FilterParams(grid=GridSpec(-15.0, 15.0, -15.0, 15.0, resolution_m), num_particles=2**10, num_birth_particles=2**8)
    fit = jax.jit(dogm.edge_velocity)
    speeds = []
    for phase in np.arange(5) * resolution_m / 5:  # a cell's worth of phases
        ages = _departure_rows(params, 5.0, phase)
        v, valid = (np.asarray(a) for a in fit(jnp.asarray(ages), params))
        assert valid.sum() >= 4 and np.all(np.abs(v[valid][:, 1]) < 0.2)  # along the face's normal
        speeds.append(float(np.median(v[valid][:, 0])))
        v_ref, valid_ref = reference.edge_velocity(ages, params)
        assert np.mean(valid_ref != valid) <= 0.02 and np.allclose(v_ref[valid & valid_ref], v[valid & valid_ref], atol=1e-3)
    print(f"{resolution_m} m grid: edge speed of a face receding at 5 m/s over its phases {np.round(speeds, 2)}, mean {np.mean(speeds):.2f}")
    assert abs(np.mean(speeds) - 5.0) < 0.15 and max(abs(np.asarray(speeds) - 5.0)) < 0.3


def test_the_departure_pooling_fits_a_block_only_with_neighbours_whose_faces_agree():
    """Two receding rear faces in neighbouring blocks, one moving along x and one along y (the
    faces of a turning car, a corner): each block's departure gradient is what it is with the
    other face absent, so faces with other normals never enter a block's fit; and the pooling
    changes the gradients where the neighbours agree (the face's other rows)."""
    from dogm_jax.filter import dogm
    params = FilterParams(grid=GridSpec(-15.0, 15.0, -15.0, 15.0, 0.2), num_particles=2**10, num_birth_particles=2**8)
    along_x = _departure_rows(params, 5.0, 0.0)
    along_x = np.where(along_x < params.edge_window_s, along_x, 1e3)  # the rows the fits see: x in [2.1, 4.5] m, y in [-0.9, 0.9]
    # The same face turned to recede along y (the square grid's transpose swaps x and y: x in
    # [-0.9, 0.9], y in [2.1, 4.5]), moved 2 m toward +x and 1 m toward -y (x falls with the row,
    # y with the column): x in [1.1, 2.9], y in [1.1, 3.5], the blocks beside the first face's.
    b, _, _ = dogm.motion_blocks(params)
    along_y = np.roll(np.swapaxes(along_x, 1, 2), (-2 * b, b), axis=(1, 2))
    both = np.minimum(along_x, along_y)
    assert not ((along_x < 1e3) & (along_y < 1e3)).any()  # no cell holds both faces' events
    gradients = jax.jit(dogm._edge_gradients, static_argnums=(1, 2))
    g_both, w_both = (np.asarray(a)[1] for a in gradients(jnp.asarray(both), params, (False, True)))
    touching = 0
    for alone in (along_x, along_y):
        g_alone, w_alone = (np.asarray(a)[1] for a in gradients(jnp.asarray(alone), params, (False, True)))
        mine = w_alone > 0
        assert np.array_equal(w_both[mine], w_alone[mine]) and np.array_equal(g_both[mine], g_alone[mine])
        other = (w_both > 0) & ~mine
        beside_other = np.asarray(dogm._neighbourhood(jnp.asarray(other, jnp.float32), jax.lax.max, 0.0)) > 0
        touching += int((mine & beside_other).sum())
    assert touching >= 2  # the faces' blocks are neighbours: the test tests something
    g_own, _ = (np.asarray(a)[1] for a in gradients(jnp.asarray(both), params, (False, False)))
    assert not np.allclose(g_own[w_both > 0], g_both[w_both > 0])
    print(f"{int((w_both > 0).sum())} blocks with departure fits, {touching} beside the other face's")


# Measured (seeds 0-2, jax 0.10.2), with the departure pooling: error after 2 s 0.19 m/s, per cell
# 0.22, dynamic-dominant after 1 s 1.00 (without it 0.14 / 0.17). The tests' 0.2 m grid: the
# convergence test above (0.42; 0.70 without the pooling).
@pytest.mark.slow
def test_a_car_receding_at_5_mps_converges_on_the_papers_grid():
    _assert_the_moving_car_converges(FilterParams(max_range_m=60.0), "receding 5 m/s, paper grid",
                                     synthetic.vehicle_scene("away", 5.0, 0.0), (0, 1, 2), 0.9, 0.5, 1.0)


def test_an_edge_velocity_that_misses_its_own_constraints_is_not_valid():
    """Constraints that disagree still solve to a velocity; with ``edge_max_residual`` (the
    default) it is valid only where it meets them, and the edges of a moving box keep theirs."""
    from dogm_jax.filter import dogm, reference

    def constraints(normals_s_per_m, weights):
        g, w = np.asarray(normals_s_per_m, np.float32), np.asarray(weights, np.float32)
        gx, gy = g[:, 0], g[:, 1]
        means = [np.average(q, weights=w) for q in (gx * gx, gy * gy, gx * gy, gx, gy)]
        return dogm.EdgeConstraints(jnp.full((1, 1), w.sum()), jnp.asarray(means, jnp.float32).reshape(1, 1, 5))

    params = FilterParams(grid=GridSpec(-15.0, 15.0, -15.0, 15.0, 0.2), num_particles=2**10, num_birth_particles=2**8)
    off = params.replace(edge_max_residual=0.0)
    # Two blocks of a front at 7 m/s along x: they agree.
    agree = constraints([(1 / 7, 0.0), (1 / 7, 0.0)], [4.0, 4.0])
    # The same front beside edges that pass at 1 m/s along the same normal (a rear's departures,
    # a flicker): least squares gives 1.1 m/s, which neither edge moves at.
    disagree = constraints([(1 / 7, 0.0), (1.0, 0.0)], [4.0, 4.0])
    for c, expected_valid in ((agree, True), (disagree, False)):
        v, valid = dogm.edge_velocity(None, params, c)
        v_off, valid_off = dogm.edge_velocity(None, off, c)
        residual = float(dogm._edge_residual(c.moments, v[..., 0], v[..., 1])[0, 0])
        print(f"velocity {np.asarray(v)[0, 0]} m/s, residual {residual:.3f}: valid {bool(valid[0, 0])} (without the test {bool(valid_off[0, 0])})")
        assert bool(valid_off[0, 0]) and np.array_equal(np.asarray(v), np.asarray(v_off))
        assert bool(valid[0, 0]) == expected_valid
    # (6.7 m/s: the solve's ridge of 1e-3 (s/m)^2 shrinks a lone normal's speed a little.)
    assert np.allclose(np.asarray(dogm.edge_velocity(None, params, agree)[0])[0, 0], (7.0, 0.0), atol=0.4)
    # A moving box's edges: the test keeps most of the blocks valid without it, the NumPy twin agrees.
    for velocity in ((7.0, 0.0), (4.0, 4.0)):
        ages = _edge_ages(params, velocity)
        valid = np.asarray(jax.jit(dogm.edge_velocity)(jnp.asarray(ages), params)[1])
        valid_off = np.asarray(jax.jit(dogm.edge_velocity)(jnp.asarray(ages), off)[1])
        print(f"box at {velocity} m/s: {valid.sum()} of {valid_off.sum()} valid blocks keep their edge velocity")
        assert not (valid & ~valid_off).any() and valid.sum() >= 0.8 * valid_off.sum()
        assert np.mean(reference.edge_velocity(ages, params)[1] != valid) <= 0.02


@pytest.mark.slow
def test_the_edge_velocity_changes_only_the_newborn_velocities():
    """One step from the same state and random numbers, with and without the edge velocity: the
    masses and the event ages are the same, the newborn particles' velocities are not. (Off, the
    filter computes what it did before the edge velocity existed: checked bit for bit against
    that commit's `run` when it was added.)"""
    from dogm_jax.filter import dogm, draw_step_noise, step_with_noise
    params = FilterParams(grid=GridSpec(-5.0, 25.0, -10.0, 10.0, 0.2), num_particles=2**12, num_birth_particles=2**10)
    world = box_world((10.0, 3.0, 0.0, 4.5, 1.9, 1.6, 0.0, -7.0))
    seq = synthetic.simulate(world, 12, 0.1, jax.random.key(0), LidarSpec(num_rings=16, num_azimuth=720, max_range_m=40.0))
    state, _ = run(init(params), seq.points[:11], seq.mask[:11], seq.sensor_poses[:11], seq.dts[:11], params, jax.random.key(1))
    assert np.asarray(dogm.edge_velocity(state.edge_age, params)[1]).any()
    args = (seq.points[11], seq.mask[11], seq.sensor_poses[11], seq.dts[11])
    noise = draw_step_noise(jax.random.key(2), params)
    on, _ = jax.jit(step_with_noise)(state, *args, params, noise)
    off, _ = jax.jit(step_with_noise)(state, *args, params.replace(edge_velocity=False), noise)
    for name in ("free", "static", "dynamic", "unknown", "edge_age"):
        assert np.array_equal(np.asarray(getattr(on, name)), np.asarray(getattr(off, name))), name
    assert not np.array_equal(np.asarray(on.particles.vy), np.asarray(off.particles.vy))
