"""Reading a built dataset: random access, deterministic shuffled batches, prefetch, host slices.

    ds = SequenceDataset("out/datasets/quick", "train")
    for batch in ds.batches(batch_size=4, seed=0, epoch=e):
        batch["x"]      # (B, 10, h, w, 4) float32: DOGM [unknown, dynamic, static] + semantics
        batch["map"]    # (B, h, w, 3) float32
        batch["y"]      # (B, 6, h, w, 1) float32 vehicle targets

Shards are memory-mapped, and each is checked against the manifest's SHA-256 the first time it
is opened (``verify=True``), so a corrupt or truncated file fails with its name instead of
feeding garbage to training. For multi-host data parallelism pass ``process_index`` and
``process_count`` (``jax.process_index()``, ``jax.process_count()``): each process reads its own
rows of every global batch of the same epoch permutation (`SequenceDataset.batches`).
"""

from __future__ import annotations

import json
import pathlib
import queue
import threading

import numpy as np

from dogm_jax import geometry
from dogm_jax.data import raster
from dogm_jax.data.schema import (
    FIELDS,
    SCHEMA_VERSION,
    SEMANTIC_SOURCES,
    SPLIT_NAME,
    TARGETS,
    DatasetError,
    config_sha256,
    field_shapes,
    file_sha256,
)
from dogm_jax.errors import ConfigError
from dogm_jax.grid import GridSpec


def _rebuild_hint(root) -> str:
    return (f"rebuild it: python -m experiments.make_dataset --config <its config> --out {root} "
            "(complete shards of the same config are kept; delete a corrupt shard's folder first; add --force for a "
            "dataset of an older dogm_jax or another config)")


class SequenceDataset:
    """One split of a dataset written by `dogm_jax.data.build.build_dataset`."""

    def __init__(self, root, split: str = "train", verify: bool = True):
        self.root = pathlib.Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.is_file():
            raise DatasetError(f"{manifest_path} not found: no complete dataset at {self.root}; {_rebuild_hint(self.root)}")
        try:
            manifest = json.loads(manifest_path.read_text())
        except ValueError as error:
            raise DatasetError(f"{manifest_path} is not valid JSON ({error}); {_rebuild_hint(self.root)}") from None
        self.manifest = self._check_manifest(manifest_path, manifest, split)
        self.split = split
        self.verify = verify
        self.shards = self.manifest["splits"][split]["shards"]
        self._offsets = np.cumsum([0] + [s["count"] for s in self.shards])
        self._open: dict[int, dict[str, np.ndarray]] = {}
        self._metas: dict[int, dict] = {}  # each shard's meta.json, read once
        self._lock = threading.Lock()

    def _check_manifest(self, path, manifest, split: str) -> dict:
        """The manifest, checked for what the loader relies on (names the first problem)."""
        hint = _rebuild_hint(self.root)
        if not isinstance(manifest, dict) or not isinstance(manifest.get("splits"), dict):
            raise DatasetError(f"{path} is not a dataset manifest (a JSON object with schema_version, config and "
                               f"splits); {hint}")
        version = manifest.get("schema_version")
        if version != SCHEMA_VERSION or not isinstance(version, int):
            raise DatasetError(f"{path} has schema version {version!r} ({type(version).__name__}), this dogm_jax reads "
                               f"version {SCHEMA_VERSION} (int); {hint}")
        if split not in manifest["splits"]:
            raise DatasetError(f"{self.root} has no split {split!r}; it has {sorted(manifest['splits'])}")
        try:
            config, info = manifest["config"], manifest["splits"][split]
            shards, grid = info["shards"], GridSpec(**manifest["network_grid"])
            self._shapes = field_shapes(grid.rows, grid.cols, config["input_frames"], config["num_targets"],
                                        config["max_vehicles"])
            self._config_sha256 = config_sha256(config)
            expected_count = int(info["sequences"])
        except (KeyError, TypeError, ValueError) as error:
            raise DatasetError(f"{path} lacks or garbles {error} (split {split!r}); {hint}") from None
        if not SPLIT_NAME.fullmatch(split):
            raise DatasetError(f"{path}: split name {split!r} is not a plain name; {hint}")
        names = [s.get("name") for s in shards]
        if names != [f"shard-{i:05d}" for i in range(len(shards))]:
            raise DatasetError(f"{path}: split {split!r} lists shards {names}, expected shard-00000 ... "
                               f"shard-{len(shards) - 1:05d} in order (a shard left out drops its data); {hint}")
        if sum(int(s["count"]) for s in shards) != expected_count:
            raise DatasetError(f"{path}: split {split!r} has {expected_count} sequences but its shards hold "
                               f"{sum(int(s['count']) for s in shards)}; {hint}")
        return manifest

    def check_all(self) -> None:
        """Open (and, with ``verify=True``, checksum) every shard now: a damaged split fails before
        training starts rather than when it is first read."""
        for index in range(len(self.shards)):
            self._shard(index)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def network_grid(self) -> GridSpec:
        """The grid of the stored arrays (the filter grid's extent at the network resolution)."""
        return GridSpec(**self.manifest["network_grid"])

    @property
    def summary(self) -> dict:
        return self.manifest["splits"][self.split]["summary"]

    def _shard(self, index: int) -> dict[str, np.ndarray]:
        with self._lock:
            if index not in self._open:
                self._open[index] = self._load_shard(index)
            return self._open[index]

    def _load_shard(self, index: int) -> dict[str, np.ndarray]:
        shard = self.shards[index]
        directory = self.root / self.split / shard["name"]
        arrays = {}
        for field in FIELDS:
            path = directory / f"{field}.npy"
            expected = shard["files"].get(f"{field}.npy")
            if expected is None:
                raise DatasetError(f"the manifest lists no {field}.npy for {directory}; {_rebuild_hint(self.root)}")
            if not path.is_file():
                raise DatasetError(f"{path} is missing; {_rebuild_hint(self.root)}")
            if path.stat().st_size != expected["bytes"]:
                raise DatasetError(f"{path} has {path.stat().st_size} bytes, the manifest says {expected['bytes']} "
                                   f"(truncated or replaced); {_rebuild_hint(self.root)}")
            if self.verify:
                if file_sha256(path) != expected["sha256"]:
                    raise DatasetError(f"{path} is corrupt (SHA-256 differs from the manifest); {_rebuild_hint(self.root)}")
            try:
                arrays[field] = np.load(path, mmap_mode="r")
            except ValueError as error:
                raise DatasetError(f"{path} is not a readable .npy file ({error}); {_rebuild_hint(self.root)}") from None
            if list(arrays[field].shape) != expected["shape"]:
                raise DatasetError(f"{path} has shape {arrays[field].shape}, the manifest says {expected['shape']}; "
                                   f"{_rebuild_hint(self.root)}")
            wanted = (int(shard["count"]), *self._shapes[field])
            if arrays[field].dtype != np.dtype(FIELDS[field][0]) or arrays[field].shape != wanted:
                raise DatasetError(f"{path} holds {arrays[field].dtype} {arrays[field].shape}, the schema says "
                                   f"{FIELDS[field][0]} {wanted}; {_rebuild_hint(self.root)}")
        # The shard's own record of the config that made it: a manifest rewritten over shards of
        # another build does not hide them.
        recorded = self._meta(index).get("config_sha256")
        if recorded != self._config_sha256:
            raise DatasetError(f"{directory} was built with another config than the manifest's (config digest "
                               f"{recorded} vs {self._config_sha256}): the dataset mixes builds; {_rebuild_hint(self.root)}")
        return arrays

    def _locate(self, index: int) -> tuple[int, int]:
        """``(shard, position in the shard)`` of sequence ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"sequence {index} out of range for {len(self)} sequences")
        shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return shard, int(index - self._offsets[shard])

    def raw(self, index: int, fields=None) -> dict[str, np.ndarray]:
        """Sequence ``index`` as stored (uint8 encodings, see `dogm_jax.data.schema.FIELDS`); only
        ``fields`` (names) if given, so that scanning a split for a flag reads just that flag."""
        shard, position = self._locate(index)
        arrays = self._shard(shard)
        return {field: np.asarray(arrays[field][position]) for field in (fields or arrays)}

    def window(self, index: int) -> tuple[str, int]:
        """``(scene name, first input frame)`` of sequence ``index`` (from its shard's meta.json)."""
        shard, position = self._locate(index)
        with self._lock:
            name, first = self._meta(shard)["windows"][position]
        return str(name), int(first)

    def _meta(self, shard: int) -> dict:
        """The shard's meta.json (window list, config digest); the caller holds ``self._lock``."""
        if shard not in self._metas:
            path = self.root / self.split / self.shards[shard]["name"] / "meta.json"
            try:
                meta = json.loads(path.read_text())
                meta["windows"]
            except (OSError, ValueError, KeyError, TypeError) as error:
                raise DatasetError(f"{path} is missing or has no window list ({error}); "
                                   f"{_rebuild_hint(self.root)}") from None
            self._metas[shard] = meta
        return self._metas[shard]

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        return decode(self.raw(index))

    def batches(self, batch_size: int, seed: int = 0, epoch: int = 0, shuffle: bool = True,
                drop_remainder: bool = True, process_index: int = 0, process_count: int = 1,
                prefetch: int = 2, semantic_source: str = "annotations", target: str = "perceived", skip: int = 0,
                mirror: bool = False):
        """Iterate over batches of decoded sequences (see `decode`), stacked on a leading axis,
        plus ``index`` ``(B,)``: the sequences' positions in the split.

        The order is a permutation drawn from ``(seed, epoch)`` (identity if not ``shuffle``),
        cut into global batches of ``batch_size * process_count`` sequences; process ``p`` of
        ``n`` takes rows ``p * batch_size ... (p + 1) * batch_size - 1`` of each (``batch_size`` is
        the per-process size). The global batch is then the same, in the same order, whatever the
        number of processes: stacked in process order it is the one-process batch of
        ``batch_size * n``, so the training step sees the same rows on the same devices.
        ``drop_remainder`` (global batches) keeps every process at the same number of batches; without
        it the last global batch is split as far as it goes. ``prefetch`` batches are prepared by a
        background thread. ``skip`` drops the first batches of the epoch without reading them (a
        resumed run continues mid-epoch). ``mirror`` (training augmentation): each sequence is
        mirrored left-right (`mirror_sample`) with probability 1/2, drawn per sequence from
        ``(seed, epoch)``, so the choice does not depend on the batching or the process count.
        """
        if batch_size < 1 or process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(f"batches needs batch_size >= 1 and 0 <= process_index < process_count, got "
                             f"{batch_size}, {process_index}, {process_count}")
        order = np.random.default_rng([seed, epoch]).permutation(len(self)) if shuffle else np.arange(len(self))
        global_size = batch_size * process_count
        stop = (len(order) // global_size) * global_size if drop_remainder else len(order)
        mine = slice(process_index * batch_size, (process_index + 1) * batch_size)
        chunks = [order[i : i + global_size][mine] for i in range(0, stop, global_size)][skip:]
        chunks = [chunk for chunk in chunks if len(chunk)]
        if mirror:
            check_mirrorable(self.network_grid)
        mirrored = np.random.default_rng([seed, epoch, 1]).random(len(self)) < 0.5 if mirror else np.zeros(len(self), bool)

        def make(chunk):
            items = [decode(self.raw(int(i)), semantic_source, target) for i in chunk]
            items = [mirror_sample(item) if mirrored[i] else item for i, item in zip(chunk, items)]
            batch = {key: np.stack([item[key] for item in items]) for key in items[0]}
            batch["index"] = np.asarray(chunk, np.int64)  # positions in this split
            return batch

        if prefetch <= 0:
            yield from (make(c) for c in chunks)
            return
        buffer: queue.Queue = queue.Queue(maxsize=prefetch)
        done = object()

        def worker():
            try:
                for chunk in chunks:
                    buffer.put(make(chunk))
                buffer.put(done)
            except BaseException as error:  # surfaced in the consumer
                buffer.put(error)

        threading.Thread(target=worker, daemon=True).start()
        while True:
            item = buffer.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item


def decode(raw: dict[str, np.ndarray], semantic_source: str = "annotations", target: str = "perceived") -> dict:
    """Model-ready float32 arrays from a stored sequence.

    Returns a dict with ``x`` (10, h, w, 4) = DOGM + the semantics of ``semantic_source``
    ("annotations" or "detector"); ``map`` (h, w, 3); ``y`` (6, h, w, 1) = the ``target``
    variant ("perceived" or "all"); ``future_dogm`` (5, h, w, 3); ``drivable`` (h, w),
    ``other`` (6, h, w) and ``target_all`` (6, h, w) float32 0/1 (every annotated vehicle: the
    OGM post-processing needs it whatever the target); and the ``vehicle_*`` fields as stored.
    """
    if semantic_source not in SEMANTIC_SOURCES:
        raise ValueError(f"semantic_source must be one of {SEMANTIC_SOURCES}, got {semantic_source!r}")
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    scale = np.float32(1.0 / 255.0)
    dogm = raw["dogm"].astype(np.float32) * scale
    labels = raw["semantics"][SEMANTIC_SOURCES.index(semantic_source)].astype(np.float32) * scale
    return {
        "x": np.concatenate([dogm, labels[..., None]], axis=-1),
        "map": raw["map"].astype(np.float32) * scale,
        "y": raw[f"target_{target}"][..., None].astype(np.float32),
        "future_dogm": raw["future_dogm"].astype(np.float32) * scale,
        "drivable": raw["drivable"].astype(np.float32),
        "other": raw["other"].astype(np.float32),
        "target_all": raw["target_all"].astype(np.float32),
        "vehicle_id": raw["vehicle_id"],
        "vehicle_box": raw["vehicle_box"],
        "vehicle_present": raw["vehicle_present"],
        "vehicle_perceived": raw["vehicle_perceived"],
        "vehicle_dynamic": raw["vehicle_dynamic"],
        "ego_box": raw["ego_box"],
        "at_junction": raw["at_junction"],
    }


# The decoded fields' column (grid y) axis; the rest are per-vehicle / per-sequence values.
_COLUMN_AXIS = {"x": 2, "map": 1, "y": 2, "future_dogm": 2, "drivable": 1, "other": 2, "target_all": 2}
_BOX_FIELDS = ("vehicle_box", "ego_box")  # (..., 6) boxes (cx, cy, yaw, length, width, height)


def check_mirrorable(grid: GridSpec) -> None:
    """A left-right mirror maps the grid onto itself only if it is symmetric about the heading axis."""
    if grid.y_min_m != -grid.y_max_m:
        raise ConfigError(f"mirroring needs a grid symmetric about the heading axis (y_min_m = -y_max_m), got "
                          f"y in ({grid.y_min_m}, {grid.y_max_m}]; set train.augment_mirror=false for this dataset")


def mirror_sample(sample: dict) -> dict:
    """A decoded sequence (`decode`) mirrored left-right about the grid frame's heading axis
    (y -> -y): every grid's columns reversed, the map's lane directions negated
    (`raster.mirrored_direction_code`), boxes at (cx, -cy) with yaw -yaw. The mirrored world
    drives on the other side of the road: a plausible scene for a forecaster, as right- and
    left-hand traffic both are (nuScenes records both). Needs a grid symmetric about the heading
    axis (`check_mirrorable`); the result is a new dict, the input is not changed.
    """
    out = dict(sample)
    for key, axis in _COLUMN_AXIS.items():
        out[key] = np.flip(sample[key], axis=axis).copy()
    out["map"][..., 2] = raster.mirrored_direction_code(out["map"][..., 2])
    for key in _BOX_FIELDS:
        boxes = np.array(sample[key], copy=True)
        boxes[..., 1], boxes[..., 2] = -boxes[..., 1], -boxes[..., 2]
        out[key] = boxes
    return out


def vehicle_masks(sample: dict, grid: GridSpec) -> np.ndarray:
    """Per-vehicle masks ``(V, T, h, w)`` bool at the target times, from a sequence's stored boxes.

    V counts the sequence's real vehicles (``vehicle_id >= 0``), in slot order; a vehicle absent
    at a target time has an empty mask there. ``grid``: `SequenceDataset.network_grid`.
    """
    count = int(np.sum(np.asarray(sample["vehicle_id"]) >= 0))
    boxes, present = np.asarray(sample["vehicle_box"]), np.asarray(sample["vehicle_present"])
    masks = np.zeros((count, boxes.shape[1]) + grid.shape, bool)
    for v in range(count):
        for t in range(boxes.shape[1]):
            if present[v, t]:
                masks[v, t] = geometry.boxes_mask(grid, boxes[v, t][None])
    return masks
