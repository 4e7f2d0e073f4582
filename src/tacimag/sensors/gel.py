"""Gel contact model: from a depth render and the physics' contact forces to the
indentation height map (TacRGB's input) and the 10x14 force field (TacFF).

Pure NumPy; knows nothing of MuJoCo or tasks. Conventions (sensor frame):
x_s along image columns, y_s along image rows (downwards), z_s out of the gel
towards the object. Heights are millimetres, negative = pressed into the gel.

Why not the solver's penetration: MuJoCo's penetration depends on mass and
solver settings, not on how hard the object presses. The gel is pressed by
``max_mm * tanh(F_n / saturation_force)`` (monotone in the normal force,
capped like Taxim's press depth) and takes the *shape* of the object's surface
as the depth camera sees it.
"""

from __future__ import annotations

import cv2
import numpy as np

FORCE_FIELD_SHAPE = (10, 14, 3)  # rows, cols, [normal, shear_x, shear_y]
CONTACT_FORCE_EPS = 1e-4  # N; below this the pad is considered untouched


def indentation_mm(normal_force: float, max_mm: float, saturation_force: float) -> float:
    """Gel press depth (mm, >= 0) for a total normal force in newtons."""
    if normal_force <= CONTACT_FORCE_EPS:
        return 0.0
    return float(max_mm * np.tanh(normal_force / saturation_force))


def height_map(depth_m: np.ndarray, gel_depth_m: float, press_mm: float,
               reach_mm: float = 1.5) -> np.ndarray:
    """Gel height map (mm, <= 0) for an object seen by the in-pad depth camera.

    Args:
        depth_m: H x W depth image (metres from the camera), orthographic.
        gel_depth_m: distance from the camera to the undeformed gel surface.
        press_mm: how far the gel is pressed at the object's closest point.
        reach_mm: the object's closest point must lie within this distance of
            the gel surface (outside the gel) to count as touching it.

    Returns:
        H x W float32, ``-(press - s)`` where the object's surface (``s`` mm
        behind its closest point) is within the press depth, else 0.
    """
    out = np.zeros(depth_m.shape, dtype=np.float32)
    if press_mm <= 0.0:
        return out
    closest = float(depth_m.min())
    if closest > gel_depth_m + reach_mm * 1e-3:
        return out
    surface_mm = (depth_m - closest) * 1e3
    np.minimum(surface_mm - press_mm, 0.0, out=out, casting="unsafe")
    return out


def force_field(pressure: np.ndarray, normal_n: float, shear_n: np.ndarray,
                contact_rc: np.ndarray | None = None) -> np.ndarray:
    """Spread the pad's total contact force over the 10 x 14 taxel grid.

    Args:
        pressure: H x W non-negative weights (the indentation, mm) at the tactile
            image resolution; cells get the force in proportion to the pressure
            they hold, so the centroid follows the contact patch.
        normal_n: total normal force on the pad, newtons (>= 0).
        shear_n: (2,) total tangential force on the pad in sensor x_s, y_s, N.
        contact_rc: (K, 2) fallback contact points as fractional (row, col) in
            [0, 1) of the field of view, used when ``pressure`` is empty (the
            touching geometry has no tactile twin). Force is split evenly.

    Returns:
        10 x 14 x 3 float32 [normal, shear_x, shear_y] in newtons whose sums
        equal the totals.
    """
    rows, cols, _ = FORCE_FIELD_SHAPE
    field = np.zeros(FORCE_FIELD_SHAPE, dtype=np.float32)
    if normal_n <= CONTACT_FORCE_EPS:
        return field
    weights = cv2.resize(pressure.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)
    total = float(weights.sum())
    if total <= 0.0:
        weights = np.zeros((rows, cols), dtype=np.float32)
        if contact_rc is None or len(contact_rc) == 0:
            return field
        r = np.clip((np.asarray(contact_rc)[:, 0] * rows).astype(int), 0, rows - 1)
        c = np.clip((np.asarray(contact_rc)[:, 1] * cols).astype(int), 0, cols - 1)
        np.add.at(weights, (r, c), 1.0)
        total = float(weights.sum())
    weights /= total
    field[..., 0] = weights * normal_n
    field[..., 1] = weights * float(shear_n[0])
    field[..., 2] = weights * float(shear_n[1])
    return field
