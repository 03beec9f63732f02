"""Throughput of one DOGM grid update: jitted JAX vs the NumPy reference, in one run.

The paper's grid (600 x 600 at 0.1 m), nuScenes-like scans (~34.7k beams) of the synthetic street
scene, particle counts 2^16 .. 2^20 (newborn particles N/8), batch 1 and 8 (`vmap`). The filter
is warmed up for 10 steps on the scene so that particles and masses are spread as in use; then
one step on that state is timed. JAX timings include drawing the random numbers; the NumPy
reference is handed pre-drawn ones. Medians of ``--repeats`` runs after 3 warm-up calls; compile time is
reported separately. Milliseconds are per grid update (a batch of 8 counts 8 updates).

    python -m benchmarks.filter_throughput            # full table (a few minutes on 2 cores)
    python -m benchmarks.filter_throughput --quick    # 2^16 and 2^18, batch 1 only
    python -m benchmarks.filter_throughput --log2-particles 18 --batches 1 --edge-velocity on no-pooling straight no-face-heading no-likelihood off  # their cost

``--edge-velocity``: ``on`` is the default filter (the edge velocity and its likelihood, the
face heading, turning particles with the face turn rate and the edge velocity's turn gate, the
vacancy's motion gate, the motion evidence's static surface and unseen guards, the edge fits'
departure pooling), ``no-pooling`` the default without the departure pooling (the default
before it), ``no-guards``
the default without those two guards (the default before them), ``no-motion-gate`` the default
without the vacancy's motion gate, ``straight`` the default with straight-moving particles (so without the face turn rate and the
gate: the default before them), ``no-face-heading`` that without the face heading,
``no-likelihood`` the edge velocity without the edge likelihood (and without the face heading),
``off`` none of them.
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax.filter import FilterParams, dogm, reference
from dogm_jax.sim import synthetic

WARMUP_CALLS = 3
_STRAIGHT = {"turn_rate_noise_rad_per_sqrt_s": 0.0}
EDGE_SETTINGS = {"on": {}, "no-pooling": {"edge_departure_pooling": False}, "no-guards": {"static_surface_guard": False, "unseen_guard": False},
                 "no-motion-gate": {"vacancy_motion_gate": 0.0}, "straight": _STRAIGHT, "no-face-heading": {**_STRAIGHT, "face_heading_concentration": 0.0},
                 "no-likelihood": {**_STRAIGHT, "edge_likelihood_std": 0.0, "face_heading_concentration": 0.0},
                 "off": {**_STRAIGHT, "edge_velocity": False, "face_heading_concentration": 0.0}}


def median_ms(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def warm_state(params, seq, key):
    state, _ = dogm.run(dogm.init(params), seq.points[:10], seq.mask[:10], seq.sensor_poses[:10], seq.dts[:10], params, key)
    return jax.block_until_ready(state)


def step_call(params, seq, batch):
    """The timed call: ``(fn, args, state, (points, mask, pose, dt))``, one jitted step (``vmap``-ped
    over a batch of copies when ``batch > 1``) on the state warmed up over ``seq``'s first 10 scans,
    fed scan 10; the key is an argument, as in `dogm.run`."""
    t = 10
    state = warm_state(params, seq, jax.random.key(0))
    points, mask, pose, dt = (jnp.asarray(a[t]) for a in (seq.points, seq.mask, seq.sensor_poses, seq.dts))
    if batch == 1:
        return dogm.step, (state, points, mask, pose, dt, params, jax.random.key(1)), state, (points, mask, pose, dt)
    fn = jax.jit(jax.vmap(dogm.step, in_axes=(0, 0, 0, 0, 0, None, 0)))
    rep = lambda a: jnp.broadcast_to(a, (batch,) + a.shape)
    args = (jax.tree_util.tree_map(rep, state), rep(points), rep(mask), rep(pose), rep(dt), params,
            jax.random.split(jax.random.key(1), batch))
    return fn, args, state, (points, mask, pose, dt)


def bench_config(params, seq, batch, repeats, numpy_repeats):
    fn, args, state, (points, mask, pose, dt) = step_call(params, seq, batch)
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    # The first calls after the compile run ~1.5x slower here (allocation, caches); they are
    # warm-up, not the step's cost.
    for _ in range(WARMUP_CALLS):
        jax.block_until_ready(fn(*args))
    jax_ms = median_ms(lambda: fn(*args), repeats)
    compile_s = max(first - jax_ms / 1e3, 0.0)

    noise = jax.block_until_ready(dogm.draw_step_noise(jax.random.key(2), params))
    np_state = reference._np(state)
    np_args = (np.asarray(points), np.asarray(mask), np.asarray(pose), float(dt), params, reference._np(noise))
    numpy_ms = median_ms(lambda: [reference.step_with_noise(np_state, *np_args) for _ in range(batch)], numpy_repeats)
    return jax_ms / batch, compile_s, numpy_ms / batch


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log2-particles", type=int, nargs="+", default=[16, 18, 20])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--numpy-repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="2^16 and 2^18 at batch 1, fewer repeats")
    parser.add_argument("--edge-velocity", nargs="+", choices=list(EDGE_SETTINGS), default=["on"],
                        help="the filter of the rows: on (the default), no-pooling, no-guards, no-motion-gate, straight, no-face-heading, no-likelihood, off "
                             "(several: their cost, measured in one run)")
    args = parser.parse_args()
    if args.quick:
        args.log2_particles, args.batches, args.repeats, args.numpy_repeats = [16, 18], [1], 5, 3

    seq = synthetic.simulate(synthetic.street_world(0), 11, 0.1, jax.random.key(0), ego_velocity=(5.0, 0.0))
    beams = seq.points.shape[1]
    print(f"# DOGM filter throughput: 600x600 grid at 0.1 m, {beams} beams/scan "
          f"(~{int(seq.mask.mean() * beams)} returns), jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}")
    print("| particles | newborn | batch | edge velocity | JAX ms/update | compile s | NumPy ms/update | NumPy / JAX |")
    print("|---:|---:|---:|---|---:|---:|---:|---:|")
    for log2 in args.log2_particles:
        n = 2**log2
        for batch in args.batches:
            for edge in args.edge_velocity:
                params = FilterParams(num_particles=n, num_birth_particles=n // 8, **EDGE_SETTINGS[edge])
                jax_ms, compile_s, numpy_ms = bench_config(params, seq, batch, args.repeats, args.numpy_repeats)
                print(f"| 2^{log2} | 2^{log2 - 3} | {batch} | {edge} | {jax_ms:.1f} | {compile_s:.1f} | {numpy_ms:.0f} | "
                      f"{numpy_ms / jax_ms:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
