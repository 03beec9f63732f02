"""The paper's Fig. 4 (qualitative examples): inputs, ground truth and forecasts (mean and
sampled futures) per sequence.

    python -m experiments.figures --config experiments/configs/quick.py [--sequences 0 5] [--samples 3]

Uses the forecaster trained on all annotated vehicles (variant ``ours_all``, shared with
`experiments.compare_ogm`; trained first if missing). Writes ``<out>/figures/fig4_seq<N>.png``
for each sequence N of the split the tables report on (test where the dataset has one; see
`dogm_jax.viz.save_forecast_figure`).
"""

from __future__ import annotations

import pathlib

import jax
import numpy as np
from flax import nnx

from dogm_jax import viz
from dogm_jax.data.loader import SequenceDataset, decode
from dogm_jax.errors import ConfigError
from dogm_jax.models.forecaster import sample_futures
from experiments import common


def busiest_sequences(val: SequenceDataset, count: int) -> list[int]:
    """The sequences of a split with the most perceived dynamic vehicles (the interesting ones)."""
    flags = (val.raw(i, fields=("vehicle_dynamic", "vehicle_perceived")) for i in range(len(val)))
    dynamic = [int(np.sum(f["vehicle_dynamic"] & f["vehicle_perceived"])) for f in flags]
    return [int(i) for i in np.argsort(dynamic, kind="stable")[::-1][:count]]


def run(setup: common.Setup, sequences=None, samples: int = 3, seed: int = 0, log=print) -> list[pathlib.Path]:
    common.ensure_dataset(setup, log)
    val = common.report_split(setup)
    trained = common.train_or_restore(setup, "ours_all", log)
    model = nnx.merge(trained.graphdef, trained.state.params)
    out = setup.out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in sequences if sequences is not None else busiest_sequences(val, 2):
        if not 0 <= index < len(val):
            raise ConfigError(f"--sequences: {index} is not a {val.split} sequence (0 ... {len(val) - 1})")
        sample = decode(val.raw(index), trained.config.train.semantic_source, trained.config.train.target)
        x, map_image = sample["x"][None], sample["map"][None]
        mean = jax.nn.sigmoid(model(x, map_image, mode="mean")["logits"])[0]
        futures = sample_futures(model, x, map_image, jax.random.key(seed + index), samples)[:, 0]
        name, first = val.window(index)
        path = out / f"fig4_seq{index}.png"
        if common.is_primary():
            viz.save_forecast_figure(path, val.network_grid, sample, mean, list(futures),
                                     title=f"{val.split} sequence {index} ({name}, frames {first}-{first + 9}); "
                                           f"model {trained.checkpoint}")
        paths.append(path)
    return paths


def main(argv=None):
    parser = common.experiment_parser("experiments.figures", __doc__)
    parser.add_argument("--sequences", type=int, nargs="+", default=None, help="default: the two busiest")
    parser.add_argument("--samples", type=int, default=3, help="sampled futures per sequence")
    args = parser.parse_args(argv)
    if args.samples < 0:
        raise ConfigError("--samples must be >= 0")
    setup = common.setup_from_args(args)
    for path in run(setup, args.sequences, args.samples):
        print(path)


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
