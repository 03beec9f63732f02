"""Traffic statistics of a built dataset: how much moves, how dense, how fast, where.

Computed from the stored fields of each sequence (no scene source needed, so it works for any
dataset: the built-in world, nuScenes, a recording driven through the lidar simulator):

- perceived vehicles per window and the share of them moving at the present time t
  (``vehicle_perceived``, ``vehicle_dynamic``; the source's moving flag);
- the moving-vehicle area: footprint area of the perceived moving vehicles present at t, m²
  within the window's grid (the 60 x 60 m of the paper);
- ego speed (``ego_box`` displacement from t to t + 0.5 s) and the share of windows with the
  ego below 3 m/s (queues, stop-and-go, signals);
- vehicle speeds: each perceived vehicle present at t and t + 0.5 s, from its box displacement;
- the share of windows at a junction (``at_junction``: lanes of crossing directions within 20 m
  of the ego at t, `dogm_jax.data.raster.junction_near`);
- how the future branches (`MANEUVERS`): each perceived vehicle moving at t and present at
  t + 2.5 s (the last target) either turns (its heading changes by more than 20°), changes lane
  (heading within 20° but displaced more than 1.5 m sideways of its heading at t), or keeps
  straight; shares of all such vehicles, and of those in windows at a junction.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SLOW_EGO_MPS = 3.0
MANEUVERS = ("straight", "turn", "lane change")
TURN_RAD = np.deg2rad(20.0)
LANE_CHANGE_M = 1.5
TRAFFIC_FIELDS = ("vehicle_id", "vehicle_box", "vehicle_present", "vehicle_perceived", "vehicle_dynamic", "ego_box", "at_junction")


@dataclasses.dataclass
class TrafficStats:
    """Per-window and per-vehicle samples of a dataset split (``(S,)`` / ``(V,)`` arrays)."""

    perceived: np.ndarray  # (S,) perceived vehicles per window
    moving: np.ndarray  # (S,) of them moving at t
    moving_area_m2: np.ndarray  # (S,)
    ego_speed_mps: np.ndarray  # (S,)
    at_junction: np.ndarray  # (S,) bool
    vehicle_speed_mps: np.ndarray  # (V,) perceived vehicles present at t and t + step
    maneuver: np.ndarray  # (M,) index into MANEUVERS of each perceived vehicle moving at t, present at the horizon
    maneuver_at_junction: np.ndarray  # (M,) bool: its window is at a junction

    def summary(self) -> dict[str, float]:
        """The figures of the report: shares, means and percentiles."""
        pct = lambda x, q: float(np.percentile(x, q)) if len(x) else float("nan")
        share = lambda flags: float(np.mean(flags)) if len(flags) else float("nan")
        return {
            "windows": int(len(self.perceived)),
            "moving_share": float(self.moving.sum() / max(self.perceived.sum(), 1)),
            "perceived_per_window": float(np.mean(self.perceived)) if len(self.perceived) else float("nan"),
            "moving_area_m2": float(np.mean(self.moving_area_m2)) if len(self.perceived) else float("nan"),
            "ego_slow_share": float(np.mean(self.ego_speed_mps < SLOW_EGO_MPS)) if len(self.perceived) else float("nan"),
            "ego_speed_p10": pct(self.ego_speed_mps, 10), "ego_speed_p50": pct(self.ego_speed_mps, 50),
            "ego_speed_p90": pct(self.ego_speed_mps, 90),
            "vehicle_speed_p10": pct(self.vehicle_speed_mps, 10), "vehicle_speed_p50": pct(self.vehicle_speed_mps, 50),
            "vehicle_speed_p90": pct(self.vehicle_speed_mps, 90),
            "junction_share": float(np.mean(self.at_junction)) if len(self.perceived) else float("nan"),
            "maneuvers": int(len(self.maneuver)), "maneuvers_at_junction": int(self.maneuver_at_junction.sum()),
            **{f"{name.replace(' ', '_')}_share": share(self.maneuver == k) for k, name in enumerate(MANEUVERS)},
            **{f"{name.replace(' ', '_')}_share_at_junction": share(self.maneuver[self.maneuver_at_junction] == k)
               for k, name in enumerate(MANEUVERS)},
        }


def maneuvers(box, present, moving) -> np.ndarray:
    """`MANEUVERS` indices of the vehicles moving at t and present at the last target time.

    box: ``(V, n, 6)`` (cx, cy, yaw, ...) per target time; present ``(V, n)`` bool; moving ``(V,)`` bool.
    """
    kept = moving & present[:, 0] & present[:, -1]
    start, end = box[kept, 0], box[kept, -1]
    turn = np.abs(np.angle(np.exp(1j * (end[:, 2] - start[:, 2])))) > TURN_RAD
    offset = end[:, :2] - start[:, :2]
    sideways = np.abs(-np.sin(start[:, 2]) * offset[:, 0] + np.cos(start[:, 2]) * offset[:, 1])
    return np.where(turn, 1, np.where(sideways > LANE_CHANGE_M, 2, 0)).astype(np.int64)


def window_traffic(raw: dict, step_s: float) -> tuple[dict, np.ndarray]:
    """The figures of one stored sequence (`TRAFFIC_FIELDS`) and its vehicles' speeds ``(V,)``
    (``figures["maneuver"]``: `maneuvers` of its vehicles).

    step_s: time between the stored target frames (``target_step_frames`` x the frame interval).
    """
    real = np.asarray(raw["vehicle_id"]) >= 0
    perceived = real & (np.asarray(raw["vehicle_perceived"]) == 1)
    moving = perceived & (np.asarray(raw["vehicle_dynamic"]) == 1)
    box, present = np.asarray(raw["vehicle_box"], np.float64), np.asarray(raw["vehicle_present"]) == 1
    now = moving & present[:, 0]
    area = float(np.sum(box[now, 0, 3] * box[now, 0, 4]))
    ego = np.asarray(raw["ego_box"], np.float64)
    ego_speed = float(np.linalg.norm(ego[1, :2] - ego[0, :2]) / step_s)
    both = perceived & present[:, 0] & present[:, 1]
    speeds = np.linalg.norm(box[both, 1, :2] - box[both, 0, :2], axis=-1) / step_s
    figures = {"perceived": int(perceived.sum()), "moving": int(moving.sum()), "moving_area_m2": area,
               "ego_speed_mps": ego_speed, "at_junction": bool(np.asarray(raw["at_junction"]).reshape(-1)[0]),
               "maneuver": maneuvers(box, present, moving)}
    return figures, speeds


def traffic_statistics(dataset, step_s: float, indices=None) -> TrafficStats:
    """Statistics of the sequences ``indices`` (default: all) of a `SequenceDataset` split (reads
    only `TRAFFIC_FIELDS`)."""
    rows, speeds = [], []
    for index in range(len(dataset)) if indices is None else indices:
        figures, vehicle_speeds = window_traffic(dataset.raw(index, fields=TRAFFIC_FIELDS), step_s)
        rows.append(figures)
        speeds.append(vehicle_speeds)
    column = lambda name, dtype: np.array([r[name] for r in rows], dtype)
    junction = column("at_junction", bool)
    maneuver = [r["maneuver"] for r in rows]
    return TrafficStats(column("perceived", np.int64), column("moving", np.int64), column("moving_area_m2", np.float64),
                        column("ego_speed_mps", np.float64), junction, np.concatenate(speeds) if speeds else np.zeros(0),
                        np.concatenate(maneuver) if rows else np.zeros(0, np.int64),
                        np.repeat(junction, [len(m) for m in maneuver]) if rows else np.zeros(0, bool))


def dataset_step_s(dataset) -> float:
    """Seconds between a dataset's target frames, from its manifest (10 Hz frames unless the
    simulated source says otherwise)."""
    config = dataset.manifest["config"]
    interval = config["sim"]["frame_interval_s"] if config.get("source", "sim") == "sim" else 0.1
    return float(config["target_step_frames"]) * float(interval)


def markdown_table(summaries: dict[str, dict[str, float]]) -> str:
    """Datasets side by side: one column per name, one row per figure."""
    rows = [("windows", "windows", "{:.0f}"), ("perceived vehicles moving at t", "moving_share", "{:.2f}"),
            ("perceived vehicles per window", "perceived_per_window", "{:.1f}"),
            ("moving-vehicle area per window (m²)", "moving_area_m2", "{:.1f}"),
            ("windows with the ego < 3 m/s", "ego_slow_share", "{:.2f}"),
            ("ego speed p10 / p50 / p90 (m/s)", ("ego_speed_p10", "ego_speed_p50", "ego_speed_p90"), "{:.1f}"),
            ("vehicle speed p10 / p50 / p90 (m/s)", ("vehicle_speed_p10", "vehicle_speed_p50", "vehicle_speed_p90"), "{:.1f}"),
            ("windows at a junction", "junction_share", "{:.2f}"),
            ("moving vehicles followed to the horizon (at a junction)", ("maneuvers", "maneuvers_at_junction"), "{:.0f}"),
            ("moving vehicles over 2.5 s: straight / turn / lane change", ("straight_share", "turn_share", "lane_change_share"),
             "{:.2f}"),
            ("... of those at a junction", ("straight_share_at_junction", "turn_share_at_junction",
                                            "lane_change_share_at_junction"), "{:.2f}")]
    names = list(summaries)
    lines = ["| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key, fmt in rows:
        keys = key if isinstance(key, tuple) else (key,)
        cells = [" / ".join(fmt.format(summaries[n][k]) for k in keys) for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
