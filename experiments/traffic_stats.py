"""Traffic statistics of built datasets, side by side (`dogm_jax.eval.traffic_stats`).

    python -m experiments.traffic_stats --dataset highway-env=out/datasets/quick --dataset sumo=out/datasets/quick-sumo [--split val] [--out FILE.md]

Each ``--dataset`` is ``NAME=FOLDER`` (or just a folder: its dataset name is used). Prints a
markdown table: share of perceived vehicles moving, perceived vehicles and moving-vehicle area
per window, ego and vehicle speed percentiles, windows with a slow ego and at junctions.
"""

from __future__ import annotations

import argparse
import pathlib

from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval.traffic_stats import dataset_step_s, markdown_table, traffic_statistics
from experiments import common


def summaries(datasets: list[str], split: str) -> dict[str, dict]:
    """``NAME=FOLDER`` (or ``FOLDER``) -> that split's `TrafficStats.summary`."""
    found = {}
    for spec in datasets:
        name, _, folder = spec.rpartition("=") if "=" in spec else ("", "", spec)
        dataset = SequenceDataset(folder, split)
        found[name or dataset.manifest["config"]["name"]] = traffic_statistics(dataset, dataset_step_s(dataset)).summary()
    return found


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.traffic_stats", description=__doc__.replace("``", ""),
                                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", action="append", required=True, metavar="NAME=FOLDER", help="a built dataset (repeatable)")
    parser.add_argument("--split", default="val", help="which split (default: %(default)s)")
    parser.add_argument("--out", help="also write the table to this markdown file")
    args = parser.parse_args(argv)
    table = markdown_table(summaries(args.dataset, args.split))
    print(table)
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(table + "\n")
        print(f"wrote {args.out}")


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
