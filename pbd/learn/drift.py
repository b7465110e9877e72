"""Slow tracker drift, estimated from the contacts and taken out of the recordings.

A tracker that drifts (a magnetic field warming up, a camera rig settling) adds a slowly
varying offset to every measured position, so that the same contact is recorded at
different places in different seconds of a demonstration. While the spindle touches a
support, though, its true configuration lies on that contact's C-surface: what the
measured configuration misses it by, over seconds, is the drift.

Per demonstration the offset o(t) = (o_y, o_z) [m] is piecewise linear in time, with knots
every ``knot_spacing`` seconds. It is found by robust least squares (Gauss-Newton with
Huber weights): every contact sample asks phi_c(q(t) - o(t)) = 0 on each labelled contact
whose fitted surface is trusted; successive knots are held together as a random walk of
``walk`` [m per sqrt(s)]; a weak prior of ``prior`` [m] pulls directions that no contact
sees towards no drift. Where nothing touches (free space) the walk carries the nearest
estimates on.

What cannot be seen: an offset common to all demonstrations (the surfaces absorb it: the
model is then in the tracker's frame, as without drift), and a drift in a direction no
contact of the time constrains (held by the walk). Orientation drift is not modelled.
Never reads ``true_*``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from pbd.learn.datasets import segments_of
from pbd.task.contacts import FREE, parse_contact, parse_formation, surface_gradient, surface_phi
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DriftSettings:
    """knot_spacing [s]: time between knots of the piecewise-linear offset; walk [m/sqrt(s)]:
    how far the drift may wander (random-walk prior on successive knots); prior [m]: scale
    of the weak pull towards no drift; noise [m]: tracker noise (scale of the Huber loss);
    trim [s]: samples this close to a change of state are not used (labels a few samples
    off, contacts forming); min_gain: a contact sample tells the drift only where, along each
    axis, its phi changes by at least this per metre of offset or by less than
    ``negligible`` (taken as nothing: a floor says nothing about y); a sample in between
    is not used (a nearly level edge: read through its small gain, a tenth of a millimetre
    of model error would pass for millimetres of drift); axes: which offsets are estimated;
    iterations: Gauss-Newton steps; rounds: fit / estimate rounds in learning; gap [m]: a
    contact sample further than this on its surface's free side is not used (a contact
    labelled before it was made or after it was lost: a gap, where drift would go either
    way)."""

    knot_spacing: float = 1.0
    walk: float = 5.0e-4
    prior: float = 5.0e-3
    noise: float = 5.0e-4
    trim: float = 0.03
    min_gain: float = 0.7
    negligible: float = 0.1
    axes: str = "yz"
    iterations: int = 6
    rounds: int = 2
    gap: float = 2.0e-3

    def __post_init__(self) -> None:
        # ranges (types are checked where settings are read: pbd.tomlconfig.typed_table)
        bad = [k for k in ("knot_spacing", "walk", "prior", "noise", "gap") if not getattr(self, k) > 0]
        bad += [k for k in ("trim", "min_gain", "negligible") if not getattr(self, k) >= 0]
        bad += [k for k in ("iterations", "rounds") if not getattr(self, k) >= 1]
        if not self.negligible <= self.min_gain:
            bad.append("negligible (at most min_gain)")
        if bad:
            raise ValueError(f"{', '.join(bad)} out of range (positive; trim, min_gain, negligible >= 0)")
        if not self.axes or set(self.axes) - set("yz"):
            raise ValueError(f"axes must be 'y', 'z' or 'yz', got {self.axes!r}")


def _basis(t: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Hat-function basis: for each sample its two knots (lo, lo+1) and the weight of lo."""
    u = (t - t[0]) / spacing
    k = int(np.floor(u[-1])) + 2
    lo = np.clip(np.floor(u).astype(int), 0, k - 2)
    return lo, lo + 1, 1.0 - (u - lo), k


def estimate_drift(task: TaskGeometry, t: np.ndarray, q: np.ndarray, labels: list[str],
                   surfaces: dict[str, dict], settings: DriftSettings | None = None) -> np.ndarray:
    """Tracker offset (N, 2) [m] in (y, z) at each sample of one demonstration.

    t: (N,) sample times [s]; q: (N, 4) measured configurations; labels: per-sample
    formations; surfaces: contact label -> fitted params (b, c, d, e, f) of the surfaces
    trusted to say where a contact is. The corrected recording is q - [offset, 0, 0].
    """
    cfg = settings or DriftSettings()
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    n = len(t)
    lo, hi, a, k = _basis(t, cfg.knot_spacing)
    # the contact samples, away from changes of state, and the trusted contacts at each
    rate = (n - 1) / max(t[-1] - t[0], 1e-9)
    trim = int(round(cfg.trim * rate))
    rows_by_contact: dict[str, list[np.ndarray]] = {}
    for seg in segments_of("", labels):
        if seg.state != FREE and len(seg) > 2 * trim:
            idx = np.arange(seg.start + trim, seg.stop - trim)
            for c in sorted(parse_formation(seg.state, task)):
                if c.label in surfaces:
                    rows_by_contact.setdefault(c.label, []).append(idx)
    offset = np.zeros((k, 2))
    if not rows_by_contact:
        return np.zeros((n, 2))
    groups = [(parse_contact(label, task), surfaces[label], np.concatenate(parts))
              for label, parts in rows_by_contact.items()]
    # prior rows: random walk between successive knots, weak pull to zero
    step = cfg.walk * np.sqrt(cfg.knot_spacing)
    walk = (np.eye(k, k, 1) - np.eye(k))[:-1] / step
    pull = np.eye(k) / cfg.prior
    for _ in range(cfg.iterations):
        blocks, rhs = [], []
        for c, params, idx in groups:
            o = a[idx, None] * offset[lo[idx]] + (1 - a[idx, None]) * offset[hi[idx]]
            x = q[idx].copy()
            x[:, :2] -= o
            r = surface_phi(c.type, c.part, params, x, task)
            g = -surface_gradient(c.type, c.part, params, x, task)[:, :2]  # d phi / d offset
            g[:, [ax not in cfg.axes for ax in "yz"]] = 0.0
            weak = np.abs(g) < cfg.negligible
            ambiguous = ~weak & (np.abs(g) < cfg.min_gain)
            g[weak] = 0.0
            usable = ~ambiguous.any(axis=1) & (g != 0.0).any(axis=1)
            # Huber: the square root of its IRLS weight on each row (quadratic within 1.5 noise)
            w = np.sqrt(np.minimum(1.0, 1.5 * cfg.noise / np.maximum(np.abs(r), 1e-12))) / cfg.noise
            w = np.where(usable & (r <= cfg.gap), w, 0.0)
            m = np.zeros((len(idx), 2 * k))
            for j in range(2):
                np.add.at(m, (np.arange(len(idx)), 2 * lo[idx] + j), a[idx] * g[:, j])
                np.add.at(m, (np.arange(len(idx)), 2 * hi[idx] + j), (1 - a[idx]) * g[:, j])
            blocks.append(w[:, None] * m)
            rhs.append(-w * r)
        for j in range(2):  # the priors act on each coordinate's knots alike
            for p in (walk, pull):
                m = np.zeros((len(p), 2 * k))
                m[:, j::2] = p
                blocks.append(m)
                rhs.append(-(p @ offset[:, j]))
        delta = np.linalg.lstsq(np.vstack(blocks), np.concatenate(rhs), rcond=None)[0]
        offset = offset + delta.reshape(k, 2)
        if np.abs(delta).max() < 1e-7:
            break
    return a[:, None] * offset[lo] + (1 - a[:, None]) * offset[hi]


def usable_surface(n_points: int, position_se: float | None, min_points: int = 20, position: float = 1e-3) -> bool:
    """Whether a fitted surface may say where a contact is: enough points, and three
    standard errors of its position where touched within ``position`` [m] (the rule the
    planner uses too, with its settings)."""
    return n_points >= min_points and position_se is not None and np.isfinite(position_se) \
        and 3 * float(position_se) <= position


def compensate(task: TaskGeometry, demos: list, labels: dict[str, list[str]], surfaces: dict[str, dict],
               settings: DriftSettings | None = None) -> tuple[list, dict[str, np.ndarray]]:
    """Each demonstration with its estimated drift taken out of q, and the offsets (N, 2) [m]
    by name. The ``true_*`` columns are left as they are (evaluation)."""
    out, offsets = [], {}
    for d in demos:
        o = estimate_drift(task, d.t, d.q, labels[d.name], surfaces, settings)
        q = d.q.copy()
        q[:, :2] -= o
        out.append(replace(d, q=q))
        offsets[d.name] = o
        log.info("%s: tracker drift estimated, up to %.2f mm", d.name, 1e3 * float(np.abs(o).max(initial=0.0)))
    return out, offsets
