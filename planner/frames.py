"""ENU (planner) <-> NED (MAVLink) conversion. The only place it is done.

The planner works in a local ENU frame: x east, y north, z up. MAVLink and
MAVSDK work in local NED: x north, y east, z down. The swap is its own inverse:

    NED = (ENU.y, ENU.x, -ENU.z)        ENU = (NED.y, NED.x, -NED.z)

Headings: ENU yaw is counter-clockwise from east (the planner's angle of a
velocity vector); NED yaw is clockwise from north (MAVLink's yaw, PX4's heading).
`yaw_ned = π/2 - yaw_enu`, also its own inverse.

2-D planner vectors (east, north) are accepted: their up component is 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Vector3 = tuple[float, float, float]
VectorIn = Sequence[float] | NDArray[np.float64]
"""A vector to convert: any sequence of floats, or a 1-D float array."""


class FrameError(ValueError):
    """A vector given for conversion has the wrong length."""


def _as3(vector: VectorIn, name: str) -> Vector3:
    if len(vector) == 3:
        return (float(vector[0]), float(vector[1]), float(vector[2]))
    if len(vector) == 2:
        return (float(vector[0]), float(vector[1]), 0.0)
    raise FrameError(f"{name} must have 2 or 3 components, got {len(vector)}")


def _swap(v: Vector3) -> Vector3:
    # 0.0 - z rather than -z: a zero stays +0.0 either way round.
    return (v[1], v[0], 0.0 - v[2])


def enu_to_ned(vector_enu: VectorIn) -> Vector3:
    """A position (m) or velocity (m/s) from ENU to NED."""
    return _swap(_as3(vector_enu, "vector_enu"))


def ned_to_enu(vector_ned: VectorIn) -> Vector3:
    """A position (m) or velocity (m/s) from NED to ENU (always 3 components)."""
    if len(vector_ned) != 3:
        raise FrameError(f"vector_ned must have 3 components, got {len(vector_ned)}")
    return _swap(_as3(vector_ned, "vector_ned"))


def _wrap_pi(angle_rad: float) -> float:
    """An angle wrapped to [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (counter-clockwise from east) to NED yaw (clockwise from north), in [-π, π)."""
    return _wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED yaw (clockwise from north) to ENU yaw (counter-clockwise from east), in [-π, π)."""
    return _wrap_pi(math.pi / 2.0 - yaw_ned_rad)
