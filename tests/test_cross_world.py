"""Traffic statistics (hand-made sequences with known answers, and the script on built datasets),
a dataset built on the SUMO world, and the cross-world study end to end at a tiny size."""

import csv
import dataclasses

import numpy as np
import pytest
from conftest import TINY
from test_train import TINY_MODEL

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.build import build_dataset, make_source, sequence_scene_layouts, sequence_scene_types
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.eval import input_cues
from dogm_jax.eval.traffic_stats import (
    MANEUVERS,
    TRAFFIC_FIELDS,
    dataset_step_s,
    maneuvers,
    markdown_table,
    traffic_statistics,
    window_traffic,
)
from dogm_jax.grid import GridSpec
from dogm_jax.models.ogm import OGMConfig
from dogm_jax.sim.scene import draw_recipe
from dogm_jax.sim.traffic import SCENE_LAYOUTS, scene_layout
from experiments import common, cross_world, traffic_stats


def hand_made(vehicles, ego_step_m, junction):
    """A stored sequence's traffic fields: ``vehicles`` = (perceived, moving, (l, w), step metres or
    None if gone at t + 0.5 s); 6 target times, 4 vehicle slots."""
    slots, targets = 4, 6
    raw = {"vehicle_id": np.full(slots, -1, np.int64), "vehicle_box": np.zeros((slots, targets, 6), np.float32),
           "vehicle_present": np.zeros((slots, targets), np.uint8), "vehicle_perceived": np.zeros(slots, np.uint8),
           "vehicle_dynamic": np.zeros(slots, np.uint8), "ego_box": np.zeros((targets, 6), np.float32),
           "at_junction": np.array([junction], np.uint8)}
    for k, (perceived, moving, (length, width), step) in enumerate(vehicles):
        raw["vehicle_id"][k] = k + 1
        raw["vehicle_perceived"][k], raw["vehicle_dynamic"][k] = perceived, moving
        raw["vehicle_box"][k, :, 3:5] = length, width
        raw["vehicle_box"][k, 0, :2] = 10.0 * k, 0.0
        raw["vehicle_present"][k, 0] = 1
        if step is not None:
            raw["vehicle_box"][k, 1, :2] = 10.0 * k + step, 0.0
            raw["vehicle_present"][k, 1] = 1
    raw["ego_box"][1, 1] = ego_step_m
    return raw


class HandMadeDataset:
    def __init__(self, sequences):
        self.sequences = sequences

    def __len__(self):
        return len(self.sequences)

    def raw(self, index, fields=None):
        assert set(fields) == set(TRAFFIC_FIELDS)  # reads only the traffic fields
        return self.sequences[index]


def test_traffic_statistics_of_hand_made_sequences():
    a = hand_made([(1, 1, (4.0, 2.0), 5.0), (1, 0, (4.5, 1.8), 0.0), (0, 1, (10.0, 2.5), 6.0)], ego_step_m=4.0, junction=1)
    b = hand_made([(1, 1, (12.0, 2.5), 10.0), (1, 1, (4.0, 2.0), None)], ego_step_m=1.0, junction=0)
    figures, speeds = window_traffic(a, step_s=0.5)
    assert len(figures.pop("maneuver")) == 0  # nobody present at 2.5 s
    # Only perceived vehicles count: 2 of them, one moving (the unperceived truck is left out).
    assert figures == {"perceived": 2, "moving": 1, "moving_area_m2": 8.0, "ego_speed_mps": 8.0, "at_junction": True}
    assert np.allclose(speeds, [10.0, 0.0])
    stats = traffic_statistics(HandMadeDataset([a, b]), step_s=0.5)
    summary = stats.summary()
    assert summary["windows"] == 2 and summary["moving_share"] == pytest.approx(3 / 4)
    assert summary["moving_area_m2"] == pytest.approx((8.0 + 30.0 + 8.0) / 2)
    assert summary["ego_slow_share"] == 0.5 and summary["junction_share"] == 0.5  # ego at 2 m/s in b
    assert summary["vehicle_speed_p50"] == pytest.approx(10.0)  # speeds 10, 0, 20 (b's second left)
    table = markdown_table({"a+b": summary})
    assert "| perceived vehicles moving at t | 0.75 |" in table and "| windows at a junction | 0.50 |" in table


def test_maneuvers_by_hand():
    # Five vehicles over 6 target times, heading along +x at t: straight on, a right-angle turn, a
    # lane change (3.5 m sideways, same heading), a slight bend (15°, 1 m sideways), and one that
    # has left by the last target time; plus one parked (not moving).
    box = np.zeros((6, 6, 6))
    box[:, -1, 0] = 20.0
    box[1, -1, 2] = np.pi / 2
    box[2, -1, 1] = 3.5
    box[3, -1, 1], box[3, -1, 2] = 1.0, np.deg2rad(15.0)
    box[5, -1, 0] = 0.0
    present = np.ones((6, 6), bool)
    present[4, -1] = False
    moving = np.array([1, 1, 1, 1, 1, 0], bool)
    names = [MANEUVERS[k] for k in maneuvers(box, present, moving)]
    assert names == ["straight", "turn", "lane change", "straight"]
    # Headings wrap: -170° to 170° is a 20° change, not 340°.
    box[1, 0, 2], box[1, -1, 2] = np.deg2rad(-170.0), np.deg2rad(170.0)
    box[1, -1, :2] = 20.0 * np.cos(np.deg2rad(-170.0)), 20.0 * np.sin(np.deg2rad(-170.0))  # along its heading
    assert MANEUVERS[maneuvers(box, present, moving)[1]] == "straight"


def test_input_cues_by_hand():
    # 10 x 10 cells of 1 m (row 0 at x = 9.5, col 0 at y = 9.5); one car over x, y in [4, 6]:
    # rows 4-5, cols 4-5. At the present frame (the last) its 4 cells are occupied, and 3 others:
    # (0, 0) on the drivable area (rows 3-6 and that cell), (9, 9) and (9, 8) off it.
    grid = GridSpec(0.0, 10.0, 0.0, 10.0, 1.0)
    dogm = np.zeros((2, 10, 10, 3), np.uint8)
    dogm[0, ..., 2] = 255  # the earlier frame is all occupied: only the present one counts
    car = [(4, 4), (4, 5), (5, 4), (5, 5)]
    for r, c in car + [(0, 0), (9, 9), (9, 8)]:
        dogm[1, r, c, 1] = 255
    drivable = np.zeros((10, 10), np.uint8)
    drivable[3:7], drivable[0, 0] = 1, 1
    semantics = np.zeros((2, 2, 10, 10), np.uint8)
    semantics[0, 1, 4, 4] = semantics[0, 1, 4, 5] = 255  # annotations: two full labels,
    semantics[0, 1, 5, 4] = semantics[0, 1, 5, 5] = semantics[0, 1, 0, 0] = 60  # three partial (one on clutter)
    semantics[0, 1, 2, 2] = 255  # a label on a cell not occupied: not a cue
    semantics[1, 1, 4, 4] = semantics[1, 1, 9, 9] = 255  # detector: one car cell, one clutter cell
    box = np.zeros((2, 2, 6), np.float32)
    box[0, :] = 5.0, 5.0, 0.0, 2.0, 2.0, 1.5
    raw = {"dogm": dogm, "semantics": semantics, "drivable": drivable, "vehicle_id": np.array([7, -1]),
           "vehicle_box": box, "vehicle_present": np.array([[1, 1], [0, 0]], np.uint8)}
    counts = input_cues.cue_counts(raw, grid)
    # (vehicle cells marked, other cells marked, vehicle cells missed), in `CUES` order
    assert counts.tolist() == [[4, 3, 0], [4, 1, 0], [4, 1, 0], [2, 0, 2], [1, 1, 3], [1, 1, 3]]

    class Dataset:
        network_grid = grid

        def __len__(self):
            return 2

        def raw(self, index, fields=None):
            assert set(fields) == set(input_cues.CUE_FIELDS)
            return raw

    separation = input_cues.cue_separation(Dataset())
    assert separation["occupied on the drivable area"] == {"precision": 0.8, "recall": 1.0, "vehicle_cells": 8, "other_cells": 2}
    assert separation["annotation semantics, label > 0.5"]["precision"] == 1.0
    assert separation["annotation semantics, label > 0.5"]["recall"] == 0.5
    table = input_cues.markdown_table({"hand": separation})
    assert "| hand | occupied | 0.571 | 1.000 | 8 | 6 |" in table


@pytest.fixture(scope="module")
def sumo_tiny_dataset(tmp_path_factory):
    """TINY on the SUMO world (a grid and a freeway scene type), built once."""
    config = dataclasses.replace(TINY, name="notebook-tiny-sumo", sim=dataclasses.replace(TINY.sim, scene_types=("sumo-grid", "sumo-freeway")))
    root = tmp_path_factory.mktemp("data") / "tiny-sumo"
    return root, config, build_dataset(config, root, progress=lambda line: None)


@pytest.mark.slow
def test_a_dataset_builds_on_the_sumo_world_with_its_traffic_fields(sumo_tiny_dataset):
    root, config, manifest = sumo_tiny_dataset
    train = SequenceDataset(root, "train")
    assert len(train) >= 2 and manifest["splits"]["train"]["summary"]["vehicles_perceived"] >= 1
    raw = train.raw(0)
    # The ego's box at the target times is the ego (its size), in the grid frame near the origin.
    assert np.allclose(raw["ego_box"][:, 3:5], [4.6, 1.9], atol=1e-5) and np.linalg.norm(raw["ego_box"][0, :2]) < 30.0
    assert raw["at_junction"].shape == (1,) and raw["at_junction"][0] in (0, 1)
    assert dataset_step_s(train) == pytest.approx(0.5)
    summary = traffic_statistics(train, dataset_step_s(train)).summary()
    assert summary["windows"] == len(train) and 0.0 <= summary["moving_share"] <= 1.0
    # Each sequence's scene type is its scene's recipe (redrawn from the seed, not simulated).
    types = sequence_scene_types(train)
    source = make_source(config)
    assert types == [draw_recipe(config.sim, source.scene_seed(train.window(i)[0])).traffic.scene_type for i in range(len(train))]
    assert set(types) <= {"sumo-grid", "sumo-freeway"}
    assert {scene_layout("sumo-grid"), scene_layout("sumo-freeway")} == set(SCENE_LAYOUTS)
    assert list(sequence_scene_layouts(train)) == [scene_layout(t) for t in types]
    with pytest.raises(ValueError, match="unknown scene type"):
        scene_layout("sumo-motorway")
    # Every cue marks a subset of the occupied cells, which hold every occupied vehicle cell.
    cues = input_cues.cue_separation(train)
    assert cues["occupied"]["recall"] == 1.0 and cues["occupied"]["vehicle_cells"] > 0
    for cue in input_cues.CUES[1:]:
        assert cues[cue]["vehicle_cells"] <= cues["occupied"]["vehicle_cells"]
        assert cues[cue]["other_cells"] <= cues["occupied"]["other_cells"]
    # Statistics of a subset are those of its sequences alone.
    subset = traffic_statistics(train, dataset_step_s(train), indices=[1]).summary()
    assert subset["windows"] == 1 and subset["perceived_per_window"] == traffic_statistics(train, dataset_step_s(train)).perceived[1]


@pytest.mark.slow
def test_traffic_script_and_the_cross_world_study_at_a_tiny_size(tiny_dataset, sumo_tiny_dataset, tmp_path, capsys):
    hw_root, _ = tiny_dataset
    sumo_root, sumo_config, _ = sumo_tiny_dataset
    traffic_stats.main(["--dataset", f"highway-env={hw_root}", "--dataset", f"sumo={sumo_root}", "--split", "train",
                        "--out", str(tmp_path / "stats.md")])
    printed = capsys.readouterr().out
    assert "| figure | highway-env | sumo |" in printed and (tmp_path / "stats.md").read_text().startswith("| figure |")
    traffic_stats.main(["--dataset", f"sumo={sumo_root}", "--split", "train", "--cues"])
    printed = capsys.readouterr().out
    assert "| dataset | cue | precision | recall | vehicle cells | other cells |" in printed
    assert sum(line.startswith("| sumo | ") for line in printed.splitlines()) == len(input_cues.CUES)
    traffic_stats.main(["--dataset", f"sumo={sumo_root}", "--split", "train", "--by-layout"])
    columns = [c.strip() for c in capsys.readouterr().out.splitlines()[0].strip("|").split("|")][1:]
    assert columns and all(c.startswith("sumo: ") and c.removeprefix("sumo: ") in SCENE_LAYOUTS for c in columns)

    train = TrainConfig(batch_size=2, epochs=1, learning_rate=1e-3, log_every_steps=1, checkpoint_every_steps=100, max_steps=1)
    ogm = lambda kind: OGMConfig(kind=kind, grid_size=32, patch=4, hidden=8, num_layers=1, kernel=3, heads=2, attention_window=2)
    setups = {name: common.Setup("tests (tiny)", ExperimentConfig(data=data, model=TINY_MODEL, train=train, dataset_dir=str(root)),
                                 ogm, tmp_path / "cross" / name)
              for name, data, root in (("highway-env", TINY, hw_root), ("sumo", sumo_config, sumo_root))}
    log = []
    markdown = cross_world.run(setups, [3], tmp_path / "cross", log=log.append)
    assert sum("training " in line for line in log) == 2  # 2 worlds x 1 seed
    for train_world in setups:
        for eval_world in setups:
            assert f"| {train_world} | {eval_world} | " in markdown
    assert "seeds [3]" in markdown and "trained on sumo: own sumo minus highway-env" in markdown
    assert "on sumo: trained on sumo minus trained on highway-env" in markdown
    assert "| figure | highway-env | sumo |" in markdown  # the traffic statistics beside it
    with open(tmp_path / "cross" / "cross_world.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and all(row["seeds"] == "1" for row in rows)
    # The two worlds' models differ; each is evaluated on both validation splits.
    assert len({row["pr_auc_mean"] for row in rows}) >= 3
    # A rerun reuses every model (trained.json), and the models of seed 3 live under seed-3/.
    cross_world.run(setups, [3], tmp_path / "cross", log=log.append)
    assert sum("training " in line for line in log) == 2
    assert (tmp_path / "cross" / "sumo" / "seed-3" / "models" / "ours" / "trained.json").is_file()


def test_seed_interval_is_the_t_interval():
    mean, half = cross_world.seed_interval([0.1, 0.2, 0.3])
    assert mean == pytest.approx(0.2) and half == pytest.approx(4.303 * 0.1 / np.sqrt(3))
    assert np.isnan(cross_world.seed_interval([0.5])[1])
