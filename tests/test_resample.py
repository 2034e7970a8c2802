"""Resampling rules onto the tick grid (hapticguide.data.ingest.resample), on hand-computed
cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hapticguide.data.ingest.resample import (
    hold,
    interp_linear,
    interp_pose,
    latest,
    segments,
    tick_grid,
)

DEG = math.pi / 180


def arr(*v) -> np.ndarray:
    return np.array(v, dtype=np.int64)


# --- tick_grid ---------------------------------------------------------------------------
@pytest.mark.parametrize(("start", "end", "expected"), [
    (0, 1000, [0, 250, 500, 750, 1000]),  # both ends on the grid: included
    (1, 999, [250, 500, 750]),  # first multiple at or after start, last at or before end
    (249, 251, [250]),
    (251, 499, []),  # no multiple inside
    (500, 500, [500]),
    (-260, 10, [-250, 0]),  # negative stamps (a clock that jumped back) still absolute
])
def test_tick_grid_absolute_multiples(start, end, expected):
    ticks = tick_grid(start, end, 250)
    assert ticks.dtype == np.int64
    assert ticks.tolist() == expected


def test_tick_grid_real_clock_is_aligned_to_absolute_multiples():
    tick = 250_000_000
    start = 1_700_000_000_123_456_789
    ticks = tick_grid(start, start + 2_000_000_000, tick)
    assert ticks[0] == 1_700_000_000_250_000_000  # not start + k * tick
    assert np.all(ticks % tick == 0)
    assert np.all(np.diff(ticks) == tick)
    assert ticks[-1] == 1_700_000_002_000_000_000
    assert ticks.size == 8


# --- interp_pose / interp_linear ---------------------------------------------------------
def test_interp_pose_position_linear():
    t = arr(0, 100, 200)
    pose = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [1.0, 4.0, 0.0]])
    out, ok = interp_pose(t, pose, arr(25, 100, 150), 500)
    assert ok.tolist() == [True, True, True]
    np.testing.assert_allclose(out[:, :2], [[0.25, 0.5], [1.0, 2.0], [1.0, 3.0]], atol=1e-12)


def test_interp_pose_yaw_shortest_arc_across_pi():
    t = arr(0, 100)
    pose = np.array([[0.0, 0.0, 179 * DEG], [1.0, 0.0, -179 * DEG]])
    out, ok = interp_pose(t, pose, arr(25, 50, 75), 500)
    assert ok.all()
    yaw = out[:, 2]
    # half way is 180 deg (the arc of 2 deg through pi), not 0 (the arc of 358 deg)
    assert abs(abs(yaw[1]) - math.pi) < 1e-9
    assert yaw[0] == pytest.approx(179.5 * DEG, abs=1e-9)
    assert yaw[2] == pytest.approx(-179.5 * DEG, abs=1e-9)
    assert np.all(np.abs(yaw) <= math.pi)


def test_interp_pose_yaw_shortest_arc_across_zero():
    t = arr(0, 100)
    pose = np.array([[0.0, 0.0, 10 * DEG], [0.0, 0.0, 350 * DEG]])  # 350 deg = -10 deg
    out, ok = interp_pose(t, pose, arr(50, 75), 500)
    assert ok.all()
    assert out[0, 2] == pytest.approx(0.0, abs=1e-9)  # not 180
    assert out[1, 2] == pytest.approx(-5 * DEG, abs=1e-9)


def test_no_interpolation_across_a_gap_longer_than_max_gap():
    t = arr(0, 100, 700, 1200)  # gaps: 100, 600, 500
    pose = np.array([[0.0, 0, 0], [1.0, 0, 0], [7.0, 0, 0], [12.0, 0, 0]])
    ticks = arr(50, 400, 950, 1200)
    out, ok = interp_pose(t, pose, ticks, 500)
    assert ok.tolist() == [True, False, True, True]  # 600 > 500; 500 <= 500 interpolates
    assert out[0, 0] == pytest.approx(0.5)
    assert out[2, 0] == pytest.approx(9.5)
    assert out[3, 0] == pytest.approx(12.0)


def test_exact_hits_are_valid_even_next_to_a_gap():
    t = arr(0, 100, 700)
    pose = np.array([[0.0, 0, 0.1], [1.0, 0, 0.2], [7.0, 0, 0.3]])
    out, ok = interp_pose(t, pose, arr(0, 100, 700), 500)  # 100 and 700 border the gap
    assert ok.all()
    np.testing.assert_allclose(out, pose, atol=1e-12)


def test_ticks_outside_the_stream_are_invalid():
    t = arr(100, 200, 300)
    pose = np.zeros((3, 3))
    _, ok = interp_pose(t, pose, arr(0, 99, 100, 300, 301, 1000), 500)
    assert ok.tolist() == [False, False, True, True, False, False]
    _, ok = interp_pose(arr(), np.zeros((0, 3)), arr(0, 100), 500)
    assert ok.tolist() == [False, False]
    _, ok = interp_pose(arr(100), np.zeros((1, 3)), arr(50, 100, 150), 500)
    assert ok.tolist() == [False, True, False]


def test_interp_linear_two_columns_and_gap():
    t = arr(0, 10, 1000)
    v = np.array([[0.0, 10.0], [1.0, 20.0], [2.0, 30.0]])
    out, ok = interp_linear(t, v, arr(5, 500, 10), 100)
    assert ok.tolist() == [True, False, True]
    np.testing.assert_allclose(out[[0, 2]], [[0.5, 15.0], [1.0, 20.0]])


def test_interp_pose_matches_numpy_interp_on_dense_data():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.integers(5, 15, 300)).astype(np.int64)
    x = rng.normal(size=300)
    pose = np.column_stack([x, 2 * x, np.zeros(300)])
    ticks = np.arange(t[0], t[-1], 7, dtype=np.int64)
    out, ok = interp_pose(t, pose, ticks, 20)
    assert ok.all()
    np.testing.assert_allclose(out[:, 0], np.interp(ticks, t, x), atol=1e-12)
    np.testing.assert_allclose(out[:, 1], np.interp(ticks, t, 2 * x), atol=1e-12)


# --- hold --------------------------------------------------------------------------------
def test_hold_last_at_or_before_and_max_age():
    t = arr(0, 100, 300)
    v = np.array([[1.0, -1.0], [2.0, -2.0], [3.0, -3.0]])
    ticks = arr(-1, 0, 50, 100, 250, 300, 350, 500, 501)
    out, ok = hold(t, v, ticks, 200)
    assert ok.tolist() == [False, True, True, True, True, True, True, True, False]
    # 500 is exactly max_age after the last sample (held); 501 is older (not commanding)
    assert out[ok, 0].tolist() == [1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 3.0]
    assert out[ok, 1].tolist() == [-1.0, -1.0, -2.0, -2.0, -3.0, -3.0, -3.0]


def test_hold_never_looks_ahead():
    _, ok = hold(arr(100), np.array([[5.0]]), arr(99), 1000)
    assert not ok[0]
    _, ok = hold(arr(), np.zeros((0, 2)), arr(0, 1), 1000)
    assert ok.tolist() == [False, False]


# --- latest (depth) ----------------------------------------------------------------------
def test_latest_takes_the_newest_frame_at_or_before_the_tick():
    t = arr(0, 100, 300)
    ticks = arr(-50, 0, 10, 99, 100, 200, 250, 299, 360, 361)
    j, ok = latest(t, ticks, 60)
    assert ok.tolist() == [False, True, True, False, True, False, False, False, True, False]
    assert j[ok].tolist() == [0, 0, 1, 2]  # 360 is exactly the tolerance after 300


def test_latest_never_uses_a_frame_stamped_after_the_tick():
    t = arr(100, 201)
    j, ok = latest(t, arr(200), 1000)
    assert ok[0] and t[j[0]] == 100  # 201 is 1 ns late: the older frame, never the closer one
    rng = np.random.default_rng(3)
    t = np.sort(rng.integers(0, 10_000, 200))
    ticks = np.arange(0, 10_000, 37)
    j, ok = latest(t, ticks, 500)
    assert np.all(t[j[ok]] <= ticks[ok])
    assert np.all(ticks[ok] - t[j[ok]] <= 500)


def test_latest_single_and_empty():
    _, ok = latest(arr(100), arr(90, 100, 300), 20)
    assert ok.tolist() == [False, True, False]
    _, ok = latest(arr(), arr(0, 1), 1000)
    assert ok.tolist() == [False, False]


# --- segments ----------------------------------------------------------------------------
@pytest.mark.parametrize(("valid", "expected"), [
    ([1, 1, 0, 1, 0, 0, 1, 1, 1], [0, 0, -1, 1, -1, -1, 2, 2, 2]),
    ([0, 1, 1, 0], [-1, 0, 0, -1]),
    ([0, 0], [-1, -1]),
    ([1], [0]),
    ([], []),
])
def test_segments_number_runs(valid, expected):
    assert segments(np.array(valid, bool)).tolist() == expected
