"""The sequence dataset: contract shapes, the perceived and semantic rules, resizing, atomic and
resumable builds, corruption and schema checks, and the loader."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from conftest import TINY

from dogm_jax import geometry
from dogm_jax.data import build, raster
from dogm_jax.data.build import box_perceived, build_dataset, merge_dataset, window_starts
from dogm_jax.data.frames import boxes_to_frame, world_to_frame
from dogm_jax.data.loader import DatasetError, SequenceDataset, check_mirrorable, mirror_sample, vehicle_masks
from dogm_jax.data.schema import FIELDS
from dogm_jax.data.semantics import semantic_channel
from dogm_jax.errors import ConfigError
from dogm_jax.grid import GridSpec
from dogm_jax.sim.scene import SimSource


@pytest.fixture(scope="module")
def built(tiny_dataset):
    return tiny_dataset


def test_windows_follow_the_paper_shape():
    config = dataclasses.replace(TINY, warmup_frames=10, sim=dataclasses.replace(TINY.sim, duration_s=20.0))
    starts = window_starts(201, config)
    # 10 warm-up frames, then non-overlapping 3.5 s windows: about five per 20 s scene.
    assert starts == [10, 45, 80, 115, 150]
    assert config.window_frames == 10 + 10 + 25


def test_fields_have_the_contract_shapes_and_dtypes(built):
    root, manifest = built
    ds = SequenceDataset(root, "train")
    assert len(ds) == manifest["splits"]["train"]["sequences"] >= 2
    h = w = TINY.network_size
    raw = ds.raw(0)
    expected = {"dogm": (10, h, w, 3), "semantics": (2, 10, h, w), "map": (h, w, 3), "target_perceived": (6, h, w),
                "target_all": (6, h, w), "future_dogm": (5, h, w, 3), "drivable": (h, w), "other": (6, h, w),
                "vehicle_id": (TINY.max_vehicles,), "vehicle_box": (TINY.max_vehicles, 6, 6)}
    for name, shape in expected.items():
        assert raw[name].shape == shape, name
    for name, (dtype, _) in FIELDS.items():
        assert raw[name].dtype == np.dtype(dtype), name
    item = ds[0]
    assert item["x"].shape == (10, h, w, 4) and item["x"].dtype == np.float32
    assert item["y"].shape == (6, h, w, 1) and set(np.unique(item["y"])) <= {0.0, 1.0}
    assert 0.0 <= item["x"].min() and item["x"].max() <= 1.0
    # DOGM channels plus free never exceed 1; the map has drivable area and lane directions.
    assert np.all(item["x"][..., :3].sum(-1) <= 1.0 + 3 / 255)
    assert item["map"][..., 0].mean() > 0.05 and (item["map"][..., 2] > 0).any()
    # Perceived vehicles are a subset of all vehicles, at every target time.
    assert np.all(raw["target_perceived"] <= raw["target_all"])
    assert raw["vehicle_perceived"].sum() >= 1
    # Per-vehicle masks of the perceived vehicles lie inside the perceived target.
    masks = vehicle_masks(raw, ds.network_grid)
    perceived = raw["vehicle_perceived"][: len(masks)].astype(bool)
    assert masks.shape[1:] == (6, h, w) and masks[perceived].any()
    assert np.all(raw["target_perceived"].astype(bool)[masks[perceived].any(0)])


def test_ego_box_is_in_every_target(built):
    root, _ = built
    ds = SequenceDataset(root, "train")
    meta = json.loads((root / "train" / ds.shards[0]["name"] / "meta.json").read_text())
    scene_name, first = meta["windows"][0]
    scene = SimSource(TINY.num_train_scenes + TINY.num_val_scenes, TINY.seed, TINY.sim).load_scene(scene_name)
    to_grid = world_to_frame(scene.frames[first].ego_pose)
    raw = ds.raw(0)
    present = first + TINY.input_frames - 1
    for j in range(TINY.num_targets):
        ego = boxes_to_frame(to_grid, scene.frames[present + 5 * j].ego_box)
        ego_cells = geometry.boxes_mask(TINY.network_grid, ego)
        assert ego_cells.sum() > 0
        for name in ("target_perceived", "target_all"):
            assert np.all(raw[name][j][ego_cells] == 1), (name, j)


def test_perceived_rule_on_a_hand_made_grid():
    grid = GridSpec(0.0, 10.0, -5.0, 5.0, 0.5)
    occupied = np.zeros(grid.shape, bool)
    box = np.array([5.0, 0.0, 0.0, 2.0, 1.0, 1.5])
    assert not box_perceived(grid, occupied, box)
    # One occupied cell inside the box makes it perceived; one just outside does not.
    row, col = 9, 10  # centre x = 5.25, y = -0.25: inside
    outside = np.zeros(grid.shape, bool)
    outside[5, 10] = True  # x = 7.25: beyond the box's front (x <= 6)
    assert not box_perceived(grid, outside, box)
    occupied[row, col] = True
    assert box_perceived(grid, occupied, box)


def test_semantic_rule_on_hand_made_cells():
    static = np.array([0.5, 0.2, 0.2, 0.0, 0.5])
    dynamic = np.array([0.0, 0.2, 0.0, 0.4, 0.5])
    vehicle = np.array([True, True, True, True, False])
    # Paper rule: static or dynamic above 0.3, and the source says vehicle.
    np.testing.assert_array_equal(semantic_channel(static, dynamic, vehicle), [True, False, False, True, False])
    # The occupied rule counts static + dynamic: 0.2 + 0.2 > 0.3.
    np.testing.assert_array_equal(semantic_channel(static, dynamic, vehicle, rule="occupied"), [True, True, False, True, False])
    with pytest.raises(ValueError, match="rule"):
        semantic_channel(static, dynamic, vehicle, rule="max")


def test_resizing_preserves_vehicle_area():
    fine, coarse = GridSpec.paper(), GridSpec(-10.0, 50.0, -30.0, 30.0, 60.0 / 256)
    boxes = np.array([[12.3, 4.1, 0.4, 4.6, 1.9, 1.6], [30.0, -7.7, 2.0, 10.5, 2.5, 3.5], [3.0, 0.2, -1.2, 4.1, 1.8, 1.5]])
    mask = geometry.boxes_mask(fine, boxes).astype(np.float32)
    resized = raster.area_resize(mask[..., None], coarse.shape)[..., 0]
    area = lambda m, g: float(m.sum()) * g.resolution_m**2
    assert area(resized, coarse) == pytest.approx(area(mask, fine), rel=1e-4)  # exact up to float32
    true_area = float(np.sum(boxes[:, 3] * boxes[:, 4]))
    assert area(mask, fine) == pytest.approx(true_area, rel=0.02)
    # Binary masks are rasterised directly at the coarse grid: area within a cell-size tolerance.
    assert area(geometry.boxes_mask(coarse, boxes), coarse) == pytest.approx(true_area, rel=0.1)


@pytest.mark.slow
def test_killed_build_resumes_in_parallel_to_the_same_bytes(built, tmp_path):
    # The reference was built serially in one process; this build is killed after one shard and
    # resumed by two spawned workers (each a process that simulates other scenes than the serial
    # build did before them): every shard must come out byte for byte the same.
    _, reference = built
    root = tmp_path / "resumed"
    assert build_dataset(TINY, root, progress=lambda line: None, max_new_shards=1) is None  # "killed"
    assert not (root / "manifest.json").exists()
    # A half-written shard of the killed process must be neither visible nor reused.
    half = root / "train" / ".tmp-shard-00001-999"
    half.mkdir(parents=True)
    (half / "dogm.npy").write_bytes(b"partial")
    lines = []
    resumed = build_dataset(TINY, root, progress=lines.append, workers=2)
    assert resumed == reference
    assert sum("written" in line for line in lines) == len(lines) - 1 >= 2  # the rest, by the workers
    assert not half.exists()
    assert set(reference["splits"]) == {"train", "val", "test"}
    with pytest.raises(ValueError, match="workers"):
        build_dataset(TINY, root, workers=0)


def shard_bytes(root):
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*.npy"))}


def test_build_in_parts_equals_the_serial_build_and_locks_out_a_second_build(built, tmp_path):
    # Two "machines" (process 0 and 1 of 2) build their fixed, disjoint shards of one folder; the
    # one that completes the set writes the manifest: shards and manifest equal the serial build's.
    reference_root, reference = built
    root = tmp_path / "parts"
    assert build_dataset(TINY, root, progress=lambda line: None, process_index=1, process_count=2) is None
    written = sorted(str(p.relative_to(root)) for p in root.glob("*/shard-*"))
    assert written == ["test/shard-00000", "train/shard-00001"]  # shards 1 and 3 of the build's 4
    assert not (root / "manifest.json").exists()
    with pytest.raises(DatasetError, match="cannot be merged: 2 shard"):
        merge_dataset(TINY, root)
    # A part of another count would own other shards: refused while this build is unfinished.
    with pytest.raises(DatasetError, match="being built in 2 parts"):
        build_dataset(TINY, root, progress=lambda line: None, process_index=0, process_count=3)
    # A second build of the same part, or a whole build, while a part holds its locks: refused.
    with build._BuildLock(root, shared=True), build._BuildLock(root, ".build-part-0-of-2.lock"):
        with pytest.raises(DatasetError, match="being built by another process"):
            build_dataset(TINY, root, progress=lambda line: None, process_index=0, process_count=2)
        with pytest.raises(DatasetError, match="being built by another process"):
            build_dataset(TINY, root, progress=lambda line: None)
        with pytest.raises(DatasetError, match="being built by another process"):
            merge_dataset(TINY, root)
    manifest = build_dataset(TINY, root, progress=lambda line: None, process_index=0, process_count=2)
    assert manifest == reference and json.loads((root / "manifest.json").read_text()) == reference
    assert shard_bytes(root) == shard_bytes(reference_root)
    assert not (root / build.PARTS_FILE).exists()  # finished: any part count may resume it now
    assert merge_dataset(TINY, root) == reference  # (the merge step alone gives the same manifest)
    with pytest.raises(ValueError, match="process_index"):
        build_dataset(TINY, root, process_index=2, process_count=2)


def test_different_seed_gives_a_different_dataset(built, tmp_path):
    _, reference = built
    config = dataclasses.replace(TINY, seed=8, num_train_scenes=1, num_val_scenes=0)
    other = build_dataset(config, tmp_path / "other", progress=lambda line: None)
    a = reference["splits"]["train"]["shards"][0]["files"]["dogm.npy"]["sha256"]
    b = other["splits"]["train"]["shards"][0]["files"]["dogm.npy"]["sha256"]
    assert a != b


def test_corrupt_shard_and_schema_mismatch_are_detected(built, tmp_path):
    root, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    target = copy / "train" / "shard-00000" / "target_all.npy"
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="target_all.npy is corrupt"):
        SequenceDataset(copy, "train")[0]
    target.write_bytes(bytes(data[:-10]))
    with pytest.raises(DatasetError, match="target_all.npy has .* bytes"):
        SequenceDataset(copy, "train", verify=False)[0]
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["schema_version"] = 999
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema version 999"):
        SequenceDataset(copy, "train")
    with pytest.raises(DatasetError, match="not found"):
        SequenceDataset(tmp_path / "nothing", "train")
    with pytest.raises(ValueError, match="another config"):
        build_dataset(dataclasses.replace(TINY, seed=99), root, progress=lambda line: None)


def test_loader_shuffles_deterministically_and_slices_per_process(built):
    root, _ = built
    ds = SequenceDataset(root, "train")
    order = lambda batches: [int(i) for b in batches for i in b["index"]]
    first = order(ds.batches(1, seed=3, epoch=0))
    assert first == order(ds.batches(1, seed=3, epoch=0))  # same seed and epoch: same order
    assert sorted(first) == list(range(len(ds)))
    assert len({tuple(order(ds.batches(1, seed=3, epoch=e))) for e in range(6)}) > 1  # epochs reshuffle
    # Two processes: disjoint, equally long slices of the same epoch.
    halves = [order(ds.batches(1, seed=3, epoch=0, process_index=p, process_count=2, prefetch=0)) for p in (0, 1)]
    assert len(halves[0]) == len(halves[1]) == len(ds) // 2
    assert not set(halves[0]) & set(halves[1])
    # Process p holds rows p * B/2 ... of every global batch: stacked in process order, the
    # processes' batches are the one-process batch of B (the same rows on the same devices).
    global_batches = [order([b]) for b in ds.batches(2, seed=3, epoch=0, prefetch=0)]
    assert [[a, b] for a, b in zip(*halves)] == global_batches
    # Random access agrees with the batches.
    item = ds[first[0]]
    np.testing.assert_array_equal(next(ds.batches(1, seed=3, epoch=0))["x"][0], item["x"])
    batch = next(ds.batches(2, seed=0, semantic_source="detector", target="all"))
    assert batch["x"].shape == (2, 10, 32, 32, 4) and batch["y"].shape == (2, 6, 32, 32, 1)
    with pytest.raises(ValueError, match="semantic_source"):
        next(ds.batches(1, semantic_source="lidar"))


def test_mirrored_directions_follow_the_negated_heading():
    headings = np.linspace(-np.pi, np.pi, 37)
    turns = (raster.mirrored_direction_code(raster.direction_code(headings)) - raster.direction_code(-headings)) / 0.9
    np.testing.assert_allclose(np.minimum(turns % 1.0, -turns % 1.0), 0.0, atol=1e-12)  # (0.1 and 1.0: one heading)
    # By hand: ahead (0.325) and oncoming (0.775) stay; right (0.1) becomes left (0.55); ahead-left
    # (45 deg: 0.4375) becomes ahead-right (-45 deg: 0.2125); off lanes stays 0.
    np.testing.assert_allclose(raster.mirrored_direction_code(np.array([0.325, 0.775, 0.1, 0.4375, 0.0])),
                               [0.325, 0.775, 0.55, 0.2125, 0.0], atol=1e-12)


def test_a_mirrored_sequence_is_the_same_scene_seen_in_a_mirror(built):
    root, _ = built
    ds = SequenceDataset(root, "train")
    sample = next(s for s in (ds[i] for i in range(len(ds))) if (s["vehicle_id"] >= 0).any())
    mirrored = mirror_sample(sample)
    # Every grid's columns (grid frame y) reversed ...
    for key in ("x", "y", "future_dogm", "other", "target_all"):
        np.testing.assert_array_equal(mirrored[key], np.flip(sample[key], axis=2))
    np.testing.assert_array_equal(mirrored["drivable"], sample["drivable"][:, ::-1])
    np.testing.assert_array_equal(mirrored["map"][..., :2], sample["map"][:, ::-1, :2])
    # ... and the boxes mirrored with them: the mirrored boxes rasterise to the mirrored vehicle
    # masks, cell for cell, so the targets and the boxes that retention reads stay one scene.
    grid = ds.network_grid
    masks, mirrored_masks = vehicle_masks(sample, grid), vehicle_masks(mirrored, grid)
    assert masks.sum() > 0
    np.testing.assert_array_equal(mirrored_masks, masks[..., ::-1])
    np.testing.assert_array_equal(mirrored["ego_box"][:, 1], -sample["ego_box"][:, 1])
    # Twice is the identity (the map's direction codes up to float rounding); the input is unchanged.
    twice = mirror_sample(mirrored)
    for key, value in sample.items():
        np.testing.assert_allclose(twice[key], value, atol=1e-6, err_msg=key)
    assert not np.array_equal(mirrored["x"], sample["x"])


def test_the_mirror_augmentation_mirrors_half_the_sequences_whatever_the_batching(built):
    root, _ = built
    ds = SequenceDataset(root, "train")
    plain = {int(b["index"][0]): b["x"][0] for b in ds.batches(1, seed=0, epoch=0, prefetch=0)}
    def mirrored_indices(batches):
        return {int(i) for b in batches for i, x in zip(b["index"], b["x"]) if not np.array_equal(x, plain[int(i)])}
    one = mirrored_indices(ds.batches(1, seed=0, epoch=0, mirror=True))
    assert one == mirrored_indices(ds.batches(2, seed=0, epoch=0, mirror=True, prefetch=0))
    halves = [mirrored_indices(ds.batches(1, seed=0, epoch=0, mirror=True, process_index=p, process_count=2)) for p in (0, 1)]
    assert halves[0] | halves[1] == one
    for index in one:
        np.testing.assert_array_equal(mirror_sample(ds[index])["x"], ds[index]["x"][:, :, ::-1])
    # Over epochs each sequence is mirrored about half the time.
    counts = [len(mirrored_indices(ds.batches(1, seed=0, epoch=e, mirror=True))) for e in range(40)]
    assert 0.3 < np.mean(counts) / len(ds) < 0.7
    assert not mirrored_indices(ds.batches(1, seed=0, epoch=0, mirror=False))
    with pytest.raises(ConfigError, match="augment_mirror=false"):
        check_mirrorable(GridSpec(-10.0, 50.0, -20.0, 30.0, 1.0))


@pytest.mark.slow
def test_batched_filtering_agrees_with_one_window_at_a_time():
    """vmap over windows vs one window per call.

    Not bitwise: XLA sums the particle weights in a different order for a batch, and a
    resampling decision at a boundary flips; the particle filter then follows another (equally
    likely) sample path. So the check is statistical: the same cells free / static / dynamic /
    unknown-dominant almost everywhere, and a small mean difference.
    """
    config = dataclasses.replace(TINY, sim=dataclasses.replace(TINY.sim, duration_s=5.0))
    source = SimSource(1, config.seed, config.sim)
    from dogm_jax.data.build import filter_windows, materialize, window_key_and_rng

    scene = materialize(source.load_scene("sim-0000"))
    first = window_starts(len(scene), config)[0]
    firsts = [first, first + 5]  # two windows (overlapping is fine for this check)
    keys = [window_key_and_rng(config, 0, w)[0] for w in range(2)]
    with pytest.raises(ValueError, match="needs frames"):
        filter_windows(scene, [first + 20], config, keys[:1])
    batched = filter_windows(scene, firsts, config, keys)
    dominant = lambda image: np.argmax(np.concatenate([1.0 - image.sum(-1, keepdims=True), image], -1), -1)
    for first, key, (to_grid, inputs, future, _) in zip(firsts, keys, batched):
        single_to_grid, single_inputs, single_future, _ = filter_windows(scene, [first], config, [key])[0]
        np.testing.assert_allclose(to_grid, single_to_grid)
        for ours, theirs in ((inputs, single_inputs), (future, single_future)):
            agreement = float(np.mean(dominant(ours) == dominant(theirs)))
            mean_difference = float(np.abs(ours - theirs).mean())
            assert agreement > 0.97 and mean_difference < 0.02, (agreement, mean_difference)
