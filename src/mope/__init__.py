"""MoPe: Motion Permanence for robust Gaussian-splatting SLAM in dynamic environments."""

__version__ = "0.1.0"
