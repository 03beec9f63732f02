"""Figures: DOGM images and velocity fields as PNGs (matplotlib, headless)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dogm_jax import geometry  # noqa: E402
from dogm_jax.filter import dogm_image  # noqa: E402
from dogm_jax.grid import GridSpec  # noqa: E402


def plot_boxes(ax, boxes, color="white", linewidth=0.6):
    """Outline boxes ``(K, >=5)`` (grid frame) on an axis drawn with `GridSpec.extent_imshow`."""
    for corners in np.asarray(geometry.box_corners(np.asarray(boxes)[:, :5])):
        ring = np.vstack([corners, corners[:1]])
        ax.plot(-ring[:, 1], ring[:, 0], color=color, linewidth=linewidth)


def save_dogm_figure(path, grid: GridSpec, state, velocity=None, boxes=None, title=""):
    """Four-state panels plus the paper's RGB image ``[unknown, dynamic, static]``.

    Args:
      path: output PNG path.
      grid: the grid of the arrays.
      state: a `FilterState` (its ``free, static, dynamic, unknown`` ``(H, W)`` grids are used).
      velocity: optional ``(H, W, 2)`` mean velocity (m/s), shown where dynamic > 0.3.
      boxes: optional ``(K, 5+)`` ground-truth boxes to outline.
    """
    names = ("free", "static", "dynamic", "unknown")
    panels = len(names) + 1 + (velocity is not None)
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 4.6))
    extent = grid.extent_imshow()
    for ax, name in zip(axes, names):
        im = ax.imshow(np.asarray(getattr(state, name)), extent=extent, vmin=0, vmax=1, cmap="magma")
        ax.set_title(name)
        fig.colorbar(im, ax=ax, fraction=0.046)
    axes[4].imshow(np.clip(np.asarray(dogm_image(state)), 0, 1), extent=extent)
    axes[4].set_title("DOGM [R unknown, G dynamic, B static]")
    if boxes is not None:
        plot_boxes(axes[4], boxes)
    if velocity is not None:
        speed = np.hypot(velocity[..., 0], velocity[..., 1]) * (np.asarray(state.dynamic) > 0.3)
        im = axes[5].imshow(speed, extent=extent, vmin=0, vmax=15, cmap="viridis")
        axes[5].set_title("speed of dynamic cells (m/s)")
        fig.colorbar(im, ax=axes[5], fraction=0.046)
        if boxes is not None:
            plot_boxes(axes[5], boxes)
    for ax in axes:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("right (m)")
        ax.set_ylabel("ahead (m)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
