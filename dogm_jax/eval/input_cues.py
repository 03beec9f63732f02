"""How far each input cue alone tells a dataset's vehicles from the rest of its occupancy.

The paper's claim 4 (semantics help most) rests on the DOGM holding much occupancy that is not a
vehicle and that only the semantic labels single out. Whether a dataset is like that can be read
from its stored fields, at each sequence's present frame (the last input DOGM):

- the occupied cells: S + D > 0.5 in the input DOGM (`OCCUPIED`); every cue below marks a subset;
- the vehicle cells: the occupied cells inside the box at t of a vehicle stored with the sequence
  (``vehicle_box`` at the first target time; the ego is not one of them);
- the cues (`CUES`): every occupied cell; the occupied cells on the drivable area (what the map
  raster can tell, ``drivable``); the occupied cells with a vehicle label from the annotation
  semantics and from the simulated detector's (``semantics`` sources 0 and 1), any label or a
  label above 0.5 (a network cell's label is the labelled share of the filter cells in it).

Each cue is scored as a detector of the vehicle cells among the occupied ones: precision (of the
cells it marks, the share that are vehicle), recall (of the vehicle cells, the share it marks).
Where "occupied on the drivable area" already has a precision near the semantics', the map
separates vehicles from clutter as well as the labels do, and semantics can add little to a
network that also has the map.
"""

from __future__ import annotations

import numpy as np

from dogm_jax import geometry

OCCUPIED = 0.5
CUES = ("occupied", "occupied on the drivable area", "annotation semantics, any label", "annotation semantics, label > 0.5",
        "detector semantics, any label", "detector semantics, label > 0.5")
CUE_FIELDS = ("dogm", "semantics", "drivable", "vehicle_id", "vehicle_box", "vehicle_present")


def cue_counts(raw: dict, grid) -> np.ndarray:
    """``(len(CUES), 3)`` int64 cell counts of one stored sequence (`CUE_FIELDS`, as stored):
    per cue, its (vehicle cells marked, other cells marked, vehicle cells missed).

    grid: the dataset's `SequenceDataset.network_grid`.
    """
    now = np.asarray(raw["dogm"][-1], np.float32) / 255.0  # (h, w, 3) [unknown, dynamic, static]
    occupied = now[..., 1] + now[..., 2] > OCCUPIED
    # The boxes at t (target time 0) of the real vehicles present then.
    at_t = (np.asarray(raw["vehicle_id"]) >= 0) & (np.asarray(raw["vehicle_present"])[:, 0] == 1)
    vehicle = occupied & geometry.boxes_mask(grid, np.asarray(raw["vehicle_box"])[at_t, 0])
    # A network cell's label is the share of its filter cells labelled (area-resized), and a car's
    # visible face fills only part of the cells it touches: any label, and a majority label.
    label = np.asarray(raw["semantics"][:, -1])  # (2, h, w) uint8: annotations, detector
    any_label, majority = label > 0, label / 255.0 > 0.5
    marks = (occupied, occupied & (np.asarray(raw["drivable"]) > 0), occupied & any_label[0], occupied & majority[0],
             occupied & any_label[1], occupied & majority[1])
    return np.array([[np.sum(m & vehicle), np.sum(m & ~vehicle), np.sum(vehicle & ~m)] for m in marks], np.int64)


def cue_separation(dataset, indices=None) -> dict[str, dict[str, float]]:
    """Summed over the sequences ``indices`` (default: all) of a `SequenceDataset` split: per cue,
    ``{"precision", "recall", "vehicle_cells", "other_cells"}`` (the marked cells' counts)."""
    grid = dataset.network_grid
    total = np.zeros((len(CUES), 3), np.int64)
    for index in range(len(dataset)) if indices is None else indices:
        total += cue_counts(dataset.raw(index, fields=CUE_FIELDS), grid)
    result = {}
    for name, (hit, other, missed) in zip(CUES, total):
        result[name] = {"precision": hit / max(hit + other, 1), "recall": hit / max(hit + missed, 1),
                        "vehicle_cells": int(hit), "other_cells": int(other)}
    return result


def markdown_table(separations: dict[str, dict[str, dict[str, float]]]) -> str:
    """Datasets side by side: a row per (dataset, cue), `cue_separation`'s figures."""
    lines = ["| dataset | cue | precision | recall | vehicle cells | other cells |", "|---|---|---:|---:|---:|---:|"]
    for dataset, cues in separations.items():
        for cue, s in cues.items():
            lines.append(f"| {dataset} | {cue} | {s['precision']:.3f} | {s['recall']:.3f} | {s['vehicle_cells']} | {s['other_cells']} |")
    return "\n".join(lines)
