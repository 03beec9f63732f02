"""Training on several processes with JAX's distributed runtime, for real: two processes on the
loopback address, one CPU device each, gloo collectives (`dogm_jax.train.distributed`).

One chain of runs checks everything the multi-process trainer promises: a 2-process run whose
second process is killed makes the first stop with JAX's error within the heartbeat timeout
(instead of hanging); the same command restarted resumes from the last checkpoint and stops at
a step budget; one process with two devices continues it to the end. The result must equal,
bit for bit, one process with two devices trained straight through (the loader gives process
``p`` rows ``p * B/2 ...`` of each global batch, so the devices see the same rows and the
two-operand all-reduce is the same sum), and one device trained straight through within the
tolerance argued in `test_multi_process_training_equals_one_process`.
"""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from dogm_jax.config import load_experiment
from dogm_jax.errors import ConfigError
from dogm_jax.train import distributed
from dogm_jax.train.loop import restore_trained, train

REPO = pathlib.Path(__file__).parent.parent
STEPS = 6  # 2 training sequences, global batch 2: one step per epoch, validated and checkpointed each
HEARTBEAT_S = 10
# Generous limits: on a loaded 2-core machine the 2-process run (two compiles of the train step,
# no cache) took over 300 s to its first checkpoint. A hang still fails, only later.
TIMEOUT_S = 900

CONFIG = """
import dataclasses
from experiments.configs import notebook


def get_config():
    base = notebook.get_config("tiny")
    return dataclasses.replace(base, dataset_dir={root!r}, train=dataclasses.replace(base.train, epochs={steps}))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def environment(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    # The session's compilation cache (conftest): the one-process runs below compile the same
    # programs. The 2-process runs must leave it alone (`distributed.initialize` turns it off).
    env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    env["JAX_PLATFORMS"] = "cpu"
    # LLVM at -O0: these runs are compile-bound (a tiny model, 6 steps; 471 -> 337 s for this
    # test on the 2-core CPU), and the bit-exact comparisons are between runs with the same flag.
    env["XLA_FLAGS"] = "--xla_backend_optimization_level=0"
    if devices > 1:
        env["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={devices}"
    return env


def train_command(config_file, workdir, *extra) -> list[str]:
    return [sys.executable, "-u", "-m", "experiments.train", "--config", str(config_file), "--out", str(workdir), *extra]


def launch_two(config_file, workdir, *extra):
    """Two processes of one run on the loopback address; returns the Popen objects."""
    port = free_port()
    return [subprocess.Popen(train_command(config_file, workdir, "--coordinator-address", f"127.0.0.1:{port}",
                                           "--num-processes", "2", "--process-id", str(i),
                                           "--heartbeat-timeout", str(HEARTBEAT_S), *extra),
                             cwd=REPO, env=environment(1), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(2)]


def finish(processes, timeout=TIMEOUT_S):
    outputs = [p.communicate(timeout=timeout) for p in processes]
    return [(p.returncode, out, err) for p, (out, err) in zip(processes, outputs)]


def run_one(config_file, workdir, devices: int, *extra):
    result = subprocess.run(train_command(config_file, workdir, *extra), cwd=REPO, env=environment(devices),
                            capture_output=True, text=True, timeout=TIMEOUT_S)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def restored(config, workdir):
    """``(step, parameter arrays, optimizer-state arrays, record)`` of a run's latest checkpoint."""
    _, state, record = restore_trained(config, workdir, "latest")
    arrays = lambda tree: [np.asarray(x) for x in jax.tree.leaves(tree)]
    return int(state.step), arrays(state.params), arrays(state.opt_state), record


def losses(workdir) -> dict[int, float]:
    rows = map(json.loads, (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines())
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


@pytest.fixture(scope="module")
def config_file(tiny_dataset, tmp_path_factory):
    root, _ = tiny_dataset
    path = tmp_path_factory.mktemp("distributed") / "tiny_distributed.py"
    path.write_text(CONFIG.format(root=str(root), steps=STEPS))
    return path


@pytest.mark.slow
def test_multi_process_training_equals_one_process(config_file, tmp_path):
    config = load_experiment(str(config_file), [])
    chain = tmp_path / "chain"

    cache = pathlib.Path(jax.config.jax_compilation_cache_dir)
    cached_before = set(os.listdir(cache))

    # 1. Two processes; the second is killed once the first checkpoint has committed.
    first, second = launch_two(config_file, chain)
    deadline = time.monotonic() + TIMEOUT_S
    while not (chain / "checkpoints" / "1").is_dir():
        assert time.monotonic() < deadline and first.poll() is None, "no checkpoint from the 2-process run"
        time.sleep(0.05)
    second.send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    (code, out, err), _ = finish([first, second])
    stopped_after = time.monotonic() - killed_at
    print(f"surviving process stopped {stopped_after:.1f} s after the kill (heartbeat timeout {HEARTBEAT_S} s), "
          f"exit status {code}")
    assert code != 0 and f"finished at step {STEPS}" not in out
    assert "another task died" in err or "heartbeat" in err, err[-2000:]
    assert stopped_after < HEARTBEAT_S + 60

    # 2. The same command again resumes from the last checkpoint and stops at a budget of 3 steps.
    results = finish(launch_two(config_file, chain, "--set", "train.max_steps=3"))
    for code, out, err in results:
        assert code == 0, err[-3000:]
    assert "resumed from step" in results[0][1] and "step budget reached at step 3" in results[0][1]
    assert "step" not in results[1][1]  # process 1 logs nothing (gloo's own line aside): process 0 reports
    # No program cached by the 2-process runs: a rerun whose process 0 loaded the train step from
    # the cache while process 1 compiled it hung in its first all-reduce (jax 0.12.1).
    assert set(os.listdir(cache)) == cached_before

    # 3. One process with two devices continues the 2-process checkpoint to the end.
    assert f"finished at step {STEPS}" in run_one(config_file, chain, 2)

    # References trained straight through: one process with two devices, and one device.
    straight_two = tmp_path / "straight-2-devices"
    run_one(config_file, straight_two, 2)
    straight_one = tmp_path / "straight-1-device"
    assert train(config, straight_one, log=lambda line: None)["step"] == STEPS

    step, chained, chained_opt, record = restored(config, chain)
    step_two, two_devices, two_devices_opt, record_two = restored(config, straight_two)
    step_one, one_device, _, _ = restored(config, straight_one)
    assert step == step_two == step_one == STEPS and record["epoch"] == record_two["epoch"] == STEPS
    assert all(np.array_equal(a, b) for a, b in zip(chained + chained_opt, two_devices + two_devices_opt)), \
        "2 processes (killed, resumed, continued on 1 process) != 1 process x 2 devices"
    assert losses(chain) == losses(straight_two)

    # Against one device the partial sums of the batch gradient are formed differently (rounding
    # ~1e-7 relative). Adam's update is lr * m / sqrt(v): for a coordinate whose gradient is
    # float noise the sign of that noise decides a step of ~lr, so such coordinates may differ
    # by up to 2 lr per step; every loss must agree to rounding, and every other coordinate by
    # far less than a step. Not to 1e-6: the rounding differences grow through the steps (the
    # network's next gradients see the differing parameters), and how far depends on the data.
    # Measured (jax 0.10.2, the tiny dataset of the filter with the arrival gate's second
    # version): 32 % of the values differ by > 1e-6 (under 1 % on the data of the filter before),
    # 0.30 % by > lr / 10, 0.16 % by > lr / 2, max 5.4e-3; losses within 2.2e-6 relative. Under
    # jax 0.12.1 on the same data: 0.2 % by > 1e-6, 0.17 % by > lr / 10, max 2.7e-3. With the
    # subprocesses' LLVM at -O0 (jax 0.10.2): 0.21 % by > 1e-6, 0.18 % by > lr / 10, max 5.4e-3.
    lr = config.train.learning_rate
    params_chain = np.concatenate([a.ravel() for a in chained])
    params_one = np.concatenate([a.ravel() for a in one_device])
    diff = np.abs(params_chain - params_one)
    print(f"against one device: of {diff.size} values {np.mean(diff > 1e-6):.4f} differ by > 1e-6, "
          f"{np.mean(diff > lr / 10):.4f} by > lr / 10, max {diff.max():.2e}")
    assert np.mean(diff > lr / 10) < 0.01 and diff.max() <= 2 * lr * STEPS
    for s, loss in losses(straight_one).items():
        assert losses(chain)[s] == pytest.approx(loss, rel=1e-5)


def test_process_group_options_are_checked_before_joining(monkeypatch):
    for name in (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES, distributed.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)
    assert not distributed.group_from().multi_process  # nothing given: one process
    assert distributed.initialize(distributed.group_from()) is False
    with pytest.raises(ConfigError, match="coordinator address and the process id"):
        distributed.group_from(num_processes=2)
    with pytest.raises(ConfigError, match="not in 0 .. 1"):
        distributed.group_from("127.0.0.1:1234", 2, 2)
    with pytest.raises(ConfigError, match="HOST:PORT"):
        distributed.group_from("localhost", 2, 0)
    with pytest.raises(ConfigError, match="single process"):
        distributed.group_from(process_id=1)
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "two")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        distributed.group_from()
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "2")
    monkeypatch.setenv(distributed.ENV_PROCESS_ID, "1")
    monkeypatch.setenv(distributed.ENV_COORDINATOR, "10.0.0.1:12355")
    group = distributed.group_from()  # from the environment; flags win over it
    assert (group.coordinator_address, group.num_processes, group.process_id) == ("10.0.0.1:12355", 2, 1)
    assert distributed.group_from(process_id=0).process_id == 0
    with pytest.raises(ConfigError, match="timeouts"):
        distributed.group_from(heartbeat_timeout_s=0)
