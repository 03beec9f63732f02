"""Forecasting models (Flax NNX)."""
