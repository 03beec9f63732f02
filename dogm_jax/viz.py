"""Figures: DOGM images, velocity fields and bird's-eye views of frames as PNGs (matplotlib, headless)."""

from __future__ import annotations

import functools

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dogm_jax import geometry  # noqa: E402
from dogm_jax.data.frames import boxes_to_frame, points_to_frame, world_to_frame  # noqa: E402
from dogm_jax.filter import dogm_image  # noqa: E402
from dogm_jax.grid import GridSpec  # noqa: E402


def plot_boxes(ax, boxes, color="white", linewidth=0.6):
    """Outline boxes ``(K, >=5)`` (grid frame) on an axis drawn with `GridSpec.extent_imshow`."""
    for corners in geometry.box_corners(np.asarray(boxes, np.float64), xp=np):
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


_CLASS_COLORS = {
    "car": "tab:blue", "truck": "navy", "pedestrian": "tab:red", "barrier": "tab:orange",
    "pole": "black", "vegetation": "tab:green", "building": "tab:brown", "ego": "magenta",
}


def _to_ego_view(world_to_ego, xy):
    """World ``(..., 2)`` -> plot coordinates ``(right, ahead)`` in the ego frame."""
    local = points_to_frame(world_to_ego, xy)
    return np.stack([-local[..., 1], local[..., 0]], -1)


def draw_frame(ax, frame, vector_map, view_pose=None):
    """Draw one `dogm_jax.scene.Frame` on ``ax`` in the frame of ``view_pose``.

    Map layers (drivable area, lane centre lines, dividers, road edges), lidar points coloured by
    height above the ground, vehicle boxes (moving solid, stopped dashed), other objects by class
    and the ego. Axes: right (m) and ahead (m) of ``view_pose`` (4 x 4 view -> world; default the
    frame's ego pose), i.e. the layout of `GridSpec.extent_imshow`. Returns the points' scatter.
    """
    world_to_view = world_to_frame(frame.ego_pose if view_pose is None else view_pose)
    view = functools.partial(_to_ego_view, world_to_view)
    for polygon in vector_map.drivable_area:
        ax.fill(*view(polygon).T, color="0.88", linewidth=0)
    for line in vector_map.lane_centerlines:
        ax.plot(*view(line).T, color="0.6", linewidth=0.6, linestyle=(0, (4, 4)))
    for line in vector_map.lane_dividers:
        ax.plot(*view(line).T, color="goldenrod", linewidth=0.8)
    for line in vector_map.road_edges:
        ax.plot(*view(line).T, color="0.2", linewidth=1.0)
    points = np.asarray(frame.points)[np.asarray(frame.mask)]
    world_points = points @ frame.sensor_pose[:3, :3].T + frame.sensor_pose[:3, 3]
    xy = view(world_points[:, :2])
    scatter = ax.scatter(xy[:, 0], xy[:, 1], c=world_points[:, 2], s=0.8, cmap="turbo", vmin=0.0, vmax=4.0, linewidths=0)
    for box, category, moving in zip(frame.vehicles.box, frame.vehicles.category, frame.vehicles.moving):
        ring = view(geometry.box_corners(box, xp=np))
        ax.fill(*ring.T, fill=False, edgecolor=_CLASS_COLORS.get(str(category), "tab:blue"), linewidth=1.2,
                linestyle="-" if moving else "--")
    objects = frame.objects
    for category, footprint, n in zip(objects.category, objects.footprint, objects.num_vertices):
        ax.fill(*view(footprint[:n]).T, color=_CLASS_COLORS.get(str(category), "0.4"), alpha=0.5, linewidth=0)
    ax.fill(*view(geometry.box_corners(frame.ego_box, xp=np)).T, color=_CLASS_COLORS["ego"], alpha=0.8)
    handles = [plt.Line2D([], [], color=c, linewidth=3, label=k) for k, c in _CLASS_COLORS.items()]
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("right (m)")
    ax.set_ylabel("ahead (m)")
    return scatter


def save_frame_figure(path, frame, vector_map, half_extent_m: float = 60.0, title: str = ""):
    """Bird's-eye view of one frame around its ego (ego heading up), to a PNG (see `draw_frame`)."""
    fig, ax = plt.subplots(figsize=(9, 9))
    scatter = draw_frame(ax, frame, vector_map)
    fig.colorbar(scatter, ax=ax, fraction=0.046, label="point height (m)")
    ax.set_xlim(-half_extent_m, half_extent_m)
    ax.set_ylim(-half_extent_m, half_extent_m)
    ax.set_title(title or f"t = {frame.timestamp_s:.1f} s")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def save_frame_and_dogm(path, frame, vector_map, grid_pose, grid: GridSpec, state, title: str = ""):
    """Side by side, on the same grid: the frame (points, boxes, map) and the DOGM RGB image.

    Args:
      grid_pose: ``(4, 4)`` grid frame -> world (the sequence's origin pose); grid: its `GridSpec`.
      state: the `FilterState` after ``frame``.
    """
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.4))
    scatter = draw_frame(axes[0], frame, vector_map, grid_pose)
    fig.colorbar(scatter, ax=axes[0], fraction=0.046, label="point height (m)")
    axes[0].set_title(f"simulated sweep, t = {frame.timestamp_s:.1f} s")
    extent = grid.extent_imshow()
    axes[1].imshow(np.clip(np.asarray(dogm_image(state)), 0, 1), extent=extent)
    plot_boxes(axes[1], boxes_to_frame(world_to_frame(grid_pose), frame.vehicles.box))
    axes[1].set_title("DOGM [R unknown, G dynamic, B static], boxes white")
    axes[1].set_xlabel("right (m)")
    axes[1].set_ylabel("ahead (m)")
    for ax in axes:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def time_coded_image(masks, map_image, cmap: str = "plasma") -> np.ndarray:
    """Occupancy at several times in one RGB image ``(H, W, 3)`` over the map.

    Args:
      masks: ``(T, H, W)`` bool, time order; each cell takes the colour of the *earliest* time it
        is occupied (``cmap`` from dark = first to bright = last).
      map_image: ``(H, W, 3)`` `dogm_jax.data.raster.map_raster` channels: drivable area in light
        grey, lane lines darker, the rest white.
    """
    masks = np.asarray(masks, bool)
    image = np.ones(masks.shape[1:] + (3,), np.float32)
    image[np.asarray(map_image)[..., 0] > 0.5] = 0.85
    image[np.asarray(map_image)[..., 1] > 0.5] = 0.65
    colors = plt.get_cmap(cmap)(np.linspace(0.0, 0.9, len(masks)))[:, :3]
    for t in reversed(range(len(masks))):  # earliest drawn last, on top
        image[masks[t]] = colors[t]
    return image


def save_forecast_figure(path, grid: GridSpec, sample: dict, mean_probabilities, sampled_probabilities=(),
                         threshold: float = 0.5, title: str = ""):
    """The paper's Fig. 4-like panels of one sequence (qualitative examples).

    Input DOGM frames at t-0.9 s and t (cells the semantic channel labels as vehicle outlined in
    yellow), the ground truth at 0.0 ... 2.5 s colour-coded by time over the map, the mean
    forecast and each sampled future (cells with ``p >= threshold``) in the same code, and with
    two samples or more their spread: the per-cell standard deviation across the samples (the
    largest over the future steps; 0.5 is the most two-valued probabilities can disagree).

    Args:
      sample: a decoded sequence (`dogm_jax.data.loader.decode`) with ``x``, ``map``, ``y``.
      mean_probabilities: ``(6, H, W)`` (or ``(6, H, W, 1)``); sampled_probabilities: a list of those.
    """
    extent = grid.extent_imshow()
    x, y, map_image = np.asarray(sample["x"]), np.asarray(sample["y"])[..., 0] > 0.5, np.asarray(sample["map"])
    squeeze = lambda p: np.asarray(p).reshape(y.shape)
    panels = [(np.clip(x[0, ..., :3], 0, 1), "input t-0.9 s", x[0, ..., 3]), (np.clip(x[-1, ..., :3], 0, 1), "input t", x[-1, ..., 3]),
              (time_coded_image(y, map_image), "ground truth 0.0-2.5 s", None),
              (time_coded_image(squeeze(mean_probabilities) >= threshold, map_image), "forecast (mean)", None)]
    panels += [(time_coded_image(squeeze(p) >= threshold, map_image), f"sampled future {k + 1}", None)
               for k, p in enumerate(sampled_probabilities)]
    if len(sampled_probabilities) > 1:  # where the samples disagree: their std per cell, the largest over time
        spread = np.std(np.stack([squeeze(p) for p in sampled_probabilities]), axis=0).max(axis=0)
        panels.append((plt.get_cmap("magma")(np.clip(spread / 0.5, 0, 1))[..., :3],
                       f"spread of {len(sampled_probabilities)} samples (std, 0-0.5)", None))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.9))
    for ax, (image, label, labels) in zip(np.atleast_1d(axes), panels):
        ax.imshow(image, extent=extent, interpolation="nearest")
        if labels is not None and labels.max() > 0.5:
            ax.contour(labels > 0.5, levels=[0.5], colors="yellow", linewidths=0.6, extent=extent, origin="upper")
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    colors = plt.get_cmap("plasma")(np.linspace(0.0, 0.9, y.shape[0]))
    handles = [plt.Line2D([], [], color=c, linewidth=4, label=f"{0.5 * t:.1f} s") for t, c in enumerate(colors)]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_postprocess_figure(path, grid: GridSpec, occupied, rules: dict, vehicles, truth, title: str = ""):
    """The paper's Fig. 5: how an OGM forecast becomes a vehicle forecast, at one future step.

    occupied: ``(H, W)`` the forecast's static + dynamic; rules: `postprocess.vehicle_rules`'
    masks at that step, each ``(H, W)``; vehicles: ``(H, W)`` what is kept; truth: ``(H, W)``
    the vehicles' ground truth.
    """
    panels = [(occupied, "OGM forecast (static + dynamic)", "gray"), (rules["drivable"], "1. drivable area", "Greens"),
              (rules["not_other"], "2. not another category", "Blues"),
              (rules["near_vehicle"], "3. within 2 m of a vehicle", "Oranges"),
              (vehicles, "vehicle forecast (all three kept)", "gray"), (truth, "ground truth vehicles", "gray")]
    extent = grid.extent_imshow()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.1 * len(panels), 3.6))
    for ax, (image, label, cmap) in zip(axes, panels):
        ax.imshow(np.asarray(image, np.float32), extent=extent, interpolation="nearest", cmap=cmap, vmin=0.0, vmax=1.0)
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)
