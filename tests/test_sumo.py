"""The SUMO world: networks made by the package, demand that reaches its exits, scenes that are
a pure function of their seed (after other scenes, in a fresh process), traffic that behaves as
the regimes it is drawn for (free flow, queues), and the map's junction flag."""

import hashlib

import numpy as np
import pytest
from test_determinism import run_python

from dogm_jax.data.raster import junction_near
from dogm_jax.scene import VectorMap
from dogm_jax.sim import sumo
from dogm_jax.sim.scene import SimConfig, SimSource
from dogm_jax.sim.traffic import TrafficConfig


@pytest.mark.parametrize("kind", sumo.SUMO_NETWORKS)
def test_every_network_type_builds_with_its_junctions_and_every_entry_reaches_an_exit(kind, tmp_path):
    for seed in range(2):
        plan = sumo.plan_network(kind, np.random.default_rng(seed))
        folder = tmp_path / f"{kind}-{seed}"
        folder.mkdir()
        net = sumo.read_network(sumo.build_network(plan, folder))
        reachable = sumo.reachable_exits(net, plan)
        assert all(reachable[entry] for entry in plan.entries), {e: r for e, r in reachable.items() if not r}
        lanes, junctions = sumo.network_geometry(net)
        assert lanes and all(np.all(lane.width > 2.5) and len(lane.center) >= 2 for lane in lanes)
        # Lane centre lines sampled about every metre, headings along them.
        for lane in lanes[:20]:
            step = np.linalg.norm(np.diff(lane.center, axis=0), axis=1)
            assert step.max() <= 1.05
            d = np.diff(lane.center, axis=0)
            assert np.allclose(np.cos(np.arctan2(d[:, 1], d[:, 0]) - lane.heading[:-1]), 1.0, atol=0.05)
        if kind == "roundabout":
            assert len(net.getRoundabouts()) == 1
        if kind in ("grid", "arterial") and any(n.type == "traffic_light" for n in plan.nodes):
            assert net.getTrafficLights()
        if kind == "freeway":
            lanes_of = {e.id: e.lanes for e in plan.edges}
            for side in "ew":  # the acceleration lane after the on-ramp
                assert lanes_of[f"{side}2_{side}3"] == lanes_of[f"{side}1_{side}2"] + 1
                # The off-ramp leaves from the carriageway's outer (rightmost) lane, not across it.
                start = np.asarray(net.getEdge(f"{side}off_a").getLanes()[0].getShape()[0])
                mainline = net.getEdge(f"{side}0_{side}1").getLanes()
                right, left = (np.asarray(mainline[i].getShape()[-1]) for i in (0, -1))
                assert abs(start[1] - right[1]) < 3.5 < abs(start[1] - left[1])  # lateral (the freeway runs along x)


def test_bad_network_and_missing_route_fail_clearly():
    with pytest.raises(ValueError, match="unknown SUMO network 'motorway'"):
        sumo.plan_network("motorway", np.random.default_rng(0))
    with pytest.raises(ValueError, match="scene_type"):
        TrafficConfig(scene_type="sumo-motorway")


def sumo_digest(scene_type: str, seed: int = 4) -> str:
    """Digest of a SUMO scene's traffic and one lidar sweep (index 3 of SimSource(2, seed))."""
    config = SimConfig(scene_types=(scene_type,), duration_s=1.0)
    sim = SimSource(2, seed=seed, config=config).simulate("sim-0001")
    tr, frame = sim.traffic, sim.frame(3)
    arrays = (tr.box, tr.speed, tr.present, tr.ego_box, tr.ego_speed, sim.world.parked_cars, frame.points, frame.mask)
    return hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest()


@pytest.mark.slow
def test_a_sumo_scene_is_identical_by_seed_after_other_scenes_and_in_a_fresh_process():
    fresh = run_python("import sys; sys.path.insert(0, 'tests'); from test_sumo import sumo_digest; print(sumo_digest('sumo-grid'))")
    first = sumo_digest("sumo-grid")
    assert first == fresh
    # Another SUMO scene and a highway-env intersection in between change nothing.
    sumo_digest("sumo-roundabout")
    SimSource(1, seed=1, config=SimConfig(scene_types=("intersection",), duration_s=1.0)).simulate("sim-0000")
    assert sumo_digest("sumo-grid") == first
    assert sumo_digest("sumo-grid", seed=5) != first


@pytest.mark.slow
def test_demand_sets_the_regime_from_free_flow_to_queues():
    """The same network at low and high demand: more vehicles near the ego, slower; the freeway's
    traffic is all moving while town traffic queues at its junctions."""
    def figures(scene_type, density, seed=2):
        tr, _ = sumo.simulate_sumo_traffic(TrafficConfig(scene_type=scene_type, duration_s=4.0, density=density, seed=seed),
                                           scene_type.removeprefix("sumo-"))
        near = tr.present & (np.linalg.norm(tr.box[..., :2] - tr.ego_box[:, None, :2], axis=-1) < 60.0)
        return near.sum(1).mean(), (tr.speed[near] > 0.5).mean(), tr
    low, low_moving, _ = figures("sumo-freeway", 0.7)
    high, high_moving, tr = figures("sumo-freeway", 3.0)
    print(f"freeway: {low:.1f} vehicles within 60 m at demand 0.7, {high:.1f} at 3.0; moving {low_moving:.2f} / {high_moving:.2f}")
    assert high > 1.5 * low and low_moving == 1.0 and high_moving > 0.9
    # Vehicle types: cars, vans, trucks and buses with their sizes; nobody drives on the ego.
    assert set(tr.category) <= {"car", "truck", "bus"} and "car" in set(tr.category)
    assert np.all(np.linalg.norm(tr.box[..., :2] - tr.ego_box[:, None, :2], axis=-1)[tr.present] > 1.0)
    town, town_moving, _ = figures("sumo-arterial", 3.0)
    print(f"arterial at demand 3.0: {town:.1f} vehicles within 60 m, moving {town_moving:.2f}")
    assert town >= 5 and town_moving < 0.9


def lane(x0, y0, x1, y1, step=1.0):
    n = int(np.hypot(x1 - x0, y1 - y0) / step) + 1
    center = np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], -1)
    return center, np.full(n, np.arctan2(y1 - y0, x1 - x0))


def make_map(*lanes):
    return VectorMap(drivable_area=(), lane_centerlines=tuple(c for c, _ in lanes), lane_headings=tuple(h for _, h in lanes),
                     lane_dividers=(), road_edges=())


def test_junction_flag_marks_crossing_lanes_only():
    crossing = make_map(lane(-50, 0, 50, 0), lane(0, -50, 0, 50))
    assert junction_near(crossing, [0.0, 0.0]) and junction_near(crossing, [10.0, 5.0])
    assert not junction_near(crossing, [0.0, 40.0])
    assert not junction_near(crossing, [40.0, 40.0])
    parallel = make_map(lane(-50, 0, 50, 0), lane(50, 3.2, -50, 3.2), lane(-50, -3.2, 50, -3.2))
    assert not junction_near(parallel, [0.0, 0.0])
    # A lane joining the next at a 45 degree bend, end to end, is not a junction.
    bend = make_map(lane(-30, 0, 0, 0), lane(0, 0, 20, 20))
    assert not junction_near(bend, [0.0, 0.0])
    # A shallow merge (an on-ramp at 10 degrees) is not one either.
    merge = make_map(lane(-50, 0, 50, 0), lane(-40, -40 * np.tan(np.radians(10)) - 0.0, 10, 10 * np.tan(np.radians(10))))
    assert not junction_near(merge, [0.0, 0.0])
