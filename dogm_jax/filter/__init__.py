"""The DOGM filter: pure, jit/vmap/scan-compatible functions (see `dogm.py` for the algorithm)."""

from dogm_jax.filter.dogm import (
    FilterState,
    Particles,
    StepDiagnostics,
    StepNoise,
    StepOutput,
    dogm_image,
    dominance_counts,
    draw_step_noise,
    forecast,
    init,
    occupancy,
    run,
    step,
    step_with_noise,
    systematic_indices,
    velocity_field,
)
from dogm_jax.filter.params import FilterParams
from dogm_jax.filter.sensor import Evidence, SensorDiagnostics, inverse_sensor_model

__all__ = [
    "Evidence",
    "FilterParams",
    "FilterState",
    "Particles",
    "SensorDiagnostics",
    "StepDiagnostics",
    "StepNoise",
    "StepOutput",
    "dogm_image",
    "dominance_counts",
    "draw_step_noise",
    "forecast",
    "init",
    "inverse_sensor_model",
    "occupancy",
    "run",
    "step",
    "step_with_noise",
    "systematic_indices",
    "velocity_field",
]
