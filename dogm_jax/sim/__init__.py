"""The built-in simulated data source: lidar ray casting and synthetic scenes."""
