"""Experiment configs: `TrainConfig`, `ExperimentConfig`, config files and ``--set`` overrides.

A config file is a Python file with ``get_config()`` returning an `ExperimentConfig` (the
dataset it builds / reads, the model, the training) and, for the comparison with OGM baselines,
``ogm_model(kind)`` returning their `dogm_jax.models.ogm.OGMConfig`. The shipped ones live in
``experiments/configs/``.

    config = load_experiment("experiments/configs/quick.py", ["train.learning_rate=1e-3",
                                                               "data.num_train_scenes=100"])

Overrides name a field by its dotted path from the `ExperimentConfig` and take a Python-like
value parsed by the field's type (``1e-3``, ``100``, ``true``, ``none``, ``"(4, 8)"``, a bare
string); every changed dataclass is rebuilt with `dataclasses.replace`, so its own validation
runs. `write_config_json` stores the effective config of a run in its work directory.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import importlib.util
import json
import pathlib
import sys
import typing

from dogm_jax.checks import Rule, check_fields, flag, instance_of, integer, number, one_of, optional, text
from dogm_jax.data.build import BuildConfig, config_from_json
from dogm_jax.data.schema import SEMANTIC_SOURCES, TARGETS
from dogm_jax.errors import ConfigError
from dogm_jax.models import family_of

SCHEDULES = ("constant", "cosine")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping (paper: Adam 2e-4, batch 6, 85 epochs, lambda_b 1, lambda_k 0.005,
    BCE positive weight 5).

    The budget: ``epochs`` passes over the training split, ``max_steps`` optimiser steps in total
    and ``max_seconds`` seconds in this run (a safety cap), whichever comes first; None = no limit.
    ``epochs=None`` means as many epochs as ``max_steps`` needs (then required): the budget is the
    steps alone, whatever the split's size (``--train-steps`` sets this). Set both and
    ``epochs * steps_per_epoch`` must reach ``max_steps``; training refuses a step budget its
    epochs would silently cut short.
    kl_free_bits: the forecaster's KL free bits, nats per latent dimension (0: the paper's loss;
      `dogm_jax.models.losses.forecast_loss`).
    kl_warmup_steps: KL annealing, lambda_kl ramped from 0 over this many steps (0: the paper's
      constant weight; `dogm_jax.models.losses.LossConfig.at_step`). Validation losses use the
      full weight.
    augment_mirror: mirror each training sequence left-right with probability 1/2 per epoch
      (`dogm_jax.data.loader.mirror_sample`; not in the paper, whose 3,499 training sequences
      are some 70 times our quick data's 48): twice the scenes a small dataset shows. Validation and test are never mirrored.
    """

    batch_size: int = 6
    epochs: int | None = 85
    learning_rate: float = 2e-4
    schedule: str = "constant"
    warmup_steps: int = 0
    grad_clip: float | None = None
    weight_decay: float = 0.0
    pos_weight: float = 5.0
    lambda_bce: float = 1.0
    lambda_kl: float = 0.005
    kl_free_bits: float = 0.0
    kl_warmup_steps: int = 0
    augment_mirror: bool = False
    semantic_source: str = "annotations"
    target: str = "perceived"
    seed: int = 0
    log_every_steps: int = 10
    checkpoint_every_steps: int = 500
    keep_checkpoints: int = 3
    max_steps: int | None = None
    max_seconds: float | None = None

    def __post_init__(self):
        positive = number(0, lo_open=True)
        check_fields(self, {
            "batch_size": integer(1), "epochs": optional(integer(1)), "learning_rate": positive, "schedule": one_of(*SCHEDULES),
            "warmup_steps": integer(0), "grad_clip": optional(positive), "weight_decay": number(0), "pos_weight": positive,
            "lambda_bce": number(0), "lambda_kl": number(0), "kl_free_bits": number(0), "kl_warmup_steps": integer(0),
            "augment_mirror": flag(),
            "semantic_source": one_of(*SEMANTIC_SOURCES),
            "target": one_of(*TARGETS), "seed": integer(0), "log_every_steps": integer(1),
            "checkpoint_every_steps": integer(1), "keep_checkpoints": integer(1), "max_steps": optional(integer(1)),
            "max_seconds": optional(positive)})
        if self.epochs is None and self.max_steps is None:
            raise ConfigError("TrainConfig.epochs is none (as many epochs as max_steps needs) but max_steps is none "
                              "too: set train.epochs or train.max_steps")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: the dataset it builds / reads, the model and its training.

    model: any registered model config (`dogm_jax.models.family_of`).
    dataset_dir: where the dataset of ``data`` lives (relative paths: to the working directory).
    """

    data: BuildConfig
    model: object
    train: TrainConfig
    dataset_dir: str

    def __post_init__(self):
        check_fields(self, {"data": instance_of(BuildConfig), "model": Rule("a registered model config", _registered, "not-a-model"),
                            "train": instance_of(TrainConfig), "dataset_dir": text(nonempty=True)})
        if self.model.grid_size != self.data.network_size:
            raise ConfigError(f"ExperimentConfig: model.grid_size {self.model.grid_size} differs from the dataset's "
                              f"network_size {self.data.network_size}")
        if self.model.n_future != self.data.num_targets - 1 or self.model.input_frames != self.data.input_frames:
            raise ConfigError("ExperimentConfig: the model's input_frames / n_future must match the dataset's windows")

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self), sort_keys=True, default=str))

    def resume_key(self) -> dict:
        """The parts of the config a checkpoint must match to be resumed (see `resume_key`)."""
        return resume_key(self.to_json())


def _registered(model) -> bool:
    try:
        family_of(model)
    except TypeError:
        return False
    return True


_BOOKKEEPING = ("epochs", "max_steps", "max_seconds", "log_every_steps", "checkpoint_every_steps", "keep_checkpoints")


def resume_key(config_json: dict) -> dict:
    """An `ExperimentConfig.to_json` without the run budget and bookkeeping (epochs, max_steps,
    max_seconds, logging and checkpoint cadence: a finished run may train on to a larger budget)
    and without ``dataset_dir`` (where the data lives is not what it is: a shared checkpoint
    restores on a machine with another path): what a resumed or restored run must share. (A
    schedule that decays over the budget is guarded in `dogm_jax.train.loop.train`.)"""
    # The data part goes through `config_from_json`, so a checkpoint written before a BuildConfig
    # field was added still matches (the field takes its default).
    data = json.loads(config_from_json(config_json["data"]).to_json())
    # Likewise the train part: a field added since takes its default.
    defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig()), default=str))
    train = {k: v for k, v in {**defaults, **config_json["train"]}.items() if k not in _BOOKKEEPING}
    return {k: v for k, v in dict(config_json, data=data, train=train).items() if k != "dataset_dir"}


def load_config_file(path):
    """A config file as a module (it defines ``get_config()``, and optionally ``ogm_model(kind)``).

    The module is registered in `sys.modules` while it runs, so a config written in the project's
    own style (``from __future__ import annotations`` and dataclasses) works.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} not found (the shipped ones are in experiments/configs/)")
    name = f"dogm_jax_config_{path.stem}_{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:8]}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception:
        del sys.modules[name]
        raise
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path} defines no get_config(); it must return a dogm_jax.config.ExperimentConfig")
    return module


def load_experiment(path, overrides=()) -> ExperimentConfig:
    """``get_config()`` of a config file with the ``--set`` style ``overrides`` applied."""
    return experiment_of(load_config_file(path), path, overrides)


def experiment_of(module, path, overrides=()) -> ExperimentConfig:
    """``get_config()`` of a loaded config file (`load_config_file`) with ``overrides`` applied."""
    config = module.get_config()
    if not isinstance(config, ExperimentConfig):
        raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, expected a dogm_jax.config.ExperimentConfig")
    return apply_overrides(config, overrides)


def apply_overrides(config, overrides):
    """``config`` with each ``"dotted.path=value"`` of ``overrides`` applied (see the module docstring).

    The top-level config is rebuilt once, after every override: its cross-field checks (the
    model's grid size against the dataset's, say) see all of them together.
    """
    changes: dict[str, object] = {}
    for override in overrides:
        path, sep, text = override.partition("=")
        if not sep or not path.strip():
            raise ConfigError(f"--set {override!r}: expected FIELD=VALUE, e.g. train.learning_rate=1e-3")
        head, *rest = path.strip().split(".")
        try:
            _field_names(config, head)
            current = changes.get(head, getattr(config, head))
            changes[head] = _replace_path(current, rest, text.strip()) if rest else _parse_field(config, head, text.strip())
        except (ValueError, TypeError) as error:  # ConfigError, or a dataclass's own validation
            raise ConfigError(f"--set {override}: {error}") from None
    if not changes:
        return config
    try:
        return dataclasses.replace(config, **changes)
    except (ValueError, TypeError) as error:
        raise ConfigError(f"--set {' '.join(overrides)}: {error}") from None


def _field_names(node, name: str):
    if not dataclasses.is_dataclass(node):
        raise ConfigError(f"{type(node).__name__} has no fields to set")
    fields = [f.name for f in dataclasses.fields(node)]
    if name not in fields:
        raise ConfigError(f"{type(node).__name__} has no field {name!r}; it has {', '.join(fields)}")


def _replace_path(node, names: list[str], text: str):
    """``node`` (a dataclass) rebuilt with the field at the dotted path ``names`` set from ``text``."""
    name, *rest = names
    _field_names(node, name)
    value = _replace_path(getattr(node, name), rest, text) if rest else _parse_field(node, name, text)
    return dataclasses.replace(node, **{name: value})


def _parse_field(node, name: str, text: str):
    """The value ``text`` gives field ``name`` of ``node`` (a leaf: groups of settings are refused)."""
    current = getattr(node, name)
    if dataclasses.is_dataclass(current):
        sub = ", ".join(f.name for f in dataclasses.fields(current))
        raise ConfigError(f"{name} is a group of settings ({type(current).__name__}); set one of its fields: {sub}")
    return parse_value(text, current, _annotation(type(node), name))


def _annotation(cls, name: str) -> str:
    try:
        hints = typing.get_type_hints(cls)
        return str(hints.get(name, ""))
    except Exception:  # annotations that do not resolve: fall back to the text
        return str(next(f.type for f in dataclasses.fields(cls) if f.name == name))


def parse_value(text: str, current, annotation: str = ""):
    """A ``--set`` value as the type of the field's ``current`` value (or its annotation when the
    current value is None)."""
    lowered = text.lower()
    if lowered in ("none", "null"):
        if current is None or "None" in annotation:
            return None
        raise ConfigError(f"the field does not take None (it holds {current!r})")
    kind = type(current) if current is not None else None
    if kind is None:
        kind = float if "float" in annotation else int if "int" in annotation else str
    try:
        if kind is bool:
            if lowered in ("true", "1", "yes"):
                return True
            if lowered in ("false", "0", "no"):
                return False
            raise ValueError
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if kind is tuple:
            value = ast.literal_eval(text)
            return tuple(value) if isinstance(value, (list, tuple)) else (value,)
        if kind is str:
            return text
    except (ValueError, SyntaxError):
        raise ConfigError(f"{text!r} is not a valid {kind.__name__}") from None
    raise ConfigError(f"a field of type {kind.__name__} cannot be set from the command line")


def write_config_json(config: ExperimentConfig, workdir) -> pathlib.Path:
    """``workdir/config.json``: the effective config of a run (after overrides)."""
    path = pathlib.Path(workdir) / "config.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config.to_json(), indent=1, sort_keys=True) + "\n")
    return path
