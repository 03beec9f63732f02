"""Figures of a training run, drawn from its ``metrics.jsonl`` (the library writes only data).

    python -m experiments.plots --out out/train/quick     # (re)draw <out>/training_curves.png
"""

from __future__ import annotations

import argparse
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_metrics(workdir) -> list[dict]:
    """The records of ``<workdir>/metrics.jsonl`` (train log steps and validations)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def save_training_figure(workdir) -> pathlib.Path:
    """``training_curves.png``: training loss per log step and validation loss per epoch (left);
    validation IoU@0.5, PR-AUC and soft-IoU (means over the future steps) per epoch (right)."""
    workdir = pathlib.Path(workdir)
    records = read_metrics(workdir)
    train = [(r["step"], r["loss"]) for r in records if "loss" in r]
    val = [r for r in records if "val_loss" in r]
    fig, (losses, quality) = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        losses.plot(*zip(*train), label="train loss", linewidth=0.8)
    if val:
        losses.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", label="validation loss")
        for key, label in (("val_iou_mean", "IoU@0.5"), ("val_pr_auc_mean", "PR-AUC"), ("val_soft_iou_mean", "soft-IoU")):
            quality.plot([r["step"] for r in val], [r[key] for r in val], "o-", label=label)
    losses.set_xlabel("step")
    losses.set_ylabel("loss")
    losses.set_yscale("log")
    losses.legend()
    quality.set_xlabel("step")
    quality.set_ylabel("validation (mean over t+0.5 ... t+2.5 s)")
    quality.set_ylim(0, 1)
    quality.legend()
    fig.tight_layout()
    path = workdir / "training_curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.plots", description="Draw training_curves.png of a run.")
    parser.add_argument("--out", required=True, help="the run's work directory (holds metrics.jsonl)")
    print(save_training_figure(parser.parse_args(argv).out))


if __name__ == "__main__":
    main()
