"""`FilterParams`: every parameter of the DOGM filter, validated, in SI units.

`FilterParams` is a pytree: the float parameters are leaves (changing them does not recompile a
jitted step) and the ones that decide what is compiled (grid, particle counts, azimuth bins, the
no-return policy, the motion radius, the edge velocity and its departure pooling, the turn-rate noise, the edge
likelihood's std, the face heading's concentration and the face turn rate's std and gate, whose
zeros switch them off) are static
metadata. Pass it to `vmap` with ``in_axes=None``.
"""

from __future__ import annotations

import dataclasses

import jax

from dogm_jax.checks import check_fields, flag, instance_of, integer, number
from dogm_jax.errors import ConfigError
from dogm_jax.grid import GridSpec

_STATIC_FIELDS = ("grid", "num_particles", "num_birth_particles", "num_azimuth_bins", "no_return_is_free", "motion_radius_m",
                  "reveal_guard", "static_surface_guard", "unseen_guard", "edge_velocity", "edge_departure_pooling", "turn_rate_noise_rad_per_sqrt_s", "edge_likelihood_std",
                  "face_heading_concentration", "face_turn_rate_std_rad_per_s", "edge_turn_gate_rad_per_s")


@dataclasses.dataclass(frozen=True)
class FilterParams:
    """Parameters of the DOGM filter (the inverse sensor model and the four-state filter).

    Grid and sampling (static: they fix array shapes):
      grid: the `GridSpec` the filter runs on (the sequence's allo-centric frame).
      num_particles: particles carrying the velocity distribution of the dynamic mass (N).
      num_birth_particles: newborn particles drawn each step where dynamic mass appears (N_b).
      num_azimuth_bins: azimuth bins of the polar inverse sensor model over 360 degrees.
      no_return_is_free: an azimuth bin without any return is free up to ``max_range_m`` (True)
        or unknown (False, the default: no return usually means the beams saw nothing at all).

    Inverse sensor model (Dempster-Shafer masses of the measurement; see `sensor.py`):
      min_range_m / max_range_m: returns outside ``[min, max]`` (horizontal range from the
        sensor) are ignored; cells beyond ``max_range_m`` get no evidence.
      ground_max_height_m: points at or below this height (grid frame z) are ground returns:
        they carry free evidence along their ray but are not obstacles.
      obstacle_max_height_m: points above this height (overhangs, canopies) are ignored.
      hit_range_std_m: standard deviation of the occupied evidence around a hit, along the ray.
      occupied_mass: occupied mass of the measurement at a hit, in (0, 1).
      free_mass_near / free_mass_far: free mass of a traversed cell at range 0 and at
        ``max_range_m`` (linear in between), in (0, 1).

    Four-state filter:
      ageing_time_constant_s: information ages toward unknown: each step keeps a fraction
        ``exp(-dt / tau)`` of the free, static and dynamic masses (> 0).
      velocity_noise_mps_per_sqrt_s: velocity random walk of the particles, std per sqrt(second).
      position_noise_m_per_sqrt_s: position jitter of the particles, std per sqrt(second).
      turn_rate_noise_rad_per_sqrt_s (static: 0 compiles a step without turn rates): random walk
        of the particles' turn rate (coordinated-turn motion: each particle's velocity turns at
        its own rate), std per sqrt(second); newborns start straight. 0: the turn rate stays 0 and
        the particles move straight (constant velocity), bit for bit the filter from before the
        turn rate, and what a stored config without the field ran. The default, 0.25, is for the
        face turn rate below, which measures it; alone, it tracks a turning car better and
        straight ones worse (the README).
      birth_velocity_std_mps: std of each velocity component of newborn particles.
      max_speed_mps: newborn velocities are clipped to this speed (> 0).
      informed_birth_std_mps / informed_birth_min_mass: every other newborn particle is born
        at the mean velocity of the dynamic mass within ``motion_radius_m`` (plus this noise)
        where that mass exceeds ``informed_birth_min_mass``; the others use the broad prior.
      unknown_birth_dynamic_fraction: share of the occupancy newly seen in unknown space that is
        born dynamic where nothing has moved nearby lately, in [0, 1] (a shadow sweeping a wall,
        a roof coming into view: new occupancy out of unknown is no evidence of motion).
      appearance_dynamic_fraction: share of the occupancy appearing where free space was
        predicted that is born dynamic (the rest is born static), in [0, 1]. This conflict is the
        signature of a moving object. Occupancy out of unknown space near recent motion is born
        dynamic in a share between the two, by the motion evidence.
      motion_radius_m (static): how far motion evidence (conflict between prediction and
        measurement) reaches, and the neighbourhood of the informed birth.
      motion_conflict_low / motion_conflict_high: conflict below ``low`` is no motion (object
        edges flicker weakly); at ``high`` the evidence is full.
      motion_memory_s: time constant with which motion evidence is forgotten (> 0), and of the
        vacancy's arrival gate (below). 1 s (0.5 s before the gate): with the gate, the crossing
        and approach scenes' speed errors fell (the README).
      reveal_guard (static): arrivals within one cell of a surface this scan revealed out of
        unknown space, away from predicted dynamic mass, are no motion evidence (True, the
        default; `dogm.arrival_cells`): such a surface's first returns spread a cell beyond it,
        into cells just seen free. False: the filter before it (a stored config without the
        field reads back so).
      static_surface_guard (static): the same beside a static surface this scan sees again
        (a return where ``S_p > 0.5``, away from predicted dynamic mass; `dogm.arrival_cells`):
        a face near a cell boundary puts its returns on both sides of it by turns (True, the
        default; False: the filter before it, as a stored config without the field reads back).
      unseen_guard (static): departures within one cell of static occupancy (``S_p > 0.5``) that
        this scan did not see are no motion evidence (`dogm.departure_cells`): a static face
        that turned edge-on and out of sight as the ego passed leaves the cell its returns had
        spread into seen free past its corner (True, the default; False: the filter before it,
        as a stored config without the field reads back).
      vacancy_check: in [0, 1]; particles that leave a cell the scan still measures occupied lose
        this share of the weight the contradiction accounts for (1: all of it).
      vacancy_threshold: in [0, 1); a cell counts as vacated only where more than this share of
        its dynamic mass left (net of what moved in), so the particle exchange inside a moving
        vehicle does not count.
      vacancy_arrival_gate: in [0, 1]; in a cell that occupancy arrived in out of predicted free
        space ``a`` seconds ago and has not left since (`dogm.edge_events`), the share ``A``, this
        times ``exp(-a / vacancy_arrival_time_s)``, of the vacated mass re-observed occupied is
        born like new occupancy out of unknown space instead of returning as static, and such
        occupancy is born dynamic in share ``beta`` from at least ``A`` as motion evidence: along
        a car's sliding side face, the mass that moved on is replaced by the next part of the same
        car. A static object's cells never fill out of free space. 0: all of it returns static
        and beta comes from the motion evidence alone (the filter before the gate).
      vacancy_arrival_time_s: the gate's time constant (> 0): 3 s, so that the side face of a car
        that covers a cell for up to ~2 s (a 4.5 m car at 2.5 m/s) stays dynamic. A stored config
        with the gate but without it (the gate's first version, 2026-12-23, whose time constant
        was ``motion_memory_s`` = 1 s and whose beta came from the motion evidence alone) reads
        back with 1 s; without the gate it is not stored.
      vacancy_motion_gate: in [0, 1]; the same for a cell without arrivals (a car's side face
        that came out of a shadow, out of unknown space): the share of its vacated mass
        re-observed occupied that is born like new occupancy out of unknown space is at least
        this times the motion evidence M near it times how clearly the vacated mass was most of
        the cell's occupancy (`dogm._vacated_dominance`: 0 below 30 % of vacated + predicted
        static, 1 above 70 %; the stray particles that leave a static cell are a small share).
        0: the filter before it (a stored config without the field reads back so).
      birth_probability: p_B of the particle DOGM (Nuss et al.): the share of new dynamic mass
        that persistent particles in a cell leave to newborn ones, in (0, 1).

    Edge velocity (the timing of moving edges as a velocity measurement; see `dogm.edge_velocity`):
      edge_velocity (static): use it (True, the default) or not (False: the filter before it,
        which the medium study's committed datasets were built with).
      edge_event_mass: an arrival is a return where more than this free mass was predicted; a
        departure, free evidence above it where this much occupied mass was predicted, in (0, 1).
      edge_window_s: events younger than this enter the edge fits (> 0).
      edge_min_events: events a block's fit needs, and the weight of the constraints around a
        block that makes its edge velocity valid (> 0).
      edge_min_fit: R^2 a block's plane fit of the event times needs, in [0, 1). Newborn
        particles where the edge velocity is valid are born at it (``informed_birth_std_mps``).
      edge_departure_pooling (static): fit each block's departures together with those of the
        neighbouring blocks whose own departure fits agree with its (True, the default;
        `dogm._pool_agreeing_blocks`: a scan leaves one row of departures, so a 1 m block holds
        two rows of a 5 m/s rear), or each block's alone (False: the filter from before it, bit
        for bit, and what a stored config without the field ran).
      edge_max_residual: the edge velocity is valid only where it meets the constraints it was
        solved from: their mean squared relative normal-speed error ``mean_w (g . v - 1)^2`` at
        it below this (>= 0; 0: no such test, the filter from before it). Inconsistent
        constraints (a side face's flicker, a rear's departures) solve to wrong velocities.
        Where it is not valid, newborns fall back on the local mean or the prior, and the edge
        likelihood (which applies where it is valid) leaves the particles alone.
      edge_likelihood_std (static): the edge constraints as a velocity measurement of the
        persistent particles (`dogm.edge_likelihood`): the std of a particle's normal-speed
        error relative to the edges' normal speed (0.15: 15 %); 0 switches it off (the filter
        from before it, bit for bit).
      edge_likelihood_floor: the likelihood's floor (>= 0): what a particle that meets no
        constraint keeps of its weight, relative to one that meets them all (1 + floor).
      edge_likelihood_gate: a block's constraints apply only where the mean velocity of the
        particles around it has a relative residual below this (> 0), or there are none.

    Face heading (the measured faces' orientation as a heading measurement; see
    `dogm.face_heading_likelihood`):
      face_heading_concentration (static): kappa of the von Mises likelihood ``exp(kappa c (cos
        4 (theta - psi) - 1))`` that reweights the persistent particles by how well their heading
        lies along or across the faces around their block (>= 0; 0 switches it off: the filter
        from before it, bit for bit, and what a stored config without the field ran).

    Face turn rate (the faces' rotation between two steps as a turn-rate measurement; see
    `dogm.face_turn_rate`; both need turning particles, ``turn_rate_noise_rad_per_sqrt_s > 0``,
    and do nothing without them):
      face_turn_rate_std_rad_per_s (static): std of the Gaussian likelihood of each persistent
        particle's turn rate under the rate its block's faces turned at (>= 0; 0 switches it off,
        what a stored config without the field ran).
      edge_turn_gate_rad_per_s (static): the edge velocity (its likelihood and the newborns born
        at it) is not used in a block whose particles turn at a mean rate above this: the edge
        fits assume a translating object, and on a turning one they are biased (>= 0; 0: used
        everywhere, what a stored config without the field ran).
    """

    grid: GridSpec = dataclasses.field(default_factory=GridSpec.paper)
    num_particles: int = 2**18
    num_birth_particles: int = 2**15
    num_azimuth_bins: int = 720
    no_return_is_free: bool = False

    min_range_m: float = 1.0
    max_range_m: float = 70.0
    ground_max_height_m: float = 0.3
    obstacle_max_height_m: float = 3.0
    hit_range_std_m: float = 0.15
    occupied_mass: float = 0.9
    free_mass_near: float = 0.7
    free_mass_far: float = 0.3

    ageing_time_constant_s: float = 2.0
    velocity_noise_mps_per_sqrt_s: float = 1.0
    position_noise_m_per_sqrt_s: float = 0.2
    turn_rate_noise_rad_per_sqrt_s: float = 0.25
    birth_velocity_std_mps: float = 8.0
    max_speed_mps: float = 30.0
    informed_birth_std_mps: float = 1.0
    informed_birth_min_mass: float = 0.5
    unknown_birth_dynamic_fraction: float = 0.1
    motion_radius_m: float = 1.0
    motion_conflict_low: float = 0.2
    motion_conflict_high: float = 0.5
    motion_memory_s: float = 1.0
    reveal_guard: bool = True
    static_surface_guard: bool = True
    unseen_guard: bool = True
    appearance_dynamic_fraction: float = 0.9
    vacancy_check: float = 1.0
    vacancy_threshold: float = 0.5
    vacancy_arrival_gate: float = 1.0
    vacancy_arrival_time_s: float = 3.0
    vacancy_motion_gate: float = 1.0
    birth_probability: float = 0.02
    edge_velocity: bool = True
    edge_event_mass: float = 0.3
    edge_window_s: float = 0.6
    edge_min_events: float = 3.0
    edge_min_fit: float = 0.5
    edge_departure_pooling: bool = True
    edge_max_residual: float = 0.3
    edge_likelihood_std: float = 0.15
    edge_likelihood_floor: float = 0.1
    edge_likelihood_gate: float = 0.3
    face_heading_concentration: float = 6.0
    face_turn_rate_std_rad_per_s: float = 1.5
    edge_turn_gate_rad_per_s: float = 0.15

    def __post_init__(self):
        # Data fields become tracers inside jit / vmap: they are checked when they hold plain values.
        mass, fraction = number(0, 1, lo_open=True, hi_open=True), number(0, 1)
        positive, non_negative = number(0, lo_open=True), number(0)
        check_fields(self, {
            "grid": instance_of(GridSpec), "num_particles": integer(1), "num_birth_particles": integer(1),
            "num_azimuth_bins": integer(8), "no_return_is_free": flag(),
            "min_range_m": non_negative, "max_range_m": positive, "ground_max_height_m": number(), "obstacle_max_height_m": number(),
            "hit_range_std_m": positive, "occupied_mass": mass, "free_mass_near": mass, "free_mass_far": mass,
            "ageing_time_constant_s": positive, "velocity_noise_mps_per_sqrt_s": non_negative,
            "position_noise_m_per_sqrt_s": non_negative, "turn_rate_noise_rad_per_sqrt_s": non_negative, "birth_velocity_std_mps": non_negative, "max_speed_mps": positive,
            "informed_birth_std_mps": non_negative, "informed_birth_min_mass": non_negative,
            "unknown_birth_dynamic_fraction": fraction, "motion_radius_m": non_negative, "motion_conflict_low": fraction, "motion_conflict_high": mass, "motion_memory_s": positive,
            "reveal_guard": flag(), "static_surface_guard": flag(), "unseen_guard": flag(),
            "appearance_dynamic_fraction": fraction, "vacancy_check": fraction, "vacancy_threshold": number(0, 1, hi_open=True), "birth_probability": mass,
            "vacancy_arrival_gate": fraction, "vacancy_arrival_time_s": positive, "vacancy_motion_gate": fraction,
            "edge_velocity": flag(), "edge_event_mass": mass, "edge_window_s": positive, "edge_min_events": positive,
            "edge_min_fit": number(0, 1, hi_open=True), "edge_departure_pooling": flag(), "edge_max_residual": non_negative, "edge_likelihood_std": non_negative,
            "edge_likelihood_floor": non_negative, "edge_likelihood_gate": positive,
            "face_heading_concentration": non_negative, "face_turn_rate_std_rad_per_s": non_negative,
            "edge_turn_gate_rad_per_s": non_negative,
        }, skip_unless_concrete=tuple(f.name for f in dataclasses.fields(self) if f.name not in _STATIC_FIELDS))
        if _is_concrete_number(self.min_range_m) and _is_concrete_number(self.max_range_m):
            if self.min_range_m >= self.max_range_m:
                raise ConfigError(
                    f"FilterParams.min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})"
                )
        if _is_concrete_number(self.motion_conflict_low) and _is_concrete_number(self.motion_conflict_high):
            if self.motion_conflict_low >= self.motion_conflict_high:
                raise ConfigError(f"FilterParams.motion_conflict_low ({self.motion_conflict_low}) must be below "
                                  f"motion_conflict_high ({self.motion_conflict_high})")
        if _is_concrete_number(self.ground_max_height_m) and _is_concrete_number(self.obstacle_max_height_m):
            if self.ground_max_height_m >= self.obstacle_max_height_m:
                raise ConfigError(
                    f"FilterParams.ground_max_height_m ({self.ground_max_height_m}) must be below "
                    f"obstacle_max_height_m ({self.obstacle_max_height_m})"
                )

    def replace(self, **changes) -> "FilterParams":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


LIKELIHOOD_FIELDS = ("edge_likelihood_std", "edge_likelihood_floor", "edge_likelihood_gate")
EDGE_FIELDS = ("edge_velocity", "edge_event_mass", "edge_window_s", "edge_min_events", "edge_min_fit", "edge_max_residual") + LIKELIHOOD_FIELDS
TURN_FIELDS = ("turn_rate_noise_rad_per_sqrt_s",)
# What a stored config (a manifest, a checkpoint's config) that lacks a field was written with:
# configs from before the edge velocity existed ran the filter without it, and those from before
# the turn rate with straight-moving particles, and those from before the vacancy's arrival gate,
# the reveal guard, the face heading, the face turn rate, the vacancy's motion gate, the static
# surface and unseen guards or the edge fits' departure pooling without them (see `read_stored_fields` for the edge likelihood, the
# edge velocity's residual test and the gate's time constant).
ABSENT_FIELD_VALUES = {"edge_velocity": False, "turn_rate_noise_rad_per_sqrt_s": 0.0, "vacancy_arrival_gate": 0.0,
                       "reveal_guard": False, "face_heading_concentration": 0.0, "face_turn_rate_std_rad_per_s": 0.0,
                       "edge_turn_gate_rad_per_s": 0.0, "vacancy_motion_gate": 0.0,
                       "static_surface_guard": False, "unseen_guard": False, "edge_departure_pooling": False}


def read_stored_fields(fields: dict) -> dict:
    """The inverse of `stored_fields`: a stored config's fields with the absent ones that matter
    filled in (`ABSENT_FIELD_VALUES`; and a config with the edge velocity but without the edge
    likelihood's fields ran the filter from before it, ``edge_likelihood_std = 0``, and one
    without ``edge_max_residual`` the edge velocity without its residual test, 0; one with the
    gate but without its time constant ran it with 1 s). The others keep their defaults."""
    fields = {**ABSENT_FIELD_VALUES, **fields}
    if fields["edge_velocity"] and "edge_likelihood_std" not in fields:
        fields["edge_likelihood_std"] = 0.0
    if fields["edge_velocity"] and "edge_max_residual" not in fields:
        fields["edge_max_residual"] = 0.0
    if fields["vacancy_arrival_gate"] != 0.0 and "vacancy_arrival_time_s" not in fields:
        # The gate's first version: its time constant was the motion memory's (1 s); its beta
        # came from the motion evidence alone, which no setting of this filter reproduces.
        fields["vacancy_arrival_time_s"] = 1.0
    return fields


def stored_fields(fields: dict) -> dict:
    """The fields of a `FilterParams` (as ``dataclasses.asdict``) that a stored config keeps:
    without the edge velocity its parameters change nothing and are left out; so is every field
    of `ABSENT_FIELD_VALUES` that holds the value configs without it were written with (a zero
    turn-rate noise: straight particles; a zero ``vacancy_arrival_gate``: the vacancy rule from
    before it, whose time constant is then left out too; no reveal guard; no face heading; no face
    turn rate; no motion gate; no departure pooling), a zero
    ``edge_max_residual`` and, with a zero ``edge_likelihood_std``, the edge likelihood's
    fields, so a dataset or a run of the filter without them has the config (and the digests)
    of one from before they existed.
    `read_stored_fields` reads such a config back."""
    left_out = () if fields.get("edge_velocity", True) else EDGE_FIELDS
    if fields.get("vacancy_arrival_gate", 0.0) == 0.0:
        left_out += ("vacancy_arrival_time_s",)  # no gate: its time constant changes nothing
    left_out += tuple(name for name, absent in ABSENT_FIELD_VALUES.items() if fields.get(name, absent) == absent)
    if fields.get("edge_likelihood_std", 0.0) == 0.0:
        left_out += LIKELIHOOD_FIELDS
    if fields.get("edge_max_residual", 0.0) == 0.0:
        left_out += ("edge_max_residual",)
    return {name: value for name, value in fields.items() if name not in left_out}


def _is_concrete_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


jax.tree_util.register_dataclass(
    FilterParams,
    data_fields=[f.name for f in dataclasses.fields(FilterParams) if f.name not in _STATIC_FIELDS],
    meta_fields=list(_STATIC_FIELDS),
)
