"""The on-disk dataset schema, shared by the builder (`dogm_jax.data.build`) and the loader
(`dogm_jax.data.loader`): the stored fields with their dtypes and encodings, the schema version,
the semantic sources and target variants, and the file checksum both sides compute.

Shapes per sequence are in `dogm_jax.data.build`'s module docstring (``h x w`` = the network grid).
"""

from __future__ import annotations

import hashlib
import pathlib

SCHEMA_VERSION = 1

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
}
SEMANTIC_SOURCES = ("annotations", "detector")  # index 0 / 1 of the stored ``semantics`` field
TARGETS = ("perceived", "all")  # the ``target_perceived`` / ``target_all`` fields


def file_sha256(path: pathlib.Path) -> str:
    """SHA-256 hex digest of a file (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
