"""dogm_jax: dynamic occupancy grid maps and vehicle motion forecasting in JAX/Flax."""

__version__ = "0.1.0"
