"""What the experiment scripts share: model variants, train-or-reuse, evaluation rows, tables.

Every experiment reads a config file (``experiments/configs/quick.py``, ``paper.py``): its
``get_config()`` is the forecaster's `ExperimentConfig` (dataset, model, training) and its
``ogm_model(kind)`` the size of the OGM baselines. Trained models live under
``<out>/models/<variant>/`` and are shared by the experiments (the demo's models are reused by
`compare_ogm`, and so on); a model is trained once (``trained.json`` marks it done) and then
restored from its best checkpoint (lowest validation loss).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import pathlib
import sys
import time

import jax

from dogm_jax.data.build import build_dataset
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval import evaluate as evaluation
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.train.loop import ExperimentConfig, restore_trained, resume_key, train
from experiments.make_dataset import load_config_module


class ProgressBar:
    """``bar(done, total)`` draws ``label [#####.....] done/total`` on stderr (one line per 10 %
    when stderr is not a terminal)."""

    def __init__(self, label: str):
        self.label, self.start, self.last_decile = label, time.perf_counter(), -1

    def __call__(self, done: int, total: int):
        fraction = done / max(total, 1)
        text = f"{self.label} [{'#' * int(30 * fraction):<30}] {done}/{total} {time.perf_counter() - self.start:.0f} s"
        if sys.stderr.isatty():
            print("\r" + text, end="\n" if done >= total else "", file=sys.stderr, flush=True)
        elif int(10 * fraction) > self.last_decile:
            self.last_decile = int(10 * fraction)
            print(text, file=sys.stderr, flush=True)


@dataclasses.dataclass(frozen=True)
class Setup:
    """A config file's experiment: the forecaster's config, the baselines' sizes, where things go."""

    config_path: str
    base: ExperimentConfig
    ogm_model: object  # kind -> OGMConfig
    out: pathlib.Path

    @property
    def name(self) -> str:
        return self.base.data.name


def experiment_parser(doc: str, train_seconds: float | None = None) -> argparse.ArgumentParser:
    """The options every experiment script takes: --config, --out, --train-seconds, --train-steps."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="experiments/configs/quick.py")
    parser.add_argument("--out", default=None, help="default: out/experiments/<config name>")
    parser.add_argument("--train-seconds", type=float, default=train_seconds,
                        help=f"training budget per model, seconds (default: {train_seconds or 'the config'})")
    parser.add_argument("--train-steps", type=int, default=None, help="training budget per model, steps")
    return parser


def setup_from_args(args) -> "Setup":
    """The `Setup` of parsed `experiment_parser` options; turns on the persistent compilation
    cache (``out/jax_cache``, unless ``JAX_COMPILATION_CACHE_DIR`` is set) so reruns start fast."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(pathlib.Path("out/jax_cache").absolute()))
    return load_setup(args.config, args.out, args.train_seconds, args.train_steps)


def load_setup(config_path: str, out: str | None = None, train_seconds: float | None = None,
               train_steps: int | None = None) -> Setup:
    """Read a config file; ``train_seconds`` / ``train_steps`` replace every model's training
    budget (steps: the same for every model whatever the machine's load; seconds: a known
    run time)."""
    module = load_config_module(config_path)
    base = module.get_config()
    if not isinstance(base, ExperimentConfig):
        raise SystemExit(f"{config_path}: get_config() must return an ExperimentConfig")
    if not hasattr(module, "ogm_model"):
        raise SystemExit(f"{config_path} defines no ogm_model(kind) (the OGM baselines' size)")
    if train_seconds is not None:
        if train_seconds <= 0:
            raise SystemExit(f"--train-seconds must be > 0, got {train_seconds}")
        base = dataclasses.replace(base, train=dataclasses.replace(base.train, max_seconds=float(train_seconds)))
    if train_steps is not None:
        if train_steps < 1:
            raise SystemExit(f"--train-steps must be >= 1, got {train_steps}")
        base = dataclasses.replace(base, train=dataclasses.replace(base.train, max_steps=int(train_steps), max_seconds=None))
    return Setup(config_path, base, module.ogm_model, pathlib.Path(out or f"out/experiments/{base.data.name}"))


def ensure_dataset(setup: Setup, log=print):
    """Build the config's dataset if it is not complete yet (resumable), with a shard progress bar."""
    root = pathlib.Path(setup.base.dataset_dir)
    if (root / "manifest.json").is_file():
        return
    data = setup.base.data
    shards = sum(-(-n // data.scenes_per_shard) for n in (data.num_train_scenes, data.num_val_scenes))
    bar, done = ProgressBar(f"simulate + filter + write {root}"), [0]
    log(f"building the dataset {root} ({data.num_train_scenes} + {data.num_val_scenes} simulated scenes) ...")

    def progress(line):
        done[0] += 1
        bar(done[0], shards)

    build_dataset(data, root, progress=progress)


def variant(setup: Setup, name: str) -> ExperimentConfig:
    """The named model variant of the config's experiment.

    - ``ours_all`` / ``ours_detector_all``: the forecaster trained on all annotated vehicles with
      annotation / simulated-detector semantics (Table I);
    - ``ours``, ``dogm``, ``dogm_map``, ``dogm_semantics``: the ablation (Table II), trained on
      perceived vehicles; ``ours`` is DOGM + map + semantics;
    - ``predrnn`` / ``taa_convlstm``: the OGM baselines (trained on the filter's future DOGM).
    """
    base = setup.base
    with_train = lambda **changes: dataclasses.replace(base.train, **changes)
    forecaster = {
        "ours_all": (dict(), dict(target="all")),
        "ours_detector_all": (dict(), dict(target="all", semantic_source="detector")),
        "ours": (dict(), dict()),
        "dogm": (dict(use_map=False, use_semantics=False), dict()),
        "dogm_map": (dict(use_semantics=False), dict()),
        "dogm_semantics": (dict(use_map=False), dict()),
    }
    if name in forecaster:
        model_changes, train_changes = forecaster[name]
        return dataclasses.replace(base, model=dataclasses.replace(base.model, **model_changes), train=with_train(**train_changes))
    if name in ("predrnn", "taa_convlstm"):
        model = setup.ogm_model(name)
        if not isinstance(model, OGMConfig):
            raise SystemExit(f"{setup.config_path}: ogm_model({name!r}) must return an OGMConfig")
        return dataclasses.replace(base, model=model, train=with_train(target="all"))
    raise ValueError(f"unknown variant {name!r}")


@dataclasses.dataclass
class Trained:
    config: ExperimentConfig
    workdir: pathlib.Path
    graphdef: object
    state: object
    step: int

    @property
    def checkpoint(self) -> str:
        return f"{self.workdir}/checkpoints (step {self.step})"


def train_or_restore(setup: Setup, name: str, log=print) -> Trained:
    """Train variant ``name`` once (resumable), then restore its best checkpoint."""
    config = variant(setup, name)
    workdir = setup.out / "models" / name
    marker = workdir / "trained.json"
    done = json.loads(marker.read_text()) if marker.is_file() else None
    if done is None or resume_key(done["resume_key"]) != config.resume_key():
        if done is not None:
            raise SystemExit(f"{workdir} holds a model of another config; delete it or use another --out")
        t = config.train
        log(f"training {name} (budget: {t.epochs} epochs, {t.max_steps} steps, {t.max_seconds} s) in {workdir} ...")
        result = train(config, workdir, log=lambda line: log(f"  [{name}] {line}"))
        marker.write_text(json.dumps({"resume_key": config.resume_key(), "status": result["status"],
                                      "step": result["step"], "max_steps": t.max_steps, "max_seconds": t.max_seconds},
                                     indent=1))
    graphdef, state, _ = restore_trained(config, workdir, "best")
    return Trained(config, workdir, graphdef, state, int(state.step))


def evaluate_row(label: str, predict, dataset: SequenceDataset, *, semantic_source: str, target: str,
                 batch_size: int, provenance: dict) -> dict:
    """One table row: the metrics of ``predict`` on ``dataset`` plus where they came from."""
    result = evaluation.run_evaluation(dataset, predict, batch_size=batch_size, semantic_source=semantic_source,
                                       target=target, progress=ProgressBar(f"evaluate {label}"))
    return {"method": label, **result, **provenance}


def provenance(setup: Setup, checkpoint: str, dataset: SequenceDataset) -> dict:
    return {"checkpoint": checkpoint, "config": setup.config_path,
            "dataset": f"{dataset.root} ({dataset.split}, {len(dataset)} sequences)"}


def write_tables(workdir: pathlib.Path, stem: str, rows: list[dict], columns: list[tuple[str, str, str]],
                 title: str) -> str:
    """``stem.md`` (the columns, then the provenance of each row) and ``stem.csv`` (every scalar
    and per-step value). columns: ``(key, header, format)``. Returns the markdown."""
    workdir.mkdir(parents=True, exist_ok=True)
    header = "| " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|" + "|".join("---" if i == 0 else "---:" for i in range(len(columns))) + "|"
    lines = [f"### {title}", "", header, rule]
    for row in rows:
        lines.append("| " + " | ".join(_format(row.get(key), fmt) for key, _, fmt in columns) + " |")
    lines += ["", "Rows came from:", ""]
    lines += [f"- {row['method']}: checkpoint {row['checkpoint']}; config {row['config']}; dataset {row['dataset']}"
              for row in rows]
    markdown = "\n".join(lines) + "\n"
    (workdir / f"{stem}.md").write_text(markdown)
    flat = [{k: (json.dumps(v) if isinstance(v, list) else v) for k, v in row.items()} for row in rows]
    keys = list(dict.fromkeys(k for row in flat for k in row))
    with open(workdir / f"{stem}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(flat)
    return markdown


def _format(value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and value != value:  # NaN: nothing was counted
        return "n/a"
    return format(value, fmt) if fmt else str(value)
