"""The four-state dynamic occupancy grid filter (CMCDOT-style), as pure JAX functions.

State per cell: masses of free (F), occupied-static (S), occupied-dynamic (D) and unknown (U),
summing to 1. The velocity distribution of the dynamic mass is carried by a fixed number N of
particles whose weights are dynamic mass: the particles in a cell sum to that cell's predicted D.

One step (`step`) is: inverse sensor model -> predict -> update -> birth -> resample.

Predict (dt seconds): every mass keeps a fraction ``keep = exp(-dt / tau)``, the rest ages into U.
F and S stay in their cells; particles move at constant velocity with process noise (or, with
``turn_rate_noise_rad_per_sqrt_s > 0``, the default, in a coordinated turn: each particle's
velocity turns at its own turn rate, a random walk that the face turn rate below measures) and carry the dynamic mass into the cells they reach (``D_p = segment_sum(weights)``,
capped at 1); incoming dynamic mass displaces F and S proportionally. The net dynamic mass that
clearly leaves a cell (more than ``vacancy_threshold`` of it) becomes *vacated* unknown mass, which
the measurement resolves: free where the scan sees free space, static where it still sees occupancy
(the mass had not moved), except for the share ``A = vacancy_arrival_gate * exp(-a /
vacancy_arrival_time_s)`` of it in a cell that occupancy arrived in out of predicted free space
``a`` seconds ago and has not left since (`edge_events`), which is born like occupancy out of
unknown space: along a car's sliding side face, the next part of the car takes the place of the
mass that moved on. A side face that came out of unknown space (a car leaving a shadow) has no
arrivals; there the share ``vacancy_motion_gate * M * dominance`` of it is born so, with M the
motion evidence below and ``dominance`` how clearly the mass that left was most of the cell's
occupancy (`_vacated_dominance`: stray particles leaving a static cell are not). Particles that leave a cell the scan still measures occupied are
penalised (``vacancy_check``): a shadow edge sweeping a wall, or a roof coming into view as the ego
drives up, moves like an object to the particles but leaves occupancy behind. Particles that leave
the grid, or become non-finite, die (weight 0) and are counted.

Update with the measurement masses ``(m_O, m_F, m_U = 1 - m_O - m_F)`` (Dempster's rule, the
conflict ``K = (S_p + D_p) m_F`` normalised away), except that occupancy seen where the prediction
had none is *born* instead of discarded:

    F+ = [F_p (1 - m_O) + U_p m_F] / (1 - K)
    S+ = [S_p (1 - m_F) + ((1 - beta) U'_p + V_p + (1 - gamma) F_p) m_O] / (1 - K)
    D+ = [D_p (1 - m_F) + (beta U'_p + gamma F_p) m_O] / (1 - K)
    U+ = [U_p m_U] / (1 - K)

with ``V_p`` the vacated mass that returns static (all of it but that share) and
``U'_p = U_p - V_p`` the other unknown mass, ``gamma =
appearance_dynamic_fraction`` (occupancy appearing in predicted free space is what a moving object
does) and ``beta = beta_0 + (gamma - beta_0) max(M, A)``: occupancy out of unknown space is born mostly
static (``beta_0 = unknown_birth_dynamic_fraction``) unless there is *motion evidence* M near the
cell: conflict between prediction and measurement (``S_p m_F + F_p m_O``, an object left or
arrived; arrivals only in cells with a return, and not beside a surface that the scan reveals
out of unknown space or sees again as static, `arrival_cells`; departures only away from returns
and from static occupancy the scan did not see, `departure_cells`) within ``motion_radius_m``,
lately (`motion_evidence`).
The inside of a receding car, seen as its rear face moves on, is born dynamic that way; a static
object never produces such conflict, whatever the ego does, so its newly seen parts are born
static. The four still sum to 1.
The new dynamic mass (the last term of D+) is explained by the persistent particles in proportion
``rho = D_p / (D_p + p_B (1 - D_p))`` (``p_B = birth_probability``): they are scaled up by it, as
in the particle DOGM of Nuss et al., and only the share ``1 - rho`` is born. Persistent particles
are thus reweighted by ``(1 - m_F) / (1 - K) + rho new / D_p`` of their cell; the newborn mass is
given to N_b particles, placed in cells by systematic sampling proportional to it (uniform inside
the cell; velocities from a Gaussian prior clipped at ``max_speed_mps``, except every other one,
which is born near the mean velocity of the dynamic mass around its cell). Birth mass in cells
that drew no newborn particle (too small to sample) goes to S and is counted. Finally the N + N_b
particles are resampled systematically back to N equal-weight particles.

Edge velocity (`edge_events`, `edge_velocity`): the newborn mass sits where a moving object's
surface is new, at its leading end, where no particle knows the speed yet; born from the broad
prior, its slow particles survived inside the body (measured occupied whatever their speed)
and the estimate lagged by about L / (2 t) for a car of length L seen for t seconds. So each cell
remembers when occupancy last arrived in it out of predicted free space and when it last left it;
the times of these events form a surface whose gradient, fitted per block, is the inverse normal
velocity of the edge that passed (``v . g = 1``); the constraints of a block's neighbourhood
(front, rear and sides have different normals) are solved for ``v``, and newborn particles where
that is valid (and meets its constraints: ``edge_max_residual``) are born near it. Occupancy out
of unknown space (shadows, roofs) makes no events.
The same constraints are a velocity measurement of the persistent particles (`edge_likelihood`,
on by default): the occupancy confirms every speed that keeps a particle on a car's body, so
born slow, particles lingered there for L / dv; they are reweighted by how well their velocity
meets the normal speeds of the edges around them (each cell's mass kept), where those edges
agree with the particles' own mean well enough (a gate: a fast front crossing a 1 m block within
one scan leaves only a side face's flicker to fit).

Face heading (`face_orientation`, `face_heading_likelihood`, on by default): the occupancy confirms
every heading that keeps a particle on a car's body too, and nothing in a cell tells a car's
current heading from the one it had a second ago, so in a turn the particles lagged it (1.8 m/s
of error at 7 m/s and 0.35 rad/s). The measured faces do: a car's sides and ends are parallel
and perpendicular to its motion. Per block, the occupancy gradients' orientation modulo 90
degrees (the mean of ``exp(4 i phi)`` over the gradients of the block's neighbourhood, weighted
by ``|grad|^4``: a side and an end, or a face seen from either side, add up instead of cancelling)
and its coherence ``c`` in [0, 1] are a heading measurement; persistent particles faster than
1 m/s are reweighted by the von Mises likelihood ``exp(kappa c (cos 4 (theta - psi) - 1))`` of
their heading ``theta`` (``kappa = face_heading_concentration``), each cell's mass kept.

Face turn rate (`face_turn_rate`, `face_turn_rate_likelihood`, on by default with turning
particles): a heading measured afresh each scan still lags a turn, because the particles'
headings follow it only by their random walk (5.8 degrees behind after 2 s at 0.35 rad/s). A
rigid body's faces all turn at its yaw rate, so the rotation of the faces' orientation of the
posterior occupancy between two steps is a turn-rate measurement per block; the persistent
particles' turn rates are reweighted by its Gaussian likelihood. And where the particles of a
block's neighbourhood turn (a mean above ``edge_turn_gate_rad_per_s``), the edge velocity is not
used: its plane fits assume translation, and on a turning car they mix a side's outward sweep
with its front end's slide and ask for more speed than the body has.

Where the choices come from: the four states, static mass without particles and birth out of
unknown space follow CMCDOT (Rummelhard et al. 2015); the persistent/newborn split with p_B, the
Dempster-Shafer combination and the multiplicative particle reweighting follow Nuss et al. (2018),
who classify static/dynamic afterwards from the particles' velocities instead; that velocity
test cannot tell a shadow edge from a car (both move consistently), so the split here is decided
by conflict with observed free space, as in the evidential grids of Steyer et al. (2018), where
only cells seen free before count as evidence of motion. The vacancy check, the vacancy's
arrival and motion gates, the motion neighbourhood and its guards (`arrival_cells`,
`departure_cells`) are this implementation's own; so is the edge velocity, which borrows the
time-surface flow of event cameras (Benosman et al. 2014, local plane fits of event times) and
gives the births, and through the edge likelihood the persistent particles, the kind of velocity
information that a radar's Doppler gives the particle DOGM of Nuss et al. (2018) with such a
sensor; the likelihood's gate is the validation gate of target tracking. The face heading is the
heading that object-level lidar trackers take from an L-shape or box fit of a car's returns
(e.g. Zhang et al. 2017, "Efficient L-shape fitting for vehicle detection using laser scanners"),
measured per block without segmenting objects, as the four-fold orientation field of image
analysis (the ``exp(4 i phi)`` average of structure-tensor methods); none of the three filters
above uses the shape of the occupancy for the particles' velocities. The turning particles are
the coordinated-turn model of target tracking (as in IMM trackers' CT mode); their turn rate
measured from the faces' rotation is this implementation's own.

Everything is static-shaped: `jit`, `vmap` (batches of sequences) and `lax.scan` (time, in `run`)
apply without retracing. Randomness is explicit: `draw_step_noise` draws every random number a
step uses, and `step_with_noise` is deterministic given them (`reference.py` consumes the same).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dogm_jax.checks import check_shape
from dogm_jax.filter import fusion
from dogm_jax.filter.params import FilterParams
from dogm_jax.filter.sensor import Evidence, SensorDiagnostics, inverse_sensor_model, neighbourhood_min

_TINY = 1e-12
_NEVER_S = 1e3  # the age of an edge event that never happened (ages are capped here)


class Particles(NamedTuple):
    """Particles of the dynamic mass, each field ``(N,)`` float32 (grid frame, metres and m/s)."""

    x: jax.Array
    y: jax.Array
    vx: jax.Array
    vy: jax.Array
    turn_rate: jax.Array  # rad/s, counter-clockwise: the velocity turns at this rate (0 = straight)
    weight: jax.Array  # dynamic mass carried; 0 = dead


class FilterState(NamedTuple):
    """The filter state: four ``(H, W)`` float32 mass grids summing to 1, and the particles."""

    free: jax.Array
    static: jax.Array
    dynamic: jax.Array
    unknown: jax.Array
    particles: Particles
    motion: jax.Array  # (Hc, Wc) recent motion evidence per block of cells, in [0, 1] (see `motion_evidence`)
    edge_age: jax.Array  # (2, H, W) seconds since occupancy last arrived in (0) / left (1) each cell (see `edge_events`)


class StepNoise(NamedTuple):
    """Every random number one step uses (standard normal or uniform in [0, 1))."""

    position: jax.Array  # (N, 2) zero mean, unit variance: particle position noise
    velocity: jax.Array  # (N, 2) zero mean, unit variance: particle velocity noise
    birth_offset: jax.Array  # (N_b, 2) uniform: newborn position inside its cell (row, col)
    birth_velocity: jax.Array  # (N_b, 2) normal: newborn velocity
    birth_u0: jax.Array  # () uniform: systematic sampling offset of the newborn cells
    resample_u0: jax.Array  # () uniform: systematic resampling offset
    turn_rate: jax.Array  # (N,) zero mean, unit variance: particle turn-rate noise


class StepDiagnostics(NamedTuple):
    """Counts and masses of one step (scalars)."""

    sensor: SensorDiagnostics
    dt_invalid: jax.Array  # 1 if dt was NaN/inf/negative (the step then used dt = 0)
    particles_left_grid: jax.Array  # live particles predicted outside the grid (killed)
    particles_nonfinite: jax.Array  # live particles whose prediction was NaN/inf (killed)
    newborn_mass: jax.Array  # dynamic mass given to newborn particles
    unplaced_birth_mass: jax.Array  # dynamic birth mass too small to draw a particle (moved to S)
    dynamic_mass: jax.Array  # total D after the step


class Prediction(NamedTuple):
    """The predicted state before the measurement (grids ``(H, W)``, particles ``(N,)``)."""

    free: jax.Array
    static: jax.Array
    dynamic: jax.Array
    unknown: jax.Array
    vacated: jax.Array  # (H, W) the part of unknown that is dynamic mass which left the cell
    particles: Particles  # moved; weights aged, not yet capped
    cell: jax.Array  # (N,) int32 flat cell of each particle (0 for dead ones)
    cap: jax.Array  # (H, W) factor bringing the particle weights of a cell to the capped D
    left_grid: jax.Array
    nonfinite: jax.Array


class Posterior(NamedTuple):
    """Masses after the measurement (``(H, W)``); dynamic split into persistent and newborn."""

    free: jax.Array
    static: jax.Array
    unknown: jax.Array
    dynamic_persistent: jax.Array
    dynamic_birth: jax.Array
    particle_factor: jax.Array  # (H, W) reweighting of the persistent particles in each cell


def init(params: FilterParams) -> FilterState:
    """All-unknown grids and N dead particles."""
    shape = params.grid.shape
    zeros = jnp.zeros(shape, jnp.float32)
    p = jnp.zeros((params.num_particles,), jnp.float32)
    _, hc, wc = motion_blocks(params)
    never = jnp.full((2,) + shape, _NEVER_S, jnp.float32)
    return FilterState(zeros, zeros, zeros, jnp.ones(shape, jnp.float32), Particles(p, p, p, p, p, p), jnp.zeros((hc, wc), jnp.float32), never)


def turns(params: FilterParams) -> bool:
    """Whether the particles carry turn rates (static: ``turn_rate_noise_rad_per_sqrt_s > 0``);
    without them the step compiles with neither the turn-rate noise nor the rotation."""
    return params.turn_rate_noise_rad_per_sqrt_s > 0


def uses_edge_likelihood(params: FilterParams) -> bool:
    """Whether the step tests the persistent particles against the edge constraints (static:
    the edge velocity on and ``edge_likelihood_std > 0``; see `edge_likelihood`)."""
    return params.edge_velocity and params.edge_likelihood_std > 0


def uses_face_heading(params: FilterParams) -> bool:
    """Whether the step reweights particles by the faces' heading (static:
    ``face_heading_concentration > 0``; see `face_heading_likelihood`)."""
    return params.face_heading_concentration > 0


def uses_face_turn_rate(params: FilterParams) -> bool:
    """Whether the step tests the turning particles' turn rates against the faces' rotation
    (static: turning particles and ``face_turn_rate_std_rad_per_s > 0``; see `face_turn_rate`)."""
    return turns(params) and params.face_turn_rate_std_rad_per_s > 0


def uses_edge_turn_gate(params: FilterParams) -> bool:
    """Whether the edge velocity is left out where the particles turn (static: turning particles,
    the edge velocity and ``edge_turn_gate_rad_per_s > 0``; see `local_mean_velocity`)."""
    return turns(params) and params.edge_velocity and params.edge_turn_gate_rad_per_s > 0


def draw_step_noise(key, params: FilterParams) -> StepNoise:
    """Draw the random numbers of one step from ``key``."""
    n, nb = params.num_particles, params.num_birth_particles
    # All of it comes from a counter-based hash of (index, a per-step seed drawn from the key)
    # instead of threefry: threefry's 20 rounds cost ~6 ms for 2N words at N = 2^18 on a 2-core
    # CPU, the hash (a Weyl sequence through murmur3's 32-bit finaliser, as in SplitMix)
    # ~0.3 ms. Each 32-bit word gives two 16-bit uniforms (65,536 levels are plenty for noise).
    seeds = jax.random.bits(key, (3,), jnp.uint32)
    turning = turns(params)
    words = _hash32(jnp.arange(2 * (n + nb) + turning * n, dtype=jnp.uint32) * jnp.uint32(0x9E3779B9) + seeds[0])
    # Each word's low and high halves, as two arrays (not one (M, 2) array: XLA wrote that
    # interleaved layout in a kernel of its own, 2 ms per step, instead of fusing it into the
    # consumers): row i of the draws is (low[i], high[i]).
    low, high = (((half).astype(jnp.float32) + 0.5) * (1.0 / 65536.0) for half in (words & 0xFFFF, words >> 16))
    pair = lambda start, stop: jnp.stack([low[start:stop], high[start:stop]], -1)  # noqa: E731
    # Process noise is uniform on [-sqrt(3), sqrt(3)] (unit variance), not Gaussian: inside the
    # step the Gaussian's erf_inv over 4N numbers cost ~20 ms per step on a 2-core CPU, and the
    # shape of a per-step random walk hardly matters (its sum over steps is near-Gaussian anyway).
    half_width = 3.0**0.5
    process = lambda u: (2.0 * u - 1.0) * half_width  # noqa: E731
    turn = process(low[2 * (n + nb) :]) if turning else jnp.zeros((n,), jnp.float32)
    # Newborn velocities are Gaussian (Box-Muller): the prior's shape matters there.
    radius = jnp.sqrt(-2.0 * jnp.log(low[2 * n + nb : 2 * (n + nb)]))
    angle = 2.0 * jnp.pi * high[2 * n + nb : 2 * (n + nb)]
    u0 = (seeds[1:] >> 8).astype(jnp.float32) * (1.0 / 16777216.0)  # 24-bit uniforms in [0, 1)
    return StepNoise(
        position=process(pair(0, n)),
        velocity=process(pair(n, 2 * n)),
        birth_offset=pair(2 * n, 2 * n + nb),
        birth_velocity=jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle)], -1),
        birth_u0=u0[0],
        resample_u0=u0[1],
        turn_rate=turn,
    )


def _hash32(x):
    """murmur3's 32-bit finaliser: a bijection of uint32 whose output bits look independent."""
    x = (x ^ (x >> 16)) * jnp.uint32(0x85EBCA6B)
    x = (x ^ (x >> 13)) * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def sanitize_dt(dt):
    """``(dt, invalid)``: NaN, inf or negative dt becomes 0 (no motion, no ageing) and is flagged."""
    dt = jnp.asarray(dt, jnp.float32)
    ok = jnp.isfinite(dt) & (dt >= 0)
    return jnp.where(ok, dt, 0.0), (~ok).astype(jnp.int32)


def predict(state: FilterState, dt, noise: StepNoise, params: FilterParams, occupied_evidence=None) -> Prediction:
    """Age the masses and move the dynamic mass with its particles (see the module docstring).

    ``occupied_evidence`` ``(H, W)``: the scan's occupied mass, for the vacancy check (None: no
    check, as in a forecast without measurements).
    """
    grid = params.grid
    keep = jnp.exp(-dt / params.ageing_time_constant_s)
    p = state.particles
    sig_v = params.velocity_noise_mps_per_sqrt_s * jnp.sqrt(dt)
    sig_p = params.position_noise_m_per_sqrt_s * jnp.sqrt(dt)
    turning = turns(params)
    if turning:
        # Coordinated turn: the velocity turns by the mean turn rate over the step (the turn
        # rate itself is a random walk), then takes the acceleration noise.
        turn_rate = p.turn_rate + params.turn_rate_noise_rad_per_sqrt_s * jnp.sqrt(dt) * noise.turn_rate
        angle = 0.5 * (p.turn_rate + turn_rate) * dt
        cos, sin = jnp.cos(angle), jnp.sin(angle)
        vx0, vy0 = cos * p.vx - sin * p.vy, sin * p.vx + cos * p.vy
    else:
        turn_rate, vx0, vy0 = jnp.zeros_like(p.turn_rate), p.vx, p.vy
    vx = vx0 + sig_v * noise.velocity[:, 0]
    vy = vy0 + sig_v * noise.velocity[:, 1]
    # Mid-point integration: the velocity noise is an acceleration over the step.
    x = p.x + 0.5 * (p.vx + vx) * dt + sig_p * noise.position[:, 0]
    y = p.y + 0.5 * (p.vy + vy) * dt + sig_p * noise.position[:, 1]
    # Materialise the moved particles once: XLA would fuse the noise transform into each of the
    # many consumers of x, y, vx, vy and compute it over and over (`fusion`).
    if turning:
        x, y, vx, vy, turn_rate = fusion.materialise(jnp.stack([x, y, vx, vy, turn_rate]))
    else:
        x, y, vx, vy = fusion.materialise(jnp.stack([x, y, vx, vy]))
    live = p.weight > 0
    finite = jnp.isfinite(x) & jnp.isfinite(y) & jnp.isfinite(vx) & jnp.isfinite(vy) & jnp.isfinite(turn_rate)
    cell, inside = grid.flat_index(jnp.stack([jnp.where(finite, x, 0.0), jnp.where(finite, y, 0.0)], -1))
    alive = live & finite & inside
    zero = jnp.float32(0.0)
    # Materialised: the cell index feeds about ten gathers and segment sums over the particles,
    # and each recomputed it from the positions in its scalar loop (`fusion`).
    cell = fusion.materialise_index(jnp.where(alive, cell, 0), grid.num_cells)
    weight = jnp.where(alive, p.weight * keep, zero)
    previous_dynamic = keep * state.dynamic
    if occupied_evidence is not None:
        # Vacancy check: dynamic mass that leaves a cell (net of what moves in) while the scan
        # still measures that cell occupied did not really leave: a static object's edge swept by
        # a shadow or revealed by the ego's motion looks like motion to the particles. Those
        # particles lose the share of their weight that the contradiction accounts for, and the
        # mass stays in its cell (as vacated mass, which `update` resolves). Only a
        # clear vacancy counts (more than ``vacancy_threshold`` of the cell's mass gone): the
        # cells inside a moving car exchange particles, and their sampling noise is no evidence.
        source_cell, _ = grid.flat_index(jnp.stack([p.x, p.y], -1))
        arrived = jnp.minimum(jax.ops.segment_sum(weight, cell, grid.num_cells).reshape(grid.shape), 1.0)
        contradiction = params.vacancy_check * occupied_evidence * _clear_vacancy(previous_dynamic, arrived, params)
        weight = weight * (1.0 - fusion.materialise(contradiction).reshape(-1)[source_cell])
    moved = Particles(
        x=jnp.where(alive, x, zero),
        y=jnp.where(alive, y, zero),
        vx=jnp.where(alive, vx, zero),
        vy=jnp.where(alive, vy, zero),
        turn_rate=jnp.where(alive, turn_rate, zero),
        weight=weight,
    )
    dynamic_raw = jax.ops.segment_sum(moved.weight, cell, grid.num_cells).reshape(grid.shape)
    dynamic = jnp.minimum(dynamic_raw, 1.0)
    cap = jnp.where(dynamic_raw > 1.0, dynamic / jnp.maximum(dynamic_raw, _TINY), 1.0)
    # Net dynamic mass that left a cell becomes unknown, marked as vacated: the measurement
    # decides what it was (free: the object moved on; occupied: it had not moved, so static).
    vacated = jnp.maximum(previous_dynamic - dynamic, 0.0) * _clear_vacancy(previous_dynamic, dynamic, params)
    free, static = keep * state.free, keep * state.static
    # Incoming dynamic mass displaces free and static mass proportionally.
    room = 1.0 - dynamic
    fs = free + static
    scale = jnp.where(fs > room, room / jnp.maximum(fs, _TINY), 1.0)
    free, static = free * scale, static * scale
    unknown = jnp.clip(1.0 - free - static - dynamic, 0.0, 1.0)
    return Prediction(
        free=free,
        static=static,
        dynamic=dynamic,
        unknown=unknown,
        vacated=jnp.minimum(vacated, unknown),
        particles=moved,
        cell=cell,
        cap=cap,
        left_grid=jnp.sum(live & finite & ~inside, dtype=jnp.int32),
        nonfinite=jnp.sum(live & ~finite, dtype=jnp.int32),
    )


def motion_blocks(params: FilterParams) -> tuple[int, int, int]:
    """``(b, Hc, Wc)``: motion evidence and the informed birth work on blocks of ``b x b`` cells
    (``b`` = ``motion_radius_m`` in cells, at least 1), a ``(Hc, Wc)`` grid of them; a block's
    neighbourhood is itself and its 8 neighbours. Blocks instead of a sliding window over cells:
    the sliding 21 x 21 passes over 600 x 600 cells cost ~15 ms per step on a 2-core CPU."""
    b = max(int(round(params.motion_radius_m / params.grid.resolution_m)), 1)
    rows, cols = params.grid.shape
    return b, -(-rows // b), -(-cols // b)


def block_index(cell, params: FilterParams):
    """Block (flat, in ``(Hc, Wc)``) of flat cell indices ``cell`` (any shape)."""
    b, _, wc = motion_blocks(params)
    cols = params.grid.cols
    return (cell // cols // b) * wc + (cell % cols) // b


def _cell_block_table(params: FilterParams) -> np.ndarray:
    """``(H * W,)`` int32: `block_index` of every flat cell, computed in NumPy at trace time (it
    depends on static fields only) and embedded in the compiled step as a constant."""
    return np.asarray(block_index(np.arange(params.grid.num_cells), params), np.int32)


def _blocks(values, params: FilterParams):
    """``(H, W, ...)`` -> ``(Hc, b, Wc, b, ...)``: each block's cells (zero-padded at the far edges)."""
    b, hc, wc = motion_blocks(params)
    rows, cols = params.grid.shape
    padded = jnp.pad(values, ((0, hc * b - rows), (0, wc * b - cols)) + ((0, 0),) * (values.ndim - 2))
    return padded.reshape((hc, b, wc, b) + values.shape[2:])


def _block_max(values, params: FilterParams):
    """``(H, W)`` non-negative -> ``(Hc, Wc)`` maximum over each block."""
    return _blocks(values, params).max(axis=(1, 3))


def _block_sum(values, params: FilterParams):
    """``(H, W, C)`` -> ``(Hc, Wc, C)`` sums over each block."""
    return _blocks(values, params).sum(axis=(1, 3))


def _neighbourhood(blocks, reduce, init):
    """``(Hc, Wc[, C])`` -> the same reduced over each block's 3 x 3 neighbourhood (inside the grid)."""
    window = (3, 3) + (1,) * (blocks.ndim - 2)
    return jax.lax.reduce_window(blocks, init, reduce, window, (1,) * blocks.ndim, "SAME")


def blocks_to_cells(blocks, params: FilterParams):
    """``(Hc, Wc)`` -> ``(H, W)``: every cell takes its block's value."""
    b, _, _ = motion_blocks(params)
    rows, cols = params.grid.shape
    return jnp.repeat(jnp.repeat(blocks, b, axis=0), b, axis=1)[:rows, :cols]


def returns(evidence: Evidence, params: FilterParams):
    """``(hit, hit_nearby)`` ``(H, W)`` bool: cells with a return in them (occupied mass at its
    maximum) and cells within one cell of such a return (the 3 x 3 neighbourhood)."""
    hit = evidence.occupied >= params.occupied_mass
    return hit, _within_one_cell(hit)


def _within_one_cell(mask):
    """``(H, W)`` bool: cells with a True cell of ``mask`` in their 3 x 3 neighbourhood."""
    return neighbourhood_min(jnp.where(mask, 0.0, 1.0)) < 0.5


def arrival_cells(hit, pred: Prediction, params: FilterParams):
    """``(H, W)`` bool: the cells with a return (``hit``) whose arrival out of predicted free space
    can count as motion evidence.

    With ``reveal_guard``, not those within one cell of a surface revealed by this scan (a return
    where unknown space was predicted, ``U_p > 0.5``, and no dynamic mass within a cell,
    ``D_p < 0.1``): a surface's first returns spread a cell beyond it (range noise, a face on a
    cell boundary, the evidence's range spread along a grazing beam), into cells a beam beside the
    surface had just seen free. Followed through the scans (small grid, the approach scene with a
    10 m/s ego, seed 0): passing an occluder, the ego saw the cells beyond its back face free from
    the face's own plane, then the face from behind; its returns fell on both sides of the cell
    boundary it lies on, the conflict saturated the motion evidence, and 9 of the face's cells,
    revealed out of unknown space, were born dynamic (D 0.8).
    A moving object's arrivals are at its front, which enters free space beside cells it covered
    the scan before; where its particles predict dynamic mass next to a revealed cell, that cell
    may be its next part, so the guard leaves those arrivals alone. A car coming out of a shadow,
    before any particle knows it, loses the arrivals beside its revealed parts.

    With ``static_surface_guard``, not those within one cell of a static surface this scan sees
    again (a return where static occupancy was predicted, ``S_p > 0.5``, and no dynamic mass
    within a cell): a face that lies near a cell boundary puts its returns on both sides of it
    by turns, so the cell beside it is seen free and occupied by turns. Followed through the
    scans (small grid, the approach scene with a 15 m/s ego, seeds 0, 3 and 5): the ego passing
    the parked car at 2.5 m saw such a cell beside its side face, at its front corner, occupied
    again (F_p 0.46), the block's motion evidence saturated, and the car's roof, coming into view
    out of unknown space, was born dynamic (1.5-2.2 % of the static-object cells D > 0.5). A
    vehicle that starts to move from rest (born static) loses the arrivals in the row of cells
    beside its old front, not those further on (a car at 5 m/s moves 2.5 cells of 0.2 m per
    scan), and its arrivals are born dynamic (share gamma) whatever the motion evidence.
    """
    guards = []
    no_dynamic_near = neighbourhood_min(-pred.dynamic) > -0.1
    if params.reveal_guard:
        guards.append(hit & (pred.unknown > 0.5) & no_dynamic_near)
    if params.static_surface_guard:
        guards.append(hit & (pred.static > 0.5) & no_dynamic_near)
    if not guards:
        return hit
    return hit & ~_within_one_cell(functools.reduce(jnp.logical_or, guards))


def departure_cells(hit_nearby, evidence: Evidence, pred: Prediction, params: FilterParams):
    """``(H, W)`` bool: the cells whose departure (free space measured where occupancy was
    predicted) can count as motion evidence: no return within a cell (``hit_nearby``: an object
    seen from a changing angle has its edge cells called free now and then, while it is still
    there beside them; a vehicle that left is a cell or more away by now).

    With ``unseen_guard``, not within one cell of static occupancy (``S_p > 0.5``) that this scan
    did not see (``m_O + m_F < 0.5``) either: passing a parked car, the ego sees its rear face
    turn edge-on and then away, out of sight, while a beam past its corner sees the cell behind
    the face free, a cell that the face's returns had spread into before (S_p 0.54). Followed
    through the scans (small grid, the approach scene with a 15 m/s ego, seeds 0-5): that one
    cell saturated the motion evidence, the car's roof, coming into view out of unknown space
    next to it, was born dynamic, and 2.8-3.8 % of the static-object cells were D > 0.5 (the
    parked car 92-95 % static-dominant). A vehicle that left its cells is seen gone from them;
    what the guard leaves out of its departures is the row beside its own unseen (occluded)
    cells, where it was born static.
    """
    counted = ~hit_nearby
    if params.unseen_guard:
        unseen_static = (pred.static > 0.5) & (evidence.occupied + evidence.free < 0.5)
        counted = counted & ~_within_one_cell(unseen_static)
    return counted


def motion_evidence(previous_motion, pred: Prediction, evidence: Evidence, dt, params: FilterParams):
    """``(Hc, Wc)`` in [0, 1] (blocks, see `motion_blocks`): has something moved nearby lately?

    Motion shows as conflict between prediction and measurement: occupancy measured where free
    space was predicted (an object arrived) and free space measured where occupancy was
    predicted (it left). Static objects do not produce it, whatever the ego does: a shadow
    sweeping a wall, or a roof coming into view, turns unknown into occupied, never free into
    occupied (and the first returns of a surface that a scan reveals, spread into the cells
    beside it that were just seen free, do not count: `arrival_cells`). The conflict counts in its
    block's neighbourhood (the cells a vehicle's new surface occupies lie near the cells it left or
    entered), above ``motion_conflict_low`` (weaker conflict is the noise of object edges),
    saturates at ``motion_conflict_high`` and is remembered with time constant ``motion_memory_s``.
    Departures count in `departure_cells` only.
    """
    # Arrivals count only in cells with a return in them (occupied mass at its maximum): the
    # range spread of the evidence reaches a cell or so beyond an object's face, where free
    # evidence from the neighbouring beams flickers with it.
    hit, hit_nearby = returns(evidence, params)
    conflict = (jnp.where(departure_cells(hit_nearby, evidence, pred, params), pred.static * evidence.free, 0.0)
                + jnp.where(arrival_cells(hit, pred, params), pred.free * evidence.occupied, 0.0))
    near = _neighbourhood(_block_max(conflict, params), jax.lax.max, -jnp.inf)
    low, high = params.motion_conflict_low, params.motion_conflict_high
    now = jnp.clip((near - low) / (high - low), 0.0, 1.0)
    return jnp.maximum(previous_motion * jnp.exp(-dt / params.motion_memory_s), now)


def _clear_vacancy(previous_dynamic, arrived, params: FilterParams):
    """``(H, W)`` in [0, 1]: how clearly a cell's dynamic mass left it (0 below the threshold)."""
    left_share = jnp.clip(1.0 - arrived / jnp.maximum(previous_dynamic, _TINY), 0.0, 1.0)
    t = params.vacancy_threshold
    return jnp.where(previous_dynamic > _TINY, jnp.clip((left_share - t) / (1.0 - t), 0.0, 1.0), 0.0)


# The vacated mass's share of a cell's occupancy (vacated + predicted static) over which the
# vacancy's motion gate opens: the stray particles that leave a static cell are a small share
# of its occupancy (without the ramp, the approach scene's occluder and parked car, where the
# ego's passing makes motion evidence, turned 1.1-1.3 % of their cells dynamic on the paper grid);
# a car's side face that was born dynamic and whose mass moved on leaves most of it.
_VACATED_DOMINANCE_LOW, _VACATED_DOMINANCE_HIGH = 0.3, 0.7


def _vacated_dominance(pred: Prediction):
    """``(H, W)`` in [0, 1]: how clearly the mass that left a cell was most of its occupancy (0 where
    the vacated share of vacated + predicted static is below 0.3, 1 above 0.7)."""
    share = pred.vacated / jnp.maximum(pred.vacated + pred.static, _TINY)
    low, high = _VACATED_DOMINANCE_LOW, _VACATED_DOMINANCE_HIGH
    return jnp.clip((share - low) / (high - low), 0.0, 1.0)


def update(pred: Prediction, evidence: Evidence, motion, arrival_age, params: FilterParams) -> Posterior:
    """Combine the prediction with the measurement masses (see the module docstring).

    ``motion`` ``(Hc, Wc)``: `motion_evidence`; ``arrival_age`` ``(H, W)``: seconds since occupancy
    arrived in each cell out of predicted free space and stayed (`arrival_since_departure`).
    """
    m_occ, m_free = evidence.occupied, evidence.free
    m_unknown = jnp.clip(1.0 - m_occ - m_free, 0.0, 1.0)
    # New occupancy out of predicted free space is born dynamic in share gamma (the signature of
    # a moving object); out of unknown space in share beta, from beta_0 (mostly static) up to
    # gamma where there is recent motion evidence nearby (`motion_evidence`).
    beta0, gamma = params.unknown_birth_dynamic_fraction, params.appearance_dynamic_fraction
    # The arrival gate A: occupancy arrived in this cell out of predicted free space ``a`` seconds
    # ago and has not left since (`arrival_since_departure`), i.e. a moving object still covers
    # it. Its unknown mass re-observed occupied is that object's, however far the object's front
    # (where the block's motion evidence M is) has gone on: a 4.5 m car's side face covers a cell
    # for 0.6 s at 7 m/s, 1.8 s at 2.5 m/s, and with beta from M alone its rear turned static.
    near_motion = blocks_to_cells(motion, params)
    gate = jnp.maximum(params.vacancy_arrival_gate * jnp.exp(-arrival_age / params.vacancy_arrival_time_s),
                       params.vacancy_motion_gate * near_motion * _vacated_dominance(pred))
    beta = beta0 + (gamma - beta0) * jnp.maximum(near_motion, gate)
    norm = 1.0 / (1.0 - (pred.static + pred.dynamic) * m_free)
    confirmed = (1.0 - m_free) * norm  # what happens to S and D masses
    new_occupancy = m_occ * norm
    # Vacated mass re-observed occupied had not moved: it returns as static; except in a cell
    # that occupancy arrived in out of predicted free space lately, where the next part of the
    # object that arrived may have taken its place: along a car's sliding side face every cell
    # stays occupied while its dynamic mass moves on, and returning that as static turned the
    # face static from its rear. That share is new occupancy out of unknown space, born dynamic
    # in share beta. A static object's cells never fill out of free space (`edge_events`).
    # The motion gate does the same for a side face revealed out of unknown space (a car coming
    # out of a shadow: no arrivals), where its cell was mostly dynamic and there is motion nearby.
    vacated = pred.vacated * (1.0 - gate)
    fresh_unknown = pred.unknown - vacated
    new_dynamic = (beta * fresh_unknown + gamma * pred.free) * new_occupancy
    new_static = ((1.0 - beta) * fresh_unknown + vacated + (1.0 - gamma) * pred.free) * new_occupancy
    # Where particles predicted dynamic mass, they explain most of the new dynamic mass (share
    # rho = D_p / (D_p + p_B (1 - D_p))) and are scaled up; only the rest is born. This
    # multiplicative reweighting is what concentrates the particles on the right velocities.
    # rho / D_p = 1 / (D_p + p_B (1 - D_p)) stays finite where D_p = 0.
    explained_per_mass = new_dynamic / (pred.dynamic + params.birth_probability * (1.0 - pred.dynamic))
    explained = pred.dynamic * explained_per_mass
    return Posterior(
        free=(pred.free * (1.0 - m_occ) + pred.unknown * m_free) * norm,
        static=pred.static * confirmed + new_static,
        unknown=pred.unknown * m_unknown * norm,
        dynamic_persistent=pred.dynamic * confirmed + explained,
        dynamic_birth=new_dynamic - explained,
        particle_factor=pred.cap * (confirmed + explained_per_mass),
    )


def systematic_indices(weights, num_samples: int, u0, *, with_counts: bool = False):
    """Systematic resampling: which of M weighted items each of ``num_samples`` draws copies.

    Item j is drawn for the sample positions ``(k + u0) / n`` that fall in
    ``[c_{j-1}, c_j)`` of the normalised cumulative weights ``c``. Computed without a search:
    the first sample of each item is scattered into an owner array and a running maximum fills
    the rest (O(M + n)).

    Args:
      weights: ``(M,)`` non-negative weights (all zero is allowed: every index is then 0).
      num_samples: n, static.
      u0: scalar in [0, 1).
      with_counts: also return how many draws each item got.
    Returns:
      ``(n,)`` int32 indices, non-decreasing (and, ``with_counts``, ``(M,)`` int32 counts).
    """
    # Prefix scans as associative (tree) scans: XLA's CPU cumsum / cummax (a reduce_window over
    # the whole array) took 2.5-4.3 ms each here at 2^18 on a 2-core CPU, the tree scans 1.3-1.7.
    cumulative = jax.lax.associative_scan(jnp.add, weights)
    total = cumulative[-1]
    c = jnp.where(cumulative >= total, 1.0, cumulative / jnp.maximum(total, _TINY))
    c_prev = jnp.concatenate([jnp.zeros((1,), c.dtype), c[:-1]])
    first = jnp.ceil(c_prev * num_samples - u0).astype(jnp.int32)
    end = jnp.ceil(c * num_samples - u0).astype(jnp.int32)
    counts = jnp.maximum(end - first, 0)
    first = jnp.where(end > first, first, num_samples)  # items drawn zero times write nothing
    owner = jnp.zeros((num_samples,), jnp.int32).at[first].max(
        jnp.arange(weights.shape[0], dtype=jnp.int32), mode="drop"
    )
    indices = jax.lax.associative_scan(jnp.maximum, owner)
    return (indices, counts) if with_counts else indices


def local_mean_velocity(particles: Particles, block, params: FilterParams, *, with_turn_rate: bool = False):
    """Weighted mean velocity ``(Hc, Wc, 2)`` of the particles in each block's neighbourhood
    (see `motion_blocks`) and ``(Hc, Wc)`` their total weight; ``block``: ``(N,)`` int32 the
    particles' blocks (`block_index` of their cells). ``with_turn_rate`` (static): their mean
    turn rate ``(Hc, Wc)`` too, from the same segment sum, as a third result."""
    _, hc, wc = motion_blocks(params)
    w = particles.weight
    columns = [w, w * particles.vx, w * particles.vy] + ([w * particles.turn_rate] if with_turn_rate else [])
    sums = jax.ops.segment_sum(jnp.stack(columns, -1), block, hc * wc)
    sums = _neighbourhood(sums.reshape(hc, wc, len(columns)), jax.lax.add, 0.0)
    mass = sums[..., 0]
    means = sums[..., 1:] / jnp.maximum(mass, _TINY)[..., None]
    return (means[..., :2], mass, means[..., 2]) if with_turn_rate else (means, mass)


def edge_events(previous_age, pred: Prediction, evidence: Evidence, dt, params: FilterParams):
    """``(2, H, W)`` seconds since occupancy last *arrived* in each cell (0) and last *left* it (1).

    An arrival: a return (occupied mass at its maximum) where more than ``edge_event_mass`` of
    free mass was predicted; a departure: free evidence above ``edge_event_mass`` where that much
    occupied mass was predicted and no return is within a cell (as in `motion_evidence`: an
    object's edge seen from a changing angle flickers). Occupancy coming out of unknown space (a
    shadow edge, a roof coming into view) is neither, so static objects leave no such events.
    """
    hit, hit_nearby = returns(evidence, params)
    mass = params.edge_event_mass
    arrived = hit & (pred.free > mass)
    left = ~hit_nearby & (evidence.free > mass) & (pred.static + pred.dynamic > mass)
    return jnp.where(jnp.stack([arrived, left]), 0.0, jnp.minimum(previous_age + dt, _NEVER_S))


def arrival_since_departure(edge_age, dt):
    """``(H, W)`` seconds since occupancy arrived in each cell out of predicted free space, where
    it has not left since (the arrival is younger than the last departure); `_NEVER_S` elsewhere.

    ``edge_age``: `edge_events` of the previous step, ``(2, H, W)``; ``dt``: this step's seconds.
    """
    return jnp.where(edge_age[0] < edge_age[1], edge_age[0] + dt, _NEVER_S)


def _edge_gradients(age, params: FilterParams, pooled: tuple[bool, ...] = ()):
    """Per block, the least-squares plane ``t = a + g . p`` through the times ``t = -age`` of the
    recent events (younger than ``edge_window_s``) at cell centres ``p``, for each kind of event.

    Args:
      age: ``(K, H, W)`` seconds since each cell's last event of each of K kinds.
      pooled: per kind, whether a valid block's gradient comes from its events together with
        those of the neighbours that agree with it (`_pool_agreeing_blocks`); its weight and
        validity stay its own fit's.
    Returns:
      ``(g (K, Hc, Wc, 2) s/m in the grid frame, weight (K, Hc, Wc))``: weight = events x R^2 of
      the fit where the fit is valid (at least ``edge_min_events`` events, two event times, R^2
      above ``edge_min_fit``, a front slower than ``max_speed_mps``), else 0.
    """
    b, hc, wc = motion_blocks(params)
    kinds, rows, cols = age.shape
    res = params.grid.resolution_m
    recent = age < params.edge_window_s
    t = jnp.where(recent, -age, 0.0)  # event times relative to now (s)
    per_cell = jnp.stack([recent.astype(jnp.float32), t, t * t], 1)  # (K, 3, H, W)
    per_cell = jnp.pad(per_cell, ((0, 0), (0, 0), (0, hc * b - rows), (0, wc * b - cols)))
    # The moments sum w t^k x^p y^q over a block separate in x and y: contractions with the
    # vectors (1, x, x^2) and (1, y, y^2) of the positions inside a block give them all from
    # three per-cell arrays (ten per-cell products cost about three times as much time here).
    # Two stages of weighted slice sums, each one fused pass: over the b columns of a block,
    # then over the b rows of what is left (a tenth of the size). As one `einsum` over both, XLA
    # made a transposed copy of the per-cell arrays first (~1.5 ms per kind here). Positions
    # inside the block (metres; grid x falls with the row, y with the column) are small numbers,
    # so the float32 moments lose nothing to cancellation.
    offsets = -res * jnp.arange(b, dtype=jnp.float32)
    powers = jnp.stack([jnp.ones_like(offsets), offsets, offsets * offsets])  # (3, b)
    per_cell = per_cell.reshape(kinds, 3, hc * b, wc, b)
    by_columns = jnp.stack([sum(powers[q, j] * per_cell[..., j] for j in range(b)) for q in range(3)], -1)
    by_columns = by_columns.reshape(kinds, 3, hc, b, wc, 3)
    m3 = jnp.stack([sum(powers[p, i] * by_columns[:, :, :, i] for i in range(b)) for p in range(3)], -2)
    m3 = jnp.moveaxis(m3, 1, -3)  # (K, Hc, Wc, t^k, x^p, y^q)
    sums = jnp.stack([m3[..., 0, 0, 0], m3[..., 0, 1, 0], m3[..., 0, 0, 1], m3[..., 1, 0, 0], m3[..., 0, 2, 0],
                      m3[..., 0, 0, 2], m3[..., 0, 1, 1], m3[..., 1, 1, 0], m3[..., 1, 0, 1], m3[..., 2, 0, 0]], -1)
    g, r2, valid = _plane_fit(sums, params)
    fits = []
    for kind in range(kinds):
        g_kind = g[kind]
        if kind < len(pooled) and pooled[kind]:
            g_pooled, _, valid_pooled = _plane_fit(_pool_agreeing_blocks(sums[kind], g[kind], valid[kind], b * res), params)
            g_kind = jnp.where((valid[kind] & valid_pooled)[..., None], g_pooled, g_kind)
        fits.append(g_kind)
    g = jnp.stack(fits)
    return g, jnp.where(valid, sums[..., 0] * r2, 0.0)


def _plane_fit(sums, params: FilterParams):
    """The least-squares planes of `_edge_gradients` from their sums ``(..., 10)`` (w, wx, wy,
    wt, wx^2, wy^2, wxy, wxt, wyt, wt^2): ``(g (..., 2), R^2 (...), valid (...))``."""
    res = params.grid.resolution_m
    n = sums[..., 0]
    m = sums / jnp.maximum(n, 1.0)[..., None]
    mx, my, mt = m[..., 1], m[..., 2], m[..., 3]
    # Centred (co)variances; a ridge of a quarter cell^2 keeps a one-cell-wide front solvable.
    ridge = (0.5 * res) ** 2
    cxx, cyy, cxy = m[..., 4] - mx * mx + ridge, m[..., 5] - my * my + ridge, m[..., 6] - mx * my
    cxt, cyt, ctt = m[..., 7] - mx * mt, m[..., 8] - my * mt, m[..., 9] - mt * mt
    det = cxx * cyy - cxy * cxy
    gx = (cyy * cxt - cxy * cyt) / det
    gy = (cxx * cyt - cxy * cxt) / det
    r2 = (gx * cxt + gy * cyt) / jnp.maximum(ctt, _TINY)
    # ctt > 0.03^2 s^2: the events span two scan times at least (two 10 Hz scans: 0.05^2).
    valid = ((n >= params.edge_min_events) & (ctt > 0.03**2) & (r2 > params.edge_min_fit)
             & (gx * gx + gy * gy > 1.0 / params.max_speed_mps ** 2))
    return jnp.stack([gx, gy], -1), r2, valid


def _shift_sums(sums, dx, dy):
    """Event sums ``(..., 10)`` (as in `_plane_fit`) of the same events at positions moved by
    ``(dx, dy)`` m, ``p -> p + d``."""
    n, sx, sy, st, sxx, syy, sxy, sxt, syt, stt = jnp.moveaxis(sums, -1, 0)
    return jnp.stack([n, sx + dx * n, sy + dy * n, st, sxx + 2 * dx * sx + dx * dx * n, syy + 2 * dy * sy + dy * dy * n,
                      sxy + dx * sy + dy * sx + dx * dy * n, sxt + dx * st, syt + dy * st, stt], -1)


# Neighbouring blocks whose departure fits agree are fitted together (`_pool_agreeing_blocks`):
# their normals within acos(0.8) = 37 degrees, their normal speeds within a factor of 2.
_POOL_MIN_COS = 0.8
_POOL_MAX_SPEED_RATIO = 2.0


def _pool_agreeing_blocks(sums, g, valid, block_m):
    """Each valid block's event sums ``(Hc, Wc, 10)`` (as in `_plane_fit`) plus those of the 8
    neighbours whose own fits ``g`` ``(Hc, Wc, 2)`` are valid and agree with its own: the
    normals within ``acos(_POOL_MIN_COS)``, the normal speeds within ``_POOL_MAX_SPEED_RATIO``.

    Why, for the departures: a scan records one row of them, the cells just behind a receding
    face (`edge_events`: a correct prediction has moved the occupancy on from the cells further
    back). At 5 m/s the rows are 0.5 m apart, so a 1 m block holds two, and on the 0.2 m grid
    they fall 2 or 3 cells apart by the face's phase: the block's fit reads 4 or 6 m/s, and the
    ridge of the fit stretches both (the check's receding 5 m/s car: 0.70 m/s error after 2 s).
    Its neighbours along the motion hold the rows of the other scans of ``edge_window_s``:
    fitted together, up to 3 m of them, they read the face's speed (synthetic rear face over
    its phases: 5.48 -> 4.99 m/s on the 0.2 m grid). Only the agreeing ones: a 3 m fit of every
    event mixes a turning car's faces (turning car 0.21 -> 0.66 m/s). Not the arrivals: a front
    leaves every cell it enters, and pooled arrivals made the oncoming car worse (0.48 -> 0.54
    m/s, six seeds; the README).
    """
    hc, wc, _ = sums.shape
    offsets = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]

    def neighbours(a):
        """``(Hc, Wc, ...)`` -> ``(8, Hc, Wc, ...)``: each block's neighbour at each offset (zeros outside)."""
        padded = jnp.pad(a, ((1, 1), (1, 1)) + ((0, 0),) * (a.ndim - 2))
        return jnp.stack([padded[1 + di:1 + di + hc, 1 + dj:1 + dj + wc] for di, dj in offsets])

    g_nb = neighbours(g)
    norm, norm_nb = jnp.hypot(g[..., 0], g[..., 1]), jnp.hypot(g_nb[..., 0], g_nb[..., 1])
    dot = g[..., 0] * g_nb[..., 0] + g[..., 1] * g_nb[..., 1]
    agree = (valid & neighbours(valid) & (dot > _POOL_MIN_COS * norm * norm_nb)
             & (norm_nb < _POOL_MAX_SPEED_RATIO * norm) & (norm < _POOL_MAX_SPEED_RATIO * norm_nb))
    # In the block's own frame: positions inside a block fall with the row and the column
    # (`_edge_gradients`' offsets), so a block one row further on lies a block_m lower in x.
    shift = -block_m * np.asarray(offsets, np.float32)[:, None, None, :]  # (8, 1, 1, 2)
    shifted = jnp.where(agree[..., None], _shift_sums(neighbours(sums), shift[..., 0], shift[..., 1]), 0.0)
    # Added one by one: a sum over the 8 XLA hands to YNNPACK with its producers (2.4 ms a step).
    return functools.reduce(jnp.add, list(shifted), sums)


class EdgeConstraints(NamedTuple):
    """The normal-velocity constraints ``g . v = 1`` around each block (see `edge_velocity`)."""

    weight: jax.Array  # (Hc, Wc) total weight of the constraints in the block's 3 x 3 neighbourhood
    moments: jax.Array  # (Hc, Wc, 5) their weighted means of gx^2, gy^2, gx gy, gx, gy ((s/m)^2, s/m)


def edge_constraints(edge_age, params: FilterParams) -> EdgeConstraints:
    """The edge-time gradients of a block's neighbourhood, arrivals and departures together, as
    the moments of their constraints ``g . v = 1`` (``edge_age`` ``(2, H, W)``, `edge_events`)."""
    g, w = _edge_gradients(edge_age, params, pooled=(False, params.edge_departure_pooling))
    gx, gy = g[..., 0], g[..., 1]
    moments = jnp.sum(jnp.stack([w, w * gx * gx, w * gy * gy, w * gx * gy, w * gx, w * gy], -1), 0)
    moments = _neighbourhood(moments, jax.lax.add, 0.0)
    weight = moments[..., 0]
    return EdgeConstraints(weight, moments[..., 1:] / jnp.maximum(weight, _TINY)[..., None])


def edge_velocity(edge_age, params: FilterParams, constraints: EdgeConstraints | None = None):
    """The velocity of the moving edges around each block, from when cells were entered and left.

    A moving object's edge reaches a cell at a time that grows along its motion: the event
    times form a surface whose gradient ``g`` (per block, `_edge_gradients`) gives the *normal*
    velocity of the edge, ``v . g = 1``. One edge alone tells only that component (the aperture
    problem: a car's side sliding along itself is all tangential), but the front and rear ends
    and the sides of one object have different normals, so the constraints of a block's 3 x 3
    neighbourhood, arrivals and departures together, are solved for ``v`` by least squares.
    This is the time-surface flow of event cameras (local plane fits, Benosman et al. 2014)
    applied to occupancy.

    Args:
      edge_age: ``(2, H, W)`` from `edge_events`.
      constraints: `edge_constraints` of ``edge_age``, if the caller has them already.
    Returns:
      ``(velocity (Hc, Wc, 2) m/s, valid (Hc, Wc) bool)``: valid where the constraints weigh at
      least ``edge_min_events``, the speed is within (0.5, ``max_speed_mps``) m/s and, with
      ``edge_max_residual > 0``, the velocity meets its constraints (`_edge_residual` below it).
    """
    if constraints is None:
        constraints = edge_constraints(edge_age, params)
    weight, m = constraints
    ridge = 1e-3  # (s/m)^2: solvable where all constraints share one normal (then v is the normal flow)
    a, d, c = m[..., 0] + ridge, m[..., 1] + ridge, m[..., 2]
    det = a * d - c * c
    vx = (d * m[..., 3] - c * m[..., 4]) / det
    vy = (a * m[..., 4] - c * m[..., 3]) / det
    speed = jnp.hypot(vx, vy)
    valid = (weight >= params.edge_min_events) & (speed > 0.5) & (speed < params.max_speed_mps)
    # Constraints that disagree (the flicker of a side face, a rear's departures, a front beside
    # them) still solve to a velocity, often a wrong one (followed on the crossing car: 1.2 or
    # 11 m/s beside a front's 7.0), and newborns were born at it. A velocity that does not meet
    # its own constraints is no measurement.
    meets = _edge_residual(m, vx, vy) < params.edge_max_residual
    valid = valid & ((params.edge_max_residual <= 0.0) | meets)
    return jnp.stack([vx, vy], -1), valid


def _edge_residual(moments, vx, vy):
    """The relative normal-speed residual ``mean_w (g . v - 1)^2`` of velocities ``v`` against the
    edge constraints (`EdgeConstraints.moments` ``(..., 5)``, broadcast against ``vx``, ``vy``)."""
    m = jnp.moveaxis(moments, -1, 0)
    residual = m[0] * vx * vx + m[1] * vy * vy + 2.0 * m[2] * vx * vy - 2.0 * (m[3] * vx + m[4] * vy) + 1.0
    return jnp.maximum(residual, 0.0)  # a mean of squares: negative only by float32 rounding


def edge_likelihood(particles: Particles, block, constraints: EdgeConstraints, edge_valid, near_velocity, near_mass,
                    params: FilterParams):
    """``(N,)``: how well each particle's velocity meets the edge constraints around it.

    The occupancy alone cannot tell the particles inside a car's body apart by velocity (every
    speed that keeps a particle on the body is confirmed alike), so the slow ones of the first
    births lingered there for L / dv. The edge-time gradients (`edge_constraints`) measure how
    fast the moving edges around a block move along their normals, ``g . v = 1``: used as a
    velocity measurement of the particles, as a radar's Doppler is in the particle DOGM of Nuss
    et al. (2018), they drop the particles that are too slow or too fast. The particles are
    tested against the constraints themselves, not against the velocity solved from them: each
    constraint leaves its tangential component free (the aperture problem), and the solved
    velocity's tangential part is the noise of the gradients. The residual is relative, ``Q =
    mean_w (g . v - 1)^2`` (the normal-speed error as a share of the normal speed: edge times
    are quantised to scan times, so a fast edge's speed is the less certain in m/s), and the
    likelihood ``floor + exp(-Q / (2 sigma^2))`` (``sigma = edge_likelihood_std``, ``floor =
    edge_likelihood_floor``: particles survive edges that mislead).

    Where the front of a fast car crosses a block within one scan, the block's fit is made of the
    flicker of its side face instead and the constraint is wrong; so, as a tracker gates a
    measurement against its prediction, the constraints of a block apply only where the mean
    velocity of the particles around it (``near_velocity``) has a residual below
    ``edge_likelihood_gate`` squared, or where there is too little dynamic mass to say
    (``near_mass`` at most ``informed_birth_min_mass``: a new object).

    The step multiplies the weights by it and renormalises each cell's weights to the cell's mass
    (`_reweight_in_cells`): the grids are unchanged, only the velocity distribution inside each
    cell moves.

    Args:
      particles: `Particles` ``(N,)``; block: ``(N,)`` int32 their blocks.
      constraints: `edge_constraints`; edge_valid: ``(Hc, Wc)`` bool from `edge_velocity`.
      near_velocity, near_mass: `local_mean_velocity` ``(Hc, Wc, 2)``, ``(Hc, Wc)`` of ``particles``.
    """
    gate = _edge_residual(constraints.moments, near_velocity[..., 0], near_velocity[..., 1]) < params.edge_likelihood_gate**2
    used = edge_valid & (gate | (near_mass <= params.informed_birth_min_mass))
    # One gather of the block's constraints and flag per particle, from a materialised table:
    # fused into the gather, the neighbourhood sums, the plane fits and the gate behind it were
    # recomputed for each particle (`fusion`).
    per_block = fusion.materialise(jnp.concatenate([constraints.moments, used[..., None].astype(jnp.float32)], -1).reshape(-1, 6))
    m = per_block[block]
    residual = _edge_residual(m[:, :5], particles.vx, particles.vy)
    return jnp.where(m[:, 5] > 0, params.edge_likelihood_floor + jnp.exp(-0.5 / params.edge_likelihood_std**2 * residual), 1.0)


def birth(dynamic_birth, noise: StepNoise, params: FilterParams, near_velocity=None, near_mass=None,
          edge_velocity_blocks=None, edge_valid=None):
    """Newborn particles carrying the newborn dynamic mass.

    Every other newborn particle (odd indices) is born near the velocity of the dynamic mass
    around its cell (``near_velocity``, with ``informed_birth_std_mps``) where there is such mass:
    a vehicle's new surface moves with the rest of it; the others draw from the broad prior, so a
    new object, or a change of speed, is still found. Where the edge velocity of the newborn's
    block is valid (`edge_velocity`) every newborn is born near it instead (same std): it is a
    measurement of the speed the new surface moves at, which the local mean, lagging behind a
    car's front as it comes into view, is not.

    Args:
      dynamic_birth: ``(H, W)`` newborn dynamic mass.
      near_velocity, near_mass: `local_mean_velocity` of the persistent particles, per block (or None).
      edge_velocity_blocks, edge_valid: `edge_velocity` (or None).
    Returns:
      ``(Particles (N_b,), placed (H, W) bool)``: ``placed`` marks the cells whose birth mass
      the newborn particles carry exactly (cells that drew at least one particle).
    """
    grid = params.grid
    flat_birth = dynamic_birth.reshape(-1)
    # The draw counts come with the systematic sampling itself (no scatter over the cells).
    cell, per_cell = systematic_indices(flat_birth, params.num_birth_particles, noise.birth_u0, with_counts=True)
    per_cell = per_cell.astype(jnp.float32)
    total = jnp.sum(flat_birth)
    weight = jnp.where(total > 0, flat_birth[cell] / jnp.maximum(per_cell[cell], 1.0), 0.0)
    center = grid.flat_to_center(cell)
    x = center[:, 0] + (0.5 - noise.birth_offset[:, 0]) * grid.resolution_m
    y = center[:, 1] + (0.5 - noise.birth_offset[:, 1]) * grid.resolution_m
    v = noise.birth_velocity * params.birth_velocity_std_mps
    block = block_index(cell, params)
    # What the newborns read of their blocks, in one gather from a materialised table (fused
    # into the gathers, the neighbourhood sums behind it were recomputed per newborn: `fusion`).
    columns = []
    if near_velocity is not None:
        columns += [near_velocity.reshape(-1, 2), near_mass.reshape(-1, 1)]
    if edge_velocity_blocks is not None:
        columns += [edge_velocity_blocks.reshape(-1, 2), edge_valid.reshape(-1, 1).astype(jnp.float32)]
    per_newborn = fusion.materialise(jnp.concatenate(columns, -1))[block] if columns else None
    if near_velocity is not None:
        informed = (jnp.arange(cell.shape[0]) % 2 == 1) & (per_newborn[:, 2] > params.informed_birth_min_mass)
        v_near = per_newborn[:, :2] + noise.birth_velocity * params.informed_birth_std_mps
        v = jnp.where(informed[:, None], v_near, v)
    if edge_velocity_blocks is not None:
        from_edges = per_newborn[:, -1] > 0
        v_edge = per_newborn[:, -3:-1] + noise.birth_velocity * params.informed_birth_std_mps
        v = jnp.where(from_edges[:, None], v_edge, v)
    speed = jnp.hypot(v[:, 0], v[:, 1])
    v = v * jnp.minimum(1.0, params.max_speed_mps / jnp.maximum(speed, _TINY))[:, None]
    placed = (per_cell.reshape(grid.shape) > 0) & (total > 0)
    return Particles(x, y, v[:, 0], v[:, 1], jnp.zeros_like(x), weight), placed


def resample(particles: Particles, num_particles: int, u0, *, turning: bool) -> Particles:
    """Systematic resampling to ``num_particles`` particles of equal weight (total mass kept).
    ``turning`` (static) False: every turn rate is 0 and is not gathered."""
    idx = systematic_indices(particles.weight, num_particles, u0)
    total = jnp.sum(particles.weight)
    # One row gather from a materialised (M, 4 or 5) array: gathering the fields separately
    # made XLA fuse (and recompute) their producers into each gather, ~5 ms each at 2^18.
    fields = [particles.x, particles.y, particles.vx, particles.vy] + ([particles.turn_rate] if turning else [])
    drawn = fusion.materialise(jnp.stack(fields, 1))[idx]
    weight = jnp.full((num_particles,), total / num_particles, jnp.float32)
    turn_rate = drawn[:, 4] if turning else jnp.zeros((num_particles,), jnp.float32)
    return Particles(drawn[:, 0], drawn[:, 1], drawn[:, 2], drawn[:, 3], turn_rate, weight)


_POINTS_HINT = "points are (x, y, z) in the sensor frame: keep the first 3 columns of (N, 4 or 5) nuScenes-style points"


def check_scan(where: str, points, mask, sensor_pose):
    """Trace-time shape checks of one scan's inputs (see `step`)."""
    check_shape(where, "points", points, (None, 3), _POINTS_HINT)
    check_shape(where, "mask", mask, (points.shape[0],), "one flag per point (True = a real return)")
    if jnp.asarray(mask).dtype != jnp.bool_:
        raise ValueError(f"{where}: argument 'mask' must be a bool array (True = a real return), got "
                         f"{jnp.asarray(mask).dtype}; convert it with mask.astype(bool) if nonzero means a return")
    check_shape(where, "sensor_pose", sensor_pose, (4, 4), "a 4x4 sensor -> grid transform")


# Particles slower than this have no heading to test: the face heading leaves them alone.
_FACE_HEADING_MIN_SPEED_MPS = 1.0


def face_orientation(occupied, params: FilterParams):
    """``(Hc, Wc, 2)``: the orientation of the measured faces around each block, modulo 90 degrees.

    The occupancy gradient ``g`` (Sobel, in the grid frame: x ahead, y left) of each cell of the
    block's 3 x 3 neighbourhood (`motion_blocks`) enters as ``(g_x + i g_y)^4 = |g|^4 exp(4 i
    phi)``: rotating a face by 90 degrees, or looking at it from the other side, leaves that
    unchanged, so a car's side and its end add up. Returned: the sum divided by the sum of
    ``|g|^4``, as (real, imaginary): its argument is ``4 psi`` (``psi`` the faces' direction
    modulo 90 degrees) and its length the coherence in [0, 1] (1: every face in the neighbourhood
    along ``psi`` or across it; near 0: no faces, or faces at every angle).

    Args:
      occupied: ``(H, W)`` the scan's occupied mass (`Evidence.occupied`).
    """
    padded = jnp.pad(occupied, 1)
    # Differences along the array's columns and rows; rows run along -x and columns along -y
    # (`GridSpec`), so the grid frame's gradient is (-d/drow, -d/dcol).
    d_col = 2 * (padded[1:-1, 2:] - padded[1:-1, :-2]) + (padded[:-2, 2:] - padded[:-2, :-2]) + (padded[2:, 2:] - padded[2:, :-2])
    d_row = 2 * (padded[2:, 1:-1] - padded[:-2, 1:-1]) + (padded[2:, :-2] - padded[:-2, :-2]) + (padded[2:, 2:] - padded[:-2, 2:])
    gx, gy = -d_row, -d_col
    gx2, gy2 = gx * gx, gy * gy
    harmonic = jnp.stack([gx2 * gx2 - 6 * gx2 * gy2 + gy2 * gy2, 4 * gx * gy * (gx2 - gy2), (gx2 + gy2) ** 2], -1)
    sums = _neighbourhood(_block_sum(harmonic, params), jax.lax.add, 0.0)
    return sums[..., :2] / jnp.maximum(sums[..., 2:], _TINY)


def face_heading_likelihood(particles: Particles, block, orientation, params: FilterParams):
    """``(N,)``: the von Mises likelihood of each particle's heading under its block's faces.

    ``exp(kappa c (cos 4 (theta - psi) - 1))`` with ``theta`` the particle's heading, ``c`` and
    ``psi`` the coherence and direction of `face_orientation` and ``kappa =
    face_heading_concentration``: 1 for a heading along or across the faces, ``exp(-2 kappa c)``
    at 45 degrees off. Particles slower than 1 m/s (no heading to speak of) get 1.

    Args:
      particles: `Particles` ``(N,)``; block: ``(N,)`` int32 their blocks; orientation:
        `face_orientation` ``(Hc, Wc, 2)``.
    """
    # One gather per particle from a materialised table (fused, the Sobel pass and the block
    # sums would be recomputed per particle: `fusion`).
    face = fusion.materialise(orientation.reshape(-1, 2))[block]
    speed2 = particles.vx * particles.vx + particles.vy * particles.vy
    inverse = 1.0 / jnp.maximum(speed2, _TINY)
    ux2, uy2, uxy = particles.vx * particles.vx * inverse, particles.vy * particles.vy * inverse, particles.vx * particles.vy * inverse
    # cos 4 theta, sin 4 theta of the unit heading, without trigonometry.
    cos4, sin4 = ux2 * ux2 - 6 * ux2 * uy2 + uy2 * uy2, 4 * uxy * (ux2 - uy2)
    coherence = jnp.sqrt(face[:, 0] * face[:, 0] + face[:, 1] * face[:, 1])
    agreement = cos4 * face[:, 0] + sin4 * face[:, 1]  # c cos 4 (theta - psi)
    fast = speed2 > _FACE_HEADING_MIN_SPEED_MPS**2
    return jnp.where(fast, jnp.exp(params.face_heading_concentration * (agreement - coherence)), 1.0)


# The faces' rotation measures a turn rate only where the faces are clear in both steps (their
# coherence, `face_orientation`, above this) and the rate is one a car can turn at: an object
# coming into view or a face seen from a new angle changes the orientation by far more.
_FACE_TURN_MIN_COHERENCE = 0.6
_FACE_TURN_MAX_RAD_PER_S = 1.0


def face_turn_rate(previous_occupancy, occupancy, dt, params: FilterParams):
    """How fast the faces around each block turned since the previous step: a turn-rate measurement.

    A rigid body's faces all turn at its yaw rate, and the four-fold orientation of
    `face_orientation` turns four times as fast, so ``arg(z_t conj(z_t-1)) / (4 dt)`` is the
    rate. Both orientations are of the filter's posterior occupancy (S + D), so that nothing
    but the grids is carried from step to step. Against the particles' own turn rates (the
    coordinated-turn particles of `predict`) it removes the lag of a heading that only a
    random walk follows (the README's turning car: 5.8 degrees behind after 2 s without it).

    Args:
      previous_occupancy: ``(H, W)`` S + D of the previous step's posterior.
      occupancy: ``(H, W)`` S + D of this step's update.
      dt: this step's seconds.
    Returns:
      ``(rate (Hc, Wc) rad/s, valid (Hc, Wc) bool)``: valid where both orientations are
      coherent (`_FACE_TURN_MIN_COHERENCE`), the rate is below `_FACE_TURN_MAX_RAD_PER_S` and
      ``dt > 0``; the rate is 0 elsewhere.
    """
    before = face_orientation(previous_occupancy, params)
    now = face_orientation(occupancy, params)
    # z_t conj(z_t-1), as (real, imaginary)
    real = now[..., 0] * before[..., 0] + now[..., 1] * before[..., 1]
    imaginary = now[..., 1] * before[..., 0] - now[..., 0] * before[..., 1]
    rate = jnp.arctan2(imaginary, real) / (4.0 * jnp.maximum(dt, _TINY))
    coherent = (jnp.hypot(now[..., 0], now[..., 1]) > _FACE_TURN_MIN_COHERENCE) & (
        jnp.hypot(before[..., 0], before[..., 1]) > _FACE_TURN_MIN_COHERENCE)
    valid = coherent & (jnp.abs(rate) < _FACE_TURN_MAX_RAD_PER_S) & (dt > 0)
    return jnp.where(valid, rate, 0.0), valid


def face_turn_rate_likelihood(particles: Particles, block, rate, valid, params: FilterParams):
    """``(N,)``: the Gaussian likelihood (std ``face_turn_rate_std_rad_per_s``) of each particle's
    turn rate under its block's `face_turn_rate` (``rate``, ``valid`` ``(Hc, Wc)``); 1 where that
    is not valid. ``block``: ``(N,)`` int32 the particles' blocks."""
    # One gather per particle from a materialised table (fused, the two Sobel passes behind it
    # would be recomputed per particle: `fusion`).
    table = fusion.materialise(jnp.stack([rate, valid.astype(jnp.float32)], -1).reshape(-1, 2))[block]
    error = particles.turn_rate - table[:, 0]
    return jnp.where(table[:, 1] > 0, jnp.exp(-0.5 / params.face_turn_rate_std_rad_per_s**2 * error * error), 1.0)


def _reweight_in_cells(particles: Particles, likelihood, cell, cell_mass, params: FilterParams) -> Particles:
    """The particles' weights times ``likelihood`` ``(N,)``, renormalised so that each cell's
    weights still sum to ``cell_mass`` ``(H, W)``: the grids are unchanged, only the velocity
    distribution inside each cell moves."""
    tested = fusion.materialise(particles.weight * likelihood)  # two consumers: computed once
    # The cell masses are the persistent dynamic masses (what the weights sum to per cell): one
    # segment sum instead of two (each scatter over the N particles costs ~5 ms at 2^18 here).
    to_cell_mass = cell_mass.reshape(-1) / jnp.maximum(jax.ops.segment_sum(tested, cell, params.grid.num_cells), _TINY)
    return particles._replace(weight=tested * fusion.materialise(to_cell_mass)[cell])


def step_with_noise(state: FilterState, points, mask, sensor_pose, dt, params: FilterParams, noise: StepNoise):
    """One filter step with given random numbers. Deterministic; see `step`."""
    check_scan("filter.step", points, mask, sensor_pose)
    evidence, sensor_diag = inverse_sensor_model(points, mask, sensor_pose, params)
    dt, dt_invalid = sanitize_dt(dt)
    pred = predict(state, dt, noise, params, evidence.occupied)
    motion = motion_evidence(state.motion, pred, evidence, dt, params)
    post = update(pred, evidence, motion, arrival_since_departure(state.edge_age, dt), params)

    # The per-cell results that particles gather are materialised: fused into the gathers they
    # would be recomputed per particle (`fusion`).
    persistent = pred.particles._replace(
        weight=pred.particles.weight * fusion.materialise(post.particle_factor).reshape(-1)[pred.cell]
    )
    dynamic_birth = fusion.materialise(post.dynamic_birth)
    edge_age = edge_events(state.edge_age, pred, evidence, dt, params)
    v_edge = edge_valid = None
    if params.edge_velocity:
        constraints = edge_constraints(edge_age, params)
        v_edge, edge_valid = edge_velocity(edge_age, params, constraints)
    # The particles' blocks from a cell -> block table: the integer divisions of `block_index`
    # cost ~0.6 ms per pass over 2^18 particles on a 2-core CPU, and XLA repeated them per consumer.
    block = jnp.asarray(_cell_block_table(params))[pred.cell]
    if uses_edge_turn_gate(params):
        near_velocity, near_mass, near_turn_rate = local_mean_velocity(persistent, block, params, with_turn_rate=True)
        # The edge fits assume translation. On a turning car a block's events mix the outward
        # sweep of a side with the slide of its front end, and the plane through both asks for
        # more speed than the body has (the README's turning car: normal speeds 20-60 % above the body's).
        turning_here = (jnp.abs(near_turn_rate) > params.edge_turn_gate_rad_per_s) & (near_mass > params.informed_birth_min_mass)
        edge_valid = edge_valid & ~turning_here
    else:
        near_velocity, near_mass = local_mean_velocity(persistent, block, params)
    # The velocity measurements of the persistent particles: one likelihood, one renormalisation.
    likelihood = None
    if uses_face_turn_rate(params):
        occupancy = post.static + post.dynamic_persistent + post.dynamic_birth
        rate, rate_valid = face_turn_rate(state.static + state.dynamic, occupancy, dt, params)
        likelihood = face_turn_rate_likelihood(persistent, block, rate, rate_valid, params)
    if uses_edge_likelihood(params):
        edges = edge_likelihood(persistent, block, constraints, edge_valid, near_velocity, near_mass, params)
        likelihood = edges if likelihood is None else likelihood * edges
    if uses_face_heading(params):
        face = face_heading_likelihood(persistent, block, face_orientation(evidence.occupied, params), params)
        likelihood = face if likelihood is None else likelihood * face
    if likelihood is not None:
        persistent = _reweight_in_cells(persistent, likelihood, pred.cell, post.dynamic_persistent, params)
    newborn, placed = birth(dynamic_birth, noise, params, near_velocity, near_mass, v_edge, edge_valid)
    placed_birth = jnp.where(placed, dynamic_birth, 0.0)
    unplaced_birth = dynamic_birth - placed_birth
    dynamic = jnp.clip(post.dynamic_persistent + placed_birth, 0.0, 1.0)
    static = post.static + unplaced_birth
    free = post.free
    unknown = jnp.clip(1.0 - free - static - dynamic, 0.0, 1.0)

    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), persistent, newborn)
    particles = resample(both, params.num_particles, noise.resample_u0, turning=turns(params))
    new_state = FilterState(free, static, dynamic, unknown, particles, motion, edge_age)
    diagnostics = StepDiagnostics(
        sensor=sensor_diag,
        dt_invalid=dt_invalid,
        particles_left_grid=pred.left_grid,
        particles_nonfinite=pred.nonfinite,
        newborn_mass=jnp.sum(placed_birth),
        unplaced_birth_mass=jnp.sum(unplaced_birth),
        dynamic_mass=jnp.sum(dynamic),
    )
    return new_state, diagnostics


@jax.jit
def step(state: FilterState, points, mask, sensor_pose, dt, params: FilterParams, key):
    """One filter step: evidence of a scan, then predict / update / birth / resample.

    Args:
      state: `FilterState` with ``(H, W)`` grids and ``(N,)`` particles.
      points: ``(P, 3)`` float32 lidar points in the sensor frame, padded to a static P.
      mask: ``(P,)`` bool, True for real points.
      sensor_pose: ``(4, 4)`` float32 sensor -> grid frame transform at the scan time.
      dt: scalar seconds since the previous step (NaN/negative -> 0, flagged).
      params: `FilterParams` (static shape fields; float fields traced).
      key: a JAX PRNG key.
    Returns:
      ``(new_state, StepDiagnostics)``.
    """
    return step_with_noise(state, points, mask, sensor_pose, dt, params, draw_step_noise(key, params))


def dogm_image(state: FilterState):
    """The paper's DOGM image ``(H, W, 3)`` float32: channels ``[unknown, dynamic, static]``."""
    return jnp.stack([state.unknown, state.dynamic, state.static], axis=-1)


def occupancy(state: FilterState):
    """Occupied probability ``(H, W)``: static + dynamic."""
    return state.static + state.dynamic


def dominance_counts(state: FilterState, region, min_occupied: float = 0.3) -> tuple[int, int, int]:
    """How the filter classified a region's occupied cells.

    Args:
      state: a `FilterState`; region: ``(H, W)`` bool cells of interest (e.g. a box mask).
      min_occupied: cells count as observed where static + dynamic exceeds this.
    Returns:
      ``(observed, dynamic_dominant, static_dominant)`` cell counts (D > S and S >= D).
    """
    observed = jnp.asarray(region, bool) & (occupancy(state) > min_occupied)
    dynamic_wins = state.dynamic > state.static
    return (int(jnp.sum(observed)), int(jnp.sum(observed & dynamic_wins)), int(jnp.sum(observed & ~dynamic_wins)))


def velocity_field(state: FilterState, params: FilterParams):
    """Per-cell mean and covariance of the velocity of the dynamic mass.

    Returns:
      ``(mean, cov)``: ``(H, W, 2)`` m/s ``(vx, vy)`` in the grid frame and ``(H, W, 3)``
      ``(var_x, cov_xy, var_y)``; zero in cells without particles.
    """
    grid = params.grid
    p = state.particles
    cell, inside = grid.flat_index(jnp.stack([p.x, p.y], -1))
    w = jnp.where(inside, p.weight, 0.0)
    moments = jnp.stack([w, w * p.vx, w * p.vy, w * p.vx * p.vx, w * p.vx * p.vy, w * p.vy * p.vy], -1)
    sums = jax.ops.segment_sum(moments, cell, grid.num_cells).reshape(grid.shape + (6,))
    total = sums[..., 0]
    has = total > _TINY
    inv = jnp.where(has, 1.0 / jnp.maximum(total, _TINY), 0.0)
    mean = sums[..., 1:3] * inv[..., None]
    second = sums[..., 3:6] * inv[..., None]
    var_x = jnp.maximum(second[..., 0] - mean[..., 0] ** 2, 0.0)
    cov_xy = second[..., 1] - mean[..., 0] * mean[..., 1]
    var_y = jnp.maximum(second[..., 2] - mean[..., 1] ** 2, 0.0)
    cov = jnp.where(has[..., None], jnp.stack([var_x, cov_xy, var_y], -1), 0.0)
    return mean, cov


def forecast(state: FilterState, params: FilterParams, dt: float, num_steps: int, *, key=None, age: bool = False):
    """The filter's own forward prediction: `predict` steps without measurements.

    Particles move at constant velocity and carry the dynamic mass; the free and static masses
    stay. The forecast spreads as far as the particles' velocities disagree (a cell's velocity
    distribution, not only its mean, moves on). By default there is no process noise (``key``
    draws it, as `predict` would) and nothing is aged: ageing models how stale unobserved
    evidence gets, and with it a 2.5 s forecast would mostly fade into unknown (``age=True``
    keeps it, for the filter's exact prediction model).

    Args:
      state: the `FilterState` at the present time; dt: seconds per forecast step (static);
      num_steps: static; key: optional PRNG key for the process noise.
    Returns:
      ``(num_steps, H, W, 3)`` `dogm_image` at ``dt, 2 dt, ...``.
    """
    if not age:
        params = dataclasses.replace(params, ageing_time_constant_s=1e30)  # exp(-dt / tau) = 1
    if key is None:
        # No process noise: the key is a placeholder that `_forecast` does not draw from.
        return _forecast(state, params, jax.random.key(0), dt, num_steps, with_noise=False)
    return _forecast(state, params, key, dt, num_steps, with_noise=True)


@functools.partial(jax.jit, static_argnames=("dt", "num_steps", "with_noise"))
def _forecast(state: FilterState, params: FilterParams, key, dt: float, num_steps: int, with_noise: bool):
    def body(carry, k):
        if with_noise:
            noise = draw_step_noise(k, params)
        else:  # predict reads only the process noise; no random numbers are drawn
            zeros = jnp.zeros((params.num_particles, 2), jnp.float32)
            noise = StepNoise(zeros, zeros, None, None, None, None, zeros[:, 0])
        pred = predict(carry, jnp.float32(dt), noise, params)
        # Particle weights capped as the cell's D (what `update` does with a vacuous measurement).
        particles = pred.particles._replace(weight=pred.particles.weight * pred.cap.reshape(-1)[pred.cell])
        new = FilterState(pred.free, pred.static, pred.dynamic, pred.unknown, particles, carry.motion, carry.edge_age)
        return new, dogm_image(new)

    return jax.lax.scan(body, state, jax.random.split(key, num_steps))[1]


class StepOutput(NamedTuple):
    """What `run` records per step."""

    image: jax.Array  # (H, W, 3) dogm_image
    velocity: jax.Array | None  # (H, W, 2) mean velocity, if requested
    diagnostics: StepDiagnostics


@functools.partial(jax.jit, static_argnames=("with_velocity",))
def run(state: FilterState, points, mask, sensor_poses, dts, params: FilterParams, key, *, with_velocity: bool = False):
    """Run the filter over a sequence with `lax.scan`.

    Args:
      state: initial `FilterState` (e.g. `init(params)`).
      points: ``(T, P, 3)`` scans in the sensor frame; mask: ``(T, P)``.
      sensor_poses: ``(T, 4, 4)`` sensor -> grid transforms; dts: ``(T,)`` seconds since the
        previous scan (the first one is usually 0).
      params: `FilterParams`; key: PRNG key (split once per step).
      with_velocity: also record the mean velocity field of every step.
    Returns:
      ``(final_state, StepOutput)`` with leading axis T on every output.
    """
    check_shape("filter.run", "points", points, (None, None, 3), "(T, P, 3): " + _POINTS_HINT)
    steps_, num_points = points.shape[:2]
    check_shape("filter.run", "mask", mask, (steps_, num_points), "(T, P): one flag per point of each scan")
    check_shape("filter.run", "sensor_poses", sensor_poses, (steps_, 4, 4), "(T, 4, 4): a pose per scan")
    check_shape("filter.run", "dts", dts, (steps_,), "(T,): seconds since the previous scan")
    keys = jax.random.split(key, dts.shape[0])

    def body(carry, inputs):
        pts, msk, pose, dt, k = inputs
        new, diag = step_with_noise(carry, pts, msk, pose, dt, params, draw_step_noise(k, params))
        velocity = velocity_field(new, params)[0] if with_velocity else None
        return new, StepOutput(dogm_image(new), velocity, diag)

    return jax.lax.scan(body, state, (points, mask, sensor_poses, dts, keys))
