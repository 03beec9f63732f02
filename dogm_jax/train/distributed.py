"""Several processes training one model: JAX's own multi-controller runtime, set up from flags or
the environment.

Every process runs the same program. `initialize` (before anything touches a JAX device) calls
`jax.distributed.initialize` with

- the coordinator's ``host:port`` (process 0 listens there), the number of processes and this
  process's id, from `ProcessGroup` (the scripts' ``--coordinator-address / --num-processes /
  --process-id`` flags, else the environment variables ``JAX_COORDINATOR_ADDRESS``,
  ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``), or
- ``cluster="auto"`` (or a named method, e.g. ``"slurm"``): JAX's cluster auto-detection fills
  whatever is not given (under SLURM: ``srun`` sets the process count and ids, and the first node
  of the allocation is the coordinator).

On the CPU the collectives go through gloo (``jax_cpu_collectives_implementation``), so several
processes on one machine (the loopback address) are a real multi-process run: that is how it is
tested. After it `jax.devices()` lists every process's devices; the trainer builds its mesh over
them and each process feeds only its own rows of each global batch
(`dogm_jax.train.step.global_batch`).

Failure is bounded: a process that stops sending heartbeats for ``heartbeat_timeout_s`` (it died,
or its machine did) makes JAX's coordination service terminate every other process with
"Terminating process because the JAX distributed service detected fatal errors ... another task
died" (exit status 134); when the coordinator itself dies the others stop at once. A process that
cannot reach the coordinator gives up after ``initialization_timeout_s``.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from dogm_jax.errors import ConfigError

ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID = "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    """How this process joins a multi-process run (all None, cluster None: a single process).

    coordinator_address: ``host:port`` of process 0 (every process passes the same one).
    num_processes, process_id: the group's size and this process's id, ``0 <= process_id < num_processes``.
    cluster: ``"auto"`` or a JAX cluster-detection method (``"slurm"``, ``"ompi"``, ...): JAX fills
      what is not given from the cluster's environment.
    heartbeat_timeout_s: a process silent this long is declared dead and the others stop.
    initialization_timeout_s: how long a process waits for the others to join.
    """

    coordinator_address: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    cluster: str | None = None
    heartbeat_timeout_s: int = 60
    initialization_timeout_s: int = 300

    @property
    def multi_process(self) -> bool:
        return self.cluster is not None or (self.num_processes or 1) > 1

    def validate(self) -> "ProcessGroup":
        """Raise `ConfigError` naming the problem and the fix; returns self."""
        if self.cluster is not None:
            return self._check_timeouts()
        given = {"coordinator address": self.coordinator_address, "process count": self.num_processes,
                 "process id": self.process_id}
        if (self.num_processes or 1) == 1:
            if self.process_id not in (None, 0):
                raise ConfigError(f"process id {self.process_id} given for a single process; pass --num-processes N "
                                  f"(or {ENV_NUM_PROCESSES}) for a multi-process run")
            return self._check_timeouts()
        missing = [name for name, value in given.items() if value is None]
        if missing:
            raise ConfigError(f"a run of {self.num_processes} processes needs the {' and the '.join(missing)} "
                              f"(--coordinator-address HOST:PORT, --process-id I, or {ENV_COORDINATOR} / "
                              f"{ENV_PROCESS_ID}); or pass --cluster auto under a cluster manager such as SLURM")
        if self.num_processes < 1 or not 0 <= self.process_id < self.num_processes:
            raise ConfigError(f"process id {self.process_id} is not in 0 .. {self.num_processes - 1} "
                              f"(--process-id must be below --num-processes)")
        host, _, port = self.coordinator_address.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"coordinator address {self.coordinator_address!r} is not HOST:PORT "
                              "(e.g. 127.0.0.1:12355, or the first node's name and a free port)")
        return self._check_timeouts()

    def _check_timeouts(self) -> "ProcessGroup":
        if self.heartbeat_timeout_s < 1 or self.initialization_timeout_s < 1:
            raise ConfigError(f"the heartbeat and initialization timeouts must be >= 1 s, got "
                              f"{self.heartbeat_timeout_s} and {self.initialization_timeout_s}")
        return self


def _int_env(name: str) -> int | None:
    value = os.environ.get(name)
    if value in (None, ""):
        return None
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"environment variable {name}={value!r} is not an integer") from None


def group_from(coordinator_address=None, num_processes=None, process_id=None, cluster=None,
               heartbeat_timeout_s: int = 60) -> ProcessGroup:
    """The `ProcessGroup` of the given values, each falling back to its environment variable; validated."""
    return ProcessGroup(
        coordinator_address=coordinator_address or os.environ.get(ENV_COORDINATOR) or None,
        num_processes=num_processes if num_processes is not None else _int_env(ENV_NUM_PROCESSES),
        process_id=process_id if process_id is not None else _int_env(ENV_PROCESS_ID),
        cluster=cluster, heartbeat_timeout_s=heartbeat_timeout_s,
    ).validate()


def initialize(group: ProcessGroup) -> bool:
    """Join the multi-process run of ``group`` (nothing for a single process). Call it before any
    JAX computation. Returns whether this is a multi-process run."""
    group.validate()
    if not group.multi_process:
        return False
    if jax.distributed.is_initialized():
        raise ConfigError("jax.distributed is already initialized in this process; initialize once per process")
    # CPU devices of several processes talk through gloo (XLA's default CPU backend has no
    # cross-process collectives). Harmless where the devices are GPUs.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # No persistent compilation cache: JAX writes it from process 0 only, so process 0 alone
    # would load a program that the others compile afresh, and with jax 0.12 the loaded and the
    # fresh executable do not meet in their collectives (a resumed run hung in its first step).
    # The others compile anyway, so the slowest process, which the run waits for, loses nothing.
    jax.config.update("jax_enable_compilation_cache", False)
    jax.distributed.initialize(
        coordinator_address=group.coordinator_address, num_processes=group.num_processes, process_id=group.process_id,
        cluster_detection_method=None if group.cluster in (None, "auto") else group.cluster,
        initialization_timeout=group.initialization_timeout_s, heartbeat_timeout_seconds=group.heartbeat_timeout_s,
        shutdown_timeout_seconds=group.heartbeat_timeout_s)
    return True


def is_primary() -> bool:
    """Whether this process writes logs, metrics, tables and figures (process 0; every process of
    a single-process run)."""
    return jax.process_index() == 0


def agree_with_primary(flag: bool) -> bool:
    """Process 0's ``flag`` on every process (a decision taken from files that process 0 writes,
    e.g. whether a model is trained yet, must be the same everywhere)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(jax.numpy.asarray(int(bool(flag)))))


def agree_any(flag: bool) -> bool:
    """True on every process if ``flag`` is true on any (a stop signal or a time cap seen by one
    process stops all at the same step, instead of leaving the others waiting in a collective)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.process_allgather(jax.numpy.asarray(int(bool(flag)))).max())
