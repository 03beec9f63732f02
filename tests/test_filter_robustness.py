"""Invariants under hostile input; vmap / jit / NumPy-reference agreement; no retracing."""

import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_world

from dogm_jax.filter import FilterParams, draw_step_noise, fusion, init, reference, run, step, step_with_noise
from dogm_jax.grid import GridSpec


def hostile_sequence(seq, num_steps, rng):
    """Repeat a real scan sequence with NaN/inf points, empty scans, far points, bad dt and poses."""
    t_src = rng.integers(0, seq.points.shape[0], num_steps)
    points = seq.points[t_src].copy()
    mask = seq.mask[t_src].copy()
    poses = seq.sensor_poses[t_src].copy()
    dts = np.full(num_steps, 0.1, np.float32)
    for t in range(num_steps):
        kind = t % 8
        if kind == 1:  # NaN and inf points mixed in
            bad = rng.random(points.shape[1]) < 0.2
            points[t, bad, rng.integers(0, 3)] = np.nan
            points[t, rng.random(points.shape[1]) < 0.05, 0] = np.inf
        elif kind == 2:  # empty scan
            mask[t] = False
        elif kind == 3:  # everything beyond range
            points[t] *= 1e4
        elif kind == 4:  # huge, NaN, negative and infinite dt
            dts[t] = rng.choice([1e6, np.nan, -1.0, np.inf, 1e38])
        elif kind == 5:  # NaN sensor pose
            poses[t, 0, 3] = np.nan
        elif kind == 6:  # a burst of steps with dt = 0
            dts[t] = 0.0
    return points, mask, poses, dts


def test_invariants_hold_over_hundreds_of_hostile_steps(small_params, simulate_small):
    seq = simulate_small(box_world((12.0, 2.0, 0.0, 4.5, 1.9, 1.6, 6.0, 0.0), (15.0, -6.0, 0.0, 10.0, 0.5, 3.0, 0.0, 0.0)), 10)
    points, mask, poses, dts = hostile_sequence(seq, 240, np.random.default_rng(0))
    final, out = run(init(small_params), points, mask, poses, dts, small_params, jax.random.key(0))
    images = np.asarray(out.image)  # (T, H, W, 3)
    assert np.all(np.isfinite(images))
    assert images.min() >= 0.0 and images.max() <= 1.0
    free = 1.0 - images.sum(-1)
    assert free.min() >= -1e-5, "free = 1 - (U + D + S) must be non-negative"
    total = np.stack([final.free, final.static, final.dynamic, final.unknown]).sum(0)
    np.testing.assert_allclose(np.asarray(total), 1.0, atol=1e-5)
    for leaf in jax.tree_util.tree_leaves(final):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(final.particles.weight) >= 0)
    diag = jax.tree_util.tree_map(np.asarray, out.diagnostics)
    # Every kind of bad input was seen and counted.
    assert diag.sensor.points_nonfinite[1::8].min() > 0
    assert diag.sensor.points_used[2::8].max() == 0
    assert diag.sensor.points_out_of_range[3::8].min() > 0
    assert diag.dt_invalid[4::8].sum() >= 0 and diag.dt_invalid.sum() == np.sum(~np.isfinite(dts) | (dts < 0))
    assert diag.sensor.pose_invalid[5::8].min() == 1
    # A huge dt ages everything to unknown and moves every particle off the grid.
    huge = np.nonzero(np.isfinite(dts) & (dts >= 1e6))[0]
    assert len(huge) > 0
    assert (diag.particles_left_grid[huge] + diag.particles_nonfinite[huge]).min() > 0
    # And the filter recovers: the last frames still show the wall as occupied.
    assert float(np.max(images[-1, ..., 2])) > 0.5


@pytest.mark.slow
def test_vmap_over_a_batch_equals_each_sequence(small_params, simulate_small):
    seqs = [
        simulate_small(box_world((12.0, 2.0, 0.0, 4.5, 1.9, 1.6, 6.0, 0.0)), 6),
        simulate_small(box_world((8.0, -3.0, 0.5, 4.0, 1.8, 1.5, 0.0, 0.0)), 6),
    ]
    keys = jax.random.split(jax.random.key(3), 2)
    stack = lambda name: jnp.stack([getattr(s, name) for s in seqs])
    batched = jax.jit(jax.vmap(run, in_axes=(None, 0, 0, 0, 0, None, 0)))
    final_b, out_b = batched(init(small_params), stack("points"), stack("mask"), stack("sensor_poses"), stack("dts"), small_params, keys)
    for i, s in enumerate(seqs):
        final_i, out_i = run(init(small_params), s.points, s.mask, s.sensor_poses, s.dts, small_params, keys[i])
        chex.assert_trees_all_close(jax.tree_util.tree_map(lambda a: a[i], final_b), final_i, atol=1e-5)
        chex.assert_trees_all_close(out_b.image[i], out_i.image, atol=1e-5)


@pytest.mark.parametrize("turn_rate_noise, edge_likelihood_std, face_heading", [(0.25, 0.15, 6.0), (0.0, 0.15, 6.0), (0.5, 0.15, 6.0),
                                                                              (0.0, 0.0, 0.0), (0.0, 0.0, 6.0)])
def test_jax_step_matches_the_numpy_reference_on_the_same_random_numbers(small_params, simulate_small, turn_rate_noise,
                                                                         edge_likelihood_std, face_heading):
    """Step by step from the same state and noise, the grids agree (with turning particles, the
    face turn rate and the edge velocity's turn gate, the default, and with straight-moving
    particles, without those two; with the edge likelihood and the face heading, the default,
    without both, and with the face heading alone).

    float32 sums run in a different order in XLA and NumPy, so a rare discrete decision (a
    particle exactly on a cell edge, a resampling count at a boundary) can flip. We allow at most
    0.1% of cells to differ by more than 1e-4 in one step, and 2e-3 in the total masses.
    """
    params = small_params.replace(turn_rate_noise_rad_per_sqrt_s=turn_rate_noise, edge_likelihood_std=edge_likelihood_std,
                                  face_heading_concentration=face_heading)
    seq = simulate_small(box_world((12.0, 2.0, 0.0, 4.5, 1.9, 1.6, 6.0, 0.0), (15.0, -6.0, 0.0, 10.0, 0.5, 3.0, 0.0, 0.0)), 8)
    jit_step = jax.jit(step_with_noise)
    from dogm_jax.filter.dogm import block_index, edge_velocity

    def cell_of(particles):
        return params.grid.flat_index(jnp.stack([jnp.asarray(particles.x), jnp.asarray(particles.y)], -1))[0]

    state = init(params)
    for t in range(8):
        noise = draw_step_noise(jax.random.key(100 + t), params)
        args = (seq.points[t], seq.mask[t], seq.sensor_poses[t], seq.dts[t], params, noise)
        ours, _ = jit_step(state, *args)
        oracle = reference.step_with_noise(state, *args)
        for name in ("free", "static", "dynamic", "unknown"):
            a, b = np.asarray(getattr(ours, name)), getattr(oracle, name)
            assert np.mean(np.abs(a - b) > 1e-4) <= 1e-3, (t, name)
            assert abs(a.sum() - b.sum()) <= 2e-3 * max(1.0, b.sum()), (t, name)
        # Particle sets: a flipped resampling count moves a copy between neighbours, so compare
        # the velocity and position distributions rather than the arrays. The float32 cumulative
        # weights differ by ~1e-6 between XLA's (tree) and NumPy's (sequential) cumsum, against a
        # sample spacing of 1/N = 6e-5: a few percent of the N copies may move (1 copy = 2 units
        # of histogram L1 distance at most).
        # The edge velocity's validity is a threshold on float32 sums too, and it has exact ties (two
        # equal rows of events fit with R^2 = 0.5 against the ridge, the default edge_min_fit), which
        # XLA and NumPy (and jax versions) break either way: where a block's validity differs, its
        # newborns take other velocities, so the particles in such blocks may differ as well.
        assert np.array_equal(np.asarray(ours.edge_age), oracle.edge_age), t
        flipped = np.asarray(edge_velocity(ours.edge_age, params)[1]) != reference.edge_velocity(oracle.edge_age, params)[1]
        in_flipped = max(int(flipped.reshape(-1)[np.asarray(block_index(cell_of(p), params))].sum()) for p in (ours.particles, oracle.particles))
        for field, edges in (("vx", np.linspace(-30, 30, 61)), ("x", np.linspace(-5, 25, 61)), ("turn_rate", np.linspace(-3, 3, 61))):
            h_ours = np.histogram(np.asarray(getattr(ours.particles, field)), edges)[0]
            h_ref = np.histogram(getattr(oracle.particles, field), edges)[0]
            assert np.abs(h_ours - h_ref).sum() <= 0.04 * params.num_particles + 2 * in_flipped, (t, field)
        state = ours
    assert float(np.sum(state.dynamic)) > 1.0  # the comparison covered a state with dynamic mass
    assert np.asarray(edge_velocity(state.edge_age, params)[1]).any()  # ... and newborns at an edge velocity
    # ... and, with the turn-rate noise, turning particles (without it they all move straight).
    assert (np.std(np.asarray(state.particles.turn_rate)) > 0.1) == (turn_rate_noise > 0)


def test_step_does_not_retrace_across_steps_or_sequences(small_params, simulate_small):
    seq = simulate_small(box_world((12.0, 2.0, 0.0, 4.5, 1.9, 1.6, 6.0, 0.0)), 6)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def traced_step(state, points, mask, pose, dt, params, key):
        return step_with_noise(state, points, mask, pose, dt, params, draw_step_noise(key, params))

    state = init(small_params)
    for t in range(6):
        state, _ = traced_step(state, seq.points[t], seq.mask[t], seq.sensor_poses[t], seq.dts[t], small_params, jax.random.key(t))
    # Changing a float parameter does not retrace either: it is a traced leaf.
    traced_step(state, seq.points[0], seq.mask[0], seq.sensor_poses[0], seq.dts[1], small_params.replace(occupied_mass=0.8), jax.random.key(9))
    # The public jitted step compiles once for a sequence too.
    before = step._cache_size()
    for t in range(3):
        step(state, seq.points[t], seq.mask[t], seq.sensor_poses[t], seq.dts[t], small_params, jax.random.key(t))
    assert step._cache_size() - before <= 1


@pytest.mark.parametrize(
    "changes, name",
    [
        (dict(occupied_mass=1.5), "occupied_mass"),
        (dict(free_mass_near=0.0), "free_mass_near"),
        (dict(velocity_noise_mps_per_sqrt_s=-1.0), "velocity_noise_mps_per_sqrt_s"),
        (dict(num_particles=0), "num_particles"),
        (dict(num_birth_particles=2.5), "num_birth_particles"),
        (dict(min_range_m=80.0), "min_range_m"),
        (dict(ground_max_height_m=5.0), "ground_max_height_m"),
        (dict(appearance_dynamic_fraction=1.2), "appearance_dynamic_fraction"),
        (dict(ageing_time_constant_s=0.0), "ageing_time_constant_s"),
        (dict(birth_probability=float("nan")), "birth_probability"),
        (dict(grid=(600, 600)), "grid"),
    ],
)
def test_invalid_parameters_fail_at_construction_naming_the_parameter(changes, name):
    with pytest.raises(ValueError, match=name):
        FilterParams(**{"grid": GridSpec(-5.0, 5.0, -5.0, 5.0, 0.5), **changes})


def test_wrong_input_shapes_fail_at_trace_time_naming_the_argument():
    from dogm_jax.filter import FilterParams, init, run, step
    from dogm_jax.grid import GridSpec

    params = FilterParams(grid=GridSpec(-5.0, 5.0, -5.0, 5.0, 0.5), num_particles=2**8, num_birth_particles=2**6)
    state, pose, key = init(params), jnp.eye(4), jax.random.key(0)
    nuscenes_points = jnp.zeros((100, 4))  # x, y, z, intensity
    with pytest.raises(ValueError, match=r"filter.step: argument 'points' must have shape \(\*, 3\), got \(100, 4\); "
                                             r"points are \(x, y, z\)"):
        step(state, nuscenes_points, jnp.ones(100, bool), pose, 0.1, params, key)
    with pytest.raises(ValueError, match=r"filter.step: argument 'mask' must have shape \(100,\), got \(99,\)"):
        step(state, nuscenes_points[:, :3], jnp.ones(99, bool), pose, 0.1, params, key)
    with pytest.raises(ValueError, match=r"filter.run: argument 'sensor_poses' must have shape \(3, 4, 4\), got \(4, 4\)"):
        run(state, jnp.zeros((3, 100, 3)), jnp.ones((3, 100), bool), pose, jnp.full(3, 0.1), params, key)


def test_masks_must_be_bool_per_point_and_poses_rigid():
    from dogm_jax.filter import FilterParams, init, step
    from dogm_jax.grid import GridSpec

    params = FilterParams(grid=GridSpec(-5.0, 5.0, -5.0, 5.0, 0.5), num_particles=2**8, num_birth_particles=2**6)
    state, key = init(params), jax.random.key(0)
    points = jnp.tile(jnp.array([[3.0, 0.5, 1.0]]), (50, 1))
    with pytest.raises(ValueError, match="argument 'mask' must be a bool array .* got int32"):
        step(state, points, jnp.full(50, 2, jnp.int32), jnp.eye(4), 0.1, params, key)  # used to drop every point
    with pytest.raises(ValueError, match=r"argument 'mask' must have shape \(50,\), got \(1,\)"):
        step(state, points, jnp.ones(1, bool), jnp.eye(4), 0.1, params, key)  # used to be broadcast
    _, good = step(state, points, jnp.ones(50, bool), jnp.eye(4), 0.1, params, key)
    assert int(good.sensor.pose_invalid) == 0 and int(good.sensor.points_used) == 50
    for name, pose in (("scaled by 0.5", jnp.eye(4).at[:3, :3].multiply(0.5)),
                       ("mirrored", jnp.diag(jnp.array([1.0, -1.0, 1.0, 1.0]))),
                       ("sheared", jnp.eye(4).at[0, 1].set(0.3)),
                       ("projective last row", jnp.eye(4).at[3, 0].set(0.1))):
        _, diag = step(state, points, jnp.ones(50, bool), pose, 0.1, params, key)
        assert int(diag.sensor.pose_invalid) == 1 and int(diag.sensor.points_used) == 0, name


def _hlo_fusions_with(op: str, fn, *args) -> int:
    """How many fused computations of ``fn``'s compiled HLO contain both ``op`` and a gather."""
    hlo = jax.jit(fn).lower(*args).compile().as_text()
    bodies = re.findall(r"^%\S+ \(.*?^}", hlo, re.MULTILINE | re.DOTALL)
    return sum(1 for body in bodies if f" {op}(" in body and " gather(" in body)


def test_materialise_index_returns_every_index_below_its_bound_exactly():
    small = jnp.array([0, 1, 2, 359_999, 2**24 - 2, 2**24 - 1], jnp.int32)
    # Above 2^24 (more cells than float32 holds integers exactly): through two halves.
    large = jnp.array([0, 1, 2**24 - 1, 2**24, 2**24 + 1, 123_456_789, 2**31 - 1], jnp.int32)
    for index, bound in ((small, 2**24), (large, 2**31)):
        for out in (jax.jit(lambda i: fusion.materialise_index(i, bound))(index), jax.vmap(lambda i: fusion.materialise_index(i, bound))(index)):
            assert out.dtype == jnp.int32
            np.testing.assert_array_equal(np.asarray(out), np.asarray(index))
    with pytest.raises(TypeError, match="integer"):
        fusion.materialise_index(index.astype(jnp.float32), bound)
    # Kept out of its consumers: an index computed with sines is not recomputed in the gather.
    cells = jnp.zeros((360_000,), jnp.float32)
    positions = jnp.zeros((2**18,), jnp.float32)
    to_index = lambda x: (jnp.abs(jnp.sin(x)) * 1000.0).astype(jnp.int32)
    assert _hlo_fusions_with("sine", lambda c, x: c[to_index(x)], cells, positions) >= 1
    assert _hlo_fusions_with("sine", lambda c, x: c[fusion.materialise_index(to_index(x), 1001)], cells, positions) == 0
    assert _hlo_fusions_with("sine", lambda c, x: c[fusion.materialise_index(to_index(x), 2**25)], cells, positions) == 0


def test_materialise_returns_its_input_and_keeps_per_cell_work_out_of_per_particle_gathers():
    values = jnp.array([[jnp.nan, -2.0, 0.0, -0.0], [jnp.inf, -jnp.inf, 1.2e-38, -7.25]], jnp.float32)
    for out in (jax.jit(fusion.materialise)(values), jax.vmap(fusion.materialise)(values)):
        np.testing.assert_array_equal(np.asarray(out).view(np.uint32), np.asarray(values).view(np.uint32))  # bit for bit
    with pytest.raises(TypeError, match="floating-point"):
        fusion.materialise(jnp.arange(3))

    # The reason it exists: a per-cell expression gathered per particle. Fused into the gather,
    # the expression (here: its sines) is evaluated once per particle; materialised, once per
    # cell. At the paper grid's sizes (compiled, not run), where XLA's fusion choices are the
    # step's: they depend on the sizes (a small reduction, for one, is fused into a gather).
    cells = jnp.zeros((600, 600), jnp.float32)
    index = jnp.zeros((2**18,), jnp.int32)
    per_cell = lambda g: jnp.sin(3.0 * g) * jnp.sin(5.0 * g) + g
    gathered = lambda g, i: per_cell(g).reshape(-1)[i]
    materialised = lambda g, i: fusion.materialise(per_cell(g)).reshape(-1)[i]
    batched = jax.vmap(materialised)
    fused = _hlo_fusions_with("sine", gathered, cells, index)
    kept_apart = _hlo_fusions_with("sine", materialised, cells, index)
    kept_apart_batched = _hlo_fusions_with("sine", batched, jnp.stack([cells, cells]), jnp.stack([index, index]))
    print(f"fusions holding the sines and the gather: {fused} plain, {kept_apart} materialised, "
          f"{kept_apart_batched} materialised under vmap")
    assert fused >= 1, "XLA no longer fuses producers into gathers: fusion.materialise may be unnecessary"
    assert kept_apart == 0 and kept_apart_batched == 0
    np.testing.assert_array_equal(np.asarray(jax.jit(materialised)(cells + 0.5, index)),
                                  np.asarray(jax.jit(gathered)(cells + 0.5, index)))
