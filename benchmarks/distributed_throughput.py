"""Data-parallel training throughput: one process with several devices against several processes
on JAX's distributed runtime (gloo collectives on the CPU), same global batch, same model.

Each layout runs in fresh subprocesses (two processes of a layout on the loopback address): the
sharded train step of `dogm_jax.train.step` on the quick forecaster (64 x 64) with random inputs
of the right shapes, each process feeding its own rows of the global batch as the trainer does
(`step.shard_batch`). Reported: compile time (first step minus a steady one), the median of
``--repeats`` steady steps, samples per second, and the ratio to the one-process, two-device
layout measured in the same run — the cost of crossing processes.

    python -m benchmarks.distributed_throughput [--batch 4] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time

LAYOUTS = (("1 process x 1 device", 1, 1), ("1 process x 2 devices", 1, 2), ("2 processes x 1 device", 2, 1))


def measure(batch_size: int, repeats: int, processes: int, process_id: int, coordinator: str | None) -> dict:
    import jax
    import numpy as np

    from dogm_jax.models.forecaster import ForecasterConfig
    from dogm_jax.train import distributed
    from dogm_jax.train import step as steps

    if processes > 1:
        distributed.initialize(distributed.ProcessGroup(coordinator, processes, process_id))
    model_config = ForecasterConfig.quick()
    size, devices = model_config.grid_size, jax.device_count()
    local = batch_size // jax.process_count()
    tx = steps.make_optimizer(2e-4)
    graphdef, state = steps.create_state(model_config, tx, seed=0)
    rng = np.random.default_rng(process_id)
    batch = {"x": rng.uniform(size=(local, 10, size, size, 4)).astype(np.float32),
             "map": rng.uniform(size=(local, size, size, 3)).astype(np.float32),
             "y": (rng.uniform(size=(local, 6, size, size, 1)) < 0.05).astype(np.float32),
             "index": np.arange(local, dtype=np.int64) + process_id * local}
    if devices > 1:
        mesh = steps.data_mesh()
        step = steps.sharded_train_step(graphdef, tx, model_config, mesh)
        state, place = steps.replicate(state, mesh), lambda b: steps.shard_batch(b, mesh)
    else:
        step, place = steps.jit_train_step(graphdef, tx, model_config), lambda b: b

    def timed():
        nonlocal state
        start = time.perf_counter()
        state, metrics = step(state, place(batch))  # (placing the batch is part of every step)
        jax.block_until_ready(metrics)
        return time.perf_counter() - start

    first = timed()
    times = [timed() for _ in range(repeats)]
    steady = float(np.median(times))
    return {"compile_s": first - steady, "step_s": steady, "samples_per_s": batch_size / steady,
            "device": str(jax.devices()[0].device_kind), "jax": jax.__version__}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_layout(processes: int, devices_per_process: int, batch: int, repeats: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices_per_process}"
    coordinator = f"127.0.0.1:{free_port()}"
    command = lambda i: [sys.executable, "-m", "benchmarks.distributed_throughput", "--batch", str(batch),
                         "--repeats", str(repeats), "--worker", str(processes), str(i), coordinator]
    workers = [subprocess.Popen(command(i), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for i in range(processes)]
    outputs = [w.communicate(timeout=900) for w in workers]
    for worker, (out, err) in zip(workers, outputs):
        if worker.returncode != 0:
            raise SystemExit(f"layout {processes} x {devices_per_process} failed:\n{err[-3000:]}")
    line = next(text for text in outputs[0][0].splitlines() if text.startswith("RESULT "))
    return json.loads(line[7:])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=4, help="global batch (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)  # internal: processes, id, coordinator
    args = parser.parse_args()
    if args.worker:
        processes, process_id, coordinator = int(args.worker[0]), int(args.worker[1]), args.worker[2]
        result = measure(args.batch, args.repeats, processes, process_id, coordinator if processes > 1 else None)
        if process_id == 0:
            print("RESULT " + json.dumps(result))
        return
    rows = [(name, run_layout(processes, devices, args.batch, args.repeats)) for name, processes, devices in LAYOUTS]
    peer = dict(rows)["1 process x 2 devices"]
    print(f"# data-parallel training throughput: quick forecaster (64 x 64), global batch {args.batch}; jax "
          f"{rows[0][1]['jax']} on {rows[0][1]['device']}, {platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}; medians of {args.repeats} steady steps")
    print("| layout | compile s | s / step | samples / s | vs 1 process x 2 devices |")
    print("|---|---:|---:|---:|---:|")
    for name, r in rows:
        print(f"| {name} | {r['compile_s']:.1f} | {r['step_s']:.3f} | {r['samples_per_s']:.2f} "
              f"| {r['samples_per_s'] / peer['samples_per_s']:.2f}x |")


if __name__ == "__main__":
    main()
