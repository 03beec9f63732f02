"""Where one DOGM grid update spends its time: the XLA kernels of the jitted step, from a trace.

The benchmark's timed call (`benchmarks.filter_throughput.step_call`): the paper's grid
(600 x 600 at 0.1 m), the synthetic street scene warmed up for 10 steps, batch 1 (``--batch 8``:
`vmap`), the key an argument. The step
runs ``--repeats`` times under `jax.profiler.trace`; the table lists the kernels (XLA fusions,
scatters, ...) by their time per step, with the shape each one writes, read from the compiled
HLO. A kernel that XLA splits over both cores counts both halves, so the kernel total can exceed
the step's wall time. Kernel names are XLA's and change with the code: read the shapes (a
``f32[262144]`` kernel works on the particles, ``f32[600,600]`` on the cells).

    python -m benchmarks.filter_profile [--log2-particles 18] [--repeats 10] [--top 30]
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import platform
import re
import tempfile

import jax

from benchmarks.filter_throughput import EDGE_SETTINGS, WARMUP_CALLS, median_ms, step_call
from dogm_jax.filter import FilterParams
from dogm_jax.sim import synthetic

# Trace events of the runtime itself, not kernels.
_NOT_KERNELS = ("$", "ThunkExecutor", "PjitFunction", "CommonPjRt", "TfrtCpu", "PjRt")


def kernel_times(fn, args, repeats: int) -> dict[str, float]:
    """Milliseconds per call of each kernel of ``fn(*args)``, summed over a traced ``repeats`` calls."""
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            for _ in range(repeats):
                jax.block_until_ready(fn(*args))
        trace = next(pathlib.Path(folder).rglob("*.trace.json.gz"))
        events = json.loads(gzip.decompress(trace.read_bytes()))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total = collections.defaultdict(float)
    for event in events:
        if event.get("ph") == "X" and not event["name"].startswith(_NOT_KERNELS):
            total[event["name"]] += event["dur"] / 1e3 / repeats  # microseconds -> ms per call
    return dict(total)


def kernel_shapes(fn, args) -> dict[str, str]:
    """The output shape of each named instruction of the compiled HLO of ``fn(*args)``."""
    hlo = fn.lower(*args).compile().as_text()
    return {m.group(1): m.group(2) for m in re.finditer(r"^\s*(?:ROOT )?%([\w.\-]+) = (\S+) ", hlo, re.MULTILINE)}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log2-particles", type=int, default=18)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--edge-velocity", choices=list(EDGE_SETTINGS), default="on",
                        help="on (with the edge likelihood, the default filter), no-likelihood or off")
    args = parser.parse_args()
    n = 2**args.log2_particles
    params = FilterParams(num_particles=n, num_birth_particles=n // 8, **EDGE_SETTINGS[args.edge_velocity])
    seq = synthetic.simulate(synthetic.street_world(0), 11, 0.1, jax.random.key(0), ego_velocity=(5.0, 0.0))
    fn, fn_args, _, _ = step_call(params, seq, args.batch)
    for _ in range(1 + WARMUP_CALLS):  # compile and warm up
        jax.block_until_ready(fn(*fn_args))
    wall_ms = median_ms(lambda: fn(*fn_args), args.repeats)
    times = kernel_times(fn, fn_args, args.repeats)
    shapes = kernel_shapes(fn, fn_args)
    print(f"# DOGM step by XLA kernel: 600x600 at 0.1 m, 2^{args.log2_particles} particles, batch {args.batch}, "
          f"jax {jax.__version__} on {jax.devices()[0].platform}, {platform.processor() or platform.machine()}; "
          f"{args.repeats} traced steps; untraced step {wall_ms:.1f} ms (median)")
    print("| kernel | writes | ms per step | share of the kernels |")
    print("|---|---|---:|---:|")
    kernels = sum(times.values())
    for name, ms in sorted(times.items(), key=lambda item: -item[1])[: args.top]:
        print(f"| {name} | {shapes.get(name, '?')} | {ms:.2f} | {ms / kernels:.0%} |")
    print(f"| all {len(times)} kernels | | {kernels:.2f} | 100% |")


if __name__ == "__main__":
    main()
