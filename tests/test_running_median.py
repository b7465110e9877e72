"""The path smoothing's running median (pbd.plan.smoothing.running_median) against
scipy.ndimage.median_filter, whose numbers it must give (it spares the commands that import).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import median_filter

from pbd.plan.smoothing import reject_outliers, running_median


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 60), window=st.sampled_from([1, 3, 5, 7, 9]), seed=st.integers(0, 2**31))
def test_the_running_median_is_scipy_s_median_filter_bit_for_bit(n, window, seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=1e-3, size=(n, 4))  # [m]
    pts[rng.integers(0, n, n // 3)] += 0.05  # outliers and repeated values
    want = median_filter(pts, size=(window, 1), mode="nearest")
    got = running_median(pts, window)
    assert got.shape == pts.shape and got.tobytes() == want.tobytes()


def test_an_even_window_has_no_centred_median_and_is_refused():
    with pytest.raises(ValueError, match="odd"):
        running_median(np.zeros((10, 2)), 4)


def test_an_outlier_of_5_cm_on_a_noisy_path_is_replaced_by_a_value_within_a_millimetre():
    t = np.linspace(0.0, 1.0, 200)
    pts = np.column_stack([0.1 * t, 0.02 * np.sin(3 * t)])  # [m]
    noisy = pts + np.random.default_rng(3).normal(scale=1e-4, size=pts.shape)  # 0.1 mm tracker noise
    noisy[80, 1] += 0.05
    out = reject_outliers(noisy)
    assert abs(out[80, 1] - pts[80, 1]) < 1e-3
    assert np.abs(out - pts).max() < 1e-3  # nothing else is moved further than the noise allows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_9_mm_spring_of_the_head_is_the_one_jump_on_a_noisy_recording(seed):
    """delta steps by 9 mm once (the head springing out) on a slow noisy path (0.1 mm and
    0.1 mrad tracker noise, every step of the motion itself below it): jumps flags that step in
    delta and nothing else, in any coordinate."""
    from pbd.plan.smoothing import jumps

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, 400)
    pts = np.column_stack([0.55 + 0.01 * t, 0.21 + 0.005 * np.sin(t), 0.05 * t, np.where(t < 1.3, 0.015, 0.006)])
    noisy = pts + rng.normal(scale=1e-4, size=pts.shape)
    out = jumps(noisy)
    k = int(np.argmax(t >= 1.3))
    assert out.shape == (len(t) - 1, 4)
    assert np.flatnonzero(out[:, 3]).tolist() == [k - 1] and not out[:, :3].any()
