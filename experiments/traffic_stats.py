"""Traffic statistics of built datasets, side by side (`dogm_jax.eval.traffic_stats`).

    python -m experiments.traffic_stats --dataset highway-env=out/datasets/quick --dataset sumo=out/datasets/quick-sumo [--split val] [--out FILE.md]

Each ``--dataset`` is ``NAME=FOLDER`` (or just a folder: its dataset name is used). Prints a
markdown table: share of perceived vehicles moving, perceived vehicles and moving-vehicle area
per window, ego and vehicle speed percentiles, windows with a slow ego and at junctions, and how
the future branches (straight / turn / lane change). ``--by-layout`` splits each simulated
dataset into its scenes at intersections and roundabouts and its highways and through roads
(`dogm_jax.sim.traffic.scene_layout`). ``--cues`` adds a second table: how far each input cue
alone (occupancy, occupancy on the drivable area, the annotation and the detector semantics)
tells the vehicles from the rest of the occupancy at the present frame
(`dogm_jax.eval.input_cues`), the evidence behind the study's claim 4.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from dogm_jax.data.build import sequence_scene_layouts
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.errors import ConfigError
from dogm_jax.eval import input_cues
from dogm_jax.eval.traffic_stats import dataset_step_s, markdown_table, traffic_statistics
from dogm_jax.sim.traffic import SCENE_LAYOUTS
from experiments import common


def named_split(spec: str, split: str) -> tuple[str, str, SequenceDataset]:
    """``NAME=FOLDER`` (or ``FOLDER``: the dataset's own name) -> ``(name, folder, that split)``."""
    name, _, folder = spec.rpartition("=") if "=" in spec else ("", "", spec)
    dataset = SequenceDataset(folder, split)
    return name or dataset.manifest["config"]["name"], folder, dataset


def summaries(datasets: list[str], split: str, by_layout: bool = False) -> dict[str, dict]:
    """``NAME=FOLDER`` (or ``FOLDER``) -> that split's `TrafficStats.summary`; with ``by_layout``
    one entry per `SCENE_LAYOUTS` entry (``NAME: LAYOUT``) instead."""
    found = {}
    for spec in datasets:
        name, folder, dataset = named_split(spec, split)
        step_s = dataset_step_s(dataset)
        if not by_layout:
            found[name] = traffic_statistics(dataset, step_s).summary()
            continue
        layouts = sequence_scene_layouts(dataset)
        if layouts is None:
            raise ConfigError(f"--by-layout: {folder} is a recorded dataset (no scene types); leave it out or drop --by-layout")
        for layout in SCENE_LAYOUTS:
            indices = [int(i) for i in np.flatnonzero(layouts == layout)]
            if indices:
                found[f"{name}: {layout}"] = traffic_statistics(dataset, step_s, indices).summary()
    return found


def cue_separations(datasets: list[str], split: str) -> dict[str, dict]:
    """``NAME=FOLDER`` (or ``FOLDER``) -> that split's `input_cues.cue_separation`."""
    return {name: input_cues.cue_separation(dataset) for name, _, dataset in (named_split(spec, split) for spec in datasets)}


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.traffic_stats", description=__doc__.replace("``", ""),
                                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", action="append", required=True, metavar="NAME=FOLDER", help="a built dataset (repeatable)")
    parser.add_argument("--split", default="val", help="which split (default: %(default)s)")
    parser.add_argument("--out", help="also write the table to this markdown file")
    parser.add_argument("--by-layout", action="store_true",
                        help="split simulated datasets into intersections / roundabouts and highways / through roads")
    parser.add_argument("--cues", action="store_true",
                        help="also tabulate how well each input cue alone separates vehicles from other occupancy")
    args = parser.parse_args(argv)
    table = markdown_table(summaries(args.dataset, args.split, args.by_layout))
    if args.cues:
        table += "\n\n" + input_cues.markdown_table(cue_separations(args.dataset, args.split))
    print(table)
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(table + "\n")
        print(f"wrote {args.out}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
