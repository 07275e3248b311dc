"""ENU <-> NED: known values both ways and round trips."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.frames import FrameError, enu_to_ned, ned_to_enu, yaw_enu_to_ned, yaw_ned_to_enu

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@pytest.mark.parametrize(
    ("enu", "ned"),
    [
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # east
        ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),  # north
        ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),  # up is negative down
        ((3.0, -4.0, 12.5), (-4.0, 3.0, -12.5)),
    ],
)
def test_known_values_both_ways(enu, ned) -> None:
    assert enu_to_ned(enu) == ned
    assert ned_to_enu(ned) == enu


def test_2d_enu_has_no_vertical() -> None:
    assert enu_to_ned((2.0, 5.0)) == (5.0, 2.0, 0.0)


@given(st.tuples(finite, finite, finite))
def test_round_trip_enu(v) -> None:
    assert ned_to_enu(enu_to_ned(v)) == v
    assert enu_to_ned(ned_to_enu(v)) == v


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [
        (0.0, math.pi / 2),  # facing east
        (math.pi / 2, 0.0),  # facing north
        (math.pi, -math.pi / 2),  # facing west (NED 270° = -90°)
        (-math.pi / 2, -math.pi),  # facing south (NED 180°, wrapped to -π)
    ],
)
def test_yaw_known_values(yaw_enu, yaw_ned) -> None:
    assert yaw_enu_to_ned(yaw_enu) == pytest.approx(yaw_ned)
    assert math.cos(yaw_ned_to_enu(yaw_ned)) == pytest.approx(math.cos(yaw_enu))
    assert math.sin(yaw_ned_to_enu(yaw_ned)) == pytest.approx(math.sin(yaw_enu))


@given(st.floats(-10.0, 10.0))
def test_yaw_round_trip_and_direction(yaw_enu) -> None:
    back = yaw_ned_to_enu(yaw_enu_to_ned(yaw_enu))
    assert math.cos(back) == pytest.approx(math.cos(yaw_enu), abs=1e-9)
    assert math.sin(back) == pytest.approx(math.sin(yaw_enu), abs=1e-9)
    # The heading's unit vector converts like any other vector.
    unit_enu = (math.cos(yaw_enu), math.sin(yaw_enu), 0.0)
    n, e, _ = enu_to_ned(unit_enu)
    yaw_ned = yaw_enu_to_ned(yaw_enu)
    assert (math.cos(yaw_ned), math.sin(yaw_ned)) == pytest.approx((n, e), abs=1e-9)
    assert -math.pi <= yaw_ned < math.pi


@pytest.mark.parametrize("bad", [(), (1.0,), (1.0, 2.0, 3.0, 4.0)])
def test_wrong_length_raises(bad) -> None:
    with pytest.raises(FrameError):
        enu_to_ned(bad)
    with pytest.raises(FrameError):
        ned_to_enu(bad)


def test_ned_to_enu_needs_three() -> None:
    with pytest.raises(FrameError):
        ned_to_enu((1.0, 2.0))
