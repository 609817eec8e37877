"""The scene's size measures (semval.scale): what each is robust to."""

from __future__ import annotations

import numpy as np

from semval.scale import box_diagonal, median_depth, median_radius


def test_the_bounding_box_follows_every_position_and_the_percentile_box_does_not():
    ring = np.c_[np.cos(np.linspace(0, 2 * np.pi, 40)), np.sin(np.linspace(0, 2 * np.pi, 40)), np.zeros(40)]
    thrown = np.vstack([ring, [[1000.0, 0.0, 0.0]]])
    assert np.isclose(box_diagonal(ring), np.sqrt(8), atol=0.01)
    assert box_diagonal(thrown) > 1000
    assert box_diagonal(thrown, 5.0) < 3


def test_the_median_radius_ignores_up_to_half_the_positions():
    ring = np.c_[np.cos(np.linspace(0, 2 * np.pi, 41)[:-1]), np.sin(np.linspace(0, 2 * np.pi, 41)[:-1]), np.zeros(40)]
    assert np.isclose(median_radius(ring), 1.0)
    far = ring.copy()
    far[:15] *= 1000  # 15 of 40 thrown far out
    assert median_radius(far) < 2


def test_fewer_than_two_positions_have_no_size():
    assert box_diagonal(np.zeros((1, 3))) == box_diagonal(np.zeros((1, 3)), 5.0) == median_radius(np.zeros((1, 3))) == 0
    assert median_depth(np.zeros((0, 3)), np.zeros((0, 3))) == 0.0
    assert median_depth(np.array([[0.0, 0, 3], [0, 0, 5], [0, 0, 100]]), np.zeros((3, 3))) == 5.0
