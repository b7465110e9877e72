"""The time law's lowering rounds (robot.timing.time_parameterise): where a sample broke a limit,
the path speed of its Ruckig piece is lowered, and so is the piece's acceleration room."""

from __future__ import annotations

import numpy as np

import robot.timing as timing
from robot.timing import JointLimits, JointPath, finite_difference_peaks, time_parameterise

LIMITS = JointLimits(np.array([1.0, 1.5, 2.0, 0.5]), np.array([5.0, 8.0, 10.0, 3.0]),
                     np.array([2000.0, 3000.0, 4000.0, 500.0]))


def _wavy_path(seed: int = 0, n: int = 400) -> JointPath:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 0.3, n)
    k = rng.normal(size=(4, 3))
    return JointPath(s, np.column_stack([np.sin(2 * np.pi * (k[i, 0] * s / 0.3 + k[i, 1])) * 0.3 * k[i, 2]
                                         for i in range(4)]))


def test_a_lowered_piece_gets_its_acceleration_room_lowered_by_the_square_of_its_speed(monkeypatch):
    calls = []
    law = timing.ruckig_time_law

    def recording(s, x, t, limits, qs, qss, qsss, max_piece, cap, room_scale, mvc):
        calls.append((cap.copy(), room_scale.copy()))
        return law(s, x, t, limits, qs, qss, qsss, max_piece, cap, room_scale, mvc)

    monkeypatch.setattr(timing, "ruckig_time_law", recording)
    path = _wavy_path()
    cap = np.full(len(path.s), 10.0)  # finite, never reached: cap * scale shows the speed scale
    tp = time_parameterise(path, LIMITS, cap, 500.0)
    assert tp.rounds >= 1 and len(calls) >= 2
    speed, room = calls[1][0] / 10.0, calls[1][1]  # after the first round of lowering
    assert speed.min() < 1.0
    np.testing.assert_allclose(room, speed ** 2, rtol=1e-12)
    v, a, j = finite_difference_peaks(tp.positions, 500.0)
    assert np.all(v <= LIMITS.velocity * (1 + 1e-9)) and np.all(a <= LIMITS.acceleration * (1 + 1e-9))
    assert np.all(j <= LIMITS.jerk * (1 + 1e-9))
