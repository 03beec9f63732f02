"""Vehicle semantics on DOGM cells, from two sources: the annotations, or a simulated detector.

The paper labels a DOGM cell "vehicle" when it is occupied and the semantic source says vehicle
there (Sec. IV-A: "the occupancy probability of either static or dynamic state ... higher than
0.3"). `semantic_channel` implements that rule (``rule="static_or_dynamic"``) and the other
defensible reading (``rule="occupied"``: static + dynamic > threshold).

`SimulatedDetector` stands in for the paper's PointPillars: per frame it detects each annotated
vehicle with a probability that falls with range and with few lidar returns on it, perturbs the
detected boxes (position, yaw, size), and adds false positives on vehicle-sized clutter (other
objects with enough returns). Its defaults are calibrated on the simulated world so that its BEV
vehicle IoU against the annotations is about 0.5 and its precision about 0.75 (the paper's
PointPillars: 0.53 and 0.77); `experiments.make_dataset` reports the measured values.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dogm_jax.checks import check_fields, integer, interval, number
from dogm_jax.errors import ConfigError
from dogm_jax.scene import Frame

SEMANTIC_RULES = ("static_or_dynamic", "occupied")


def semantic_channel(static, dynamic, vehicle_mask, rule: str = "static_or_dynamic", threshold: float = 0.3):
    """``(..., H, W)`` bool: occupied cells (by ``rule``) where the source says vehicle."""
    static, dynamic = np.asarray(static), np.asarray(dynamic)
    if rule == "static_or_dynamic":
        occupied = np.maximum(static, dynamic) > threshold
    elif rule == "occupied":
        occupied = static + dynamic > threshold
    else:
        raise ValueError(f"semantic rule {rule!r} is unknown; use one of {SEMANTIC_RULES}")
    return occupied & np.asarray(vehicle_mask, bool)


def returns_in_boxes(points_world, boxes, min_height_m: float = 0.2) -> np.ndarray:
    """``(K,)`` number of lidar returns inside each box footprint (above ``min_height_m``).

    Args:
      points_world: ``(P, 3)`` points in the world; boxes: ``(K, 6)`` world boxes.
    """
    pts = np.asarray(points_world)[np.asarray(points_world)[:, 2] > min_height_m]
    counts = np.zeros(len(boxes), np.int64)
    for k, (cx, cy, yaw, length, width, height) in enumerate(np.asarray(boxes)):
        d = pts[:, :2] - (cx, cy)
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        counts[k] = int(np.count_nonzero((np.abs(u) <= 0.5 * length + 0.1) & (np.abs(v) <= 0.5 * width + 0.1)
                                         & (pts[:, 2] <= height + 0.3)))
    return counts


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """A simulated lidar vehicle detector (PointPillars stand-in); lengths in metres.

    p_detect = max_detection_probability * min(1, returns / full_detection_returns)
               * clip((max_range - range) / (max_range - full_range), 0, 1)
    and no detection below ``min_returns``. Detected boxes get Gaussian noise on the centre
    (``position_noise_m``, plus ``position_noise_per_m`` per metre of range), yaw and relative
    size. Each clutter object (not a vehicle) with footprint area in ``clutter_area_m2`` and at
    least ``min_returns`` returns becomes a false positive with ``false_positive_probability``,
    as a car-sized box on it.

    Calibration (36 frames of 12 simulated scenes, all scene types, 60 x 60 m ego-centred grid
    at 0.2 m, every annotated vehicle box as the truth): IoU 0.53, precision 0.75. A perfect
    detector of every vehicle with at least one return scores IoU 0.67 here: a third of the
    annotated vehicle area is hidden behind other objects.
    """

    max_detection_probability: float = 0.97
    min_returns: int = 2
    full_detection_returns: int = 10
    full_range_m: float = 35.0
    max_range_m: float = 65.0
    position_noise_m: float = 0.1
    position_noise_per_m: float = 0.005
    yaw_noise_rad: float = 0.04
    size_noise_fraction: float = 0.05
    clutter_area_m2: tuple[float, float] = (0.5, 40.0)
    false_positive_probability: float = 0.04

    def __post_init__(self):
        check_fields(self, {
            "max_detection_probability": number(0, 1), "min_returns": integer(0), "full_detection_returns": integer(1),
            "full_range_m": number(0, lo_open=True), "max_range_m": number(0, lo_open=True), "position_noise_m": number(0),
            "position_noise_per_m": number(0), "yaw_noise_rad": number(0), "size_noise_fraction": number(0, 1),
            "clutter_area_m2": interval(0.0), "false_positive_probability": number(0, 1)})
        if not self.full_range_m < self.max_range_m:
            raise ConfigError(f"DetectorConfig needs full_range_m < max_range_m, got {self.full_range_m} and {self.max_range_m}")


def detect_vehicles(frame: Frame, config: DetectorConfig, rng: np.random.Generator) -> np.ndarray:
    """Detected vehicle boxes ``(K', 6)`` in the world for one frame (true and false positives)."""
    sensor = frame.sensor_pose[:3, 3]
    points = np.asarray(frame.points)[np.asarray(frame.mask)]
    points_world = points @ frame.sensor_pose[:3, :3].T + sensor
    boxes = np.asarray(frame.vehicles.box, np.float64).reshape(-1, 6)
    returns = returns_in_boxes(points_world, boxes)
    distance = np.linalg.norm(boxes[:, :2] - sensor[:2], axis=1)
    p = (config.max_detection_probability * np.minimum(1.0, returns / config.full_detection_returns)
         * np.clip((config.max_range_m - distance) / (config.max_range_m - config.full_range_m), 0.0, 1.0))
    p = np.where(returns >= config.min_returns, p, 0.0)
    detected = boxes[rng.uniform(size=len(boxes)) < p]
    d_range = np.linalg.norm(detected[:, :2] - sensor[:2], axis=1)
    sigma = config.position_noise_m + config.position_noise_per_m * d_range
    noisy = detected.copy()
    noisy[:, :2] += rng.normal(size=(len(detected), 2)) * sigma[:, None]
    noisy[:, 2] += rng.normal(size=len(detected)) * config.yaw_noise_rad
    noisy[:, 3:5] *= np.clip(1.0 + rng.normal(size=(len(detected), 2)) * config.size_noise_fraction, 0.5, 1.5)

    objects = frame.objects
    false_positives = []
    if len(objects):
        footprints = [fp[:n] for fp, n in zip(objects.footprint, objects.num_vertices)]
        areas = np.array([0.5 * abs(np.dot(f[:, 0], np.roll(f[:, 1], -1)) - np.dot(f[:, 1], np.roll(f[:, 0], -1)))
                          for f in footprints])
        eligible = (areas >= config.clutter_area_m2[0]) & (areas <= config.clutter_area_m2[1])
        for f, ok in zip(footprints, eligible):
            if not ok or rng.uniform() >= config.false_positive_probability:
                continue
            centre = f.mean(axis=0)
            edge = f[1] - f[0]
            box = np.array([centre[0], centre[1], np.arctan2(edge[1], edge[0]), rng.uniform(3.8, 4.8), rng.uniform(1.7, 2.0), 1.6])
            if returns_in_boxes(points_world, box[None])[0] >= config.min_returns:
                false_positives.append(box)
    return np.concatenate([noisy, np.asarray(false_positives).reshape(-1, 6)])
