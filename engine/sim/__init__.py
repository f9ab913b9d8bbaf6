"""Sensor simulation of the synthetic world: ray-cast cameras and LiDAR as warp kernels."""
