"""Config files, ``--set`` overrides, and the scripts as a user meets them: from any folder, with
one-line errors and plain help text."""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import pytest

from dogm_jax.config import apply_overrides, load_config_file, load_experiment, write_config_json
from dogm_jax.errors import ConfigError, DogmError
from experiments import common

QUICK = str(common.DEFAULT_CONFIG)


def test_overrides_reach_nested_fields_with_the_fields_types():
    config = load_experiment(QUICK, ["train.learning_rate=1e-3", "data.num_train_scenes=100", "data.sim.duration_s=10",
                                     "train.grad_clip=none", "train.max_steps=7", "model.use_map=false",
                                     "data.other_categories=('pole', 'building')"])
    assert config.train.learning_rate == 1e-3 and isinstance(config.train.learning_rate, float)
    assert config.data.num_train_scenes == 100 and isinstance(config.data.num_train_scenes, int)
    assert config.data.sim.duration_s == 10.0 and config.train.grad_clip is None and config.train.max_steps == 7
    assert config.model.use_map is False and config.data.other_categories == ("pole", "building")
    # Fields that must agree change together: the cross-field check runs after all overrides.
    bigger = load_experiment(QUICK, ["data.network_size=128", "model.grid_size=128"])
    assert bigger.data.network_grid.rows == bigger.model.grid_size == 128
    base = load_experiment(QUICK)
    assert dataclasses.replace(config.train, learning_rate=base.train.learning_rate, grad_clip=base.train.grad_clip,
                               max_steps=base.train.max_steps) == base.train  # nothing else changed


@pytest.mark.parametrize("override, message", [
    ("train.learning_rat=1e-3", "TrainConfig has no field 'learning_rat'; it has batch_size, epochs, learning_rate"),
    ("train.batch_size=0", "TrainConfig.batch_size must be an integer >= 1, got 0"),  # the dataclass's own validation
    ("train.batch_size=six", "'six' is not a valid int"),
    ("data.sim=3", "sim is a group of settings \\(SimConfig\\); set one of its fields"),
    ("train.learning_rate", "expected FIELD=VALUE"),
    ("data.network_size=128", "model.grid_size 64 differs from the dataset's network_size 128"),
    ("train.batch_size=none", "does not take None"),
    ("train.epochs=none", "epochs is none .as many epochs as max_steps needs. but max_steps is none too"),
])
def test_bad_overrides_name_the_field_and_the_problem(override, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(load_experiment(QUICK), [override])


def test_a_config_file_in_the_projects_own_style_loads(tmp_path):
    # `from __future__ import annotations` + a dataclass: crashed when the module was not in sys.modules.
    path = tmp_path / "mine.py"
    path.write_text(f'''from __future__ import annotations

import dataclasses

from dogm_jax.config import load_experiment


@dataclasses.dataclass(frozen=True)
class Sizes:
    scenes: int = 5


def get_config():
    return load_experiment({QUICK!r}, [f"data.num_train_scenes={{Sizes().scenes}}"])
''')
    assert load_experiment(path).data.num_train_scenes == 5
    assert hasattr(load_config_file(QUICK), "ogm_model")
    with pytest.raises(ConfigError, match="not found"):
        load_experiment(tmp_path / "missing.py")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="defines no get_config"):
        load_experiment(tmp_path / "empty.py")


def test_effective_config_is_written_and_reads_back(tmp_path):
    config = load_experiment(QUICK, ["train.learning_rate=3e-4"])
    stored = json.loads(write_config_json(config, tmp_path).read_text())
    assert stored == config.to_json() and stored["train"]["learning_rate"] == 3e-4


def run_script(module, *args, cwd):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=300)


@pytest.mark.slow
def test_scripts_run_from_any_folder_with_plain_help_and_one_line_errors(tmp_path):
    # Outside the repository: `experiments` is installed with the package.
    help_text = run_script("experiments.train", "--help", cwd=tmp_path)
    assert help_text.returncode == 0, help_text.stderr
    assert help_text.stdout.startswith("usage: python -m experiments.train") and "``" not in help_text.stdout
    assert "--set FIELD=VALUE" in help_text.stdout and "--out OUT" in help_text.stdout
    for module in ("experiments.demo", "experiments.make_dataset", "experiments.compare_ogm", "experiments.ablation",
                   "experiments.figures"):
        out = run_script(module, "--help", cwd=tmp_path)
        assert out.returncode == 0 and f"usage: python -m {module}" in out.stdout and "--config" in out.stdout, module

    missing = run_script("experiments.make_dataset", "--config", "nope.py", cwd=tmp_path)
    assert missing.returncode == 2 and missing.stderr.strip().count("\n") == 0, missing.stderr
    assert missing.stderr.startswith("error: config file nope.py not found")
    bad = run_script("experiments.train", "--set", "train.batch_size=0", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.strip() == "error: --set train.batch_size=0: TrainConfig.batch_size must be an integer >= 1, got 0"


def test_dataset_and_nuscenes_errors_are_project_errors(tmp_path):
    from dogm_jax.data.loader import DatasetError, SequenceDataset
    from dogm_jax.data.nuscenes import NuScenesError, NuScenesSource

    with pytest.raises(DatasetError) as error:
        SequenceDataset(tmp_path, "train")
    assert isinstance(error.value, DogmError)
    with pytest.raises(NuScenesError, match="NUSCENES_DATAROOT") as error:
        NuScenesSource(str(tmp_path / "no-such-folder"), "v1.0-mini", "all")
    assert isinstance(error.value, DogmError)
    out = run_script("experiments.make_dataset", "--config", str(pathlib.Path(common.DEFAULT_CONFIG).parent / "nuscenes.py"),
                     "--set", f"data.nuscenes.dataroot={tmp_path / 'none'}", cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "NUSCENES_DATAROOT" in out.stderr, out.stderr


def test_a_config_without_the_edge_velocity_keeps_the_digests_of_before_it():
    """Stored configs from before the edge velocity read back without it, and a config that turns
    it off stores what they stored (so the medium study's committed units keep their keys)."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    from dogm_jax.filter.params import EDGE_FIELDS
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(edge_velocity=False))
    stored_off, stored_on = json.loads(off.to_json()), json.loads(on.to_json())
    assert not set(EDGE_FIELDS) & set(stored_off["filter"]) and set(EDGE_FIELDS) <= set(stored_on["filter"])
    assert config_from_json(stored_off) == off and config_from_json(stored_on) == on


def test_a_config_without_the_turn_rate_keeps_the_digests_of_before_it():
    """A zero turn-rate noise (straight-moving particles, the filter from before the turn rate) is
    left out of a stored config, so the digests of datasets built without it stay; a stored config
    that has it (the default, 0.25) reads back with it."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    from dogm_jax.filter.params import TURN_FIELDS
    on = BuildConfig()
    assert on.filter.turn_rate_noise_rad_per_sqrt_s > 0
    off = dataclasses.replace(on, filter=on.filter.replace(turn_rate_noise_rad_per_sqrt_s=0.0))
    stored_off, stored_on = json.loads(off.to_json()), json.loads(on.to_json())
    assert not set(TURN_FIELDS) & set(stored_off["filter"]) and set(TURN_FIELDS) <= set(stored_on["filter"])
    assert config_from_json(stored_off) == off and config_from_json(stored_on) == on
    assert off.to_json() != on.to_json()


def test_a_config_from_before_the_edge_likelihood_reads_back_without_it():
    """A stored config with the edge velocity but without the edge likelihood's fields (every
    dataset built before it) reads back with ``edge_likelihood_std = 0``: the filter that built
    it. Turned off, the likelihood's fields are left out again; on (the default), they are stored."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    from dogm_jax.filter.params import LIKELIHOOD_FIELDS
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(edge_likelihood_std=0.0))
    stored_off, stored_on = json.loads(off.to_json()), json.loads(on.to_json())
    assert not set(LIKELIHOOD_FIELDS) & set(stored_off["filter"]) and set(LIKELIHOOD_FIELDS) <= set(stored_on["filter"])
    assert stored_off["filter"]["edge_velocity"] is True
    assert config_from_json(stored_off) == off and config_from_json(stored_on) == on
    assert config_from_json(stored_off).filter.edge_likelihood_std == 0.0


def test_a_config_without_the_vacancy_arrival_gate_keeps_the_digests_of_before_it():
    """A zero ``vacancy_arrival_gate`` (the filter from before it) is left out of a stored config,
    and a stored config without it (every dataset built before it) reads back with it off; the
    demo and the medium study pin the filter of their committed results, so they store what they
    stored before the gate and the 1 s motion memory became the defaults."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    from experiments.configs import demo, medium
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(vacancy_arrival_gate=0.0))
    stored_off, stored_on = json.loads(off.to_json()), json.loads(on.to_json())
    assert "vacancy_arrival_gate" not in stored_off["filter"] and stored_on["filter"]["vacancy_arrival_gate"] == 1.0
    assert config_from_json(stored_off) == off and config_from_json(stored_on) == on
    for module in (demo, medium):
        stored = json.loads(module.get_config().data.to_json())["filter"]
        assert "vacancy_arrival_gate" not in stored and stored["motion_memory_s"] == 0.5 and "edge_velocity" not in stored
        assert "vacancy_arrival_time_s" not in stored and "reveal_guard" not in stored
        assert "face_heading_concentration" not in stored and "turn_rate_noise_rad_per_sqrt_s" not in stored
        assert "face_turn_rate_std_rad_per_s" not in stored and "edge_turn_gate_rad_per_s" not in stored
        assert "vacancy_motion_gate" not in stored
        assert "static_surface_guard" not in stored and "unseen_guard" not in stored and "edge_departure_pooling" not in stored


def test_a_config_without_the_face_heading_reads_back_without_it():
    """The face heading (on by default) is stored; a stored config without it (every dataset built
    before it) reads back with it off, and a config with it off stores what it stored before."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(face_heading_concentration=0.0))
    stored_on, stored_off = json.loads(on.to_json()), json.loads(off.to_json())
    assert stored_on["filter"]["face_heading_concentration"] > 0 and "face_heading_concentration" not in stored_off["filter"]
    assert config_from_json(stored_on) == on and config_from_json(stored_off) == off
    assert config_from_json(stored_off).filter.face_heading_concentration == 0.0


def test_a_config_without_the_face_turn_rate_reads_back_without_it():
    """The face turn rate's likelihood and the edge velocity's turn gate (on by default) are
    stored; a stored config without them (every dataset built before them) reads back with both
    off, and a config with them off stores what it stored before."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    fields = ("face_turn_rate_std_rad_per_s", "edge_turn_gate_rad_per_s")
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(**{name: 0.0 for name in fields}))
    stored_on, stored_off = json.loads(on.to_json()), json.loads(off.to_json())
    assert all(stored_on["filter"][name] > 0 for name in fields) and not set(fields) & set(stored_off["filter"])
    assert config_from_json(stored_on) == on and config_from_json(stored_off) == off
    read_back = config_from_json(stored_off).filter
    assert read_back.face_turn_rate_std_rad_per_s == 0.0 and read_back.edge_turn_gate_rad_per_s == 0.0


def test_a_config_without_the_vacancy_motion_gate_reads_back_without_it():
    """The vacancy's motion gate (on by default) is stored; a stored config without it (every
    dataset built before it) reads back with it off, and a config with it off stores what it
    stored before."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(vacancy_motion_gate=0.0))
    stored_on, stored_off = json.loads(on.to_json()), json.loads(off.to_json())
    assert stored_on["filter"]["vacancy_motion_gate"] == 1.0 and "vacancy_motion_gate" not in stored_off["filter"]
    assert config_from_json(stored_on) == on and config_from_json(stored_off) == off
    assert config_from_json(stored_off).filter.vacancy_motion_gate == 0.0


@pytest.mark.parametrize("guard", ["reveal_guard", "static_surface_guard", "unseen_guard", "edge_departure_pooling"])
def test_a_config_without_a_motion_evidence_guard_reads_back_without_it(guard):
    """The motion evidence's guards (the reveal guard, the static surface guard and the unseen
    guard) and the edge fits' departure pooling, flags on by default, are stored; a stored config
    without one (every dataset built before it) reads back with it off, and a config with it off
    stores what it stored before."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(**{guard: False}))
    stored_on, stored_off = json.loads(on.to_json()), json.loads(off.to_json())
    assert stored_on["filter"][guard] is True and guard not in stored_off["filter"]
    assert config_from_json(stored_on) == on and config_from_json(stored_off) == off
    assert getattr(config_from_json(stored_off).filter, guard) is False


def test_a_config_without_the_edge_velocitys_residual_test_reads_back_without_it():
    """``edge_max_residual`` (0.3 by default) is stored; a stored config without it (every dataset
    built before it) reads back with the test off (0), and a config with it off stores what it
    stored before; without the edge velocity it is left out with the other edge fields."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    on = BuildConfig()
    off = dataclasses.replace(on, filter=on.filter.replace(edge_max_residual=0.0))
    no_edges = dataclasses.replace(on, filter=on.filter.replace(edge_velocity=False))
    stored_on, stored_off = json.loads(on.to_json()), json.loads(off.to_json())
    assert stored_on["filter"]["edge_max_residual"] == 0.3 and "edge_max_residual" not in stored_off["filter"]
    assert "edge_max_residual" not in json.loads(no_edges.to_json())["filter"]
    assert config_from_json(stored_on) == on and config_from_json(stored_off) == off
    assert config_from_json(stored_off).filter.edge_max_residual == 0.0


def test_a_config_from_the_gates_first_version_reads_back_with_its_time_constant():
    """The gate's time constant came after the gate: a stored config with the gate but without
    ``vacancy_arrival_time_s`` ran it with 1 s (the motion memory's default then) and reads back
    so; the default (3 s) is stored; without the gate the time constant changes nothing and is
    left out (the configs of before the gate keep their digests)."""
    from dogm_jax.data.build import BuildConfig, config_from_json
    on = BuildConfig()
    stored = json.loads(on.to_json())
    assert stored["filter"]["vacancy_arrival_time_s"] == 3.0 and config_from_json(stored) == on
    del stored["filter"]["vacancy_arrival_time_s"]
    assert config_from_json(stored).filter.vacancy_arrival_time_s == 1.0
    no_gate = dataclasses.replace(on, filter=on.filter.replace(vacancy_arrival_gate=0.0))
    stored_no_gate = json.loads(no_gate.to_json())
    assert "vacancy_arrival_time_s" not in stored_no_gate["filter"] and config_from_json(stored_no_gate) == no_gate
