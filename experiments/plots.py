"""Figures of a training run, drawn from its ``metrics.jsonl`` (the library writes only data).

    python -m experiments.plots --out out/train/quick     # (re)draw <out>/training_curves.png
"""

from __future__ import annotations

import argparse
import json
import pathlib

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_metrics(workdir) -> list[dict]:
    """The records of ``<workdir>/metrics.jsonl`` (train log steps and validations)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def save_retention_curve(path, curves: dict, title: str):
    """The paper's Fig. 6: the share of dynamic vehicles retained at each future step.

    curves: label -> ``(S, T)`` retained fractions of S seeds (or ``(T,)`` for one) at
    t+0.5 ... s; drawn as the mean over seeds with a min-max band where S > 1.
    """
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, values in curves.items():
        values = np.atleast_2d(np.asarray(values, np.float64))
        times = 0.5 * (np.arange(values.shape[1]) + 1)
        (line,) = ax.plot(times, 100 * np.nanmean(values, 0), "o-", label=label)
        if values.shape[0] > 1:
            ax.fill_between(times, 100 * np.nanmin(values, 0), 100 * np.nanmax(values, 0), color=line.get_color(), alpha=0.15)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("dynamic vehicles retained (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_reliability_diagram(path, rows: list[dict], steps, step_labels, title: str):
    """Reliability diagrams, one panel per future step in ``steps``: each row's (a method's) mean
    predicted probability against the observed frequency per bin (`experiments.futures`'
    ``calibration_row``), with the diagonal of a calibrated predictor; the marker area grows
    with the bin's share of cells. One legend below, with each method's ECE at those steps."""
    fig, axes = plt.subplots(1, len(steps), figsize=(5.2 * len(steps), 5.2), squeeze=False)
    lines = []
    for ax, step in zip(axes[0], steps):
        ax.plot([0, 1], [0, 1], color="0.6", linewidth=1, linestyle="--")
        for k, row in enumerate(rows):
            predicted = np.asarray(row["reliability_predicted"], np.float64)[step]
            observed = np.asarray(row["reliability_observed"], np.float64)[step]
            cells = np.asarray(row["reliability_cells"], np.float64)[step]
            kept = cells > 0
            color = plt.get_cmap("tab10")(k % 10)
            (line,) = ax.plot(predicted[kept], observed[kept], "-", linewidth=1.2, color=color)
            ax.scatter(predicted[kept], observed[kept], s=10 + 200 * np.sqrt(cells[kept] / cells.sum()), color=color)
            if step == steps[0]:
                eces = ", ".join(f"t+{step_labels[s]} {row['ece'][s]:.3f}" for s in steps)
                lines.append((line, f"{row['method']} (ECE {eces})"))
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("predicted probability (bin mean)")
        ax.set_ylabel("observed frequency")
        ax.set_title(f"t+{step_labels[step]}")
        ax.grid(alpha=0.3)
    fig.legend([line for line, _ in lines], [label for _, label in lines], loc="lower center", ncol=2, fontsize=7,
               frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.04 + 0.035 * ((len(rows) + 1) // 2), 1, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
