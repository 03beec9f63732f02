"""What the experiment scripts share: options, model variants, train-or-reuse, evaluation rows, tables.

Several processes: the scripts that train (demo, study, compare_ogm, ablation, figures,
postprocess_figure) take the options of `add_process_options` and then run as N processes
unchanged: every process runs the whole script (training together, evaluating the same numbers
on its own), whether a model must be trained is decided by process 0 for all, and only process 0
writes files and prints (`is_primary`).

Every script takes ``--config FILE`` (default: `DEFAULT_CONFIG`, the quick CPU size), any number of
``--set FIELD=VALUE`` overrides (`dogm_jax.config.apply_overrides`) and ``--out DIR``. A config
file's ``get_config()`` is the forecaster's `ExperimentConfig` (dataset, model, training) and its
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

from dogm_jax.config import ExperimentConfig, apply_overrides, experiment_of, load_config_file, resume_key, write_config_json
from dogm_jax.data.build import build_dataset
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.errors import ConfigError, DogmError, TrainingStopped
from dogm_jax.eval import evaluate as evaluation
from dogm_jax.models.ogm import KINDS as OGM_KINDS
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.train import distributed
from dogm_jax.train.loop import restore_trained, train
from experiments import plots

DEFAULT_CONFIG = pathlib.Path(__file__).parent / "configs" / "quick.py"


class ProgressBar:
    """``bar(done, total)`` draws ``label [#####.....] done/total`` on stderr (one line per 10 %
    when stderr is not a terminal)."""

    def __init__(self, label: str):
        self.label, self.start, self.last_decile = label, time.perf_counter(), -1

    def __call__(self, done: int, total: int):
        if not is_primary():  # (several processes: process 0 shows the progress)
            return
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


def parser(module: str, doc: str, default_config: pathlib.Path = DEFAULT_CONFIG) -> argparse.ArgumentParser:
    """An argument parser whose usage line is ``python -m <module>`` and whose description is the
    script's docstring as plain text; with the ``--config`` and ``--set`` options every script takes."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=doc.replace("``", ""),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(default_config), help="a config file (default: %(default)s)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a config value, e.g. --set train.learning_rate=1e-3 --set data.num_train_scenes=100 "
                             "(repeatable)")
    return parser


def add_process_options(parser: argparse.ArgumentParser):
    """The options of a multi-process run (`dogm_jax.train.distributed`); unset, the environment
    variables JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID are used, and without
    them the run is one process."""
    group = parser.add_argument_group("several processes (JAX's distributed runtime)")
    group.add_argument("--coordinator-address", metavar="HOST:PORT",
                       help="process 0's address, the same for every process (env JAX_COORDINATOR_ADDRESS)")
    group.add_argument("--num-processes", type=int, help="how many processes take part (env JAX_NUM_PROCESSES)")
    group.add_argument("--process-id", type=int, help="this process's id, 0 .. N-1 (env JAX_PROCESS_ID)")
    group.add_argument("--cluster", metavar="METHOD",
                       help="'auto' (or 'slurm', 'ompi', ...): let JAX read the process count, ids and coordinator "
                            "from the cluster manager's environment")
    group.add_argument("--heartbeat-timeout", type=int, default=60, metavar="SECONDS",
                       help="a process silent this long is declared dead and the others stop (default: %(default)s)")


def start_processes(args) -> bool:
    """Join the multi-process run the options of `add_process_options` describe (before any JAX
    computation); returns whether there are several processes. Every process but 0 prints
    nothing from here on (its standard output goes to /dev/null; errors still reach stderr)."""
    group = distributed.group_from(args.coordinator_address, args.num_processes, args.process_id, args.cluster,
                                   args.heartbeat_timeout)
    several = distributed.initialize(group)
    if not distributed.is_primary():
        sys.stdout = open(os.devnull, "w")
    return several


is_primary = distributed.is_primary  # whether this process writes the files and prints (process 0)


def experiment_parser(module: str, doc: str, train_steps: int | None = None,
                      default_config: pathlib.Path = DEFAULT_CONFIG) -> argparse.ArgumentParser:
    """The options of the experiment scripts: --config, --set, --out, --train-steps, --train-seconds."""
    p = parser(module, doc, default_config)
    p.add_argument("--out", default=None, help="output folder (default: out/experiments/<config name>)")
    p.add_argument("--train-steps", type=int, default=train_steps,
                   help=f"training budget per model, optimiser steps (default: {train_steps or 'the config'})")
    p.add_argument("--train-seconds", type=float, default=None,
                   help="a safety cap per model, seconds: training stops there even short of its steps, and the "
                        "tables say so (numbers cut by it depend on the machine)")
    add_process_options(p)
    return p


def default_workers() -> int:
    """The cores this process may use (its CPU affinity; the CPU count where that is unknown): the
    default number of processes that build a dataset."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def use_compilation_cache():
    """Turn on JAX's persistent compilation cache (``out/jax_cache``, unless
    ``JAX_COMPILATION_CACHE_DIR`` is set) so reruns start fast."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(pathlib.Path("out/jax_cache").absolute()))


def setup_from_args(args) -> "Setup":
    """The `Setup` of parsed `experiment_parser` options (the effective config is written to
    ``<out>/config.json``); turns on the compilation cache."""
    setup = load_setup(args.config, args.out, args.train_seconds, args.train_steps, args.overrides)
    start_processes(args)
    use_compilation_cache()
    if is_primary():
        write_config_json(setup.base, setup.out)
    return setup


def load_setup(config_path: str, out: str | None = None, train_seconds: float | None = None,
               train_steps: int | None = None, overrides=()) -> Setup:
    """Read a config file and apply ``overrides`` (``--set``); ``train_steps`` replaces every model's
    training budget (the same optimiser steps for every model whatever the machine's load, over as
    many epochs as they need),
    ``train_seconds`` sets a safety cap on each model's training time (reported when it fires)."""
    module = load_config_file(config_path)
    if not hasattr(module, "ogm_model"):
        raise ConfigError(f"{config_path} defines no ogm_model(kind) (the OGM baselines' size)")
    base = experiment_of(module, config_path, overrides)
    if train_seconds is not None:
        if train_seconds <= 0:
            raise ConfigError(f"--train-seconds must be > 0, got {train_seconds}")
        base = apply_overrides(base, [f"train.max_seconds={float(train_seconds)}"])
    if train_steps is not None:
        if train_steps < 1:
            raise ConfigError(f"--train-steps must be >= 1, got {train_steps}")
        # The steps are the budget: as many epochs as they need (the config's epochs would cut them short).
        base = apply_overrides(base, [f"train.max_steps={int(train_steps)}", "train.epochs=none"])
    return Setup(str(config_path), base, module.ogm_model, pathlib.Path(out or f"out/experiments/{base.data.name}"))


def run_cli(main, argv=None):
    """Run a script's ``main``; the project's own errors (config, dataset, nuScenes: `DogmError`)
    are printed as one line and exit with status 2 instead of a traceback; a training stopped by a
    signal (`TrainingStopped`) says how to resume and exits with 130."""
    try:
        return main(argv)
    except TrainingStopped as stop:
        print(f"stopped: {stop}", file=sys.stderr)
        raise SystemExit(130) from None
    except DogmError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


def ensure_dataset(setup: Setup, log=print, workers: int = 1):
    """Build the config's dataset if it is not complete yet (resumable; ``workers`` processes),
    with a shard progress bar."""
    root = pathlib.Path(setup.base.dataset_dir)
    if (root / "manifest.json").is_file():
        return
    if jax.process_count() > 1:
        raise ConfigError(f"no dataset at {root}: build it before a multi-process run "
                          f"(python -m experiments.make_dataset --config {setup.config_path})")
    data = setup.base.data
    counts = (data.num_train_scenes, data.num_val_scenes, data.num_test_scenes)
    shards = sum(-(-n // data.scenes_per_shard) for n in counts)
    bar, done = ProgressBar(f"simulate + filter + write {root}"), [0]
    log(f"building the dataset {root} ({' + '.join(map(str, counts))} train + val + test simulated scenes, "
        f"{workers} process{'es' if workers > 1 else ''}) ...")

    def progress(line):
        done[0] += 1
        bar(done[0], shards)

    build_dataset(data, root, progress=progress, workers=workers)


def seeded(setup: Setup, seed: int) -> Setup:
    """The setup of one training seed: its models under ``<out>/seed-<seed>/models/``."""
    train = dataclasses.replace(setup.base.train, seed=seed)
    return dataclasses.replace(setup, base=dataclasses.replace(setup.base, train=train), out=setup.out / f"seed-{seed}")


def report_split(setup: Setup) -> SequenceDataset:
    """The split the tables report on: ``test`` where the dataset has one (nothing is chosen on
    it: checkpoints are selected on ``val``), else ``val`` (and the tables say so)."""
    manifest = json.loads((pathlib.Path(setup.base.dataset_dir) / "manifest.json").read_text())
    return SequenceDataset(setup.base.dataset_dir, "test" if "test" in manifest["splits"] else "val")


FREE_BITS = 0.25  # nats per latent dimension of the ``ours_all_free_bits`` variant
KL_WARMUP_STEPS = 120  # the ``ours_all_kl_warmup`` variant's KL annealing: half the study's 240-step budget
LARGE_LATENT_FACTOR = 4  # the ``ours_all_large_latent`` variant: this many times the config's latent_dim


def variant(setup: Setup, name: str) -> ExperimentConfig:
    """The named model variant of the config's experiment.

    - ``ours_all`` / ``ours_detector_all``: the forecaster trained on all annotated vehicles with
      annotation / simulated-detector semantics (Table I); ``ours_all_free_bits``: ``ours_all``
      with ``FREE_BITS`` nats of KL free bits per latent dimension, ``ours_all_kl_warmup`` with the
      KL weight ramped up over ``KL_WARMUP_STEPS``, ``ours_all_large_latent`` with
      ``LARGE_LATENT_FACTOR`` times the latent dimensions (the fixes for posterior collapse that
      `experiments.futures` compares);
    - ``ours``, ``dogm``, ``dogm_map``, ``dogm_semantics``: the ablation (Table II), trained on
      perceived vehicles; ``ours`` is DOGM + map + semantics;
    - ``predrnn`` / ``taa_convlstm`` / ``lmc_memory``: the OGM baselines (trained on the filter's
      future DOGM, each with its own published objective: `dogm_jax.models.ogm`).
    """
    base = setup.base
    with_train = lambda **changes: dataclasses.replace(base.train, **changes)
    forecaster = {
        "ours_all": (dict(), dict(target="all")),
        "ours_all_free_bits": (dict(), dict(target="all", kl_free_bits=FREE_BITS)),
        "ours_all_kl_warmup": (dict(), dict(target="all", kl_warmup_steps=KL_WARMUP_STEPS)),
        "ours_all_large_latent": (dict(latent_dim=LARGE_LATENT_FACTOR * base.model.latent_dim), dict(target="all")),
        "ours_detector_all": (dict(), dict(target="all", semantic_source="detector")),
        "ours": (dict(), dict()),
        "dogm": (dict(use_map=False, use_semantics=False), dict()),
        "dogm_map": (dict(use_semantics=False), dict()),
        "dogm_semantics": (dict(use_map=False), dict()),
    }
    if name in forecaster:
        model_changes, train_changes = forecaster[name]
        return dataclasses.replace(base, model=dataclasses.replace(base.model, **model_changes), train=with_train(**train_changes))
    if name in OGM_KINDS:
        model = setup.ogm_model(name)
        if not isinstance(model, OGMConfig):
            raise ConfigError(f"{setup.config_path}: ogm_model({name!r}) must return an OGMConfig")
        return dataclasses.replace(base, model=model, train=with_train(target="all"))
    raise ConfigError(f"unknown variant {name!r}")


@dataclasses.dataclass
class Trained:
    config: ExperimentConfig
    workdir: pathlib.Path
    graphdef: object
    state: object
    step: int
    status: str = "finished"  # how training ended (`train`'s status: "time cap reached" says the cap fired)
    trained_steps: int = 0  # optimiser steps trained (the restored checkpoint may be an earlier, better one)
    seconds: float = 0.0  # wall time of the (last) training run

    @property
    def checkpoint(self) -> str:
        cap = "; TIME CAP FIRED" if self.status == "time cap reached" else ""
        return f"{self.workdir}/checkpoints (step {self.step} of {self.trained_steps} trained{cap})"


def finished_budget(done: dict, t) -> bool:
    """Whether a model's ``trained.json`` marks the budget of ``t`` as trained: the same step budget,
    reached (or cut by the time cap, which is reported). A run a signal stopped, or one whose
    epochs ran out short of its steps (a config of before `TrainConfig.epochs` could be None),
    is not: it is trained on from its checkpoint."""
    if done["status"].startswith("stopped by") or done.get("max_steps") != t.max_steps:
        return False
    return t.max_steps is None or done["step"] >= t.max_steps or done["status"] == "time cap reached"


def train_or_restore(setup: Setup, name: str, log=print, which: str = "best") -> Trained:
    """Train variant ``name`` once (resumable), then restore its ``best`` (lowest validation loss)
    or ``latest`` checkpoint.

    A model trained to fewer steps than asked is trained on to the new budget (from its latest
    checkpoint); one trained to more is refused (its checkpoints are past the budget). Raises
    `TrainingStopped` where a signal stops the training (nothing is marked trained).
    """
    config = variant(setup, name)
    t = config.train
    workdir = setup.out / "models" / name
    marker = workdir / "trained.json"
    done = json.loads(marker.read_text()) if marker.is_file() else None
    if done is not None and resume_key(done["resume_key"]) != config.resume_key():
        raise ConfigError(f"{workdir} holds a model of another config; delete it or use another --out")
    if done is not None and done.get("max_steps") != t.max_steps:
        if t.max_steps is None or (done.get("max_steps") is not None and done["max_steps"] > t.max_steps):
            raise ConfigError(f"{workdir} holds {name} trained to {done.get('max_steps') or 'all its epochs'} steps, more "
                              f"than the budget of {t.max_steps or 'the epochs'}; delete it or use another --out")
    if done is not None and not finished_budget(done, t):
        done = None  # trained on below, from its latest checkpoint
    # Several processes train together or not at all: process 0's files decide for every process.
    if distributed.agree_with_primary(done is None):
        log(f"training {name} (budget: {t.epochs or 'as many'} epochs, {t.max_steps} steps, cap {t.max_seconds} s) in {workdir} ...")
        start = time.perf_counter()
        result = train(config, workdir, log=lambda line: log(f"  [{name}] {line}"))
        if result["status"].startswith("stopped by"):  # not a trained model: no marker, nothing evaluated
            raise TrainingStopped(f"{name} {result['status']} at step {result['step']} (its checkpoint is kept in "
                                  f"{workdir}): rerun the same command to resume")
        done = {"resume_key": config.resume_key(), "status": result["status"], "step": result["step"],
                "max_steps": t.max_steps, "max_seconds": t.max_seconds, "seconds": time.perf_counter() - start}
        if is_primary():
            plots.save_training_figure(workdir)
            marker.write_text(json.dumps(done, indent=1))
    elif done is None:  # (this process read the marker before process 0 had written it)
        done = json.loads(marker.read_text())
    graphdef, state, _ = restore_trained(config, workdir, which)
    if done["status"] == "time cap reached":
        log(f"note: {name} was cut by the time cap at step {done['step']} of {t.max_steps or 'its epochs'}")
    return Trained(config, workdir, graphdef, state, int(state.step), done["status"], int(done["step"]),
                   float(done.get("seconds", 0.0)))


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
    if not is_primary():
        return markdown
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
    if isinstance(value, list):  # an interval
        return "[" + ", ".join(_format(v, fmt) for v in value) + "]"
    return format(value, fmt) if fmt else str(value)
