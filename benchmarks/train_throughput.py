"""Training throughput and inference latency of the forecaster, per model config.

For each config (the paper's 256 x 256 model at batch 6, and the quick 64 x 64 model at batch 6),
in a fresh subprocess (so that peak memory is the config's own): compile time of the jitted
train step (first call minus a steady call), the median of ``--repeats`` steady train steps
(samples per second), the median inference latency (present-mean forecast, batch 1), and the
process's peak resident memory. Random inputs of the right shapes (speed does not depend on
values).

    python -m benchmarks.train_throughput                 # paper and quick
    python -m benchmarks.train_throughput --configs quick
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time

CONFIGS = ("paper", "quick")


def measure(name: str, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from dogm_jax.models.forecaster import ForecasterConfig
    from dogm_jax.train import step as steps

    model_config = ForecasterConfig.paper() if name == "paper" else ForecasterConfig.quick()
    batch_size, size = 6, model_config.grid_size
    tx = steps.make_optimizer(2e-4)
    graphdef, state = steps.create_state(model_config, tx, seed=0)
    rng = np.random.default_rng(0)
    batch = {"x": rng.uniform(size=(batch_size, 10, size, size, 4)).astype(np.float32),
             "map": rng.uniform(size=(batch_size, size, size, 3)).astype(np.float32),
             "y": (rng.uniform(size=(batch_size, 6, size, size, 1)) < 0.05).astype(np.float32),
             "index": np.arange(batch_size, dtype=np.int64)}
    step = steps.jit_train_step(graphdef, tx, model_config)

    def timed(fn):
        start = time.perf_counter()
        out = jax.block_until_ready(fn())
        return out, time.perf_counter() - start

    (state, _), first = timed(lambda: step(state, batch))
    times = []
    for _ in range(repeats):
        (state, _), t = timed(lambda: step(state, batch))
        times.append(t)
    steady = float(np.median(times))
    infer = jax.jit(lambda s, x, m: jax.nn.sigmoid(nnx.merge(graphdef, s.params)(x, m, mode="mean")["logits"]))
    x1, m1 = jnp.asarray(batch["x"][:1]), jnp.asarray(batch["map"][:1])
    _, infer_first = timed(lambda: infer(state, x1, m1))
    infer_times = [timed(lambda: infer(state, x1, m1))[1] for _ in range(repeats)]
    params = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(state.params))
    return {"config": name, "grid": size, "batch": batch_size, "params": params,
            "compile_s": first - steady, "step_s": steady, "samples_per_s": batch_size / steady,
            "infer_compile_s": infer_first - float(np.median(infer_times)), "infer_ms": 1e3 * float(np.median(infer_times)),
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            "device": str(jax.devices()[0].device_kind), "jax": jax.__version__}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=CONFIGS)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one config, print JSON
    args = parser.parse_args()
    if args.one:
        print("RESULT " + json.dumps(measure(args.one, args.repeats)))
        return
    rows = []
    for name in args.configs:
        out = subprocess.run([sys.executable, "-m", "benchmarks.train_throughput", "--one", name, "--repeats", str(args.repeats)],
                             capture_output=True, text=True)
        line = next((text for text in out.stdout.splitlines() if text.startswith("RESULT ")), None)
        if line is None:
            raise SystemExit(f"config {name} failed:\n{out.stderr[-2000:]}")
        rows.append(json.loads(line[7:]))
    print(f"# forecaster training throughput: jax {rows[0]['jax']} on {rows[0]['device']}, {platform.machine()}, "
          f"python {platform.python_version()}; medians of {args.repeats} steady steps")
    print("| config | grid | batch | parameters | compile s | s / step | samples / s | inference ms (batch 1) | peak RSS GiB |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['config']} | {r['grid']} | {r['batch']} | {r['params'] / 1e6:.2f} M | {r['compile_s']:.1f} | {r['step_s']:.3f} "
              f"| {r['samples_per_s']:.2f} | {r['infer_ms']:.1f} | {r['peak_rss_gib']:.1f} |")


if __name__ == "__main__":
    main()
