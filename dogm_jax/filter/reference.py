"""A plain NumPy version of the DOGM filter step: the test oracle and the benchmark peer.

It follows `dogm.py` equation by equation, written for reading rather than speed (but without
per-particle Python loops, so it is a fair benchmark peer). It consumes the same `StepNoise` as
the JAX step, so both can be compared on identical random numbers. Arrays are float32 like the
JAX version; NumPy's sequential sums differ from XLA's only by rounding.
"""

from __future__ import annotations

import numpy as np

from dogm_jax.filter import sensor
from dogm_jax.filter.dogm import (
    _FACE_HEADING_MIN_SPEED_MPS,
    _FACE_TURN_MAX_RAD_PER_S,
    _FACE_TURN_MIN_COHERENCE,
    _NEVER_S,
    _POOL_MAX_SPEED_RATIO,
    _POOL_MIN_COS,
    _VACATED_DOMINANCE_HIGH,
    _VACATED_DOMINANCE_LOW,
    FilterState,
    Particles,
    StepNoise,
    block_index,
    motion_blocks,
    uses_edge_likelihood,
    uses_edge_turn_gate,
    uses_face_heading,
    uses_face_turn_rate,
)
from dogm_jax.filter.params import FilterParams

f32 = np.float32


def _np(tree):
    """Convert the leaves of a NamedTuple (nested) to numpy."""
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return type(tree)(*[_np(v) for v in tree])
    return np.asarray(tree)


def inverse_sensor_model(points, mask, sensor_pose, params: FilterParams):
    """``(occupied, free)`` evidence masses, each ``(H, W)`` float32. See `sensor.py`."""
    grid = params.grid
    points = np.asarray(points, f32)
    pose = np.asarray(sensor_pose, f32)
    if not np.all(np.isfinite(pose)):
        pose, mask = np.eye(4, dtype=f32), np.zeros_like(mask)
    valid = np.asarray(mask, bool) & np.all(np.isfinite(points), axis=1)
    xyz = np.where(valid[:, None], points, f32(0)) @ pose[:3, :3].T + pose[:3, 3]
    sx, sy = pose[0, 3], pose[1, 3]
    rng = np.hypot(xyz[:, 0] - sx, xyz[:, 1] - sy)
    used = valid & (rng >= params.min_range_m) & (rng <= params.max_range_m)
    ground = used & (xyz[:, 2] <= params.ground_max_height_m)
    obstacle = used & ~ground & (xyz[:, 2] <= params.obstacle_max_height_m)

    bins = params.num_azimuth_bins

    def azimuth_bin(dx, dy):
        return sensor.azimuth_bin(dx, dy, bins, np)

    point_bin = azimuth_bin(xyz[:, 0] - sx, xyz[:, 1] - sy)
    r_hit = np.full(bins, np.inf, f32)
    np.minimum.at(r_hit, point_bin[obstacle], rng[obstacle])
    r_ground = np.zeros(bins, f32)
    np.maximum.at(r_ground, point_bin[ground], rng[ground])
    has_hit = np.isfinite(r_hit)
    no_return = params.max_range_m if params.no_return_is_free else 0.0
    r_reach = np.where(has_hit, r_hit, np.where(r_ground > 0, r_ground, f32(no_return)))
    r_reach = np.minimum(r_reach, np.minimum(np.roll(r_reach, 1), np.roll(r_reach, -1)))

    cx, cy = grid.cell_centers(np)
    dx, dy = cx - sx, cy - sy
    cell_range = np.hypot(dx, dy)
    cell_bin = azimuth_bin(dx, dy)
    in_range = cell_range <= params.max_range_m
    z = (cell_range - np.where(has_hit, r_hit, 0)[cell_bin]) / f32(params.hit_range_std_m)
    g = np.where(has_hit[cell_bin] & in_range, np.exp(f32(-0.5) * z * z), f32(0))
    frac = np.clip(cell_range / f32(params.max_range_m), 0, 1)
    free_at_range = f32(params.free_mass_near) + f32(params.free_mass_far - params.free_mass_near) * frac
    free = np.where((cell_range < r_reach[cell_bin]) & in_range, free_at_range * (1 - g), f32(0))
    occupied = f32(params.occupied_mass) * g
    flat, inside = grid.flat_index(xyz[:, :2])
    hit_range = np.full(grid.num_cells, np.inf, f32)
    np.minimum.at(hit_range, flat[obstacle & inside], rng[obstacle & inside])
    hit_range = hit_range.reshape(grid.shape)
    occupied = np.where(np.isfinite(hit_range), f32(params.occupied_mass), occupied)
    beside_hit = -_window(-hit_range, 1, np.max) < cell_range + f32(0.5 * grid.resolution_m)
    free = np.where(beside_hit, f32(0), np.minimum(free, 1 - occupied))
    return occupied.astype(f32), free.astype(f32)


def _window(values, radius, reduce):
    """``reduce`` (np.max or np.sum) over the ``(2r + 1)^2`` cells around each cell of ``(H, W[, C])``; outside the grid ignored."""
    pad_value = 0 if reduce is np.sum else -np.inf
    pad = [(radius, radius), (radius, radius)] + [(0, 0)] * (values.ndim - 2)
    padded = np.pad(values, pad, constant_values=pad_value)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (2 * radius + 1, 2 * radius + 1), axis=(0, 1))
    return reduce(windows, axis=(-2, -1)).astype(values.dtype)


def _within_one_cell(mask):
    """``(H, W)`` bool: cells with a True cell of ``mask`` in their 3 x 3 neighbourhood (`dogm._within_one_cell`)."""
    return _window(mask.astype(f32), 1, np.max) > 0.5


def _block_sum(values, params: FilterParams):
    """``(H, W, C)`` -> ``(Hc, Wc, C)`` sums over each block."""
    b, hc, wc = motion_blocks(params)
    rows, cols = params.grid.shape
    padded = np.pad(values, ((0, hc * b - rows), (0, wc * b - cols), (0, 0)))
    return padded.reshape(hc, b, wc, b, values.shape[-1]).sum(axis=(1, 3), dtype=f32)


def edge_velocity(edge_age, params: FilterParams):
    """``(velocity (Hc, Wc, 2), valid (Hc, Wc))`` from the event ages ``(2, H, W)``: per block a plane
    fit of the event times, then the normal-flow constraints ``v . g = 1`` of a block's 3 x 3
    neighbourhood solved by least squares (see `dogm.edge_velocity`)."""
    velocity, valid, _ = _edge_fit(edge_age, params)
    return velocity, valid


def _edge_fit(edge_age, params: FilterParams):
    """`edge_velocity` and the constraints' weighted means ``(Hc, Wc, 5)`` of gx^2, gy^2, gx gy, gx, gy."""
    b, _, _ = motion_blocks(params)
    res = f32(params.grid.resolution_m)
    x = np.broadcast_to(-res * (np.arange(params.grid.rows, dtype=f32)[:, None] % b), params.grid.shape)
    y = np.broadcast_to(-res * (np.arange(params.grid.cols, dtype=f32)[None, :] % b), params.grid.shape)
    constraints = 0
    for kind, age in enumerate(edge_age):
        w = (age < f32(params.edge_window_s)).astype(f32)
        t = -np.minimum(age, f32(params.edge_window_s))
        sums = _block_sum(np.stack([w, w * x, w * y, w * t, w * x * x, w * y * y, w * x * y, w * x * t, w * y * t, w * t * t], -1), params)
        gx, gy, r2, valid = _plane_fit(sums, params)
        if kind == 1 and params.edge_departure_pooling:
            pooled = _pool_agreeing_blocks(sums, gx, gy, valid, f32(b) * res)
            px, py, _, pooled_valid = _plane_fit(pooled, params)
            gx, gy = np.where(valid & pooled_valid, px, gx), np.where(valid & pooled_valid, py, gy)
        wb = np.where(valid, sums[..., 0] * r2, f32(0))
        constraints = constraints + np.stack([wb, wb * gx * gx, wb * gy * gy, wb * gx * gy, wb * gx, wb * gy], -1)
    constraints = _window(constraints.astype(f32), 1, np.sum)
    weight = constraints[..., 0]
    moments = (constraints / np.maximum(weight, f32(1e-12))[..., None])[..., 1:]
    a, d, c, bx, by = np.moveaxis(moments, -1, 0)
    a, d = a + f32(1e-3), d + f32(1e-3)
    det = a * d - c * c
    vx, vy = (d * bx - c * by) / det, (a * by - c * bx) / det
    speed = np.hypot(vx, vy)
    valid = (weight >= params.edge_min_events) & (speed > 0.5) & (speed < params.max_speed_mps)
    if params.edge_max_residual > 0:
        valid = valid & (_edge_residual(moments, vx, vy) < f32(params.edge_max_residual))
    return np.stack([vx, vy], -1).astype(f32), valid, moments


def _plane_fit(sums, params: FilterParams):
    """Per block, the plane ``t = a + g . p`` from the sums ``(Hc, Wc, 10)`` of w, wx, wy, wt,
    wx^2, wy^2, wxy, wxt, wyt, wt^2: ``(gx, gy, R^2, valid)`` (`dogm._plane_fit`)."""
    res = f32(params.grid.resolution_m)
    n = sums[..., 0]
    mx, my, mt, mxx, myy, mxy, mxt, myt, mtt = np.moveaxis(sums[..., 1:] / np.maximum(n, f32(1))[..., None], -1, 0)
    ridge = f32(0.5) * res * f32(0.5) * res
    cxx, cyy, cxy = mxx - mx * mx + ridge, myy - my * my + ridge, mxy - mx * my
    cxt, cyt, ctt = mxt - mx * mt, myt - my * mt, mtt - mt * mt
    det = cxx * cyy - cxy * cxy
    gx, gy = (cyy * cxt - cxy * cyt) / det, (cxx * cyt - cxy * cxt) / det
    r2 = (gx * cxt + gy * cyt) / np.maximum(ctt, f32(1e-12))
    valid = ((n >= params.edge_min_events) & (ctt > f32(0.03) ** 2) & (r2 > params.edge_min_fit)
             & (gx * gx + gy * gy > f32(1.0 / params.max_speed_mps ** 2)))
    return gx, gy, r2, valid


def _pool_agreeing_blocks(sums, gx, gy, valid, block_m):
    """Each valid block's sums plus those of its 8 neighbours whose valid fits agree with its own
    (normals within acos `_POOL_MIN_COS`, normal speeds within `_POOL_MAX_SPEED_RATIO`), moved into
    its frame (`dogm._pool_agreeing_blocks`)."""
    hc, wc, _ = sums.shape
    norm = np.hypot(gx, gy)
    pooled = sums.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            # The neighbour (i + di, j + dj) of each block (i, j), where it is inside the grid.
            rows_c, rows_n = slice(max(-di, 0), hc - max(di, 0)), slice(max(di, 0), hc - max(-di, 0))
            cols_c, cols_n = slice(max(-dj, 0), wc - max(dj, 0)), slice(max(dj, 0), wc - max(-dj, 0))
            gxc, gyc, nc = gx[rows_c, cols_c], gy[rows_c, cols_c], norm[rows_c, cols_c]
            gxn, gyn, nn = gx[rows_n, cols_n], gy[rows_n, cols_n], norm[rows_n, cols_n]
            agree = (valid[rows_c, cols_c] & valid[rows_n, cols_n] & (gxc * gxn + gyc * gyn > f32(_POOL_MIN_COS) * nc * nn)
                     & (nn < f32(_POOL_MAX_SPEED_RATIO) * nc) & (nc < f32(_POOL_MAX_SPEED_RATIO) * nn))
            # Positions inside a block fall with its row and column: the neighbour's events lie
            # di (dj) blocks lower in x (y) in the block's frame.
            dx, dy = -f32(di) * block_m, -f32(dj) * block_m
            n, sx, sy, st, sxx, syy, sxy, sxt, syt, stt = np.moveaxis(sums[rows_n, cols_n], -1, 0)
            moved = np.stack([n, sx + dx * n, sy + dy * n, st, sxx + 2 * dx * sx + dx * dx * n, syy + 2 * dy * sy + dy * dy * n,
                              sxy + dx * sy + dy * sx + dx * dy * n, sxt + dx * st, syt + dy * st, stt], -1)
            pooled[rows_c, cols_c] += np.where(agree[..., None], moved, f32(0))
    return pooled


def _edge_residual(m, vx, vy):
    """``mean_w (g . v - 1)^2`` of velocities against the constraints' moments ``(..., 5)``."""
    gxx, gyy, gxy, gx, gy = np.moveaxis(m, -1, 0)
    return np.maximum(gxx * vx * vx + gyy * vy * vy + 2 * gxy * vx * vy - 2 * (gx * vx + gy * vy) + 1, 0)


def face_orientation(occupied, params: FilterParams):
    """``(Hc, Wc, 2)`` the faces' orientation modulo 90 degrees around each block (see `dogm.face_orientation`)."""
    padded = np.pad(np.asarray(occupied, f32), 1)
    d_col = 2 * (padded[1:-1, 2:] - padded[1:-1, :-2]) + (padded[:-2, 2:] - padded[:-2, :-2]) + (padded[2:, 2:] - padded[2:, :-2])
    d_row = 2 * (padded[2:, 1:-1] - padded[:-2, 1:-1]) + (padded[2:, :-2] - padded[:-2, :-2]) + (padded[2:, 2:] - padded[:-2, 2:])
    gx, gy = -d_row, -d_col  # rows run along -x, columns along -y
    gx2, gy2 = gx * gx, gy * gy
    harmonic = np.stack([gx2 * gx2 - 6 * gx2 * gy2 + gy2 * gy2, 4 * gx * gy * (gx2 - gy2), (gx2 + gy2) ** 2], -1)
    sums = _window(_block_sum(harmonic, params), 1, np.sum)
    return (sums[..., :2] / np.maximum(sums[..., 2:], f32(1e-12))).astype(f32)


def face_heading_likelihood(vx, vy, face, params: FilterParams):
    """``(N,)`` the von Mises likelihood of the headings ``(vx, vy)`` under ``face`` ``(N, 2)``
    (see `dogm.face_heading_likelihood`)."""
    speed2 = vx * vx + vy * vy
    inverse = 1 / np.maximum(speed2, f32(1e-12))
    ux2, uy2, uxy = vx * vx * inverse, vy * vy * inverse, vx * vy * inverse
    cos4, sin4 = ux2 * ux2 - 6 * ux2 * uy2 + uy2 * uy2, 4 * uxy * (ux2 - uy2)
    coherence = np.sqrt(face[:, 0] ** 2 + face[:, 1] ** 2)
    agreement = cos4 * face[:, 0] + sin4 * face[:, 1]
    fast = speed2 > f32(_FACE_HEADING_MIN_SPEED_MPS) ** 2
    return np.where(fast, np.exp(f32(params.face_heading_concentration) * (agreement - coherence)), f32(1)).astype(f32)


def face_turn_rate(previous_occupancy, occupancy, dt, params: FilterParams):
    """``(rate (Hc, Wc) rad/s, valid (Hc, Wc))``: how fast the faces around each block turned (see `dogm.face_turn_rate`)."""
    before, now = face_orientation(previous_occupancy, params), face_orientation(occupancy, params)
    real = now[..., 0] * before[..., 0] + now[..., 1] * before[..., 1]
    imaginary = now[..., 1] * before[..., 0] - now[..., 0] * before[..., 1]
    rate = (np.arctan2(imaginary, real) / (f32(4) * max(dt, f32(1e-12)))).astype(f32)
    coherent = (np.hypot(now[..., 0], now[..., 1]) > _FACE_TURN_MIN_COHERENCE) & (np.hypot(before[..., 0], before[..., 1]) > _FACE_TURN_MIN_COHERENCE)
    valid = coherent & (np.abs(rate) < _FACE_TURN_MAX_RAD_PER_S) & (dt > 0)
    return np.where(valid, rate, f32(0)), valid


def systematic_indices(weights, num_samples, u0):
    """Item j is copied ``count_j`` times, ``count_j = #{k : (k + u0) / n in [c_{j-1}, c_j)}``."""
    cumulative = np.cumsum(np.asarray(weights, f32), dtype=f32)
    total = cumulative[-1]
    c = np.where(cumulative >= total, f32(1), cumulative / max(total, f32(1e-12))).astype(f32)
    c_prev = np.concatenate([[f32(0)], c[:-1]])
    counts = np.ceil(c * f32(num_samples) - f32(u0)) - np.ceil(c_prev * f32(num_samples) - f32(u0))
    idx = np.repeat(np.arange(len(c)), np.maximum(counts, 0).astype(np.int64))
    return idx[:num_samples] if len(idx) >= num_samples else np.pad(idx, (0, num_samples - len(idx)), mode="edge")


def step_with_noise(state: FilterState, points, mask, sensor_pose, dt, params: FilterParams, noise: StepNoise):
    """One filter step in NumPy. Returns the new `FilterState` (numpy leaves)."""
    state, noise = _np(state), _np(noise)
    grid = params.grid
    num_cells = grid.num_cells
    m_occ, m_free = inverse_sensor_model(points, mask, sensor_pose, params)

    dt = f32(dt) if np.isfinite(dt) and dt >= 0 else f32(0)

    # --- predict ---
    keep = np.exp(-dt / f32(params.ageing_time_constant_s))
    p = state.particles
    source_cell, _ = grid.flat_index(np.stack([p.x, p.y], -1))
    sig_v = f32(params.velocity_noise_mps_per_sqrt_s) * np.sqrt(dt)
    sig_p = f32(params.position_noise_m_per_sqrt_s) * np.sqrt(dt)
    turn_rate = p.turn_rate + f32(params.turn_rate_noise_rad_per_sqrt_s) * np.sqrt(dt) * noise.turn_rate
    angle = f32(0.5) * (p.turn_rate + turn_rate) * dt
    cos, sin = np.cos(angle), np.sin(angle)
    vx = cos * p.vx - sin * p.vy + sig_v * noise.velocity[:, 0]
    vy = sin * p.vx + cos * p.vy + sig_v * noise.velocity[:, 1]
    x = p.x + f32(0.5) * (p.vx + vx) * dt + sig_p * noise.position[:, 0]
    y = p.y + f32(0.5) * (p.vy + vy) * dt + sig_p * noise.position[:, 1]
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(vx) & np.isfinite(vy) & np.isfinite(turn_rate)
        cell, inside = grid.flat_index(np.stack([np.where(finite, x, 0), np.where(finite, y, 0)], -1))
    alive = (p.weight > 0) & finite & inside
    weight = np.where(alive, p.weight * keep, f32(0))
    cell = np.where(alive, cell, 0)
    previous_dynamic = keep * state.dynamic

    def clear_vacancy(arrived):
        with np.errstate(divide="ignore", invalid="ignore"):
            left = np.clip(1 - arrived / np.maximum(previous_dynamic, f32(1e-12)), 0, 1)
        t = f32(params.vacancy_threshold)
        return np.where(previous_dynamic > 1e-12, np.clip((left - t) / (1 - t), 0, 1), f32(0)).astype(f32)

    arrived = np.minimum(np.bincount(cell, weights=weight, minlength=num_cells).astype(f32).reshape(grid.shape), f32(1))
    contradiction = f32(params.vacancy_check) * m_occ * clear_vacancy(arrived)
    weight = (weight * (1 - contradiction.reshape(-1)[source_cell])).astype(f32)
    dynamic_raw = np.bincount(cell, weights=weight, minlength=num_cells).astype(f32).reshape(grid.shape)
    dynamic = np.minimum(dynamic_raw, f32(1))
    cap = np.where(dynamic_raw > 1, dynamic / np.maximum(dynamic_raw, f32(1e-12)), f32(1))
    vacated = np.maximum(previous_dynamic - dynamic, f32(0)) * clear_vacancy(dynamic)
    free, static = keep * state.free, keep * state.static
    fs = free + static
    scale = np.where(fs > 1 - dynamic, (1 - dynamic) / np.maximum(fs, f32(1e-12)), f32(1))
    free, static = free * scale, static * scale
    unknown = np.clip(1 - free - static - dynamic, 0, 1)
    vacated = np.minimum(vacated, unknown)

    # --- motion evidence ---
    hit = m_occ >= f32(params.occupied_mass)
    hit_nearby = _within_one_cell(hit)
    no_dynamic_near = _window(dynamic, 1, np.max) < f32(0.1)
    guarded = np.zeros(grid.shape, bool)  # arrivals beside these surfaces are no motion evidence
    if params.reveal_guard:  # revealed by this scan out of unknown space, away from dynamic mass
        guarded |= hit & (unknown > f32(0.5)) & no_dynamic_near
    if params.static_surface_guard:  # a static surface seen again, away from dynamic mass
        guarded |= hit & (static > f32(0.5)) & no_dynamic_near
    arrival = hit & ~_within_one_cell(guarded)
    departure = ~hit_nearby
    if params.unseen_guard:  # not beside static occupancy this scan did not see
        unseen_static = (static > f32(0.5)) & (m_occ + m_free < f32(0.5))
        departure &= ~_within_one_cell(unseen_static)
    conflict = np.where(departure, static * m_free, f32(0)) + np.where(arrival, free * m_occ, f32(0))
    low, high = f32(params.motion_conflict_low), f32(params.motion_conflict_high)
    b, hc, wc = motion_blocks(params)
    padded = np.pad(conflict, ((0, hc * b - grid.rows), (0, wc * b - grid.cols)))
    now = np.clip((_window(padded.reshape(hc, b, wc, b).max(axis=(1, 3)), 1, np.max) - low) / (high - low), 0, 1)
    motion = np.maximum(state.motion * np.exp(-dt / f32(params.motion_memory_s)), now).astype(f32)

    # --- edge events (arrivals in predicted free space, departures from predicted occupancy) ---
    mass = f32(params.edge_event_mass)
    arrived = hit & (free > mass)
    left = ~hit_nearby & (m_free > mass) & (static + dynamic > mass)
    edge_age = np.where(np.stack([arrived, left]), f32(0), np.minimum(state.edge_age + dt, f32(_NEVER_S))).astype(f32)

    # --- update ---
    beta0, gamma = f32(params.unknown_birth_dynamic_fraction), f32(params.appearance_dynamic_fraction)
    # The arrival gate: occupancy arrived out of predicted free space and has not left since.
    arrival_age = np.where(state.edge_age[0] < state.edge_age[1], state.edge_age[0] + dt, f32(_NEVER_S))  # before this scan's events
    near_motion = np.repeat(np.repeat(motion, b, 0), b, 1)[: grid.rows, : grid.cols]
    # The motion gate: a side face out of unknown space whose mass (most of the cell's) moved on.
    low, width = f32(_VACATED_DOMINANCE_LOW), f32(_VACATED_DOMINANCE_HIGH - _VACATED_DOMINANCE_LOW)
    dominance = np.clip((vacated / np.maximum(vacated + static, f32(1e-12)) - low) / width, 0, 1)
    gate = np.maximum(f32(params.vacancy_arrival_gate) * np.exp(-arrival_age / f32(params.vacancy_arrival_time_s)),
                      f32(params.vacancy_motion_gate) * near_motion * dominance)
    beta = beta0 + (gamma - beta0) * np.maximum(near_motion, gate)
    norm = 1 / (1 - (static + dynamic) * m_free)
    confirmed = (1 - m_free) * norm
    new_occupancy = m_occ * norm
    post_free = (free * (1 - m_occ) + unknown * m_free) * norm
    vacated = vacated * (1 - gate)  # returns static
    fresh_unknown = unknown - vacated
    post_static = static * confirmed + ((1 - beta) * fresh_unknown + vacated + (1 - gamma) * free) * new_occupancy
    new_dynamic = (beta * fresh_unknown + gamma * free) * new_occupancy
    explained_per_mass = new_dynamic / (dynamic + f32(params.birth_probability) * (1 - dynamic))
    dynamic_persistent = dynamic * confirmed + dynamic * explained_per_mass
    dynamic_birth = new_dynamic - dynamic * explained_per_mass
    persistent_weight = weight * (cap * (confirmed + explained_per_mass)).reshape(-1)[cell]
    block = block_index(cell, params)
    v_edge, edge_valid, edge_moments = _edge_fit(edge_age, params) if params.edge_velocity else (None, None, None)

    # --- local velocity of the persistent particles (informed birth, the edge likelihood's gate) ---
    persistent_turn_rate = np.where(alive, turn_rate, 0)
    columns = (persistent_weight, persistent_weight * np.where(alive, vx, 0), persistent_weight * np.where(alive, vy, 0))
    if uses_edge_turn_gate(params):  # their mean turn rate too, for the gate below
        columns += (persistent_weight * persistent_turn_rate,)
    sums = np.stack([np.bincount(block, weights=w, minlength=hc * wc) for w in columns], -1)
    sums = _window(sums.astype(f32).reshape(hc, wc, len(columns)), 1, np.sum)
    near_mass = sums[..., 0]
    near_velocity = sums[..., 1:3] / np.maximum(near_mass, f32(1e-12))[..., None]
    if uses_edge_turn_gate(params):
        # --- no edge velocity where the particles turn (the edge fits assume translation) ---
        near_turn_rate = sums[..., 3] / np.maximum(near_mass, f32(1e-12))
        edge_valid = edge_valid & ~((np.abs(near_turn_rate) > f32(params.edge_turn_gate_rad_per_s)) & (near_mass > params.informed_birth_min_mass))

    likelihood = None
    if uses_face_turn_rate(params):
        # --- face turn rate: the particles' turn rates tested against the faces' rotation ---
        rate, rate_valid = face_turn_rate(state.static + state.dynamic, post_static + dynamic_persistent + dynamic_birth, dt, params)
        error = persistent_turn_rate - rate.reshape(-1)[block]
        likelihood = np.where(rate_valid.reshape(-1)[block], np.exp(-error * error / (2 * f32(params.face_turn_rate_std_rad_per_s) ** 2)), f32(1))
    if uses_edge_likelihood(params):
        # --- edge likelihood: the persistent particles tested against the edges' normal speeds ---
        gate = _edge_residual(edge_moments, near_velocity[..., 0], near_velocity[..., 1]) < f32(params.edge_likelihood_gate) ** 2
        used = (edge_valid & (gate | (near_mass <= params.informed_birth_min_mass))).reshape(-1)[block]
        pvx, pvy = np.where(alive, vx, 0), np.where(alive, vy, 0)
        q = _edge_residual(edge_moments.reshape(-1, 5)[block], pvx, pvy)
        edge_likelihood = np.where(used, f32(params.edge_likelihood_floor) + np.exp(-q / (2 * f32(params.edge_likelihood_std) ** 2)), 1)
        likelihood = edge_likelihood if likelihood is None else likelihood * edge_likelihood
    if uses_face_heading(params):
        # --- face heading: the persistent particles' headings tested against the faces' orientation ---
        face = face_orientation(m_occ, params).reshape(-1, 2)[block]
        face_likelihood = face_heading_likelihood(np.where(alive, vx, 0), np.where(alive, vy, 0), face, params)
        likelihood = face_likelihood if likelihood is None else likelihood * face_likelihood
    if likelihood is not None:
        cell_mass = np.bincount(cell, weights=persistent_weight, minlength=num_cells)
        cell_tested = np.bincount(cell, weights=persistent_weight * likelihood, minlength=num_cells)
        persistent_weight = (persistent_weight * likelihood * (cell_mass / np.maximum(cell_tested, 1e-12))[cell]).astype(f32)

    # --- birth ---
    flat_birth = dynamic_birth.reshape(-1)
    born_cell = systematic_indices(flat_birth, params.num_birth_particles, noise.birth_u0)
    per_cell = np.bincount(born_cell, minlength=num_cells)
    total_birth = flat_birth.sum(dtype=f32)
    born_weight = np.where(total_birth > 0, flat_birth[born_cell] / np.maximum(per_cell[born_cell], 1), 0).astype(f32)
    center = grid.flat_to_center(born_cell, np)
    born_x = center[:, 0] + (f32(0.5) - noise.birth_offset[:, 0]) * f32(grid.resolution_m)
    born_y = center[:, 1] + (f32(0.5) - noise.birth_offset[:, 1]) * f32(grid.resolution_m)
    v = noise.birth_velocity * f32(params.birth_velocity_std_mps)
    born_block = block_index(born_cell, params)
    informed = (np.arange(len(born_cell)) % 2 == 1) & (near_mass.reshape(-1)[born_block] > params.informed_birth_min_mass)
    v_near = near_velocity.reshape(-1, 2)[born_block] + noise.birth_velocity * f32(params.informed_birth_std_mps)
    v = np.where(informed[:, None], v_near, v)
    if params.edge_velocity:
        from_edges = edge_valid.reshape(-1)[born_block]
        v_from_edges = v_edge.reshape(-1, 2)[born_block] + noise.birth_velocity * f32(params.informed_birth_std_mps)
        v = np.where(from_edges[:, None], v_from_edges, v)
    speed = np.hypot(v[:, 0], v[:, 1])
    v = v * np.minimum(f32(1), f32(params.max_speed_mps) / np.maximum(speed, f32(1e-12)))[:, None]
    placed = (per_cell.reshape(grid.shape) > 0) & (total_birth > 0)
    placed_birth = np.where(placed, dynamic_birth, f32(0))
    new_dynamic = np.clip(dynamic_persistent + placed_birth, 0, 1)
    new_static = post_static + (dynamic_birth - placed_birth)
    new_unknown = np.clip(1 - post_free - new_static - new_dynamic, 0, 1)

    # --- resample ---
    all_x = np.concatenate([np.where(alive, x, 0), born_x])
    all_y = np.concatenate([np.where(alive, y, 0), born_y])
    all_vx = np.concatenate([np.where(alive, vx, 0), v[:, 0]])
    all_vy = np.concatenate([np.where(alive, vy, 0), v[:, 1]])
    all_turn = np.concatenate([np.where(alive, turn_rate, 0), np.zeros_like(born_x)])
    all_w = np.concatenate([persistent_weight, born_weight]).astype(f32)
    idx = systematic_indices(all_w, params.num_particles, noise.resample_u0)
    n = params.num_particles
    particles = Particles(
        all_x[idx].astype(f32), all_y[idx].astype(f32), all_vx[idx].astype(f32), all_vy[idx].astype(f32), all_turn[idx].astype(f32),
        np.full(n, all_w.sum(dtype=f32) / f32(n), f32),
    )
    return FilterState(
        post_free.astype(f32), new_static.astype(f32), new_dynamic.astype(f32), new_unknown.astype(f32), particles, motion, edge_age
    )
