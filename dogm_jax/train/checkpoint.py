"""Orbax checkpoints of a `TrainState`: the latest N and the best by a validation metric, in one
manager, each sealed with checksums.

A checkpoint holds the whole `TrainState` (parameters, optimizer state, step, RNG key data) and
a JSON record with the config, the data position (epoch and batch within it), the steps per
epoch (what the learning-rate schedule needs, so a checkpoint restores without its dataset) and
the metrics, so that a resumed run continues exactly where it stopped. One
`orbax.checkpoint.CheckpointManager` under ``<workdir>/checkpoints`` keeps, by its preservation
policy, the ``keep_latest`` newest checkpoints and the one with the best ``best_metric`` (saves
that carry metrics: the end of each epoch).

Integrity: once a save has committed, the SHA-256 of each of its files is written to
``<workdir>/checkpoint_checksums/<step>.json``. A restore verifies them; a damaged checkpoint
(a flipped byte, a truncated file, deleted metadata, or one orbax cannot read) is reported in one
line and the next candidate is used (for ``latest``: the newest older one; for ``best``: the next
best, then the newest); if none is valid, `CheckpointError` says so. A checkpoint whose checksums
were never written (the process died between its commit and the next save) is restored as
unverified.

Several processes: every process calls `Checkpointer.save` / `restore` at the same steps (orbax
saves one copy, each array written once by the process that holds it, into a folder all of them
see); only process 0 writes the checksums, every process verifies them on restore.
"""

from __future__ import annotations

import json
import logging
import pathlib

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

from dogm_jax.data.schema import file_sha256, write_json_atomically
from dogm_jax.errors import DogmError

# Saves between epochs carry no metrics by design (the policy ranks only the epoch ends); orbax
# warns about each of them.
logging.getLogger("absl").addFilter(lambda record: not str(record.msg).startswith("Requested `tracked_metric`"))


class CheckpointError(DogmError):
    """No valid checkpoint could be restored (the message lists what was tried and why it failed)."""


class Checkpointer:
    """The orbax manager of a work directory (see the module docstring); close() when done.

    log: called with one line when a damaged checkpoint is skipped.
    """

    def __init__(self, workdir, keep_latest: int = 3, best_metric: str = "val_loss", best_mode: str = "min", log=print):
        workdir = pathlib.Path(workdir).absolute()
        self.directory = workdir / "checkpoints"
        self.checksums = workdir / "checkpoint_checksums"
        self.best_metric, self.best_mode, self.log = best_metric, best_mode, log
        self._damaged: set[int] = set()
        metric = lambda metrics: metrics[best_metric]
        keep = policies.AnyPreservationPolicy([
            policies.LatestN(n=keep_latest),
            # BestN keeps the last n of the sorted order: sort descending for "min".
            policies.BestN(get_metric_fn=metric, reverse=best_mode == "min", n=1, keep_checkpoints_without_metrics=False),
        ])
        # best_fn: orbax stores a save's metrics only when it tracks a best (the ranking is ours, `_candidates`).
        options = ocp.CheckpointManagerOptions(create=True, preservation_policy=keep, best_fn=metric, best_mode=best_mode)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, state, record: dict, metrics: dict | None = None):
        """Save ``state`` and ``record`` at the state's step; ``metrics`` (with the best metric) rank it."""
        self.wait()  # the previous save has committed and is sealed
        step = int(jax.device_get(state.step))
        ranked = metrics is not None and self.best_metric in metrics
        if step in self.manager.all_steps():  # the same step saved twice is the same state ...
            if not ranked and step not in self._damaged:
                return
            self.manager.delete(step)  # ... but now it comes with the metrics that rank it (or it was damaged)
            self._damaged.discard(step)
            if jax.process_index() == 0:
                (self.checksums / f"{step}.json").unlink(missing_ok=True)
        args = ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
        self.manager.save(step, args=args, metrics={k: float(v) for k, v in metrics.items()} if ranked else None, force=True)

    def wait(self):
        """Wait for the save in flight, then write the checksums of every committed checkpoint."""
        self.manager.wait_until_finished()
        self._seal()

    def _files(self, step: int) -> dict[str, pathlib.Path]:
        root = self.directory / str(step)
        return {str(p.relative_to(root)): p for p in sorted(root.rglob("*")) if p.is_file()}

    def _seal(self):
        if jax.process_index() != 0:  # one writer (process 0) for a folder every process shares
            return
        self.checksums.mkdir(parents=True, exist_ok=True)
        steps = set(self.manager.all_steps())
        for path in self.checksums.glob("*.json"):
            if path.stem.isdigit() and int(path.stem) not in steps:
                path.unlink()  # the policy removed that checkpoint
        for step in steps - self._damaged:
            path = self.checksums / f"{step}.json"
            if not path.exists():
                digests = {name: file_sha256(file) for name, file in self._files(step).items()}
                write_json_atomically(path, digests, indent=1, sort_keys=True)

    def damage(self, step: int) -> str | None:
        """Why checkpoint ``step`` is damaged (None if its files match their checksums, or if it has none)."""
        path = self.checksums / f"{step}.json"
        if not path.exists():
            return None
        try:
            expected = json.loads(path.read_text())
        except ValueError:
            return f"its checksum file {path} is unreadable"
        files = self._files(step)
        for name, digest in expected.items():
            if name not in files:
                return f"file {name} is missing"
            if file_sha256(files[name]) != digest:
                return f"file {name} differs from its checksum"
        return None

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def _candidates(self, which: str) -> list[int]:
        newest_first = sorted(self.manager.all_steps(), reverse=True)
        if which == "latest":
            return newest_first
        scores = {}
        for s in newest_first:
            try:
                value = (self.manager.metrics(s) or {}).get(self.best_metric)
            except Exception:  # unreadable metrics: a damaged checkpoint, tried last
                value = None
            if value is not None:
                scores[s] = value
        ranked = sorted(scores, key=scores.get, reverse=self.best_mode == "max")
        return ranked + [s for s in newest_first if s not in scores]

    def restore(self, abstract_state, which: str = "latest", step: int | None = None):
        """``(state, record)`` of the latest (or ``which="best"``, or ``step``) valid checkpoint,
        into ``abstract_state``'s structure (see the module docstring for damaged ones)."""
        self.wait()
        candidates = [step] if step is not None else self._candidates(which)
        if not candidates:
            raise FileNotFoundError(f"no {which} checkpoint under {self.directory}")
        failures = []
        for candidate in candidates:
            reason = self.damage(candidate)
            if reason is None:
                try:
                    restored = self.manager.restore(candidate, args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract_state), record=ocp.args.JsonRestore()))
                    if failures:
                        self.log(f"checkpoint {failures[-1]}; restored step {candidate} instead")
                    return restored["state"], restored["record"]
                except Exception as error:  # orbax / TensorStore / JSON errors of a damaged checkpoint
                    reason = f"orbax cannot read it ({type(error).__name__}: {str(error).splitlines()[0][:200]})"
            self._damaged.add(candidate)
            failures.append(f"step {candidate} in {self.directory} is damaged: {reason}")
        raise CheckpointError(f"no valid checkpoint to restore ({which}): " + "; ".join(failures)
                              + f". Delete {self.directory} to start over")

    def close(self):
        self.wait()
        self.manager.close()
