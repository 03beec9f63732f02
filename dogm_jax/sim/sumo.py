"""Traffic from Eclipse SUMO: road networks made here, demand drawn per seed, the ego one of the
simulated vehicles; recorded at 10 Hz into the same `TrafficRecord` as the highway-env source.

SUMO (Eclipse SUMO 1.28, EPL-2.0, PyPI ``eclipse-sumo`` + ``libsumo``) is the microscopic
simulator of traffic research: multi-lane car following (Krauss), lane changing (LC2013, with
3 s lateral manoeuvres here rather than SUMO's default jump between lanes), junction
right-of-way, traffic lights, roundabouts. This module

1. plans a road network from the scene's seed (`plan_network`): a freeway section with an
   off-ramp and an on-ramp whose acceleration lane ends (a lane drop: where stop-and-go waves
   start near capacity), an urban grid (signalised, priority and right-before-left junctions),
   an arterial with side streets, or a roundabout with its arms;
2. writes it as SUMO "plain" XML (nodes, edges) and builds the network with ``netconvert``
   (junction shapes, connections, traffic-light programs are SUMO's own);
3. draws the demand (`plan_demand`): flows between the network's entries and exits at a rate
   set by ``TrafficConfig.density`` (1 = moderate, 2-4 = near and beyond capacity: queues at red
   lights, congestion on the freeway), with a vehicle-type mix of cars, vans, trucks and buses;
4. runs SUMO in process (libsumo) for a warm-up (so the network is full when recording starts),
   inserts the ego on a long route and records every vehicle near the ego each frame.

The lane geometry (`network_geometry`: lane centre lines with their widths, junction polygons)
goes to `dogm_jax.sim.world.build_world`, which places the static world and the map as for
highway-env. SUMO's frame is right-handed (x east, y north) like the world frame; its vehicle
angle is clockwise from north and its position is the front bumper, converted here.

Determinism: the network and demand are pure functions of the seed; SUMO gets ``--seed`` and
is started and closed per scene, so a scene is the same whatever the process simulated before.
libsumo holds one simulation per process: do not call `simulate_sumo_traffic` from two threads.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import subprocess
import tempfile
from xml.sax.saxutils import quoteattr

import numpy as np

from dogm_jax.errors import DogmError
from dogm_jax.sim.traffic import LaneGeometry, TrafficConfig, TrafficRecord, clip_lane

SUMO_NETWORKS = ("freeway", "grid", "arterial", "roundabout")
WARMUP_S = 150.0  # simulated before the ego enters: the network fills and queues form
LANE_CHANGE_DURATION_S = 3.0

# Vehicle types: (id, SUMO vClass, annotation category, length, width, height, max speed m/s, accel, decel, share)
VEHICLE_TYPES = (
    ("car", "passenger", "car", 4.5, 1.85, 1.55, 50.0, 2.6, 4.5, 0.78),
    ("van", "delivery", "car", 5.3, 2.0, 2.2, 40.0, 2.0, 4.0, 0.10),
    ("truck", "truck", "truck", 10.0, 2.5, 3.6, 25.0, 1.1, 3.5, 0.08),
    ("bus", "bus", "bus", 12.0, 2.55, 3.2, 22.0, 1.2, 3.5, 0.04),
)
EGO_SIZE = (4.6, 1.9, 1.7)  # length, width, height: the ego of the highway-env source


class SumoError(DogmError):
    """SUMO is missing, or a network / simulation step failed (the message names the fix)."""


# ----------------------------------------------------------------------------- installation


def sumo_home() -> pathlib.Path:
    """The installed SUMO (the ``eclipse-sumo`` wheel's ``sumo`` package, or ``$SUMO_HOME``)."""
    try:
        import sumo
    except ImportError:
        home = os.environ.get("SUMO_HOME")
        if home and (pathlib.Path(home) / "bin").is_dir():
            return pathlib.Path(home)
        raise SumoError("SUMO is not installed: `pip install eclipse-sumo libsumo` (the project's default install brings both)") from None
    return pathlib.Path(sumo.__file__).parent


def _binary(name: str) -> str:
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoError(f"SUMO's {name} is missing at {path}; reinstall eclipse-sumo")
    return str(path)


def _libsumo():
    os.environ.setdefault("SUMO_HOME", str(sumo_home()))
    try:
        import libsumo
    except ImportError:
        raise SumoError("libsumo is not installed: `pip install libsumo` (same version as eclipse-sumo)") from None
    return libsumo


# ----------------------------------------------------------------------------- network plans


@dataclasses.dataclass(frozen=True)
class Node:
    id: str
    x: float
    y: float
    type: str = "priority"  # SUMO node type: priority, traffic_light, right_before_left, dead_end


@dataclasses.dataclass(frozen=True)
class Edge:
    id: str
    start: str
    end: str
    lanes: int
    speed: float  # m/s
    priority: int = 1
    shape: tuple[tuple[float, float], ...] = ()  # inner points; empty = straight
    # Whether the first / last shape point replaces the node position as the edge's end (a ramp
    # that leaves from the carriageway's side rather than from the node on its median side).
    shape_ends: tuple[bool, bool] = (False, False)


@dataclasses.dataclass(frozen=True)
class NetworkPlan:
    """A road network before netconvert: nodes, edges and where traffic enters and leaves.

    entries / exits: edge ids at the network's fringe; ego_origins / ego_exits: edges the ego's
    route may start on and end at (its route is the longest of the drawn pairs); urban: streets
    (parking, sidewalks) rather than a freeway.
    """

    kind: str
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    entries: tuple[str, ...]
    exits: tuple[str, ...]
    ego_origins: tuple[str, ...]
    ego_exits: tuple[str, ...]
    urban: bool


def _two_way(edges, a: Node, b: Node, lanes: int, speed: float, priority: int = 1):
    edges.append(Edge(f"{a.id}_{b.id}", a.id, b.id, lanes, speed, priority))
    edges.append(Edge(f"{b.id}_{a.id}", b.id, a.id, lanes, speed, priority))


def _freeway(rng) -> NetworkPlan:
    """Two carriageways 4 m apart; each: an off-ramp, then an on-ramp whose acceleration lane ends
    (and, in 60 % of the networks, one more lane after it)."""
    lanes = int(rng.integers(3, 6))
    speed = float(rng.choice([27.8, 33.3]))
    bottleneck = bool(rng.uniform() < 0.6)
    width = 3.2 * lanes
    nodes, edges, entries, exits, origins, ends = [], [], [], [], [], []
    for side, sign in (("e", 1.0), ("w", -1.0)):
        # Eastbound lanes lie right of (below) y = 0, westbound right of (above) y = 4.
        y0 = 0.0 if sign > 0 else 4.0
        x = [0.0, 700.0, 1300.0, 1300.0 + rng.uniform(200.0, 300.0), 2400.0]
        xs = x if sign > 0 else [2400.0 - v for v in x]
        chain = [Node(f"{side}{i}", xs[i], y0) for i in range(5)]
        nodes.extend(chain)
        # After the acceleration lane, a lane drop in a share of the scenes (a work zone, a
        # narrowing): the bottleneck where queues and stop-and-go waves start at high demand.
        lane_counts = [lanes, lanes, lanes + 1, lanes - 1 if bottleneck else lanes]
        for i in range(4):
            edges.append(Edge(f"{side}{i}_{side}{i + 1}", chain[i].id, chain[i + 1].id, lane_counts[i], speed, 3))
        out = -sign * (width + 40.0)  # the ramps leave to the right of the carriageway
        off = [Node(f"{side}off1", xs[1] + sign * 250.0, y0 + 0.4 * out), Node(f"{side}off2", xs[1] + sign * 450.0, y0 + 2.5 * out)]
        on = [Node(f"{side}on1", xs[2] - sign * 500.0, y0 + 2.5 * out), Node(f"{side}on2", xs[2] - sign * 250.0, y0 + 0.4 * out)]
        nodes.extend(off + on)
        # The ramps leave from / join the carriageway's outer edge (its nodes lie on the median
        # side): their first / last shape point is there, so a ramp never runs across the lanes.
        outer_edge = y0 - sign * width
        edges += [Edge(f"{side}off_a", chain[1].id, off[0].id, 1, 22.0, 2, ((xs[1] + sign * 40.0, outer_edge),), shape_ends=(True, False)),
                  Edge(f"{side}off_b", off[0].id, off[1].id, 1, 22.0, 2),
                  Edge(f"{side}on_a", on[0].id, on[1].id, 1, 22.0, 2),
                  Edge(f"{side}on_b", on[1].id, chain[2].id, 1, 22.0, 2, ((xs[2] + sign * 40.0, outer_edge),), shape_ends=(False, True))]
        entries += [f"{side}0_{side}1", f"{side}on_a"]
        exits += [f"{side}3_{side}4", f"{side}off_b"]
        origins.append(f"{side}0_{side}1")
        ends.append(f"{side}3_{side}4")
    return NetworkPlan("freeway", tuple(nodes), tuple(edges), tuple(entries), tuple(exits), tuple(origins), tuple(ends), urban=False)


def _junction_type(rng, p_signal: float, p_priority: float) -> str:
    u = rng.uniform()
    return "traffic_light" if u < p_signal else "priority" if u < p_signal + p_priority else "right_before_left"


def _grid(rng) -> NetworkPlan:
    """An urban grid of k x k junctions, blocks 70-150 m, 1-2 lanes a way, 60 m stubs at the fringe."""
    k = int(rng.integers(3, 6))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 150.0, k - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 150.0, k - 1))])
    lanes_x = rng.integers(1, 3, k)  # lanes a way of each east-west street (row j)
    lanes_y = rng.integers(1, 3, k)  # ... of each north-south street (column i)
    p_signal = rng.uniform(0.3, 0.8)
    nodes, edges, entries, exits = [], [], [], []
    grid = {}
    for i in range(k):
        for j in range(k):
            grid[i, j] = Node(f"n{i}_{j}", float(xs[i]), float(ys[j]), _junction_type(rng, p_signal, 0.7 * (1 - p_signal)))
            nodes.append(grid[i, j])
    for i in range(k):
        for j in range(k):
            if i + 1 < k:
                _two_way(edges, grid[i, j], grid[i + 1, j], int(lanes_x[j]), 13.9)
            if j + 1 < k:
                _two_way(edges, grid[i, j], grid[i, j + 1], int(lanes_y[i]), 13.9)
    stub = 60.0
    for i in range(k):
        for j in range(k):
            for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                if 0 <= i + di < k and 0 <= j + dj < k:
                    continue
                inner = grid[i, j]
                fringe = Node(f"f{i}_{j}_{di}{dj}", inner.x + di * stub, inner.y + dj * stub, "dead_end")
                nodes.append(fringe)
                lanes = int(lanes_x[j] if di else lanes_y[i])
                _two_way(edges, fringe, inner, lanes, 13.9)
                entries.append(f"{fringe.id}_{inner.id}")
                exits.append(f"{inner.id}_{fringe.id}")
    return NetworkPlan("grid", tuple(nodes), tuple(edges), tuple(entries), tuple(exits), tuple(entries), tuple(exits), urban=True)


def _arterial(rng) -> NetworkPlan:
    """A 1.4-1.8 km arterial (2 lanes a way, 50-60 km/h) crossed by side streets every 110-250 m;
    the big crossings signalised, the others priority for the arterial."""
    lanes = int(rng.integers(2, 4))
    speed = float(rng.choice([13.9, 16.7]))
    length = rng.uniform(1400.0, 1800.0)
    xs = [0.0]
    while xs[-1] < length:
        xs.append(xs[-1] + rng.uniform(110.0, 250.0))
    nodes, edges, entries, exits = [], [], [], []
    main = []
    for i, x in enumerate(xs):
        fringe = i in (0, len(xs) - 1)
        kind = "dead_end" if fringe else ("traffic_light" if rng.uniform() < 0.5 else "priority")
        main.append(Node(f"a{i}", float(x), 0.0, kind))
    nodes.extend(main)
    for a, b in zip(main[:-1], main[1:]):
        _two_way(edges, a, b, lanes, speed, 3)
    entries += [f"{main[0].id}_{main[1].id}", f"{main[-1].id}_{main[-2].id}"]
    exits += [f"{main[1].id}_{main[0].id}", f"{main[-2].id}_{main[-1].id}"]
    for node in main[1:-1]:
        side_lanes = 2 if node.type == "traffic_light" and rng.uniform() < 0.5 else 1
        for sign in (1.0, -1.0):
            if rng.uniform() < 0.15:  # a T-junction now and then
                continue
            far = Node(f"{node.id}s{int(sign)}", node.x, sign * rng.uniform(100.0, 160.0), "dead_end")
            nodes.append(far)
            _two_way(edges, far, node, side_lanes, 13.9, 1)
            entries.append(f"{far.id}_{node.id}")
            exits.append(f"{node.id}_{far.id}")
    origins = (f"{main[0].id}_{main[1].id}", f"{main[-1].id}_{main[-2].id}")
    ends = (f"{main[-2].id}_{main[-1].id}", f"{main[1].id}_{main[0].id}")
    return NetworkPlan("arterial", tuple(nodes), tuple(edges), tuple(entries), tuple(exits), origins, ends, urban=True)


def _roundabout(rng) -> NetworkPlan:
    """A roundabout (radius 14-24 m, 1-2 ring lanes, counter-clockwise) with 3-5 arms of 200-300 m;
    each arm has a priority junction with a side street halfway."""
    radius = rng.uniform(14.0, 24.0)
    ring_lanes = int(rng.integers(1, 3))
    arms = int(rng.integers(3, 6))
    angles = np.sort(np.mod(np.arange(arms) * 2 * np.pi / arms + rng.uniform(-0.25, 0.25, arms) + rng.uniform(0, 2 * np.pi), 2 * np.pi))
    nodes, edges, entries, exits, origins, ends = [], [], [], [], [], []
    ring = [Node(f"r{i}", float(radius * np.cos(a)), float(radius * np.sin(a))) for i, a in enumerate(angles)]
    nodes.extend(ring)
    for i in range(arms):
        a0, a1 = angles[i], angles[(i + 1) % arms] + (2 * np.pi if i + 1 == arms else 0.0)
        inner = np.linspace(a0, a1, max(3, int((a1 - a0) * radius / 3.0)))[1:-1]
        shape = tuple((float(radius * np.cos(a)), float(radius * np.sin(a))) for a in inner)
        edges.append(Edge(f"ring{i}", ring[i].id, ring[(i + 1) % arms].id, ring_lanes, 8.3, 5, shape))
    for i, a in enumerate(angles):
        arm_lanes = int(rng.integers(1, 3))
        direction = np.array([np.cos(a), np.sin(a)])
        mid_r, far_r = radius + rng.uniform(80.0, 140.0), radius + rng.uniform(200.0, 300.0)
        mid = Node(f"m{i}", *map(float, mid_r * direction), "priority")
        far = Node(f"f{i}", *map(float, far_r * direction), "dead_end")
        nodes += [mid, far]
        _two_way(edges, far, mid, arm_lanes, 13.9, 3)
        _two_way(edges, mid, ring[i], arm_lanes, 13.9, 3)
        normal = np.array([-direction[1], direction[0]])
        for sign in (1.0, -1.0):
            side = Node(f"m{i}s{int(sign)}", *map(float, mid_r * direction + sign * rng.uniform(80.0, 120.0) * normal), "dead_end")
            nodes.append(side)
            _two_way(edges, side, mid, 1, 11.1, 1)
            entries.append(f"{side.id}_{mid.id}")
            exits.append(f"{mid.id}_{side.id}")
        entries.append(f"{far.id}_{mid.id}")
        exits.append(f"{mid.id}_{far.id}")
        origins.append(f"{far.id}_{mid.id}")
        ends.append(f"{mid.id}_{far.id}")
    return NetworkPlan("roundabout", tuple(nodes), tuple(edges), tuple(entries), tuple(exits), tuple(origins), tuple(ends), urban=True)


_PLANNERS = {"freeway": _freeway, "grid": _grid, "arterial": _arterial, "roundabout": _roundabout}


def plan_network(kind: str, rng: np.random.Generator) -> NetworkPlan:
    """The road network of one scene of network type ``kind`` (a key of `SUMO_NETWORKS`)."""
    if kind not in _PLANNERS:
        raise ValueError(f"unknown SUMO network {kind!r}; use one of {SUMO_NETWORKS}")
    return _PLANNERS[kind](rng)


def _plain_xml(plan: NetworkPlan) -> tuple[str, str]:
    node_lines = [f'  <node id="{n.id}" x="{n.x:.2f}" y="{n.y:.2f}" type="{n.type}"/>' for n in plan.nodes]
    edge_lines = []
    for e in plan.edges:
        shape = ""
        if e.shape:
            by_id = {n.id: n for n in plan.nodes}
            start = [] if e.shape_ends[0] else [(by_id[e.start].x, by_id[e.start].y)]
            end = [] if e.shape_ends[1] else [(by_id[e.end].x, by_id[e.end].y)]
            points = [*start, *e.shape, *end]
            shape = " shape=" + quoteattr(" ".join(f"{x:.2f},{y:.2f}" for x, y in points))
        edge_lines.append(f'  <edge id="{e.id}" from="{e.start}" to="{e.end}" numLanes="{e.lanes}" speed="{e.speed:.2f}" priority="{e.priority}"{shape}/>')
    return ("<nodes>\n" + "\n".join(node_lines) + "\n</nodes>\n", "<edges>\n" + "\n".join(edge_lines) + "\n</edges>\n")


def build_network(plan: NetworkPlan, directory: pathlib.Path) -> pathlib.Path:
    """Write the plan as plain XML in ``directory`` and build ``net.net.xml`` with netconvert."""
    directory = pathlib.Path(directory)
    nodes, edges = _plain_xml(plan)
    (directory / "plan.nod.xml").write_text(nodes)
    (directory / "plan.edg.xml").write_text(edges)
    net = directory / "net.net.xml"
    command = [_binary("netconvert"), "-n", str(directory / "plan.nod.xml"), "-e", str(directory / "plan.edg.xml"),
               "-o", str(net), "--no-turnarounds", "true", "--roundabouts.guess", "true", "--junctions.corner-detail", "5",
               "--tls.default-type", "static", "--tls.cycle.time", "60", "--offset.disable-normalization", "true", "--no-warnings", "true"]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0 or not net.exists():
        raise SumoError(f"netconvert failed on the {plan.kind} network ({result.returncode}): {result.stderr.strip()[-800:]}")
    return net


# ----------------------------------------------------------------------------- geometry


def _resample(polyline: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """``(L, 2)`` points every ~``step_m`` along a polyline (its vertices' corners cut)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / step_m)) + 1))
    return np.stack([np.interp(s, arc, polyline[:, 0]), np.interp(s, arc, polyline[:, 1])], -1)


def _lane_geometry(shape, width: float, index: int, lanes: int, internal: bool) -> LaneGeometry:
    center = _resample(np.asarray(shape, np.float64))
    d = np.gradient(center, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    left = np.stack([-np.sin(heading), np.cos(heading)], -1)
    borders = np.stack([center - 0.5 * width * left, center + 0.5 * width * left])
    # Lines: striped between lanes of one edge, continuous at the edge's sides; none in junctions.
    types = (0, 0) if internal else (2 if index == 0 else 1, 1 if index < lanes - 1 else 2)
    return LaneGeometry(center, heading, np.full(len(center), width), borders, types)


def read_network(net_file):
    """The built network (sumolib's reader, internal junction lanes included)."""
    import sumolib

    return sumolib.net.readNet(str(net_file), withInternal=True)


def _same_street(a: str, b: str) -> bool:
    """Edge ids are "<from node>_<to node>": the reversed id is the same street the other way."""
    return a.split("_")[::-1] == b.split("_")


def reachable_exits(net, plan: NetworkPlan) -> dict[str, tuple[str, ...]]:
    """For each entry of the plan, the exits a vehicle can reach from it (breadth-first over the
    built network's connections; a U-turn back onto the entry's own street does not count)."""
    found = {}
    for entry in plan.entries:
        seen, todo = {entry}, [net.getEdge(entry)]
        while todo:
            edge = todo.pop()
            for nxt in edge.getOutgoing():
                if nxt.getID() not in seen:
                    seen.add(nxt.getID())
                    todo.append(nxt)
        found[entry] = tuple(e for e in plan.exits if e in seen and not _same_street(e, entry))
    return found


def network_geometry(net) -> tuple[tuple[LaneGeometry, ...], tuple[np.ndarray, ...]]:
    """Lanes (edges' and junctions' internal lanes, sampled every metre) and junction polygons
    of a network read by `read_network`."""
    lanes = []
    for edge in net.getEdges(withInternal=True):
        internal = edge.getFunction() == "internal"
        edge_lanes = edge.getLanes()
        for lane in edge_lanes:
            shape = np.asarray(lane.getShape(), np.float64)
            # SUMO writes some internal lanes as one segment of a few centimetres: left out.
            if len(shape) < 2 or (len(shape) == 2 and np.linalg.norm(shape[1] - shape[0]) < 0.5):
                continue
            lanes.append(_lane_geometry(shape, lane.getWidth(), lane.getIndex(), len(edge_lanes), internal))
    junctions = tuple(np.asarray(node.getShape(), np.float64) for node in net.getNodes() if len(node.getShape()) >= 3)
    return tuple(lanes), junctions


# ----------------------------------------------------------------------------- demand

# Vehicles per hour per lane of an entry at density 1 (free flow; density 3 is near capacity on
# the freeway, queues through the signals in town).
_ENTRY_RATE_VPH = {"freeway": 700.0, "grid": 110.0, "arterial": 150.0, "roundabout": 140.0}


def _vtypes_xml(speed_factor: float) -> str:
    lines = ['  <vTypeDistribution id="mix">']
    for name, vclass, _, length, width, height, vmax, accel, decel, share in VEHICLE_TYPES:
        lines.append(f'    <vType id="{name}" vClass="{vclass}" length="{length}" width="{width}" height="{height}" maxSpeed="{vmax}" '
                     f'accel="{accel}" decel="{decel}" sigma="0.5" speedFactor="normc({speed_factor:.3f},0.1,0.2,2)" probability="{share}"/>')
    lines.append("  </vTypeDistribution>")
    length, width, height = EGO_SIZE
    lines.append(f'  <vType id="ego" vClass="passenger" length="{length}" width="{width}" height="{height}" accel="2.6" decel="4.5" sigma="0.3" '
                 f'speedFactor="{speed_factor:.3f}" speedDev="0"/>')
    return "\n".join(lines)


def plan_demand(plan: NetworkPlan, reachable: dict[str, tuple[str, ...]], density: float, duration_s: float,
                rng: np.random.Generator) -> list[tuple[float, str, str]]:
    """Trips ``(depart_s, from_edge, to_edge)`` sorted by departure: Poisson arrivals at every entry
    (rate ∝ its lanes × ``density``), each to a random exit reachable from it (`reachable_exits`),
    drawn in proportion to the exit's lanes (freeway off-ramps: about 15 % of the traffic)."""
    lanes = {edge.id: edge.lanes for edge in plan.edges}
    trips = []
    for entry in plan.entries:
        exits = reachable[entry]
        if not exits:
            continue
        rate = _ENTRY_RATE_VPH[plan.kind] * density * lanes[entry] / 3600.0
        if plan.kind == "freeway" and "on" in entry:
            rate = 0.6 * _ENTRY_RATE_VPH["freeway"] * density / 3600.0
        # Exits weighted by their lanes; a freeway off-ramp takes about 15 % of the traffic.
        weight = np.array([0.75 if plan.kind == "freeway" and "off" in e else float(lanes[e]) for e in exits])
        weight /= weight.sum()
        t = rng.exponential(1.0 / rate)
        while t < duration_s:
            trips.append((float(t), entry, exits[int(rng.choice(len(exits), p=weight))]))
            t += rng.exponential(1.0 / rate)
    trips.sort()
    return trips


def _routes_xml(trips, speed_factor: float) -> str:
    lines = ["<routes>", _vtypes_xml(speed_factor)]
    for i, (depart, start, end) in enumerate(trips):
        lines.append(f'  <trip id="v{i}" type="mix" depart="{depart:.2f}" from="{start}" to="{end}" departLane="free" departSpeed="avg"/>')
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- simulation


@dataclasses.dataclass(frozen=True)
class SumoRun:
    """What one SUMO scene drew besides the traffic: its network plan and the ego's route."""

    plan: NetworkPlan
    ego_route: tuple[str, ...]
    trips: int


def _yaw(angle_deg: float) -> float:
    """SUMO angle (degrees clockwise from north) -> yaw (radians counter-clockwise from east)."""
    return float(np.angle(np.exp(1j * np.radians(90.0 - angle_deg))))


def _ego_route(traci, plan: NetworkPlan, rng) -> tuple[str, ...]:
    """The longest route from a random ego origin to any ego exit (ties: the first)."""
    origin = plan.ego_origins[int(rng.integers(len(plan.ego_origins)))]
    best = ()
    best_length = -1.0
    for end in plan.ego_exits:
        if _same_street(end, origin):
            continue
        route = traci.simulation.findRoute(origin, end)
        if route.edges and route.length > best_length:
            best, best_length = tuple(route.edges), route.length
    if not best:
        raise SumoError(f"{plan.kind} network: no route from {origin} to any exit")
    return best


def simulate_sumo_traffic(config: TrafficConfig, network: str, region_margin_m: float = 110.0,
                          record_radius_m: float = 150.0) -> tuple[TrafficRecord, SumoRun]:
    """Simulate one SUMO scene of network type ``network`` and record it (deterministic given the config).

    The record is ``unusable`` (the scene is redrawn) when the ego could not enter the network
    within 30 s, collided, was teleported by SUMO (stuck for two minutes) or reached the end of
    its route before the last frame. Vehicles are recorded within ``record_radius_m`` of the ego;
    the lane geometry is kept within ``region_margin_m`` of its path (beyond the annotation range).
    """
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 23]))
    plan = plan_network(network, rng)
    step_s = config.frame_interval_s / config.substeps
    with tempfile.TemporaryDirectory(prefix="dogm-sumo-") as tmp:
        directory = pathlib.Path(tmp)
        net_file = build_network(plan, directory)
        net = read_network(net_file)
        lanes, junctions = network_geometry(net)
        trips = plan_demand(plan, reachable_exits(net, plan), config.density, WARMUP_S + config.duration_s + 30.0, rng)
        routes = directory / "demand.rou.xml"
        routes.write_text(_routes_xml(trips, config.speed_factor))
        traci = _libsumo()
        traci.start(["sumo", "-n", str(net_file), "-r", str(routes), "--seed", str(config.seed % (2**31)),
                     "--step-length", f"{step_s:.4f}", "--lanechange.duration", str(LANE_CHANGE_DURATION_S),
                     "--time-to-teleport", "120", "--collision.action", "warn", "--no-step-log", "true",
                     "--no-warnings", "true", "--duration-log.disable", "true", "--device.rerouting.probability", "0"])
        try:
            route = _ego_route(traci, plan, rng)
            recorded = _record(traci, config, plan, route, rng, step_s, record_radius_m)
        finally:
            traci.close()
    num_frames = config.num_frames
    times = np.arange(num_frames) * config.frame_interval_s
    if recorded is None:
        empty = np.zeros((num_frames, 0))
        traffic = TrafficRecord(times, np.zeros((num_frames, 6)), np.zeros(num_frames), np.zeros(0, np.int64), np.zeros(0, "<U16"),
                                empty.astype(bool), np.zeros((num_frames, 0, 6)), empty, (), unusable=True)
        return traffic, SumoRun(plan, route, len(trips))
    ego_box, ego_speed, tracks, rows, unusable = recorded
    num_tracks = len(tracks)
    present = np.zeros((num_frames, num_tracks), bool)
    box = np.zeros((num_frames, num_tracks, 6))
    speed = np.zeros((num_frames, num_tracks))
    for t, frame_rows in enumerate(rows):
        for n, b, v in frame_rows:
            present[t, n], box[t, n], speed[t, n] = True, b, v
    lo = ego_box[:, :2].min(0) - region_margin_m
    hi = ego_box[:, :2].max(0) + region_margin_m
    clipped = tuple(piece for lane in lanes for piece in clip_lane(lane, lo, hi))
    near_junctions = tuple(j for j in junctions if np.all(j.max(0) >= lo) and np.all(j.min(0) <= hi))
    traffic = TrafficRecord(
        times=times, ego_box=ego_box, ego_speed=ego_speed,
        track_ids=np.arange(1, num_tracks + 1, dtype=np.int64),
        category=np.array(tracks, dtype="<U16"),
        present=present, box=box, speed=speed, lanes=clipped, unusable=unusable, junctions=near_junctions)
    return traffic, SumoRun(plan, route, len(trips))


EGO_LEAD_S = 20.0  # the ego drives this long before the first frame (into the network, up to speed)
EGO_ENTRY_WAIT_S = 30.0


def _record(traci, config: TrafficConfig, plan: NetworkPlan, route, rng, step_s: float, record_radius_m: float):
    """Warm up, insert the ego, let it drive in, then step and read every frame.

    Returns ``(ego_box (T, 6), ego_speed (T,), tracks (each track's category), rows, unusable)``, or None when the ego
    could not enter its route (a queue back to the network's fringe).
    """
    category = {name: cat for name, _, cat, *_ in VEHICLE_TYPES}
    height = {name: h for name, _, _, _, _, h, *_ in VEHICLE_TYPES}
    for _ in range(int(round((WARMUP_S - EGO_LEAD_S) / step_s))):
        traci.simulationStep()
    traci.route.add("ego_route", list(route))
    # On the freeway the ego starts where it meets the ramps (and their queues) while recorded.
    depart_pos = f"{rng.uniform(50.0, 650.0):.1f}" if plan.kind == "freeway" else "base"
    traci.vehicle.add("ego", "ego_route", typeID="ego", depart="now", departLane="best", departSpeed="max", departPos=depart_pos)
    waited = 0
    while "ego" not in traci.vehicle.getIDList():
        traci.simulationStep()
        waited += 1
        if waited * step_s > EGO_ENTRY_WAIT_S:
            return None
    for _ in range(int(round(EGO_LEAD_S / step_s))):
        traci.simulationStep()
    tracks: list[str] = []  # each track's category (its size is in every box)
    index: dict[str, int] = {}
    rows, ego_boxes, ego_speeds = [], [], []
    unusable = "ego" not in traci.vehicle.getIDList()
    for frame in range(config.num_frames):
        if frame > 0:
            for _ in range(config.substeps):
                traci.simulationStep()
            unusable |= "ego" in traci.simulation.getCollidingVehiclesIDList()
            unusable |= "ego" in traci.simulation.getStartingTeleportIDList()
        if "ego" not in traci.vehicle.getIDList():
            return np.zeros((config.num_frames, 6)), np.zeros(config.num_frames), [], [[]] * config.num_frames, True
        ego = _box(traci, "ego", EGO_SIZE)
        ego_boxes.append(ego)
        ego_speeds.append(float(traci.vehicle.getSpeed("ego")))
        frame_rows = []
        for vid in traci.vehicle.getIDList():
            if vid == "ego":
                continue
            type_id = traci.vehicle.getTypeID(vid)
            size = (traci.vehicle.getLength(vid), traci.vehicle.getWidth(vid), height[type_id])
            b = _box(traci, vid, size)
            if np.hypot(b[0] - ego[0], b[1] - ego[1]) > record_radius_m:
                continue
            if vid not in index:
                index[vid] = len(tracks)
                tracks.append(category[type_id])
            frame_rows.append((index[vid], b, float(abs(traci.vehicle.getSpeed(vid)))))
        rows.append(frame_rows)
    return np.asarray(ego_boxes, np.float64), np.asarray(ego_speeds), tracks, rows, bool(unusable)


def _box(traci, vid: str, size) -> list[float]:
    """``[cx, cy, yaw, length, width, height]`` of a vehicle (SUMO gives its front bumper)."""
    x, y = traci.vehicle.getPosition(vid)
    yaw = _yaw(traci.vehicle.getAngle(vid))
    length = size[0]
    return [x - 0.5 * length * np.cos(yaw), y - 0.5 * length * np.sin(yaw), yaw, *size]
