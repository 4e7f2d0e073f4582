"""Simulated tactile sensors."""

from tacimag.sensors.shading import (
    TactileShader,
    background,
    load_calibration,
    shade_height_map,
)

__all__ = [
    "TactileShader",
    "background",
    "load_calibration",
    "shade_height_map",
]
