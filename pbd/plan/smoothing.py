"""Taking the tracker's noise out of a demonstrated path before it is used as a path.

Projection onto a C-surface removes the noise across the surface, not along it; along it,
white tracker noise makes a slow motion look many times longer than it was. A smoothing
spline per coordinate (FITPACK's, scipy.interpolate.splrep) whose residual matches the
noise level measured from the path itself (second differences, robustly) removes it
without a tuned window; a Hampel filter first replaces rare outliers (which would pull any
least-squares smoother) by the local median (a running median over an odd window, the
ends padded with the end samples: scipy.ndimage.median_filter's ``mode="nearest"``, in numpy,
so that the path smoothing does not import scipy.ndimage).
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.interpolate import splev, splrep


def running_median(pts: np.ndarray, window: int) -> np.ndarray:
    """Median of each column of pts (N, d) over the ``window`` samples centred on each sample
    (window odd), the ends padded with the first and last samples: the same numbers as
    ``scipy.ndimage.median_filter(pts, size=(window, 1), mode="nearest")``."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"the running median's window must be a positive odd number of samples, got {window}")
    half = window // 2
    padded = np.pad(pts, ((half, half), (0, 0)), mode="edge")
    return np.median(sliding_window_view(padded, window, axis=0), axis=-1)


def reject_outliers(pts: np.ndarray, window: int = 7, threshold: float = 6.0) -> np.ndarray:
    """pts (N, d) with samples further than ``threshold`` robust standard deviations (MAD of
    the residual from a running median over ``window`` samples, odd) from that median, in any
    coordinate, replaced by the median."""
    pts = np.asarray(pts, dtype=float)
    if len(pts) < window:
        return pts.copy()
    med = running_median(pts, window)
    r = pts - med
    sigma = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
    bad = np.any(np.abs(r) > threshold * np.maximum(sigma, 1e-12), axis=1)
    out = pts.copy()
    out[bad] = med[bad]
    return out


def noise_level(y: np.ndarray) -> float:
    """Standard deviation of white noise on a smooth signal y (N,), from its second
    differences (whose variance is 6 sigma^2 where the signal's curvature is small), by the
    median absolute deviation so that fast moments and outliers do not count."""
    d2 = np.diff(np.asarray(y, dtype=float), 2)
    if len(d2) == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))


def _cleaned(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pts (N, d) with its outliers replaced (:func:`reject_outliers`), and each coordinate's
    noise level (d,) measured on it (:func:`noise_level`)."""
    clean = reject_outliers(pts)
    return clean, np.array([noise_level(clean[:, j]) for j in range(pts.shape[1])])


def _jumps(clean: np.ndarray, sigma: np.ndarray, jump_factor: float) -> np.ndarray:
    """(N - 1, d) whether each step of clean (N, d) is beyond ``jump_factor`` times the noise
    of a difference (sqrt(2) sigma, sigma (d,) per coordinate)."""
    return np.abs(np.diff(clean, axis=0)) > jump_factor * np.sqrt(2.0) * np.maximum(sigma, 1e-12)


def jumps(pts: np.ndarray, jump_factor: float = 8.0) -> np.ndarray:
    """(N - 1, d) whether each step of the path pts (N, d) is a jump, as :func:`smooth_track`
    finds them (after its outlier rejection): beyond ``jump_factor`` times the noise of a
    difference in that coordinate. Fewer than 5 samples: none."""
    pts = np.asarray(pts, dtype=float)
    if len(pts) < 5:
        return np.zeros((max(len(pts) - 1, 0), pts.shape[1]), dtype=bool)
    return _jumps(*_cleaned(pts), jump_factor)


def smooth_track(pts: np.ndarray, keep_ends: bool = True, jump_factor: float = 8.0) -> np.ndarray:
    """The path pts (N, d), sampled at equal steps, with its measurement noise removed
    (outliers first, then a smoothing spline per coordinate whose residual is the noise
    level, on each stretch between jumps: steps beyond ``jump_factor`` times the noise of a
    difference in some coordinate). keep_ends: the first and
    last samples stay as measured (where a neighbouring segment joins)."""
    pts = np.asarray(pts, dtype=float)
    if len(pts) < 5:
        return pts.copy()
    clean, sigma = _cleaned(pts)
    out = clean.copy()
    # a jump (the head springing out) is not noise: smooth each side of it on its own
    jump = _jumps(clean, sigma, jump_factor).any(axis=1)
    cuts = np.r_[0, np.flatnonzero(jump) + 1, len(pts)]
    for a, b in zip(cuts[:-1], cuts[1:]):
        if b - a < 5:
            continue
        s = np.arange(b - a, dtype=float)
        for j in range(pts.shape[1]):
            y = clean[a:b, j]
            if np.ptp(y) > 0.0 and sigma[j] > 0.0:
                out[a:b, j] = splev(s, splrep(s, y, k=3, s=len(y) * sigma[j] ** 2))
    if keep_ends:
        out[0], out[-1] = pts[0], pts[-1]
    return out
