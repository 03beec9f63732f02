"""From scenes to the paper's training sequences, written as shards (resumable, atomic).

A *window* (one sequence) of a scene has 10 input frames at 0.1 s (t-0.9 ... t) and 6 targets at
t+0.0, 0.5, ... 2.5 s; windows do not overlap (a new one every 3.5 s), and the filter runs over
``warmup_frames`` before the first input frame and on through the future frames. Each window has
its own grid frame: the ego pose at its first input frame (heading up; the filter's `GridSpec`,
10 m behind / 50 m ahead / +-30 m by default).

Stored per sequence (``h x w`` = the network grid; see `dogm_jax.data.schema.FIELDS` for dtypes and encodings):

- ``dogm`` (10, h, w, 3): input DOGM images [unknown, dynamic, static], area-resized;
- ``semantics`` (2, 10, h, w): vehicle labels on occupied cells, source 0 = annotations,
  1 = simulated detector (area-resized: the fraction of each cell that is labelled);
- ``map`` (h, w, 3): `dogm_jax.data.raster.map_raster` at the network grid;
- ``target_perceived`` / ``target_all`` (6, h, w): vehicles perceived in the input plus the ego
  box / every annotated vehicle plus the ego box, at the 6 target times;
- ``future_dogm`` (5, h, w, 3): the filter's DOGM at t+0.5 ... t+2.5 (OGM baselines' targets);
- ``drivable`` (h, w) and ``other`` (6, h, w): drivable area; non-vehicle categories at the targets;
- ``vehicle_*``: per vehicle seen in the input (padded to ``max_vehicles``): instance id, box at
  each target time (grid frame), present at that time, perceived, dynamic (moving at t);
- ``ego_box`` (6, 6): the ego's box at the target times (grid frame); ``at_junction`` (1,): the
  ego is at a junction at t (`raster.junction_near`) — both for traffic statistics.

Binary rasters are drawn directly at the network grid (cell centres inside the shape); DOGM and
semantic images are computed on the filter grid and area-resized (`raster.area_resize`).

"Perceived": some cell of the vehicle's box (at that frame) has static + dynamic > 0.3 in some
input frame. Semantic label: `semantics.semantic_channel` with ``semantic_rule`` (default the
paper's: static or dynamic > 0.3) where the source's vehicle boxes cover the cell.

Shards: the windows of ``scenes_per_shard`` consecutive scenes of a split, one folder of ``.npy``
files (memory-mappable for random access) and a ``meta.json`` with counts, per-file SHA-256 and
the shard's statistics. A shard is written to a temporary folder and renamed into place, so a
half-written shard is never visible; a rerun skips complete shards and so resumes a killed
build, with the same bytes as an uninterrupted one. ``manifest.json`` is written last.

Several processes: ``workers`` spawned processes on one machine build shards side by side, and
``process_index`` / ``process_count`` split a build over machines sharing the folder (process ``i``
builds shards ``i, i + n, ...`` of the build's shard list, a fixed set). Every window's keys and
random draws come from its scene and window index, so the shards have the same bytes whoever
builds them. The part that finds every shard complete writes the manifest (`merge_dataset` does
it on its own). Locks (``fcntl.flock``, released when a process dies, also on NFS v4): a whole
build holds ``.build.lock`` exclusively; a part holds it shared plus ``.build-part-<i>-of-<n>.lock``
exclusively, and ``.build-parts.json`` records ``n`` until the manifest is written, so a second
build of the same folder — the whole, the same part, or parts of another count — fails with a
clear error instead of writing over the first one's shards.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import pathlib
import shutil
import socket
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax import geometry
from dogm_jax.checks import check_fields, instance_of, integer, number, one_of, subset_of, text
from dogm_jax.data import raster, semantics
from dogm_jax.data.frames import (
    boxes_to_frame,
    filter_input,
    points_to_frame,
    world_to_frame,
)
from dogm_jax.data.nuscenes import NuScenesConfig, NuScenesSource, split_scene_names
from dogm_jax.data.schema import (
    FIELDS,
    SCHEMA_VERSION,
    DatasetError,
    config_differences,
    config_sha256,
    field_shapes,
    file_sha256,
    write_json_atomically,
)
from dogm_jax.data.semantics import DetectorConfig
from dogm_jax.errors import ConfigError
from dogm_jax.filter import FilterParams, FilterState, init, run
from dogm_jax.filter import params as filter_params
from dogm_jax.grid import GridSpec
from dogm_jax.scene import OBJECT_CLASSES, Scene, SceneSource
from dogm_jax.sim.scene import SimConfig

SOURCES = ("sim", "nuscenes")


@dataclasses.dataclass(frozen=True)
class BuildConfig:
    """Everything that determines a dataset (stored in its manifest).

    source: "sim" (the built-in simulator) or "nuscenes" (`dogm_jax.data.nuscenes`).
    sim / num_train_scenes / num_val_scenes / num_test_scenes / seed: the simulated source; the
      first ``num_train_scenes`` scenes are the train split, the next ``num_val_scenes`` val,
      the next ``num_test_scenes`` test (no test split when 0). Selection (checkpoints, any
      choice) is made on val; test is the split nothing was chosen on.
    nuscenes: where the nuScenes source is and which splits it uses (its splits decide the
      scenes; the ``num_*_scenes`` apply to the simulator only).
    filter: the DOGM filter (its grid is every sequence's grid frame layout).
    warmup_frames, input_frames, target_step_frames, num_targets, window_stride_frames: the
      window shape in frames of 0.1 s (paper: 10 input frames, targets every 5 frames, 6 targets,
      non-overlapping 3.5 s windows).
    network_size: rows of the network grid (the paper: 256); columns follow the grid's aspect.
    semantic_rule / occupied_threshold: see `semantics.semantic_channel`.
    detector: the simulated detector (semantic source 1).
    other_categories: object classes of the ``other`` mask.
    max_vehicles: per-sequence vehicle slots of the evaluation fields (error if exceeded).
    scenes_per_shard: scenes per shard (the unit of resumption).
    filter_batch: windows of a scene filtered together under `jax.vmap`; 0 = automatic (1 on
      CPU, where a batch is slower per window, all of a scene's windows on an accelerator).
    """

    name: str = "quick"
    source: str = "sim"
    sim: SimConfig = SimConfig()
    nuscenes: NuScenesConfig = NuScenesConfig()
    num_train_scenes: int = 8
    num_val_scenes: int = 2
    num_test_scenes: int = 0
    seed: int = 0
    filter: FilterParams = FilterParams()
    warmup_frames: int = 10
    input_frames: int = 10
    target_step_frames: int = 5
    num_targets: int = 6
    window_stride_frames: int = 35
    network_size: int = 256
    semantic_rule: str = "static_or_dynamic"
    occupied_threshold: float = 0.3
    detector: DetectorConfig = DetectorConfig()
    other_categories: tuple[str, ...] = OBJECT_CLASSES
    max_vehicles: int = 128
    scenes_per_shard: int = 4
    filter_batch: int = 0

    def __post_init__(self):
        check_fields(self, {
            "name": text(nonempty=True), "source": one_of(*SOURCES), "sim": instance_of(SimConfig),
            "nuscenes": instance_of(NuScenesConfig), "num_train_scenes": integer(0), "num_val_scenes": integer(0),
            "num_test_scenes": integer(0), "seed": integer(0), "filter": instance_of(FilterParams), "warmup_frames": integer(0), "input_frames": integer(1),
            "target_step_frames": integer(1), "num_targets": integer(2), "window_stride_frames": integer(1),
            "network_size": integer(1), "semantic_rule": one_of(*semantics.SEMANTIC_RULES),
            "occupied_threshold": number(0, 1, lo_open=True, hi_open=True), "detector": instance_of(DetectorConfig),
            "other_categories": subset_of(OBJECT_CLASSES, nonempty=False), "max_vehicles": integer(1),
            "scenes_per_shard": integer(1), "filter_batch": integer(0)})
        if self.source == "nuscenes" and not self.nuscenes.dataroot:
            raise ConfigError("BuildConfig.source is 'nuscenes' but nuscenes.dataroot is empty: set it to the folder "
                             "that holds v1.0-*/, samples/, sweeps/ and maps/")
        self.network_grid  # validates the network size against the grid
        if self.source == "sim" and self.window_frames > self.sim.num_frames:
            raise ConfigError(f"BuildConfig: a window needs {self.window_frames} frames but sim scenes have "
                             f"{self.sim.num_frames}; lengthen sim.duration_s")

    @property
    def window_frames(self) -> int:
        """Frames the filter runs over per window: warm-up, input, and on to the last target."""
        return self.warmup_frames + self.input_frames + (self.num_targets - 1) * self.target_step_frames

    @property
    def network_grid(self) -> GridSpec:
        """The filter grid's extent at the network resolution."""
        g = self.filter.grid
        resolution = (g.x_max_m - g.x_min_m) / self.network_size
        try:
            return GridSpec(g.x_min_m, g.x_max_m, g.y_min_m, g.y_max_m, resolution)
        except ValueError as error:
            raise ConfigError(f"BuildConfig.network_size {self.network_size} does not divide the grid's "
                             f"lateral extent into whole cells ({error}); pick another size") from None

    def to_json(self) -> str:
        fields = dataclasses.asdict(self)
        fields["filter"] = filter_params.stored_fields(fields["filter"])
        return json.dumps(fields, sort_keys=True, default=str)


def config_from_json(data: dict) -> BuildConfig:
    """The `BuildConfig` of ``json.loads(config.to_json())`` (as stored in a manifest). Fields
    missing from ``data`` (added to `BuildConfig` after it was written) take their defaults."""
    return _dataclass_from_json(BuildConfig, data)


def _dataclass_from_json(cls, data: dict):
    # Field types are read off the defaults: nested configs are dataclasses, sequences tuples.
    template = cls()
    if cls is FilterParams:
        data = filter_params.read_stored_fields(data)
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {sorted(unknown)} (a config of another dogm_jax version?)")
    values = {}
    for name, value in data.items():
        default = getattr(template, name)
        if dataclasses.is_dataclass(default):
            value = _dataclass_from_json(type(default), value)
        elif isinstance(default, tuple):
            value = tuple(value)
        values[name] = value
    return cls(**values)


def window_starts(num_frames: int, config: BuildConfig) -> list[int]:
    """First input frame index of every window of a scene of ``num_frames`` frames."""
    starts, first = [], config.warmup_frames
    while first - config.warmup_frames + config.window_frames <= num_frames:
        starts.append(first)
        first += config.window_stride_frames
    return starts


def _u8(probability) -> np.ndarray:
    return np.round(np.clip(probability, 0.0, 1.0) * 255.0).astype(np.uint8)


@dataclasses.dataclass
class WindowStats:
    """Counts over windows (summed over a shard / a split)."""

    sequences: int = 0
    vehicles_seen: int = 0
    vehicles_perceived: int = 0
    perceived_dynamic: int = 0
    detector_intersection: int = 0
    detector_union: int = 0
    detector_positive: int = 0

    def add(self, other: "WindowStats"):
        for field in dataclasses.fields(self):
            setattr(self, field.name, getattr(self, field.name) + getattr(other, field.name))

    def summary(self) -> dict:
        return {
            "sequences": self.sequences,
            "vehicles_perceived": self.vehicles_perceived,
            "dynamic_share_of_perceived": self.perceived_dynamic / max(self.vehicles_perceived, 1),
            "detector_iou": self.detector_intersection / max(self.detector_union, 1),
            "detector_precision": self.detector_intersection / max(self.detector_positive, 1),
        }


def box_perceived(grid: GridSpec, occupied, box) -> bool:
    """Whether any cell of ``box`` (grid frame, centre rule) is occupied in ``occupied`` ``(H, W)``."""
    return bool(np.asarray(occupied)[geometry.polygon_cells(grid, geometry.box_corners(box, xp=np))].any())


class FilteredWindow(NamedTuple):
    """The filter's output for one window (filter grid)."""

    to_grid: np.ndarray  # (4, 4) world -> grid frame transform
    inputs: np.ndarray  # (input_frames, H, W, 3) DOGM images of the input frames
    future: np.ndarray | None  # (num_targets - 1, H, W, 3) DOGM images at the future target times
    present: FilterState  # the filter state at the last input frame (for `dogm_jax.filter.forecast`)


def filter_windows(scene: Scene, firsts: list[int], config: BuildConfig, keys, with_future: bool = True) -> list[FilteredWindow]:
    """Run the filter over windows of a scene, each in its own grid frame.

    One window runs as the jitted `run` (a `lax.scan` over its frames); several run together as
    ``jax.vmap(run)`` over a batch (what a GPU wants; on a 2-core CPU a batch is slower per
    window, so CPU builds use batches of one, see `BuildConfig.filter_batch`).

    ``with_future=False`` stops at the present (``future`` is None): for the filter's own forecast
    from `FilteredWindow.present`, without filtering (or reading) the future frames.

    Returns:
      A `FilteredWindow` per window.
    """
    params = config.filter
    n_in = config.warmup_frames + config.input_frames
    span = config.window_frames if with_future else n_in
    origins = [scene.frames[first].ego_pose for first in firsts]
    windows = [scene.frames[first - config.warmup_frames : first - config.warmup_frames + span] for first in firsts]
    for first, frames in zip(firsts, windows):
        if first < config.warmup_frames or len(frames) != span:
            raise ValueError(f"scene {scene.name!r}: a window at frame {first} needs frames {first - config.warmup_frames} "
                             f"... {first - config.warmup_frames + config.window_frames - 1}, the scene has {len(scene.frames)}")
    num_points = max(len(f.points) for frames in windows for f in frames)
    seqs = [filter_input(frames, origin, num_points) for frames, origin in zip(windows, origins)]
    split_keys = [jax.random.split(key) for key in keys]
    future_index = np.arange(1, config.num_targets) * config.target_step_frames - 1

    def segment(state, arrays, keys_, batched):
        if not batched:
            return run(state, *arrays, params, keys_)
        return jax.vmap(run, in_axes=(0, 0, 0, 0, 0, None, 0))(state, *arrays, params, keys_)

    batched = len(firsts) > 1
    stack = (lambda xs: np.stack(xs)) if batched else (lambda xs: xs[0])
    inputs_in = tuple(stack([getattr(q, f)[:n_in] for q in seqs]) for f in ("points", "mask", "sensor_poses", "dts"))
    state0 = init(params)
    if batched:
        state0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(firsts),) + a.shape), state0)
    keys_in, keys_future = (jnp.stack([k[i] for k in split_keys]) if batched else split_keys[0][i] for i in (0, 1))
    state, out_in = segment(state0, inputs_in, keys_in, batched)
    images_in = np.asarray(out_in.image).reshape((len(firsts), n_in) + params.grid.shape + (3,))
    future = [None] * len(firsts)
    if with_future:
        inputs_future = tuple(stack([getattr(q, f)[n_in:] for q in seqs]) for f in ("points", "mask", "sensor_poses", "dts"))
        _, out_future = segment(state, inputs_future, keys_future, batched)
        images_future = np.asarray(out_future.image).reshape((len(firsts), -1) + params.grid.shape + (3,))
        future = [images_future[b, future_index] for b in range(len(firsts))]
    present = lambda b: jax.tree_util.tree_map(lambda a: a[b], state) if batched else state
    return [FilteredWindow(world_to_frame(origin), images_in[b, config.warmup_frames:], future[b], present(b))
            for b, origin in enumerate(origins)]


def filter_window(scene: Scene, first: int, config: BuildConfig, key, with_future: bool = True) -> FilteredWindow:
    """`filter_windows` for one window (no batching)."""
    return filter_windows(scene, [first], config, [key], with_future)[0]


def build_window(scene: Scene, first: int, config: BuildConfig, key, rng: np.random.Generator, filtered=None):
    """One sequence (a dict of `FIELDS` arrays) and its `WindowStats`.

    ``filtered``: the window's `filter_window` output, if already computed (else it is run here).
    """
    grid, net = config.filter.grid, config.network_grid
    size = net.shape
    to_grid, inputs, future, _ = filter_window(scene, first, config, key) if filtered is None else filtered
    static, dynamic = inputs[..., 2], inputs[..., 1]
    occupied = static + dynamic > config.occupied_threshold
    stats = WindowStats(sequences=1)

    labels = np.zeros((2, config.input_frames) + grid.shape, bool)
    seen: dict[int, dict] = {}
    for k in range(config.input_frames):
        frame = scene.frames[first + k]
        boxes = boxes_to_frame(to_grid, frame.vehicles.box)
        truth = geometry.boxes_mask(grid, boxes)
        detected = geometry.boxes_mask(grid, boxes_to_frame(to_grid, semantics.detect_vehicles(frame, config.detector, rng)))
        stats.detector_intersection += int(np.count_nonzero(truth & detected))
        stats.detector_union += int(np.count_nonzero(truth | detected))
        stats.detector_positive += int(np.count_nonzero(detected))
        for source, mask in enumerate((truth, detected)):
            labels[source, k] = semantics.semantic_channel(static[k], dynamic[k], mask, config.semantic_rule, config.occupied_threshold)
        for vid, box, moving in zip(frame.vehicles.instance_id, boxes, frame.vehicles.moving):
            entry = seen.setdefault(int(vid), {"perceived": False, "moving": bool(moving)})
            entry["moving"] = bool(moving)  # the latest input frame's flag: at t where present
            entry["perceived"] |= box_perceived(grid, occupied[k], box)

    ids = sorted(seen)
    if len(ids) > config.max_vehicles:
        raise ValueError(f"scene {scene.name!r} window at frame {first}: {len(ids)} vehicles in the input but "
                         f"max_vehicles={config.max_vehicles}; raise BuildConfig.max_vehicles")
    perceived_ids = {i for i in ids if seen[i]["perceived"]}
    stats.vehicles_seen = len(ids)
    stats.vehicles_perceived = len(perceived_ids)
    stats.perceived_dynamic = sum(seen[i]["moving"] for i in perceived_ids)

    present_index = first + config.input_frames - 1
    target_frames = [scene.frames[present_index + j * config.target_step_frames] for j in range(config.num_targets)]
    slot = {vid: n for n, vid in enumerate(ids)}
    vehicle_box = np.zeros((config.max_vehicles, config.num_targets, 6), np.float32)
    vehicle_present = np.zeros((config.max_vehicles, config.num_targets), np.uint8)
    ego_box = np.zeros((config.num_targets, 6), np.float32)
    target_perceived = np.zeros((config.num_targets,) + size, np.uint8)
    target_all = np.zeros((config.num_targets,) + size, np.uint8)
    other = np.zeros((config.num_targets,) + size, np.uint8)
    for j, frame in enumerate(target_frames):
        boxes = boxes_to_frame(to_grid, frame.vehicles.box)
        ego = boxes_to_frame(to_grid, frame.ego_box)
        ego_box[j] = ego[0]
        keep = np.array([int(v) in perceived_ids for v in frame.vehicles.instance_id], bool)
        target_perceived[j] = geometry.boxes_mask(net, np.concatenate([boxes[keep], ego]))
        target_all[j] = geometry.boxes_mask(net, np.concatenate([boxes, ego]))
        for vid, box in zip(frame.vehicles.instance_id, boxes):
            if int(vid) in slot:
                vehicle_box[slot[int(vid)], j] = box
                vehicle_present[slot[int(vid)], j] = 1
        objects = frame.objects
        chosen = [points_to_frame(to_grid, fp[:n]) for fp, n, c in zip(objects.footprint, objects.num_vertices, objects.category)
                  if c in config.other_categories]
        other[j] = geometry.polygons_mask(net, chosen)

    vehicle_id = np.full((config.max_vehicles,), -1, np.int64)
    vehicle_id[: len(ids)] = ids
    flags = lambda key: np.array([seen[i][key] for i in ids] + [False] * (config.max_vehicles - len(ids)), np.uint8)
    map_image = raster.map_raster(net, scene.map, to_grid)
    sample = {
        "dogm": _u8(raster.area_resize(inputs, size)),
        "semantics": _u8(raster.area_resize(labels[..., None].astype(np.float32), size)[..., 0]),
        "map": _u8(map_image),
        "target_perceived": target_perceived,
        "target_all": target_all,
        "future_dogm": _u8(raster.area_resize(future, size)),
        "drivable": (map_image[..., 0] > 0.5).astype(np.uint8),
        "other": other,
        "vehicle_id": vehicle_id,
        "vehicle_box": vehicle_box,
        "vehicle_present": vehicle_present,
        "vehicle_perceived": flags("perceived"),
        "vehicle_dynamic": flags("moving"),
        "ego_box": ego_box,
        "at_junction": np.array([raster.junction_near(scene.map, target_frames[0].ego_box[:2])], np.uint8),
    }
    return sample, stats


def materialize(scene: Scene) -> Scene:
    """The scene with its frames read once into a list (windows read each frame several times)."""
    return dataclasses.replace(scene, frames=list(scene.frames))


def window_key_and_rng(config: BuildConfig, scene_index: int, window_index: int):
    """The filter's PRNG key and the detector's generator of one window (fixed by the seed)."""
    seed = np.random.SeedSequence([config.seed, scene_index, window_index])
    return jax.random.key(int(seed.generate_state(1)[0] % (2**31))), np.random.default_rng(seed.spawn(1)[0])


class WindowReplay:
    """The filter's state at a stored window's present, recomputed exactly as the build made it.

    For predictors that start from the filter itself (`dogm_jax.filter.forecast`): the scene is
    reloaded from the config's source and the window refiltered with the build's key, without
    its future frames. Scenes are cached one at a time (a split's windows of a scene are
    consecutive).
    """

    def __init__(self, config: BuildConfig):
        self.config = config
        self.source = make_source(config)
        self._names = list(self.source.scene_names())
        self._scene: tuple[str, Scene] | None = None

    def present_state(self, scene_name: str, first: int) -> tuple[FilterState, float]:
        """``(state, dt)``: the filter state at the last input frame of the window that starts at
        input frame ``first`` of ``scene_name``, and the seconds between targets after it."""
        config = self.config
        if self._scene is None or self._scene[0] != scene_name:
            self._scene = (scene_name, materialize(self.source.load_scene(scene_name)))
        scene = self._scene[1]
        window = window_starts(len(scene), config).index(first)
        key, _ = window_key_and_rng(config, self._names.index(scene_name), window)
        present = filter_window(scene, first, config, key, with_future=False).present
        now = first + config.input_frames - 1
        dt = scene.frames[now + config.target_step_frames].timestamp_s - scene.frames[now].timestamp_s
        return present, float(dt)


def make_source(config: BuildConfig) -> SceneSource:
    """The scene source the config names (the simulator: its scenes in split order, train then val;
    nuScenes: every scene of the version)."""
    if config.source == "nuscenes":
        n = config.nuscenes
        return NuScenesSource(n.dataroot, n.version, "all", n.splits_file or None, n.cache_dir or None)
    from dogm_jax.sim.scene import SimSource

    return SimSource(config.num_train_scenes + config.num_val_scenes + config.num_test_scenes, config.seed, config.sim)


def sequence_scene_types(dataset) -> list[str] | None:
    """The simulated scene type (`dogm_jax.sim.traffic.ALL_SCENE_TYPES`) of every sequence of a
    `SequenceDataset` split, from its manifest's config and its shards' window lists (the scene's
    recipe is redrawn from its seed; nothing is simulated); None for a recorded (nuScenes) dataset."""
    config = config_from_json(dataset.manifest["config"])
    if config.source != "sim":
        return None
    from dogm_jax.sim.scene import draw_recipe

    source = make_source(config)
    names = [dataset.window(index)[0] for index in range(len(dataset))]
    types = {name: draw_recipe(config.sim, source.scene_seed(name)).traffic.scene_type for name in set(names)}
    return [types[name] for name in names]


def sequence_scene_layouts(dataset) -> np.ndarray | None:
    """``(N,)`` str: the `dogm_jax.sim.traffic.SCENE_LAYOUTS` entry of every sequence of a split
    (`sequence_scene_types` grouped by `dogm_jax.sim.traffic.scene_layout`); None for recorded data."""
    from dogm_jax.sim.traffic import scene_layout

    types = sequence_scene_types(dataset)
    return None if types is None else np.asarray([scene_layout(t) for t in types])


def split_scenes(config: BuildConfig, source: SceneSource) -> dict[str, list[str]]:
    """Train / val [/ test] scene names (splits are by scene, never by window)."""
    names = list(source.scene_names())
    if config.source == "nuscenes":
        n = config.nuscenes
        named = [("train", n.train_split), ("val", n.val_split)] + ([("test", n.test_split)] if n.test_split else [])
        return {split: split_scene_names(name, names, n.splits_file or None) for split, name in named}
    ends = np.cumsum([config.num_train_scenes, config.num_val_scenes, config.num_test_scenes])
    splits = {"train": names[: ends[0]], "val": names[ends[0] : ends[1]], "test": names[ends[1] : ends[2]]}
    return {split: scenes for split, scenes in splits.items() if split != "test" or scenes}


def split_shards(config: BuildConfig, splits: dict[str, list[str]]) -> list[tuple[str, int, list[str]]]:
    """Every shard of a build, in order: ``(split, shard index, its scene names)``."""
    return [(split, i, names[first : first + config.scenes_per_shard])
            for split, names in splits.items() for i, first in enumerate(range(0, len(names), config.scenes_per_shard))]


def _shard_complete(path: pathlib.Path) -> dict | None:
    """The shard's meta if it is complete (meta present, every file there with its size), else None."""
    try:
        meta = json.loads((path / "meta.json").read_text())
        files = meta["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    for name, info in files.items():
        file = path / name
        if not file.is_file() or file.stat().st_size != info["bytes"]:
            return None
    return meta


def write_shard(directory: pathlib.Path, samples: list[dict], meta: dict, shapes: dict[str, tuple] | None = None) -> dict:
    """Write a shard atomically (temporary folder, then rename). Returns its meta with checksums.

    shapes: the per-sequence shape of each field (`schema.field_shapes`), checked before writing.
    A failed write (a full disk, say) removes the temporary folder and names the file.
    """
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.parent / f".tmp-{directory.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    files = {}
    path = tmp
    try:
        tmp.mkdir()
        for field, (dtype, _) in FIELDS.items():
            array = np.stack([s[field] for s in samples]).astype(dtype)
            if shapes is not None and array.shape[1:] != shapes[field]:
                raise ValueError(f"field {field} has shape {array.shape[1:]} per sequence, the schema says {shapes[field]}")
            path = tmp / f"{field}.npy"
            np.save(path, array)
            files[f"{field}.npy"] = {"sha256": file_sha256(path), "bytes": path.stat().st_size, "shape": list(array.shape)}
        meta = {**meta, "files": files}
        path = tmp / "meta.json"
        path.write_text(json.dumps(meta, indent=1, sort_keys=True))
    except OSError as error:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(f"writing {path} failed ({error.strerror or error}); nothing of shard {directory} was kept: "
                           "free some space and rerun (complete shards are kept)") from None
    if directory.exists():  # an incomplete shard from a killed build
        shutil.rmtree(directory)
    os.replace(tmp, directory)
    return meta


class _BuildLock:
    """A lock on a dataset folder's lock file ``name`` while it is built: exclusive, or ``shared``
    (the parts of one build share the folder lock). Released when the process ends, also when killed."""

    def __init__(self, root: pathlib.Path, name: str = ".build.lock", shared: bool = False):
        self.path, self.shared = root / name, shared

    def __enter__(self):
        self._file = open(self.path, "a+")
        try:
            fcntl.flock(self._file, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.seek(0)
            holder = self._file.read().strip() or "another process"
            self._file.close()
            raise DatasetError(f"{self.path.parent} is being built by another process ({holder}, lock {self.path}); "
                               "wait for it to finish or build into another folder") from None
        if not self.shared:  # (a shared holder must not overwrite the others' names)
            self._file.seek(0)
            self._file.truncate()
            self._file.write(f"PID {os.getpid()} on {socket.gethostname()}\n")
            self._file.flush()
        return self

    def __exit__(self, *exc):
        fcntl.flock(self._file, fcntl.LOCK_UN)
        self._file.close()


PARTS_FILE = ".build-parts.json"


def _claim_parts(root: pathlib.Path, process_count: int, digest: str):
    """Record that ``root`` is built in ``process_count`` parts (a build in another number of parts
    would assign other shards to its processes: refused while this one is unfinished)."""
    path = root / PARTS_FILE
    plan = {"process_count": process_count, "config_sha256": digest}
    try:
        recorded = json.loads(path.read_text())
    except FileNotFoundError:
        recorded = None
    except ValueError:
        recorded = {}
    if recorded is None or recorded.get("config_sha256") != digest:
        write_json_atomically(path, plan)
    elif recorded.get("process_count") != process_count:
        raise DatasetError(f"{root} is being built in {recorded.get('process_count')} parts ({path}); pass "
                           f"--process-count {recorded.get('process_count')}, or delete {path} if that build was abandoned")


def _write_manifest(path: pathlib.Path, manifest: dict):
    try:
        write_json_atomically(path, manifest, indent=1, sort_keys=True)
    except OSError as error:
        raise DatasetError(f"writing {path} failed ({error.strerror or error}); free some space and rerun "
                           "(complete shards are kept)") from None


def _refusal(reason: str, root: pathlib.Path) -> DatasetError:
    return DatasetError(f"{reason}; build into a new folder, or pass --force (force=True) to rebuild what differs in {root}")


def _mismatch(what: str, recorded: dict | None, config_json: dict) -> str:
    if not recorded:
        return f"{what} records no config (built by an older dogm_jax)"
    changes = config_differences(recorded, config_json)
    return f"{what} was built with another config ({'; '.join(changes[:6])}{' ...' if len(changes) > 6 else ''})"


def build_dataset(config: BuildConfig, root, progress: Callable[[str], None] = print,
                  max_new_shards: int | None = None, force: bool = False, workers: int = 1,
                  process_index: int = 0, process_count: int = 1) -> dict | None:
    """Build (or resume building) the dataset of ``config`` under ``root`` (or this process's part of it).

    Resuming reuses complete shards only if they record this config (its digest); a folder that
    holds shards or a manifest of another config is refused, naming what differs, unless
    ``force`` (those are then rebuilt). One build at a time holds the folder's lock (see the
    module docstring for builds in parts).

    Args:
      progress: called with one line per finished shard.
      max_new_shards: stop after writing this many new shards (without a manifest): a build can
        be done in parts; rerunning continues it.
      force: rebuild shards (and the manifest) of another config instead of refusing.
      workers: processes that build shards side by side (spawned, each with its own scene
        source; every window's keys and random draws come from its scene and window index, so
        the shards have the same bytes as a serial build's).
      process_index, process_count: build only shards ``process_index, process_index +
        process_count, ...`` of the shard list (one part of a build spread over machines that
        share ``root``); the part that completes the set writes the manifest.
    Returns:
      The manifest (also written to ``root/manifest.json``), or None if stopped early or if
      other parts' shards are still missing.
    """
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"build_dataset: workers must be an integer >= 1, got {workers!r}")
    if not (isinstance(process_count, int) and isinstance(process_index, int) and 0 <= process_index < process_count):
        raise ValueError(f"build_dataset: needs 0 <= process_index < process_count, got {process_index!r} of "
                         f"{process_count!r}")
    root = pathlib.Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if process_count == 1:
        with _BuildLock(root):
            return _build_locked(config, root, progress, max_new_shards, force, workers, 0, 1)
    with _BuildLock(root, shared=True), _BuildLock(root, f".build-part-{process_index}-of-{process_count}.lock"):
        return _build_locked(config, root, progress, max_new_shards, force, workers, process_index, process_count)


def merge_dataset(config: BuildConfig, root) -> dict:
    """Write the manifest of a dataset built in parts once every shard is complete (what the
    last part does by itself); `DatasetError` lists the shards still missing."""
    root = pathlib.Path(root)
    with _BuildLock(root):
        source = make_source(config)
        splits = split_scenes(config, source)
        digest = config_sha256(json.loads(config.to_json()))
        metas, missing = _complete_shards(config, root, split_shards(config, splits), digest, force=False)
        if missing:
            names = ", ".join(f"{split}/shard-{i:05d}" for split, i, _ in missing[:8])
            raise DatasetError(f"{root} cannot be merged: {len(missing)} shard(s) missing or incomplete ({names}"
                               f"{' ...' if len(missing) > 8 else ''}); build them (rerun the parts that own them)")
        return _write_dataset_manifest(config, root, splits, metas)


def _complete_shards(config: BuildConfig, root: pathlib.Path, shards, digest: str, force: bool, progress=None):
    """``(metas, missing)``: the metas of the complete shards of this config among ``shards``
    (keyed ``(split, index)``) and the ``(split, index, scenes)`` still to build. A complete shard
    of another config is refused unless ``force`` (then it is rebuilt)."""
    config_json = json.loads(config.to_json())
    metas, missing = {}, []
    for split, shard_index, group in shards:
        directory = root / split / f"shard-{shard_index:05d}"
        meta = _shard_complete(directory)
        if meta is not None and meta.get("config_sha256") != digest:
            if not force:
                raise _refusal(_mismatch(f"shard {directory}", meta.get("config"), config_json), root)
            meta = None  # rebuilt
        if meta is None:
            missing.append((split, shard_index, group))
        else:
            metas[split, shard_index] = meta
            if progress is not None:
                progress(f"[{split}] shard {shard_index} already complete: {meta['count']} sequences")
    return metas, missing


def _build_locked(config: BuildConfig, root: pathlib.Path, progress, max_new_shards, force, workers,
                  process_index: int, process_count: int) -> dict | None:
    config_json = json.loads(config.to_json())
    digest = config_sha256(config_json)
    manifest_path = root / "manifest.json"
    if manifest_path.exists():
        try:
            existing = json.loads(manifest_path.read_text())
            same = config_from_json(existing["config"]) == config  # (fields added since take their defaults)
        except (ValueError, KeyError, TypeError):
            existing, same = {}, False
        if not same:
            if not force:
                raise _refusal(_mismatch(f"{root}", existing.get("config") if isinstance(existing, dict) else None,
                                         config_json), root)
            manifest_path.unlink()
    source = make_source(config)
    splits = split_scenes(config, source)
    all_shards = split_shards(config, splits)
    mine = all_shards[process_index::process_count]
    if process_count > 1:
        _claim_parts(root, process_count, digest)
    # Half-written shards (and manifests) of a killed build: a part removes only its own shards'.
    stale = [*root.glob("*/.tmp-*"), *root.glob(".tmp-*")] if process_count == 1 else [
        path for split, i, _ in mine for path in (root / split).glob(f".tmp-shard-{i:05d}-*")]
    for path in stale:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    all_names = list(source.scene_names())
    metas, missing = _complete_shards(config, root, mine, digest, force, progress)
    todo = missing if max_new_shards is None else missing[:max_new_shards]
    jobs = [(split, i, group, [all_names.index(name) for name in group]) for split, i, group in todo]
    if workers > 1 and len(jobs) > 1:
        import concurrent.futures
        import multiprocessing

        # Spawned, not forked: a forked JAX (or libsumo) process is not safe to use.
        with concurrent.futures.ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"),
                                                    initializer=_worker_init, initargs=(config,)) as pool:
            futures = {pool.submit(_worker_build, root, *job): job for job in jobs}
            for future in concurrent.futures.as_completed(futures):
                split, i, group, _ = futures[future]
                metas[split, i] = meta = future.result()
                progress(f"[{split}] shard {i} written: {len(group)} scenes, {meta['count']} sequences")
    else:
        for split, i, group, indices in jobs:
            metas[split, i] = meta = build_shard(config, source, root, split, i, group, indices)
            progress(f"[{split}] shard {i} written: {len(group)} scenes, {meta['count']} sequences")
    if len(todo) < len(missing):
        return None
    if process_count > 1:  # the other parts' shards: complete, or the manifest waits for them
        others = [shard for shard in all_shards if shard not in mine]
        other_metas, others_missing = _complete_shards(config, root, others, digest, force=False)
        if others_missing:  # (the part that completes the set, or `merge_dataset`, writes it)
            return None
        metas.update(other_metas)
    return _write_dataset_manifest(config, root, splits, metas)


def _write_dataset_manifest(config: BuildConfig, root: pathlib.Path, splits: dict, metas: dict) -> dict:
    """Write ``root/manifest.json`` from every shard's meta (keyed ``(split, index)``) and return it."""
    config_json = json.loads(config.to_json())
    manifest = {"schema_version": SCHEMA_VERSION, "config": config_json,
                "fields": {k: {"dtype": d, "encoding": e} for k, (d, e) in FIELDS.items()},
                "network_grid": dataclasses.asdict(config.network_grid), "splits": {}}
    for split, names in splits.items():
        shards, total = [], WindowStats()
        for (shard_split, i), meta in sorted(metas.items(), key=lambda item: item[0][1]):
            if shard_split == split:
                total.add(WindowStats(**meta["stats"]))
                shards.append({"name": f"shard-{i:05d}", "count": meta["count"], "files": meta["files"]})
        manifest["splits"][split] = {"scenes": names, "sequences": total.sequences, "shards": shards,
                                     "stats": dataclasses.asdict(total), "summary": total.summary()}
    _write_manifest(root / "manifest.json", manifest)
    (root / PARTS_FILE).unlink(missing_ok=True)  # a finished build: any part count may rebuild or resume it
    return manifest


def build_shard(config: BuildConfig, source: SceneSource, root: pathlib.Path, split: str, shard_index: int,
                group: list[str], scene_indices: list[int]) -> dict:
    """Filter and write one shard: the windows of the scenes ``group`` (their indices in the
    source: the seeds of their windows). Returns the shard's meta."""
    config_json = json.loads(config.to_json())
    shapes = field_shapes(config.network_grid.rows, config.network_grid.cols, config.input_frames, config.num_targets,
                          config.max_vehicles)
    samples, stats, windows = [], WindowStats(), []
    for name, scene_index in zip(group, scene_indices):
        scene = materialize(source.load_scene(name))
        firsts = window_starts(len(scene), config)
        keys_rngs = [window_key_and_rng(config, scene_index, w) for w in range(len(firsts))]
        batch = config.filter_batch or (1 if jax.default_backend() == "cpu" else len(firsts))
        for b in range(0, len(firsts), batch):
            chunk = list(range(b, min(b + batch, len(firsts))))
            filtered = filter_windows(scene, [firsts[w] for w in chunk], config, [keys_rngs[w][0] for w in chunk])
            for w, result in zip(chunk, filtered):
                key, rng = keys_rngs[w]
                sample, window_stats = build_window(scene, firsts[w], config, key, rng, filtered=result)
                samples.append(sample)
                stats.add(window_stats)
                windows.append([name, firsts[w]])
    if not samples:
        raise ValueError(f"scenes {group} are too short for one window of {config.window_frames} frames")
    return write_shard(root / split / f"shard-{shard_index:05d}", samples,
                       {"count": len(samples), "scenes": group, "windows": windows, "stats": dataclasses.asdict(stats),
                        "config_sha256": config_sha256(config_json), "config": config_json}, shapes)


_WORKER: dict = {}  # a build worker's config and scene source (made once per process)


def _worker_init(config: BuildConfig):
    _WORKER["config"], _WORKER["source"] = config, make_source(config)


def _worker_build(root: pathlib.Path, split: str, shard_index: int, group: list[str], scene_indices: list[int]) -> dict:
    return build_shard(_WORKER["config"], _WORKER["source"], root, split, shard_index, group, scene_indices)
