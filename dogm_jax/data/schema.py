"""The on-disk dataset schema, shared by the builder (`dogm_jax.data.build`) and the loader
(`dogm_jax.data.loader`): the stored fields with their dtypes and encodings, the schema version,
the semantic sources and target variants, and the file checksum both sides compute.

Shapes per sequence are in `dogm_jax.data.build`'s module docstring (``h x w`` = the network grid).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import re
import socket

from dogm_jax.errors import DogmError

SCHEMA_VERSION = 3  # 2: shards record the digest of the config that built them; 3: ego_box, at_junction

# name -> (dtype, encoding). Probabilities are stored as uint8 round(p * 255); binary masks as uint8 0/1.
FIELDS = {
    "dogm": ("uint8", "p*255"),
    "semantics": ("uint8", "p*255"),
    "map": ("uint8", "p*255"),
    "target_perceived": ("uint8", "0/1"),
    "target_all": ("uint8", "0/1"),
    "future_dogm": ("uint8", "p*255"),
    "drivable": ("uint8", "0/1"),
    "other": ("uint8", "0/1"),
    "vehicle_id": ("int64", "instance id, -1 = padding"),
    "vehicle_box": ("float32", "(cx, cy, yaw, length, width, height) grid frame per target time"),
    "vehicle_present": ("uint8", "0/1 per target time"),
    "vehicle_perceived": ("uint8", "0/1"),
    "vehicle_dynamic": ("uint8", "0/1 moving at the present frame"),
    "ego_box": ("float32", "(cx, cy, yaw, length, width, height) grid frame per target time"),
    "at_junction": ("uint8", "0/1 lanes of crossing directions near the ego at the present frame"),
}
# Split names a manifest may use (nothing that reaches outside the dataset folder); shard names
# must be shard-00000, shard-00001, ... in order.
SPLIT_NAME = re.compile(r"[A-Za-z0-9_-]+")
SEMANTIC_SOURCES = ("annotations", "detector")  # index 0 / 1 of the stored ``semantics`` field
TARGETS = ("perceived", "all")  # the ``target_perceived`` / ``target_all`` fields


def file_sha256(path: pathlib.Path) -> str:
    """SHA-256 hex digest of a file (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_json_atomically(path: pathlib.Path, data, **dumps_options):
    """Write ``data`` as JSON to ``path`` through a temporary file in the same folder and a rename,
    so a reader never sees a half-written file; on failure the temporary file is removed and the
    `OSError` re-raised."""
    path = pathlib.Path(path)
    # (unique per process and machine: parts of a build on several machines may write the same file)
    tmp = path.parent / f".tmp-{path.name}-{socket.gethostname()}-{os.getpid()}"
    try:
        tmp.write_text(json.dumps(data, **dumps_options))
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


class DatasetError(DogmError):
    """A dataset on disk is missing, corrupt, mixed or of another schema (the message names the fix)."""


def field_shapes(rows: int, cols: int, input_frames: int, num_targets: int, max_vehicles: int) -> dict[str, tuple]:
    """Per-sequence shape of every field (the arrays of a shard have one more, leading, axis)."""
    h, w, t, n, v = rows, cols, input_frames, num_targets, max_vehicles
    return {
        "dogm": (t, h, w, 3), "semantics": (len(SEMANTIC_SOURCES), t, h, w), "map": (h, w, 3),
        "target_perceived": (n, h, w), "target_all": (n, h, w), "future_dogm": (n - 1, h, w, 3), "drivable": (h, w),
        "other": (n, h, w), "vehicle_id": (v,), "vehicle_box": (v, n, 6), "vehicle_present": (v, n),
        "vehicle_perceived": (v,), "vehicle_dynamic": (v,), "ego_box": (n, 6), "at_junction": (1,),
    }


def config_sha256(config_json: dict) -> str:
    """The digest a shard records of the `BuildConfig` (as JSON) that made it."""
    return hashlib.sha256(json.dumps(config_json, sort_keys=True).encode()).hexdigest()


def config_differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``["seed: 7 -> 8", ...]``: the leaves in which two config JSONs differ."""
    changes = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            changes += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            changes.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return changes
