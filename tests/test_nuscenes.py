"""The native nuScenes reader against a tiny nuScenes-format dataset the tests write."""

import json
import math

import numpy as np
import pytest
from nuscenes_tiny import LOCATION, POLE_XY, VERSION, write_tiny_nuscenes

from dogm_jax.data import nuscenes, raster
from dogm_jax.data.frames import filter_input, world_to_frame
from dogm_jax.grid import GridSpec
from dogm_jax.scene import validate_scene


@pytest.fixture(scope="module")
def tiny_nuscenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    facts = write_tiny_nuscenes(root)
    return root, facts


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def source(tiny_nuscenes, cache_dir):
    root, _ = tiny_nuscenes
    return nuscenes.NuScenesSource(root, VERSION, cache_dir=cache_dir)


def test_scenes_splits_and_frame_timing(source, tiny_nuscenes, cache_dir):
    _, facts = tiny_nuscenes
    assert source.scene_names() == ["scene-0061", "scene-0103"]
    scene = source.load_scene("scene-0061")
    validate_scene(scene)
    assert len(scene) == 51  # 5 s at 0.1 s, both ends included
    times = np.array([f.timestamp_s for f in scene.frames])
    # Every frame is the sweep nearest its 0.1 s slot: the sweeps are jittered by <= 3 ms.
    assert np.abs(times - 0.1 * np.arange(51)).max() <= 0.0031
    assert times[0] == 0.0 and times[-1] == pytest.approx(5.0)
    root, _ = tiny_nuscenes
    # The tiny dataset holds 2 of the 10 mini scenes: the built-in mini split names the others.
    with pytest.raises(nuscenes.NuScenesError, match="7 scenes this version does not have"):
        nuscenes.NuScenesSource(root, VERSION, split="mini_train", cache_dir=cache_dir)
    assert nuscenes.MINI_SPLITS["mini_val"] == ("scene-0103", "scene-0916")
    with pytest.raises(KeyError, match="no scene"):
        source.load_scene("scene-9999")


def test_a_point_at_a_known_world_position_lands_in_its_grid_cell(source):
    scene = source.load_scene("scene-0061")
    frames = scene.frames[10:12]
    origin = frames[0].ego_pose
    seq = filter_input(frames, origin)
    grid = GridSpec(-10.0, 50.0, -30.0, 30.0, 0.2)
    pole_grid = world_to_frame(origin) @ np.array([*POLE_XY, 1.0, 1.0])
    for t in range(2):
        points = seq.points[t][seq.mask[t]]
        in_grid = points @ seq.sensor_poses[t][:3, :3].T + seq.sensor_poses[t][:3, 3]
        pole = in_grid[np.hypot(in_grid[:, 0] - pole_grid[0], in_grid[:, 1] - pole_grid[1]) < 0.05]
        assert len(pole) == 10  # the pole's points, z 0.5 ... 2.75
        np.testing.assert_allclose(pole[:, :2], np.broadcast_to(pole_grid[:2], pole[:, :2].shape), atol=1e-3)
        np.testing.assert_allclose(np.sort(pole[:, 2]), np.arange(0.5, 3.0, 0.25), atol=1e-3)
        row, col = (np.floor(c).astype(int) for c in grid.cell_of(pole[:, :2]))
        expected = tuple(int(np.floor(c[0])) for c in grid.cell_of(pole_grid[None, :2]))
        assert set(zip(row.tolist(), col.tolist())) == {expected}
    # Ground points lie on the ground plane (z = 0 in the world and so in the grid frame).
    ground = in_grid[in_grid[:, 2] < 0.2]
    assert np.abs(ground[:, 2]).max() < 1e-3


def test_interpolated_box_sits_between_its_keyframes_and_classes_come_through(source, tiny_nuscenes):
    _, facts = tiny_nuscenes
    record = source.index["scene-0061"]
    k0, k1 = record.keyframe_us[2], record.keyframe_us[3]
    middle = nuscenes.interpolate_boxes(record, (k0 + k1) / 2)
    before = {b.instance: b for b in record.keyframe_boxes[2]}
    after = {b.instance: b for b in record.keyframe_boxes[3]}
    moving_car = next(b for b in middle if b.category == "car" and b.moving)
    expected = (np.asarray(before[moving_car.instance].center) + np.asarray(after[moving_car.instance].center)) / 2
    np.testing.assert_allclose(moving_car.center, expected, atol=1e-9)
    assert np.hypot(*moving_car.velocity) == pytest.approx(8.0, abs=1e-6)
    # The truck is annotated from keyframe 3 on: it appears half-way between keyframes 2 and 3.
    assert not any(b.category == "truck" for b in nuscenes.interpolate_boxes(record, k0 + 0.4 * (k1 - k0)))
    assert any(b.category == "truck" for b in nuscenes.interpolate_boxes(record, k0 + 0.6 * (k1 - k0)))

    scene = source.load_scene("scene-0061")
    frame = scene.frames[25]  # t = 2.5 s, a keyframe
    v = frame.vehicles
    by_class = {c: v.moving[v.category == c].tolist() for c in set(v.category.tolist())}
    assert by_class == {"car": [True, False], "truck": [True]}
    assert frame.objects.category.tolist() == ["pedestrian"]
    car = v.box[(v.category == "car") & v.moving][0]
    assert car[:2] == pytest.approx([100.0 + 15.0 + 8.0 * 2.5, 200.0], abs=1e-6)
    assert car[3:] == pytest.approx([4.5, 1.9, 1.6])  # (length, width, height) from nuScenes' (w, l, h)
    # The ego box: ahead of the rear axle, the Zoe's size.
    ego = frame.ego_box
    assert ego[0] == pytest.approx(100.0 + 5.0 * 2.5 + nuscenes.EGO_CENTER_X) and ego[3] == pytest.approx(4.084)
    # Scene 0103 heads +y: yaws come through the quaternions.
    other = source.load_scene("scene-0103").frames[0]
    assert other.vehicles.box[0, 2] == pytest.approx(math.pi / 2)
    assert math.atan2(other.ego_pose[1, 0], other.ego_pose[0, 0]) == pytest.approx(math.pi / 2)


def test_map_raster_shows_the_drivable_polygon_and_the_lane_direction(source):
    scene = source.load_scene("scene-0061")
    frame = scene.frames[0]
    to_grid = world_to_frame(frame.ego_pose)
    grid = GridSpec(-10.0, 50.0, -30.0, 30.0, 0.5)
    image = raster.map_raster(grid, scene.map, to_grid)
    x, y = (np.asarray(a) for a in grid.cell_centers())
    # The road spans world y in [196, 207]: grid y in [-4, 7] (the ego is at y = 200).
    on_road = (y > -3.5) & (y < 6.5) & (x > 0) & (x < 40)
    off_road = ((y < -5) | (y > 8)) & (x > 0) & (x < 40)
    assert image[..., 0][on_road].min() == 1.0 and image[..., 0][off_road].max() == 0.0
    # Lane centre lines at world y = 204 (heading +x) and y = 199 (heading -x).
    left_lane = (np.abs(y - 4.0) < 0.3) & (x > 0) & (x < 40)
    right_lane = (np.abs(y + 1.0) < 0.3) & (x > 0) & (x < 40)
    np.testing.assert_allclose(image[..., 2][left_lane], raster.direction_code(0.0), atol=1e-3)
    np.testing.assert_allclose(image[..., 2][right_lane], raster.direction_code(math.pi), atol=1e-3)
    # The divider at world y = 201.5 is drawn.
    assert image[..., 1][(np.abs(y - 1.5) < 0.3) & (x > 0) & (x < 40)].min() == 1.0


def test_arcline_paths_follow_their_arcs():
    quarter = {"start_pose": [0.0, 0.0, 0.0], "shape": "LSR", "radius": 10.0, "segment_length": [10 * math.pi / 2, 0.0, 0.0]}
    points, headings = nuscenes.arcline_points(quarter, step_m=0.5)
    np.testing.assert_allclose(points[-1], [10.0, 10.0], atol=1e-9)  # a left quarter circle of radius 10
    assert headings[-1] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(np.hypot(points[:, 0], points[:, 1] - 10.0), 10.0, atol=1e-9)
    s_curve = {"start_pose": [0.0, 0.0, 0.0], "shape": "RSL", "radius": 5.0, "segment_length": [1.0, 3.0, 1.0]}
    points, headings = nuscenes.arcline_points(s_curve)
    assert headings[-1] == pytest.approx(0.0, abs=1e-9) and points[-1, 1] < 0
    with pytest.raises(nuscenes.NuScenesError, match="L, S or R"):
        nuscenes.arcline_points(dict(s_curve, shape="LXR"))


def test_clear_errors_for_missing_pieces(tiny_nuscenes, tmp_path):
    root, _ = tiny_nuscenes
    with pytest.raises(nuscenes.NuScenesError, match="not a folder"):
        nuscenes.NuScenesSource(tmp_path / "nowhere", VERSION, cache_dir=tmp_path)
    with pytest.raises(nuscenes.NuScenesError, match=r"no version folder .*v1.0-trainval.*v1.0-mini"):
        nuscenes.NuScenesSource(root, "v1.0-trainval", cache_dir=tmp_path)
    # The official val list: from nuscenes-devkit if importable (it names 150 scenes the tiny
    # dataset lacks), else an error saying where to get it.
    with pytest.raises(nuscenes.NuScenesError, match="official scene lists|150 scenes this version does not have"):
        nuscenes.split_scene_names("val", ["scene-0061"])
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"val": ["scene-0103"], "bad": ["scene-0001"]}))
    assert nuscenes.split_scene_names("val", ["scene-0061", "scene-0103"], str(splits)) == ["scene-0103"]
    with pytest.raises(nuscenes.NuScenesError, match="does not have"):
        nuscenes.split_scene_names("bad", ["scene-0061", "scene-0103"], str(splits))
    # A copy with a missing table, a missing sweep file and a missing map.
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / VERSION / "instance.json").unlink()
    with pytest.raises(nuscenes.NuScenesError, match="instance.json is missing"):
        nuscenes.NuScenesSource(broken, VERSION, cache_dir=tmp_path / "c1")
    shutil.copy(root / VERSION / "instance.json", broken / VERSION / "instance.json")
    source = nuscenes.NuScenesSource(broken, VERSION, cache_dir=tmp_path / "c2")
    sweep = source.index["scene-0061"].sweeps[8].filename  # the sweep of frame 4 (t = 0.4 s)
    (broken / sweep).unlink()
    scene = source.load_scene("scene-0061")
    with pytest.raises(nuscenes.NuScenesError, match="lidar file .* is missing"):
        [scene.frames[i] for i in range(len(scene))]
    (broken / "maps" / "expansion" / f"{LOCATION}.json").unlink()
    with pytest.raises(nuscenes.NuScenesError, match="map expansion"):
        nuscenes.NuScenesSource(broken, VERSION, cache_dir=tmp_path / "c2").load_scene("scene-0103")
    # Sweeps missing from sample_data: a frame has no sweep near it.
    records = json.loads((broken / VERSION / "sample_data.json").read_text())
    gap = [r for r in records if not (0.9e6 < r["timestamp"] - records[0]["timestamp"] < 1.4e6) or r["is_key_frame"]]
    by_token = {r["token"]: r for r in gap}
    ordered = sorted(gap, key=lambda r: r["timestamp"])
    for a, b in zip(ordered, ordered[1:]):
        a["next"], b["prev"] = b["token"], a["token"]
    (broken / VERSION / "sample_data.json").write_text(json.dumps(list(by_token.values())))
    shutil.copy(root / "maps" / "expansion" / f"{LOCATION}.json", broken / "maps" / "expansion" / f"{LOCATION}.json")
    with pytest.raises(nuscenes.NuScenesError, match="no LIDAR_TOP sweep within"):
        nuscenes.NuScenesSource(broken, VERSION, cache_dir=tmp_path / "c3").load_scene("scene-0061")


def test_the_index_is_cached_as_data_keyed_by_the_tables_contents(tiny_nuscenes, tmp_path, monkeypatch):
    import os
    import pickle
    import shutil

    root, _ = tiny_nuscenes
    first = nuscenes.NuScenesSource(root, VERSION, cache_dir=tmp_path)
    caches = list(tmp_path.glob(f"{VERSION}-*.json"))
    assert len(caches) == 1 and not list(tmp_path.glob("*.pkl"))
    built = nuscenes._index_to_json(first.index)
    with monkeypatch.context() as m:
        m.setattr(nuscenes, "build_index", lambda tables: pytest.fail("the cache was not used"))
        second = nuscenes.NuScenesSource(root, VERSION, cache_dir=tmp_path)
    assert nuscenes._index_to_json(second.index) == built  # the JSON round trip is exact

    # A crafted cache file never runs code: a pickle payload in the cache file's place is not
    # unpickled; the index is rebuilt (and the payload's marker never appears).
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    caches[0].write_bytes(pickle.dumps(Payload()))
    third = nuscenes.NuScenesSource(root, VERSION, cache_dir=tmp_path)
    assert not marker.exists() and third.scene_names() == first.scene_names()
    assert nuscenes._index_to_json(third.index) == built

    # A table changed with the same size and modification time is a new key, not a stale index.
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    table = copy / VERSION / "scene.json"
    stat = table.stat()
    text = table.read_text()
    changed = text.replace("scene-0061", "scene-0062", 1)
    assert len(changed) == len(text)
    table.write_text(changed)
    os.utime(table, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert nuscenes._cache_key(copy, VERSION) != nuscenes._cache_key(root, VERSION)
    assert "scene-0062" in nuscenes.NuScenesSource(copy, VERSION, cache_dir=tmp_path).scene_names()


@pytest.mark.slow
def test_a_dataset_builds_from_nuscenes_through_make_dataset(tiny_nuscenes, tmp_path):
    from dogm_jax.data.loader import SequenceDataset
    from experiments import make_dataset

    root, _ = tiny_nuscenes
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"train": ["scene-0061"], "val": ["scene-0103"]}))
    config_file = tmp_path / "nuscenes_tiny.py"
    config_file.write_text(f'''
from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.build import BuildConfig
from dogm_jax.data.nuscenes import NuScenesConfig
from dogm_jax.filter import FilterParams
from dogm_jax.grid import GridSpec
from experiments.configs import notebook


def get_config():
    data = BuildConfig(name="nuscenes-tiny", source="nuscenes",
                       nuscenes=NuScenesConfig(dataroot={str(root)!r}, version="{VERSION}", train_split="train",
                                               val_split="val", splits_file={str(splits)!r},
                                               cache_dir={str(tmp_path / "cache")!r}),
                       filter=FilterParams(grid=GridSpec(-10.0, 50.0, -30.0, 30.0, 0.5), num_particles=2**13,
                                           num_birth_particles=2**11, num_azimuth_bins=360),
                       warmup_frames=5, network_size=32, scenes_per_shard=1)
    return ExperimentConfig(data=data, model=notebook.get_config("tiny").model, train=TrainConfig(),
                            dataset_dir="unused: --out names the folder")
''')
    out = tmp_path / "dataset"
    make_dataset.main(["--config", str(config_file), "--out", str(out)])
    train, val = SequenceDataset(out, "train"), SequenceDataset(out, "val")
    assert len(train) == 1 and len(val) == 1  # one 4 s window in each 5 s scene
    assert train.window(0) == ("scene-0061", 5) and val.window(0)[0] == "scene-0103"
    sample = train[0]
    # The moving car ahead is perceived and dynamic; the parked one perceived and static.
    ids = sample["vehicle_id"] >= 0
    assert sample["vehicle_perceived"][ids].tolist().count(1) >= 2
    assert sample["vehicle_dynamic"][ids & (sample["vehicle_perceived"] == 1)].tolist().count(0) >= 1
    assert sample["map"][..., 0].mean() > 0.05 and sample["y"][0].sum() > 0
    assert np.asarray(sample["other"]).sum() > 0  # the pedestrian


def test_matches_nuscenes_devkit_when_importable(tiny_nuscenes, source):
    devkit = pytest.importorskip("nuscenes.nuscenes")
    root, _ = tiny_nuscenes
    nusc = devkit.NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    record = source.index["scene-0061"]
    frames = source.load_scene("scene-0061").frames
    sweep_of_frame = source.frame_schedule(record)[1]
    by_timestamp = {sd["timestamp"]: sd for sd in nusc.sample_data}
    for k in (0, 3, 25):  # keyframes 0 and 2.5 s, and an interpolated sweep at 0.3 s
        sweep = record.sweeps[int(sweep_of_frame[k])]
        theirs = [b for b in nusc.get_boxes(by_timestamp[sweep.timestamp_us]["token"]) if b.name.startswith("vehicle.")]
        ours = frames[k].vehicles
        assert len(theirs) == len(ours)
        their_centres = sorted(tuple(np.round(b.center[:2], 6)) for b in theirs)
        our_centres = sorted(tuple(np.round(c, 6)) for c in ours.box[:, :2])
        np.testing.assert_allclose(our_centres, their_centres, atol=1e-4)
        # The devkit's lidar -> global chain for one point.
        calibration = nusc.get("calibrated_sensor", by_timestamp[sweep.timestamp_us]["calibrated_sensor_token"])
        ego = nusc.get("ego_pose", by_timestamp[sweep.timestamp_us]["ego_pose_token"])
        from pyquaternion import Quaternion

        point = np.array([3.0, -2.0, 0.5])
        via_devkit = Quaternion(ego["rotation"]).rotate(Quaternion(calibration["rotation"]).rotate(point)
                                                        + calibration["translation"]) + ego["translation"]
        np.testing.assert_allclose(sweep.sensor_pose[:3, :3] @ point + sweep.sensor_pose[:3, 3], via_devkit, atol=1e-9)


def test_damaged_tables_and_lidar_files_are_named(tiny_nuscenes, tmp_path):
    import shutil

    root, _ = tiny_nuscenes
    # A dangling token: an annotation whose instance is not in instance.json.
    dangling = tmp_path / "dangling"
    shutil.copytree(root, dangling)
    annotations = json.loads((dangling / VERSION / "sample_annotation.json").read_text())
    annotations[0]["instance_token"] = "nope"
    (dangling / VERSION / "sample_annotation.json").write_text(json.dumps(annotations))
    with pytest.raises(nuscenes.NuScenesError, match="instance.json has no record with token 'nope'"):
        nuscenes.NuScenesSource(dangling, VERSION, cache_dir=tmp_path / "c1")
    # A zero quaternion in an ego pose.
    zero = tmp_path / "zero"
    shutil.copytree(root, zero)
    poses = json.loads((zero / VERSION / "ego_pose.json").read_text())
    poses[0]["rotation"] = [0.0, 0.0, 0.0, 0.0]
    (zero / VERSION / "ego_pose.json").write_text(json.dumps(poses))
    with pytest.raises(nuscenes.NuScenesError, match=r"ego_pose .*rotation \[0.0, 0.0, 0.0, 0.0\] is not a quaternion"):
        nuscenes.NuScenesSource(zero, VERSION, cache_dir=tmp_path / "c2")
    # A .pcd.bin 2 bytes too long (trailing bytes used to be dropped) and an empty one.
    source = nuscenes.NuScenesSource(root, VERSION, cache_dir=tmp_path / "c3")
    name = source.index["scene-0061"].sweeps[0].filename
    data = (root / name).read_bytes()
    damaged = tmp_path / "lidar"
    (damaged / name).parent.mkdir(parents=True)
    (damaged / name).write_bytes(data + b"\0\0")
    with pytest.raises(nuscenes.NuScenesError, match=f"has {len(data) + 2} bytes: a .pcd.bin holds 5 float32"):
        nuscenes.read_points(damaged, name)
    (damaged / name).write_bytes(b"")
    with pytest.raises(nuscenes.NuScenesError, match="has 0 bytes"):
        nuscenes.read_points(damaged, name)
    assert nuscenes.read_points(root, name).shape == (len(data) // 20, 3)
