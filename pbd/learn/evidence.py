"""How well a contact formation explains one sample of a demonstration.

Two kinds of evidence, both from what was recorded (never ``true_*``):

- **force**: each support's measured wrench must be a non-negative combination of the
  wrenches its contacts in the formation can exert: forces inside a friction cone about the
  contact normal, applied at the contact point (a polyhedral cone, two edges per contact,
  fitted by non-negative least squares). A support with no contact must carry no load.
- **geometry**: every contact in the formation should touch under the nominal geometry,
  ``phi ~ 0`` (tolerant: the nominal model may be off by millimetres).

The cost is a sum of squared residuals in noise units; lower is better.

The non-negative least squares of every sample of a block are solved together
(:func:`nnls_residual2`): with three wrench channels the optimum is the least-squares fit on
some at most three linearly independent cone edges with non-negative weights
(Caratheodory), and no feasible such fit does better, so the least squared residual over
the feasible fits of every subset of at most three edges is the NNLS residual (the result
of scipy.optimize.nnls per sample, to round-off).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np

from pbd.io.demo import Demonstration
from pbd.task.contacts import parse_formation
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvidenceSettings:
    """friction: friction coefficient bounding tangential forces (estimate it from the
    recordings with :func:`estimate_friction`; the default is a guess for when they cannot
    tell); min_force [N]: least normal
    force of a contact that is part of a formation; geometry_sigma [m]: how far
    a touching contact's nominal phi may be from zero; moment_arm [m]: length that turns a
    moment into a force when comparing channels; geometry_cap: largest geometric cost per
    contact (so a wrong nominal geometry cannot outvote the force signal)."""

    friction: float = 0.1
    min_force: float = 0.12
    geometry_sigma: float = 1e-3
    moment_arm: float = 0.05
    geometry_cap: float = 25.0


#: a subset of cone edges whose Gram determinant is below this fraction of the product of its
#: diagonal is taken as dependent (a zero friction coefficient makes a contact's two edges one)
DEPENDENT = 1e-12


def _solve_small(g: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solutions x (K, s) of g x = b for symmetric g (K, s, s), s <= 3, by cofactors, and
    whether each g is independent enough to solve (``DEPENDENT``)."""
    s = g.shape[-1]
    if s == 1:
        det = g[:, 0, 0]
        ok = det > DEPENDENT * det
        return b / np.where(ok, det, 1.0)[:, None], ok
    if s == 2:
        p, r, q = g[:, 0, 0], g[:, 0, 1], g[:, 1, 1]
        det = p * q - r * r
        ok = det > DEPENDENT * p * q
        x = np.stack([q * b[:, 0] - r * b[:, 1], p * b[:, 1] - r * b[:, 0]], axis=1)
        return x / np.where(ok, det, 1.0)[:, None], ok
    a, bb, c, e, f, i = g[:, 0, 0], g[:, 0, 1], g[:, 0, 2], g[:, 1, 1], g[:, 1, 2], g[:, 2, 2]
    ca, cb, cc = e * i - f * f, c * f - bb * i, bb * f - c * e  # cofactors of the symmetric 3 x 3
    cd, ce, cf = a * i - c * c, bb * c - a * f, a * e - bb * bb
    det = a * ca + bb * cb + c * cc
    ok = det > DEPENDENT * a * e * i
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    x = np.stack([ca * b0 + cb * b1 + cc * b2, cb * b0 + cd * b1 + ce * b2, cc * b0 + ce * b1 + cf * b2], axis=1)
    return x / np.where(ok, det, 1.0)[:, None], ok


def nnls_residual2(cols: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Squared residual of min |cols^T x - y| over x >= 0, for every sample at once.

    cols: (K, k, 3) the k cone-edge wrenches of each sample (rows); y: (K, 3) the wrenches to
    explain (noise units). Returns (K,) squared residuals (noise units squared): the least
    over the empty fit and the least-squares fits on every subset of at most three edges
    whose weights are all non-negative (the module's header says why that is the NNLS
    optimum)."""
    best = np.einsum("ki,ki->k", y, y)
    for size in range(1, min(3, cols.shape[1]) + 1):
        for sub in combinations(range(cols.shape[1]), size):
            a = cols[:, list(sub), :]  # (K, s, 3)
            x, ok = _solve_small(np.einsum("ksi,kti->kst", a, a), np.einsum("ksi,ki->ks", a, y))
            r = y - np.einsum("ks,ksi->ki", x, a)
            fit = ok & np.all(x >= 0.0, axis=1)
            best = np.where(fit, np.minimum(best, np.einsum("ki,ki->k", r, r)), best)
    return best


def _noise_scale(w: np.ndarray) -> np.ndarray:
    """Robust per-channel noise level from first differences (MAD)."""
    d = np.diff(w, axis=0)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0) * 1.4826 / np.sqrt(2)
    return np.where(mad > 1e-9, mad, 1.0)


class Evidence:
    """Costs of formations for the samples of one demonstration under a nominal task."""

    def __init__(self, task: TaskGeometry, demo: Demonstration, settings: EvidenceSettings | None = None):
        self.task, self.demo = task, demo
        self.cfg = settings or EvidenceSettings()
        self.q = demo.q
        self.wrench = {}
        self.scale = {}
        for s in task.supports:
            cols = [f"f_{s.name}_y", f"f_{s.name}_z", f"m_{s.name}_x"]
            if all(c in demo.wrench for c in cols):
                w = np.column_stack([demo.wrench[c] for c in cols])
                self.wrench[s.name] = w
                self.scale[s.name] = _noise_scale(w)
        self._cost = lru_cache(maxsize=4096)(self._cost_of)

    @property
    def has_force(self) -> bool:
        return bool(self.wrench)

    def normal_and_point(self, contact, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Direction of the force the contact exerts on its support, (len(k), 2), and the
        contact point in the task plane [m], (len(k), 2), at samples k (nominal geometry)."""
        task = self.task
        sup = task.support(contact.support)
        q = self.q[k]
        if contact.type == "VE":
            n = -sup.polygon.normals[contact.edge]  # force on the support
            n = np.broadcast_to(n, (len(k), 2))
            x = task.to_task(q, contact.part, task.part_polygon(contact.part).vertices[[contact.vertex]])[:, 0]
        else:
            m = task.part_polygon(contact.part).normals[contact.edge]
            c, s_ = np.cos(q[:, 2]), np.sin(q[:, 2])
            n = np.column_stack([c * m[0] - s_ * m[1], s_ * m[0] + c * m[1]])
            x = np.broadcast_to(sup.polygon.vertices[contact.vertex], (len(k), 2))
        return n, x

    def _unit_wrenches(self, contact, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Friction-cone edge wrenches on the support, (len(k), 2, 3): [f_y, f_z, m_x]."""
        sup = self.task.support(contact.support)
        n, x = self.normal_and_point(contact, k)
        t = np.column_stack([-n[:, 1], n[:, 0]])
        arm = x - sup.sensor_origin
        edges = []
        for sign in (1.0, -1.0):
            f = n + sign * self.cfg.friction * t
            mx = arm[:, 0] * f[:, 1] - arm[:, 1] * f[:, 0]
            edges.append(np.column_stack([f, mx]))
        return np.stack(edges, 1), x

    def _cost_of(self, state: str, start: int, stop: int) -> np.ndarray:
        k = np.arange(start, stop)
        contacts = sorted(parse_formation(state, self.task))  # a fixed order of summing
        cost = np.zeros(len(k))
        # geometry: contacts of the formation should touch
        for c in contacts:
            phi = c.phi(self.task, self.q[k])
            cost += np.minimum((phi / self.cfg.geometry_sigma) ** 2, self.cfg.geometry_cap)
        # force: each support's wrench from its contacts' friction cones
        for s, w in self.wrench.items():
            scale = self.scale[s]
            mine = [c for c in contacts if c.support == s]
            meas = w[k] / scale
            if not mine:
                cost += np.sum(meas * meas, axis=1)
                continue
            cols = np.concatenate([self._unit_wrenches(c, k)[0] for c in mine], axis=1) / scale  # (K, 2m, 3)
            # every contact of the formation bears at least min_force along its normal (the
            # mean of its two cone edges): a contact carrying nothing is no contact, and
            # without this a formation with more contacts would fit noise better
            base = self.cfg.min_force * 0.5 * (cols[:, 0::2] + cols[:, 1::2]).sum(axis=1)
            cost += nnls_residual2(cols, meas - base)
        return cost

    def scaled_wrench(self, support: str) -> np.ndarray:
        """(N, 3) wrench of a support in noise units (zeros where it has no sensor)."""
        if support not in self.wrench:
            return np.zeros((len(self.q), 3))
        return self.wrench[support] / self.scale[support]

    def jump(self, support: str) -> np.ndarray:
        """(N,) size of the wrench step into each sample at a support, in noise units (0 at
        sample 0; 0 where the support has no sensor)."""
        out = np.zeros(len(self.q))
        if support in self.wrench:
            out[1:] = np.linalg.norm(np.diff(self.wrench[support], axis=0) / self.scale[support], axis=1)
        return out

    def cost(self, state: str, start: int, stop: int) -> np.ndarray:
        """Cost of ``state`` for samples [start, stop) (cached by block)."""
        return self._cost(state, int(start), int(stop))


def estimate_friction(task: TaskGeometry, demos: list[Demonstration], labels: dict[str, list[str]],
                      guard: float = 0.0, quantile: float = 0.9, min_load: float = 10.0,
                      min_samples: int = 50) -> float | None:
    """Friction coefficient shown by the recordings, or None where they cannot tell.

    Uses the samples where a support touches the spindle with a single contact (by
    ``labels``, at least ``guard`` [s] from any change of label, so that coarse
    labels do not mix states) and is loaded by at least ``min_load`` noise units along the
    contact normal: the ratio of tangential to normal force there is what friction
    carried. Its ``quantile`` (sticking contacts carry less than the limit, sliding ones the
    limit itself) is the estimate. Tangential force within twice the sensor's noise level is
    not counted, so frictionless contacts give about zero rather than the noise's ratio.
    """
    ratios = []
    for d in demos:
        lab = labels.get(d.name)
        if lab is None:
            continue
        ev = Evidence(task, d)
        n, g = len(lab), int(round(guard * d.rate_hz))
        change = np.flatnonzero([lab[k] != lab[k - 1] for k in range(1, n)]) + 1
        near_change = np.zeros(n, dtype=bool)
        for c in change:
            near_change[max(0, c - g):c + g] = True
        by_state: dict[str, list[int]] = {}
        for k in np.flatnonzero(~near_change):
            if lab[k]:
                by_state.setdefault(lab[k], []).append(k)
        for state, ks in by_state.items():
            k = np.asarray(ks)
            contacts = parse_formation(state, task)
            for s in ev.wrench:
                mine = [c for c in contacts if c.support == s]
                if len(mine) != 1:
                    continue
                nrm, _ = ev.normal_and_point(mine[0], k)
                f = ev.wrench[s][k, :2]
                fn = np.sum(f * nrm, axis=1)
                ft = np.abs(nrm[:, 0] * f[:, 1] - nrm[:, 1] * f[:, 0])
                sigma = float(np.max(ev.scale[s][:2]))
                ok = fn > min_load * sigma
                # only the tangential force beyond what the sensor's noise explains
                ratios.append(np.maximum(ft[ok] - 2.0 * sigma, 0.0) / fn[ok])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    if len(r) < min_samples:
        log.warning("too few loaded single-contact samples (%d) to estimate friction", len(r))
        return None
    mu = float(np.quantile(r, quantile))
    log.info("friction estimated from %d single-contact samples: %.3f", len(r), mu)
    return mu
