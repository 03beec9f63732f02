"""Orbax checkpoints of a `TrainState`: the latest N and the best by a validation metric, in one
manager.

A checkpoint holds the whole `TrainState` (parameters, optimizer state, step, RNG key data) and
a JSON record with the config, the data position (epoch and batch within it), the steps per
epoch (what the learning-rate schedule needs, so a checkpoint restores without its dataset) and
the metrics, so that a resumed run continues exactly where it stopped. One
`orbax.checkpoint.CheckpointManager` under ``<workdir>/checkpoints`` keeps, by its preservation
policy, the ``keep_latest`` newest checkpoints and the one with the best ``best_metric`` (saves
that carry metrics: the end of each epoch).
"""

from __future__ import annotations

import pathlib

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies


class Checkpointer:
    """The orbax manager of a work directory (see the module docstring); close() when done."""

    def __init__(self, workdir, keep_latest: int = 3, best_metric: str = "val_loss", best_mode: str = "min"):
        self.directory = pathlib.Path(workdir).absolute() / "checkpoints"
        self.best_metric = best_metric
        metric = lambda metrics: metrics[best_metric]
        keep = policies.AnyPreservationPolicy([
            policies.LatestN(n=keep_latest),
            policies.BestN(get_metric_fn=metric, reverse=best_mode == "min", n=1, keep_checkpoints_without_metrics=False),  # keeps the last n of the sorted order
        ])
        options = ocp.CheckpointManagerOptions(create=True, preservation_policy=keep, best_fn=metric, best_mode=best_mode)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, state, record: dict, metrics: dict | None = None):
        """Save ``state`` and ``record`` at the state's step; ``metrics`` (with the best metric) rank it."""
        step = int(jax.device_get(state.step))
        ranked = metrics is not None and self.best_metric in metrics
        if step in self.manager.all_steps():  # the same step saved twice is the same state ...
            if not ranked:
                return
            self.manager.wait_until_finished()
            self.manager.delete(step)  # ... but now it comes with the metrics that rank it
        args = ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
        self.manager.save(step, args=args, metrics={k: float(v) for k, v in metrics.items()} if ranked else None, force=True)

    def wait(self):
        self.manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def best_step(self) -> int | None:
        """The step with the best metric (None while no save carried metrics)."""
        return self.manager.best_step()

    def restore(self, abstract_state, which: str = "latest", step: int | None = None):
        """``(state, record)`` of the latest (or ``which="best"``) checkpoint, into ``abstract_state``'s structure."""
        if step is None:
            step = self.latest_step() if which == "latest" else self.best_step()
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint under {self.directory}")
        restored = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                                      record=ocp.args.JsonRestore()))
        return restored["state"], restored["record"]

    def close(self):
        self.wait()
        self.manager.close()
