"""Each demonstration's slow tracker drift, estimated with the holder fit
(:mod:`pbd.learn.holder`) rather than before it.

A tracker that drifts adds to every recorded (y, z) a slowly varying offset ``o(t)`` [m],
common to every contact of that moment. Fitted contact by contact, it shows up as an offset
per series that the series' samples cannot average away; but at one moment it is the same
for the seat's floor and the cap's ceiling (equal and opposite distances), for a wall and a
corner, and the holder's rigid geometry sees that. So each demonstration gets its own
offset, piecewise linear in time [s] with a knot every ``knot_spacing`` seconds over its
contact samples, estimated jointly with the holder's placement and features:

- prior: a random walk of ``walk`` [m / sqrt(s)] per axis from nothing when the recording
  begins: the first knot ``~ N(0, walk^2 t_1)`` (``t_1`` [s] from the recording's start to the
  first contact sample, at least one knot spacing), each step to the next
  ``~ N(0, walk^2 dt)``;
- what a sample then asks: ``phi_c(q - o(t)) = 0`` on its contact's surface, linearised in
  ``o`` for the Jacobian (``d phi / d(y, z)``, :func:`position_gradient`);
- ``walk`` is the data's (type-II maximum likelihood): after each pass, MacKay's fixed point
  ``walk^2 = sum(m^2 / dt) / sum(1 - v / (walk^2 dt))`` over every step of every
  demonstration's walk and both axes (``m`` a step's posterior mean, ``v`` its posterior
  variance), until it changes by no more than ``tolerance`` (or ``resolution``). A tracker
  that does not drift drives it towards its floor (``MIN_WALK``); a fitted drift under
  ``negligible`` rms leaves the holder fit without it.

On the outside variant (``python tools/eval_learning.py --variant outside --seed S``, a
random-walk drift of 0.75 mm rms), the walk comes out at 0.3-0.6 mm / sqrt(s) (the
simulator's own steps: 0.2-0.6); on the six default demonstrations, which do not drift, at
0.07. Times are taken to the millisecond (:func:`pbd.learn.holder.collect_visits`).

What cannot be seen: an offset common to every demonstration (the placement absorbs it;
the walk's prior keeps the two apart only as far as the demonstrations' drifts differ), and
a drift along a direction no contact of the time constrains (the walk carries it over, and
a feature touched then, by one demonstration only, is known no better than that). The drift
is estimated for the fit; the recordings the planner follows are left as recorded (taking
this estimate out of them did not plan better on the variant sets). Orientation drift is
not modelled. Never reads ``true_*``.

Sources: D. J. C. MacKay, "Bayesian interpolation", Neural Computation 4 (1992) 415-447
(the evidence fixed point for a Gaussian prior's variance); C. M. Bishop, "Pattern
Recognition and Machine Learning" (2006), 3.5.2.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix

log = logging.getLogger(__name__)

#: the smallest walk [m / sqrt(s)] the estimate goes down to (a tracker that does not drift:
#: the offsets are then nothing, yet the problem stays well posed)
MIN_WALK = 1e-5


@dataclass(frozen=True)
class DriftPrior:
    """The drift model and where its estimate starts: a random walk of ``walk`` [m / sqrt(s)]
    (one sigma of the offset's change over a second, per axis) from nothing when the
    recording begins, its value held at knots every ``knot_spacing`` [s] over the contact
    samples (linear between them); ``passes``: at most this many passes re-estimating the
    walk; it is settled when it changes by no more than ``tolerance`` of itself or
    ``resolution`` [m / sqrt(s)]; ``max_walk`` [m / sqrt(s)]: the largest estimated;
    ``negligible`` [m]: a fitted drift with a smaller rms over the contact samples is not
    told from the tracker's noise (the holder fit is then made without it). On the variant
    sets (``tools/eval_learning.py``) the recordings without drift come out at 0.02-0.07 mm
    rms (a walk of 0.04-0.10 mm / sqrt(s)), those with 0.75 mm rms of drift at 0.53-0.84 mm
    (0.28-0.57)."""

    walk: float = 5.0e-4
    knot_spacing: float = 1.0
    passes: int = 8
    tolerance: float = 0.05
    resolution: float = 2e-5
    max_walk: float = 5e-3
    negligible: float = 2.5e-4

    def __post_init__(self):
        for name in ("walk", "knot_spacing", "max_walk"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"DriftPrior.{name} must be finite and positive, got {value!r}")

    def settled(self, other: "DriftPrior") -> bool:
        """Whether ``other``'s walk is within ``tolerance`` (or ``resolution``) of this one's."""
        return abs(other.walk - self.walk) <= max(self.tolerance * self.walk, self.resolution)


@dataclass(frozen=True)
class DriftEstimate:
    """The fitted drift: the prior it settled on, and per demonstration its knots' times [s
    since its recording began] and offsets (K, 2) [m, (y, z)]; ``rms`` and ``largest`` [m] over
    the contact samples."""

    prior: DriftPrior
    knots: dict[str, tuple[np.ndarray, np.ndarray]]
    rms: float
    largest: float

    def at(self, name: str, t: np.ndarray) -> np.ndarray:
        """(N, 2) offset [m] of demonstration ``name`` at times ``t`` [s since its recording
        began] (held beyond its first and last knot; nothing for a demonstration without
        contacts)."""
        if name not in self.knots:
            return np.zeros((len(t), 2))
        times, o = self.knots[name]
        return np.column_stack([np.interp(t, times, o[:, 0]), np.interp(t, times, o[:, 1])])


class DriftBasis:
    """The knots of every demonstration's offset and the linear map from their values, in
    units of ``prior.walk`` times a square-root second (the fit's z units: 2 per knot, y then
    z), to every sample's offset [m]; the prior's rows on them (unit-variance residuals: each
    step of the walk, the first from nothing at the recording's start)."""

    def __init__(self, demo: np.ndarray, t: np.ndarray, names: tuple[str, ...], prior: DriftPrior):
        """demo: per sample the index of its demonstration in ``names``; t: its time [s] since
        that demonstration's recording began."""
        self.prior = prior
        rows, cols, vals = [], [], []
        self.steps: list[tuple[int, float, bool]] = []  # (knot, dt [s] from the one before, from the start)
        self.times: dict[str, np.ndarray] = {}
        k0 = 0
        for d, name in enumerate(names):
            idx = np.flatnonzero(demo == d)
            if not len(idx):
                continue
            knots = self._knots(t[idx])
            m = len(knots)
            if m == 1:
                rows.append(idx)
                cols.append(np.full(len(idx), k0))
                vals.append(np.ones(len(idx)))
            else:
                j = np.clip(np.searchsorted(knots, t[idx], side="right") - 1, 0, m - 2)
                u = (t[idx] - knots[j]) / (knots[j + 1] - knots[j])
                rows += [idx, idx]
                cols += [k0 + j, k0 + j + 1]
                vals += [1.0 - u, u]
            first = max(float(knots[0]), prior.knot_spacing)
            self.steps += [(k0, first, True)] + [(k0 + a + 1, float(knots[a + 1] - knots[a]), False)
                                                 for a in range(m - 1)]
            self.times[name] = knots
            k0 += m
        self.n_knots = k0
        cat = (lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype))
        self.basis: csr_matrix = coo_matrix((cat(vals, float), (cat(rows, int), cat(cols, int))),
                                            shape=(len(t), k0)).tocsr()
        self.prior_rows = self._prior_rows()

    def _knots(self, t: np.ndarray) -> np.ndarray:
        lo, hi = float(t.min()), float(t.max())
        if hi - lo < self.prior.knot_spacing / 2:
            return np.array([lo])
        return np.linspace(lo, hi, int(np.ceil((hi - lo) / self.prior.knot_spacing)) + 1)

    def with_prior(self, prior: DriftPrior) -> "DriftBasis":
        """The same knots under another prior (its walk: the knots, the map and the prior's
        rows in z units do not depend on it, only the unit does)."""
        if prior.knot_spacing != self.prior.knot_spacing:
            raise ValueError("a drift basis keeps its knot spacing")
        out = copy.copy(self)
        out.prior = prior
        return out

    def _prior_rows(self) -> np.ndarray:
        """(R, K): each step of the walk / sqrt(dt) (a demonstration's first: its first knot's
        value, the walk having started from nothing)."""
        out = np.zeros((len(self.steps), self.n_knots))
        for r, (k, dt, start) in enumerate(self.steps):
            out[r, k] = 1.0 / np.sqrt(dt)
            if not start:
                out[r, k - 1] = -1.0 / np.sqrt(dt)
        return out

    @property
    def n(self) -> int:
        """Number of parameters (2 per knot)."""
        return 2 * self.n_knots

    def offsets(self, zo: np.ndarray) -> np.ndarray:
        """(N, 2) offset [m] of every sample from the knots' values ``zo`` (z units)."""
        return self.basis @ (zo.reshape(-1, 2) * self.prior.walk)

    def prior_residual(self, zo: np.ndarray) -> np.ndarray:
        """The prior's unit-variance residuals: y's rows, then z's."""
        return (self.prior_rows @ zo.reshape(-1, 2)).T.ravel()

    @cached_property
    def prior_jacobian(self) -> np.ndarray:
        """d prior_residual / d zo, (2 R, 2 K) (a constant)."""
        r = len(self.prior_rows)
        out = np.zeros((2 * r, self.n))
        out[:r, 0::2] = self.prior_rows
        out[r:, 1::2] = self.prior_rows
        return out

    def data_jacobian(self, rows: np.ndarray, gradient: np.ndarray) -> np.ndarray:
        """d (distance of each sample ``rows``) / d zo, (len(rows), 2 K), from each sample's
        d distance / d (y, z) ``gradient`` (len(rows), 2): the offset is taken out, so
        minus the gradient along each knot's weight."""
        b = self.basis[rows]
        out = np.empty((len(rows), self.n))
        out[:, 0::2] = -b.multiply(gradient[:, :1]).toarray() * self.prior.walk
        out[:, 1::2] = -b.multiply(gradient[:, 1:2]).toarray() * self.prior.walk
        return out

    def updated(self, zo: np.ndarray, cov: np.ndarray) -> DriftPrior:
        """The walk the posterior (mean ``zo``, covariance ``cov``, z units) makes most likely
        (the module header's fixed point over every step of every demonstration's walk, both
        axes), within ``MIN_WALK`` and ``max_walk``."""
        if not self.steps:
            return self.prior
        rows = self.prior_rows  # each step over sqrt(its dt), in units of the walk
        num, gam = 0.0, 0.0
        for ax in range(2):
            z = zo.reshape(-1, 2)[:, ax]
            c = cov[ax::2, ax::2]
            e = rows @ z
            var = np.einsum("rk,kl,rl->r", rows, c, rows)
            num += float(np.sum(e * e))
            gam += float(np.sum(1.0 - var))
        walk = self.prior.walk * float(np.sqrt(num / max(gam, 1e-3)))
        if walk > self.prior.max_walk:
            log.warning("the tracker's drift comes out walking %.1f mm per square-root second; taken as %.1f, "
                        "where it cannot be told from the holder's placement", 1e3 * walk, 1e3 * self.prior.max_walk)
        return replace(self.prior, walk=float(np.clip(walk, MIN_WALK, self.prior.max_walk)))

    def estimate(self, zo: np.ndarray) -> DriftEstimate:
        """The fitted drift at ``zo``, per demonstration by name."""
        o = zo.reshape(-1, 2) * self.prior.walk
        knots, k0 = {}, 0
        for name, times in self.times.items():
            knots[name] = (times, o[k0:k0 + len(times)].copy())
            k0 += len(times)
        off = self.offsets(zo)
        rms = float(np.sqrt(np.mean(off ** 2))) if len(off) else 0.0
        return DriftEstimate(self.prior, knots, rms, float(np.abs(off).max(initial=0.0)))


def position_gradient(ctype: str, x: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
    """d distance / d (y, z) of the configurations [m / m], (N, 2), for a primitive contact of
    type ``ctype`` with surface parameters ``x = (c, d, alpha, b)`` and the residual's
    Jacobian in them (:meth:`pbd.learn.regression.SurfaceModel.jacobian`, (N, 4)): a part's
    vertex on a support's line moves with the part (the line's normal); a support's vertex on
    the part's line moves the other way (minus the turned normal, the Jacobian's c and d)."""
    if ctype == "VE":
        return np.broadcast_to(np.array([np.cos(x[2]), np.sin(x[2])]), (len(jacobian), 2))
    return -jacobian[:, :2]
