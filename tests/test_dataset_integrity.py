"""A dataset never silently mixes builds or configs, and the loader trusts nothing it has not
checked: config digests per shard, a lock per build, the schema's dtypes and shapes, manifest
names that stay inside the dataset, every split checked before training, and writes that fail
cleanly."""

import dataclasses
import errno
import json
import pathlib
import shutil

import numpy as np
import pytest
from conftest import TINY

from dogm_jax.data import build
from dogm_jax.data.build import build_dataset
from dogm_jax.data.loader import DatasetError, SequenceDataset
from dogm_jax.data.schema import file_sha256

quiet = dict(progress=lambda line: None)


@pytest.mark.slow
def test_a_resume_with_another_config_refuses_naming_the_difference(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    part = tmp_path / "part"
    assert build_dataset(TINY, part, max_new_shards=1, **quiet) is None  # killed after one shard, say
    other = dataclasses.replace(TINY, seed=8)
    with pytest.raises(DatasetError, match=r"shard .*shard-00000 was built with another config \(seed: 7 -> 8\); build "
                                           r"into a new folder, or pass --force"):
        build_dataset(other, part, **quiet)
    forced = build_dataset(other, part, force=True, **quiet)
    fresh = build_dataset(other, tmp_path / "fresh", **quiet)
    assert forced["splits"] == fresh["splits"]  # every shard rebuilt with seed 8: no seed-7 data left
    # A complete dataset of another config is refused too, and rebuilt with force.
    with pytest.raises(DatasetError, match="seed: 8 -> 7"):
        build_dataset(TINY, part, **quiet)
    assert build_dataset(TINY, part, force=True, **quiet)["splits"] == json.loads((root / "manifest.json").read_text())["splits"]


def test_a_second_build_into_the_same_folder_fails_naming_the_holder(tmp_path):
    import os

    with build._BuildLock(tmp_path):
        with pytest.raises(DatasetError, match=f"being built by another process \\(PID {os.getpid()}"):
            build_dataset(TINY, tmp_path, **quiet)


def copy_of(root, tmp_path) -> pathlib.Path:
    target = tmp_path / "copy"
    shutil.copytree(root, target)
    return target


def edit_manifest(root, change):
    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    changed = change(manifest)
    manifest = changed if isinstance(changed, list) else manifest  # (a lambda returning [] replaces the manifest)
    path.write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage, message", [
    (lambda m: m.update(schema_version="1"), r"schema version '1' \(str\), this dogm_jax reads version 3 \(int\)"),
    (lambda m: [], "is not a dataset manifest"),
    (lambda m: m.pop("splits"), "is not a dataset manifest"),
    (lambda m: m["splits"]["train"]["shards"][0].update(name="../../x"), "lists shards \\['../../x'"),
    (lambda m: m["splits"]["train"]["shards"].pop(0), "expected shard-00000 .*a shard left out drops its data"),
    (lambda m: m["splits"]["train"].update(sequences=99), "has 99 sequences but its shards hold"),
])
def test_a_garbled_manifest_is_named(tiny_dataset, tmp_path, damage, message):
    root = copy_of(tiny_dataset[0], tmp_path)
    edit_manifest(root, damage)
    with pytest.raises(DatasetError, match=message):
        SequenceDataset(root, "train")


def test_a_shard_of_the_wrong_dtype_or_another_build_is_refused(tiny_dataset, tmp_path):
    root = copy_of(tiny_dataset[0], tmp_path)
    # Re-saved as float x 100, with a manifest that agrees on checksum, size and shape.
    path = root / "train" / "shard-00000" / "dogm.npy"
    np.save(path, np.load(path).astype(np.float32) * 100)
    edit_manifest(root, lambda m: m["splits"]["train"]["shards"][0]["files"]["dogm.npy"].update(
        sha256=file_sha256(path), bytes=path.stat().st_size))
    with pytest.raises(DatasetError, match=r"dogm.npy holds float32 .* the schema says uint8"):
        SequenceDataset(root, "train")[0]
    # A shard whose own record names another config (a manifest rewritten over a mixed build).
    root2 = copy_of(tiny_dataset[0], tmp_path / "b")
    meta_path = root2 / "val" / "shard-00000" / "meta.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "config_sha256": "0" * 64}))
    with pytest.raises(DatasetError, match="built with another config than the manifest's"):
        SequenceDataset(root2, "val")[0]


def test_training_checks_every_split_before_its_first_step(tiny_dataset, tmp_path):
    from test_train import experiment

    from dogm_jax.train.loop import train

    root = copy_of(tiny_dataset[0], tmp_path)
    path = root / "val" / "shard-00000" / "map.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="val/shard-00000/map.npy is corrupt"):
        train(experiment(root), tmp_path / "run", log=lambda line: None)
    assert not (tmp_path / "run" / "metrics.jsonl").exists() or "loss" not in (tmp_path / "run" / "metrics.jsonl").read_text()


def test_a_full_disk_names_the_file_and_leaves_nothing_behind(tmp_path, monkeypatch):
    def full(path, array, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(build.np, "save", full)
    with pytest.raises(DatasetError, match=r"writing .*\.tmp-shard-00000-\d+/dogm.npy failed \(No space left on device\)"):
        build_dataset(TINY, tmp_path, **quiet)
    assert not list(tmp_path.rglob(".tmp-*"))
    monkeypatch.undo()
    original = pathlib.Path.write_text

    def full_manifest(self, *args, **kwargs):
        if self.name.startswith(".tmp-manifest"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "write_text", full_manifest)
    with pytest.raises(DatasetError, match=r"writing .*manifest.json failed \(No space left on device\)"):
        build_dataset(TINY, tmp_path, **quiet)
    assert not list(tmp_path.glob(".tmp-*")) and not (tmp_path / "manifest.json").exists()
