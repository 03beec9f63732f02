"""Orbax checkpoints of a `TrainState`: the latest N, and the best by a validation metric.

A checkpoint holds the whole `TrainState` (parameters, optimizer state, step, RNG key data)
and a JSON record with the config, the data position (epoch and batch within it) and the
metrics, so that a resumed run continues exactly where it stopped. Two managers under the
work directory: ``checkpoints/latest`` (``max_to_keep`` newest) and ``checkpoints/best`` (one,
chosen by ``best_metric``).
"""

from __future__ import annotations

import pathlib

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    """The two orbax managers of a work directory (see the module docstring); close() when done."""

    def __init__(self, workdir, max_to_keep: int = 3, best_metric: str = "val_loss", best_mode: str = "min"):
        root = pathlib.Path(workdir).absolute() / "checkpoints"
        self.best_metric = best_metric
        self.latest = ocp.CheckpointManager(root / "latest", options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True))
        self.best = ocp.CheckpointManager(
            root / "best",
            options=ocp.CheckpointManagerOptions(max_to_keep=1, create=True, best_fn=lambda m: m[best_metric], best_mode=best_mode),
        )

    def save(self, state, record: dict, metrics: dict | None = None):
        """Save to ``latest`` (and to ``best`` when ``metrics`` has the best metric)."""
        step = int(jax.device_get(state.step))
        args = lambda: ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
        if step not in self.latest.all_steps():  # the same step saved twice is the same state
            self.latest.save(step, args=args(), force=True)
        if metrics is not None and self.best_metric in metrics and step not in self.best.all_steps():
            self.best.save(step, args=args(), metrics={k: float(v) for k, v in metrics.items()}, force=True)

    def wait(self):
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def restore(self, abstract_state, which: str = "latest", step: int | None = None):
        """``(state, record)`` of the latest (or ``which="best"``) checkpoint, into ``abstract_state``'s structure."""
        manager = self.latest if which == "latest" else self.best
        step = step if step is not None else (manager.latest_step() if which == "latest" else manager.best_step())
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint under {manager.directory}")
        restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                                 record=ocp.args.JsonRestore()))
        return restored["state"], restored["record"]

    def close(self):
        self.wait()
        self.latest.close()
        self.best.close()
