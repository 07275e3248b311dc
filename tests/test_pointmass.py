"""The point-mass model: double integrator, velocity tracking, approach, braking."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.pointmass import (
    PointMassError,
    approach_velocity,
    clip_norm,
    double_integrator_step,
    stopping_point,
    track_velocity,
)

finite = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
a_max_s = st.floats(0.1, 10.0)
dt_s = st.floats(0.0, 2.0)


def test_double_integrator_known_values() -> None:
    p, v = double_integrator_step([1.0, 2.0], [3.0, -1.0], [2.0, 4.0], 0.5)
    # p + dt v + dt²/2 a = (1 + 1.5 + 0.25, 2 - 0.5 + 0.5); v + dt a = (4, 1)
    np.testing.assert_allclose(p, [2.75, 2.0])
    np.testing.assert_allclose(v, [4.0, 1.0])


@given(p0=vec3, v0=vec3, a=vec3, steps=st.integers(1, 20), dt=st.floats(0.01, 0.5))
def test_double_integrator_matches_constant_acceleration(p0, v0, a, steps, dt) -> None:
    p, v = p0, v0
    for _ in range(steps):
        p, v = double_integrator_step(p, v, a, dt)
    t = steps * dt
    np.testing.assert_allclose(p, p0 + v0 * t + 0.5 * a * t * t, atol=1e-7, rtol=1e-9)
    np.testing.assert_allclose(v, v0 + a * t, atol=1e-9, rtol=1e-9)


@given(p=vec3, v=vec3, target=vec3, a_max=a_max_s, dt=dt_s)
def test_track_velocity_never_exceeds_a_max(p, v, target, a_max, dt) -> None:
    _, v_new = track_velocity(p, v, target, a_max, dt)
    assert np.linalg.norm(v_new - v) <= a_max * dt * (1 + 1e-9) + 1e-12


@given(p=vec3, v=vec3, target=vec3, a_max=a_max_s, dt=st.floats(0.01, 2.0))
def test_track_velocity_moves_towards_setpoint(p, v, target, a_max, dt) -> None:
    _, v_new = track_velocity(p, v, target, a_max, dt)
    before, after = np.linalg.norm(target - v), np.linalg.norm(target - v_new)
    assert after == pytest.approx(max(0.0, before - a_max * dt), abs=1e-9)


@given(
    p=vec3, v=vec3, target=vec3, a_max=a_max_s, dt=st.floats(0.0, 2.0), split=st.floats(0.0, 1.0)
)
def test_track_velocity_is_exact_under_subdivision(p, v, target, a_max, dt, split) -> None:
    one = track_velocity(p, v, target, a_max, dt)
    half = track_velocity(p, v, target, a_max, dt * split)
    two = track_velocity(half.position, half.velocity, target, a_max, dt * (1 - split))
    np.testing.assert_allclose(two.position, one.position, atol=1e-8)
    np.testing.assert_allclose(two.velocity, one.velocity, atol=1e-9)


def test_track_velocity_accelerates_then_cruises() -> None:
    # 0 -> 2 m/s at 4 m/s² takes 0.5 s (4 · 0.5² / 2 = 0.5 m), then 0.5 s at 2 m/s (1 m).
    p, v = track_velocity([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0], 4.0, 1.0)
    np.testing.assert_allclose(v, [2.0, 0.0, 0.0])
    np.testing.assert_allclose(p, [1.5, 0.0, 0.0])


@given(v=vec3, target=vec3, a_max=a_max_s)
def test_track_velocity_reaches_setpoint(v, target, a_max) -> None:
    t_needed = float(np.linalg.norm(target - v)) / a_max
    _, v_new = track_velocity(np.zeros(3), v, target, a_max, t_needed + 0.01)
    np.testing.assert_allclose(v_new, target, atol=1e-9)


@given(v=vec3, target=vec3, a_max=a_max_s, v_max=st.floats(0.5, 10.0))
def test_track_velocity_respects_v_max(v, target, a_max, v_max) -> None:
    start = clip_norm(v, v_max)
    p, v_new = np.zeros(3), start
    for _ in range(10):
        p, v_new = track_velocity(p, v_new, target, a_max, 0.3, v_max=v_max)
        assert np.linalg.norm(v_new) <= v_max * (1 + 1e-9)


near = st.tuples(*[st.floats(-10.0, 10.0)] * 3).map(np.array)


@given(p=near, target=near, v_max=st.floats(0.5, 8.0), a_max=st.floats(0.5, 8.0))
@settings(max_examples=25, deadline=None)
def test_approach_stops_at_target_without_overshoot(p, target, v_max, a_max) -> None:
    pos, vel = p, np.zeros(3)
    dist0 = float(np.linalg.norm(target - p))
    dt = 0.02
    horizon_s = dist0 / v_max + v_max / a_max + 10.0  # cruise, brake, then the final approach
    for _ in range(int(horizon_s / dt)):
        cmd = approach_velocity(pos, target, v_max, a_max)
        assert np.linalg.norm(cmd) <= v_max * (1 + 1e-9)
        pos, vel = track_velocity(pos, vel, cmd, a_max, dt, v_max)
        # Never further from the start's distance, never past the target by more than a hair.
        assert np.linalg.norm(target - pos) <= dist0 + 1e-9
        if np.linalg.norm(target - pos) < 1e-3 and np.linalg.norm(vel) < 1e-2:
            break
    assert np.linalg.norm(target - pos) < 1e-2
    assert np.linalg.norm(vel) < 5e-2


def test_approach_at_target_is_zero() -> None:
    np.testing.assert_array_equal(approach_velocity([1.0, 1.0], [1.0, 1.0], 3.0, 2.0), [0.0, 0.0])


@given(v=vec3, a_max=a_max_s)
def test_braking_ends_at_stopping_point(v, a_max) -> None:
    p0 = np.array([1.0, -2.0, 3.0])
    expected = stopping_point(p0, v, a_max)
    t_stop = float(np.linalg.norm(v)) / a_max
    p, v_end = track_velocity(p0, v, np.zeros(3), a_max, t_stop)
    np.testing.assert_allclose(v_end, 0.0, atol=1e-9)
    np.testing.assert_allclose(p, expected, atol=1e-7)


def test_clip_norm() -> None:
    np.testing.assert_allclose(clip_norm([3.0, 4.0], 2.5), [1.5, 2.0])
    np.testing.assert_allclose(clip_norm([0.3, 0.4], 2.5), [0.3, 0.4])


@pytest.mark.parametrize(
    "call",
    [
        lambda: double_integrator_step([0.0, math.nan], [0.0, 0.0], [0.0, 0.0], 0.1),
        lambda: double_integrator_step([0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0], 0.1),
        lambda: double_integrator_step([0.0], [0.0], [0.0], -0.1),
        lambda: track_velocity([0.0], [0.0], [math.inf], 1.0, 0.1),
        lambda: track_velocity([0.0], [0.0], [1.0], 0.0, 0.1),
        lambda: track_velocity([0.0], [0.0], [1.0], 1.0, math.nan),
        lambda: approach_velocity([0.0], [1.0], 1.0, -1.0),
        lambda: stopping_point([[0.0]], [[0.0]], 1.0),
    ],
)
def test_bad_arguments_raise(call) -> None:
    with pytest.raises(PointMassError):
        call()
