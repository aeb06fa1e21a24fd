"""Stacking scene geometry: cube, hand and workspace sizes, observation layout sizes.

Plain constants shared by the MJCF builders (``scene``), the kinematics, the task
sampler and the env; no imports from the rest of the package.
"""

from __future__ import annotations

HALF = 0.025
"""half side of a cube (m)"""
ROBOT_DIM = 11
"""robot features in the observation"""
CUBE_DIM = 16
"""features per cube slot in the observation"""
COLORS = (
    (1.0, 0.0, 0.0),
    (1.0, 1.0, 0.0),
    (0.2, 0.8, 0.8),
    (0.8, 0.2, 0.8),
    (0.1, 0.1, 0.1),
    (0.0, 0.0, 1.0),
    (0.5, 0.2, 0.0),
    (0.2, 0.7, 0.2),
)
"""cube colours by id (the original's palette, then green)"""

WORKSPACE_LOW = (0.25, -0.25, 0.0)
"""lower corner of the end-effector workspace (m)"""
WORKSPACE_HIGH = (0.6, 0.25, 0.4)
"""upper corner of the end-effector workspace (m)"""

FINGER_HALF = (0.01, 0.006, 0.025)
"""finger pad half sizes (x, thickness y, length z) (m)"""
FINGER_Z = 0.015
"""finger pad centre height above the eef point (m): tips 1 cm below it"""
PALM_HALF = (0.02, 0.06, 0.01)
"""palm half sizes (m)"""
PALM_Z = 0.05
"""palm centre height above the eef point (m)"""
PARK = (10.0, 10.0, 5.0)
"""where absent cubes are parked (slot i at x + 0.2 i): nothing is near it"""
