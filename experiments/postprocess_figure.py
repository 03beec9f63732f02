"""The paper's Fig. 5: an OGM forecast post-processed into a vehicle forecast, rule by rule.

    python -m experiments.postprocess_figure --config experiments/configs/quick.py [--method persistence] [--sequence N] [--step 5]

For one sequence of the split the tables report on (default: the one with the most perceived
dynamic vehicles) and one future step (1 ... 5 = t+0.5 ... t+2.5 s): the OGM method's forecast
occupancy, the three masks of `dogm_jax.eval.postprocess` (drivable area, not another category,
within 2 m of an annotated vehicle), what is kept, and the ground truth. ``--method``: one of
the OGM methods of Table I (``persistence``, the default, needs no training; a learned one is
trained first if missing). Writes ``<out>/figures/fig5_postprocess_seq<N>.png``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dogm_jax import viz
from dogm_jax.errors import ConfigError
from dogm_jax.eval.postprocess import vehicle_rules
from dogm_jax.models.ogm import KINDS as OGM_KINDS
from dogm_jax.train.predict import make_eval_fn
from experiments import common, figures

METHODS = ("persistence", *OGM_KINDS)


def forecast_dogm(setup: common.Setup, method: str, batch: dict, log=print):
    """``(1, 5, H, W, 3)`` the method's DOGM forecast of a one-sequence batch."""
    if method == "persistence":
        return jnp.repeat(jnp.asarray(batch["x"][:, -1, ..., :3])[:, None], 5, axis=1)
    trained = common.train_or_restore(setup, method, log)
    keys = ("x", "future_dogm", "index")
    probabilities, _ = make_eval_fn(trained.graphdef, trained.config.model)(trained.state, {k: batch[k] for k in keys})
    return probabilities


def run(setup: common.Setup, method: str = "persistence", sequence: int | None = None, step: int = 5, log=print):
    if method not in METHODS:
        raise ConfigError(f"--method must be one of {METHODS}, got {method!r}")
    if not 1 <= step <= 5:
        raise ConfigError(f"--step must be 1 ... 5 (t+0.5 ... t+2.5 s), got {step}")
    common.ensure_dataset(setup, log)
    split = common.report_split(setup)
    index = figures.busiest_sequences(split, 1)[0] if sequence is None else sequence
    if not 0 <= index < len(split):
        raise ConfigError(f"--sequence: {index} is not a {split.split} sequence (0 ... {len(split) - 1})")
    batch = next(split.batches(1, shuffle=False, drop_remainder=False, target="all", skip=index))
    dogm = np.asarray(forecast_dogm(setup, method, batch, log))
    grid = split.network_grid
    rules = vehicle_rules(batch["drivable"], batch["other"][:, 1:], batch["target_all"][:, 1:], grid.resolution_m)
    k = step - 1
    occupied = np.clip(dogm[0, k, ..., 1] + dogm[0, k, ..., 2], 0.0, 1.0)
    keep = np.asarray(rules["drivable"] & rules["not_other"] & rules["near_vehicle"])[0, k]
    out = setup.out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"fig5_postprocess_seq{index}.png"
    if common.is_primary():
        viz.save_postprocess_figure(path, grid, occupied, {name: np.asarray(mask)[0, k] for name, mask in rules.items()},
                                    np.where(keep, occupied, 0.0), np.asarray(batch["y"])[0, step].reshape(occupied.shape),
                                    title=f"Fig. 5: {method} at t+{0.5 * step:.1f} s, {split.split} sequence {index}")
    return path


def main(argv=None):
    parser = common.experiment_parser("experiments.postprocess_figure", __doc__)
    parser.add_argument("--method", default="persistence", choices=METHODS)
    parser.add_argument("--sequence", type=int, default=None, help="default: the busiest")
    parser.add_argument("--step", type=int, default=5, help="future step 1 ... 5 (default: 5, t+2.5 s)")
    args = parser.parse_args(argv)
    print(run(common.setup_from_args(args), args.method, args.sequence, args.step))


def cli():
    common.run_cli(main)


if __name__ == "__main__":
    cli()
