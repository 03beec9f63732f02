"""Writes a tiny dataset in the public nuScenes format, with known truth, for the reader's tests.

Two 5 s scenes ("scene-0061", in mini_train, and "scene-0103", in mini_val) at boston-seaport:
the ego drives along a straight two-lane road (scene 0061 heading +x, scene 0103 heading +y),
LIDAR_TOP sweeps every 50 ms with a few ms of jitter (keyframes every 0.5 s), a moving car
ahead in the ego's lane, a parked car, a pedestrian, a truck annotated from the fourth keyframe
on, and a pole at a known place. Points are generated in the global frame (ground, the pole,
box sides) and written in the lidar frame with explicit cos/sin rotations (independent of the
reader's quaternion code). The lidar is mounted rotated by -90 degrees, as on the nuScenes car.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

VERSION = "v1.0-mini"
LOCATION = "boston-seaport"
LIDAR_MOUNT = (0.94, 0.0, 1.84, -math.pi / 2)  # x, y, z, yaw of the lidar in the ego frame
POLE_XY = (118.1, 204.1)  # scene-0061's pole, global frame
KEYFRAME_US = 500_000
SWEEP_US = 50_000
START_US = 1_533_000_000_000_000


def yaw_quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def rotation_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Writer:
    def __init__(self):
        self.tables = {name: [] for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                                             "sample_annotation", "instance", "category", "attribute", "log", "map",
                                             "visibility")}
        self.counter = 0

    def token(self, prefix: str) -> str:
        self.counter += 1
        return f"{prefix}{self.counter:08d}"

    def add(self, table: str, **record) -> str:
        record.setdefault("token", self.token(table[:3]))
        self.tables[table].append(record)
        return record["token"]


def scene_truth(name: str):
    """Per scene: the ego's start and heading, and the annotated objects as functions of time."""
    if name == "scene-0061":
        origin, heading = np.array([100.0, 200.0]), 0.0
    else:
        origin, heading = np.array([300.0, 100.0]), math.pi / 2
    forward = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    # (category, attribute, centre(t), yaw, (w, l, h), first keyframe annotated)
    objects = [
        ("vehicle.car", "vehicle.moving", lambda t: origin + forward * (15.0 + 8.0 * t), heading, (1.9, 4.5, 1.6), 0),
        ("vehicle.car", "vehicle.parked", lambda t: origin + forward * 30.0 - left * 3.5, heading, (1.8, 4.2, 1.5), 0),
        ("human.pedestrian.adult", "pedestrian.moving", lambda t: origin + forward * 12.0 + left * (6.0 - 1.0 * t),
         heading + math.pi / 2, (0.6, 0.7, 1.8), 0),
        ("vehicle.truck", "vehicle.moving", lambda t: origin + forward * (40.0 + 6.0 * t) + left * 3.5, heading,
         (2.5, 8.0, 3.2), 3),
    ]
    ego = lambda t: origin + forward * 5.0 * t
    return ego, heading, objects


def box_side_points(center, yaw, size, spacing=0.25) -> np.ndarray:
    """Points on the four vertical sides of a box (global frame), heights 0.3 ... h - 0.1."""
    w, length, h = size
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[length / 2, w / 2], [-length / 2, w / 2], [-length / 2, -w / 2], [length / 2, -w / 2]])
    corners = corners @ np.array([[c, s], [-s, c]]) + center
    points = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        n = max(int(np.linalg.norm(b - a) / spacing), 2)
        for u in np.linspace(0, 1, n, endpoint=False):
            for z in np.arange(0.3, h - 0.05, 0.3):
                points.append([*(a + u * (b - a)), z])
    return np.asarray(points)


def write_tiny_nuscenes(root, duration_s: float = 5.0) -> dict:
    """Write the dataset under ``root``; returns facts the tests check against."""
    root = pathlib.Path(root)
    w = Writer()
    sensor = w.add("sensor", channel="LIDAR_TOP", modality="lidar")
    mx, my, mz, myaw = LIDAR_MOUNT
    calibration = w.add("calibrated_sensor", sensor_token=sensor, translation=[mx, my, mz], rotation=yaw_quaternion(myaw),
                        camera_intrinsic=[])
    attributes = {name: w.add("attribute", name=name, description="") for name in
                  ("vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving")}
    categories = {}
    log = w.add("log", location=LOCATION, logfile="tiny", vehicle="n008", date_captured="2018-08-01")
    w.add("map", category="semantic_prior", filename="maps/tiny.png", log_tokens=[log])
    w.add("visibility", level="v80-100", description="")
    rng = np.random.default_rng(0)
    facts = {"scenes": {}}
    for scene_index, name in enumerate(("scene-0061", "scene-0103")):
        ego, heading, objects = scene_truth(name)
        scene_start = START_US + scene_index * 100_000_000
        num_keyframes = int(round(duration_s * 1e6 / KEYFRAME_US)) + 1
        keyframe_us = [scene_start + k * KEYFRAME_US for k in range(num_keyframes)]
        sample_tokens = [w.token("sam") for _ in keyframe_us]
        scene_token = w.token("sce")
        for k, (token, t_us) in enumerate(zip(sample_tokens, keyframe_us)):
            w.add("sample", token=token, scene_token=scene_token, timestamp=t_us,
                  prev=sample_tokens[k - 1] if k else "", next=sample_tokens[k + 1] if k + 1 < len(sample_tokens) else "")
        w.add("scene", token=scene_token, name=name, description="tiny", log_token=log, nbr_samples=len(sample_tokens),
              first_sample_token=sample_tokens[0], last_sample_token=sample_tokens[-1])
        # Annotations at keyframes, linked per instance.
        for category, attribute, center, yaw, size, first in objects:
            if category not in categories:
                categories[category] = w.add("category", name=category, description="")
            instance = w.add("instance", category_token=categories[category], nbr_annotations=0,
                             first_annotation_token="", last_annotation_token="")
            tokens = [w.token("ann") for _ in range(first, num_keyframes)]
            for n, k in enumerate(range(first, num_keyframes)):
                t = (keyframe_us[k] - scene_start) * 1e-6
                w.add("sample_annotation", token=tokens[n], sample_token=sample_tokens[k], instance_token=instance,
                      visibility_token="1", attribute_tokens=[attributes[attribute]],
                      translation=[*center(t), size[2] / 2], size=list(size), rotation=yaw_quaternion(yaw),
                      prev=tokens[n - 1] if n else "", next=tokens[n + 1] if n + 1 < len(tokens) else "",
                      num_lidar_pts=10, num_radar_pts=0)
        # Sweeps every 50 ms (jittered by up to 3 ms), keyframes exactly on the samples.
        times = []
        for k in range(int(round(duration_s * 1e6 / SWEEP_US)) + 1):
            exact = scene_start + k * SWEEP_US
            keyframe = (k * SWEEP_US) % KEYFRAME_US == 0
            times.append((exact if keyframe else exact + int(rng.integers(-3000, 3001)), keyframe))
        tokens = [w.token("sd") for _ in times]
        for n, ((t_us, keyframe), token) in enumerate(zip(times, tokens)):
            t = (t_us - scene_start) * 1e-6
            ego_xy = ego(t)
            pose = w.add("ego_pose", translation=[*ego_xy, 0.0], rotation=yaw_quaternion(heading), timestamp=t_us)
            folder = "samples" if keyframe else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{name}__LIDAR_TOP__{t_us}.pcd.bin"
            sample = sample_tokens[(t_us - scene_start) // KEYFRAME_US] if keyframe else \
                sample_tokens[min(int(round((t_us - scene_start) / KEYFRAME_US)), num_keyframes - 1)]
            w.add("sample_data", token=token, sample_token=sample, ego_pose_token=pose, calibrated_sensor_token=calibration,
                  filename=filename, fileformat="pcd", timestamp=t_us, is_key_frame=keyframe, height=0, width=0,
                  prev=tokens[n - 1] if n else "", next=tokens[n + 1] if n + 1 < len(tokens) else "")
            world = [_ground_points(ego_xy)]
            if name == "scene-0061":
                world.append(np.array([[*POLE_XY, z] for z in np.arange(0.5, 3.0, 0.25)]))
            for _, _, center, yaw, size, first in objects:
                if t >= first * KEYFRAME_US * 1e-6:
                    world.append(box_side_points(center(t), yaw, size))
            points = np.concatenate(world)
            # global -> ego -> lidar, with explicit rotations.
            in_ego = (points - np.array([*ego_xy, 0.0])) @ rotation_z(heading)
            in_lidar = (in_ego - np.array([mx, my, mz])) @ rotation_z(myaw)
            records = np.concatenate([in_lidar, np.full((len(points), 1), 10.0), np.zeros((len(points), 1))], axis=1)
            path = root / filename
            path.parent.mkdir(parents=True, exist_ok=True)
            records.astype(np.float32).tofile(path)
        facts["scenes"][name] = {"keyframe_us": keyframe_us, "sweep_us": [t for t, _ in times], "heading": heading}
    version_dir = root / VERSION
    version_dir.mkdir(parents=True, exist_ok=True)
    for table, records in w.tables.items():
        (version_dir / f"{table}.json").write_text(json.dumps(records))
    write_map(root)
    # The (unused) raster semantic prior the map table names; nuscenes-devkit opens it.
    import matplotlib.image

    matplotlib.image.imsave(root / "maps" / "tiny.png", np.zeros((8, 8)), cmap="gray")
    return facts


def _ground_points(ego_xy) -> np.ndarray:
    r, a = np.meshgrid(np.arange(3.0, 30.0, 1.5), np.linspace(0, 2 * math.pi, 90, endpoint=False))
    return np.stack([ego_xy[0] + (r * np.cos(a)).ravel(), ego_xy[1] + (r * np.sin(a)).ravel(), np.zeros(r.size)], 1)


def write_map(root):
    """Two straight roads (one per scene) with a lane each way, a divider and arcline centre lines."""
    nodes, polygons, lines = [], [], []

    def node(x, y):
        token = f"node{len(nodes):05d}"
        nodes.append({"token": token, "x": float(x), "y": float(y)})
        return token

    drivable, dividers, arclines = [], [], {}
    # scene-0061: road along +x, y in [196, 207], divider at y = 201.5; scene-0103: along +y, x in [293, 304].
    for (x0, y0, x1, y1), divider, lanes in (
        ((60.0, 196.0, 260.0, 207.0), ((60.0, 201.5), (260.0, 201.5)), (((60.0, 204.0, 0.0), 200.0), ((260.0, 199.0, math.pi), 200.0))),
        ((293.0, 60.0, 304.0, 260.0), ((298.5, 60.0), (298.5, 260.0)), (((296.0, 60.0, math.pi / 2), 200.0), ((301.0, 260.0, -math.pi / 2), 200.0))),
    ):
        ring = [node(x0, y0), node(x1, y0), node(x1, y1), node(x0, y1)]
        token = f"poly{len(polygons):05d}"
        polygons.append({"token": token, "exterior_node_tokens": ring, "holes": []})
        drivable.append({"token": f"da{len(drivable):05d}", "polygon_tokens": [token]})
        line = f"line{len(lines):05d}"
        lines.append({"token": line, "node_tokens": [node(*divider[0]), node(*divider[1])]})
        dividers.append({"token": f"ld{len(dividers):05d}", "line_token": line, "lane_divider_segments": []})
        for start, length in lanes:
            arclines[f"lane{len(arclines):05d}"] = [{"start_pose": list(start), "end_pose": [], "shape": "LSR",
                                                    "radius": 999.0, "segment_length": [0.0, length, 0.0]}]
    raw = {"version": "1.3", "polygon": polygons, "line": lines, "node": nodes, "drivable_area": drivable,
           "road_segment": [], "road_block": [], "lane": [], "ped_crossing": [], "walkway": [], "stop_line": [],
           "carpark_area": [], "road_divider": [], "lane_divider": dividers, "traffic_light": [],
           "lane_connector": [], "arcline_path_3": arclines, "connectivity": {}}
    path = pathlib.Path(root) / "maps" / "expansion" / f"{LOCATION}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(raw))
