"""Does a set of demonstrations reproduce another? Column by column, to stated physical tolerances.

The simulator is deterministic for (task, seed, config), but not to the last bit across CPUs
and BLAS kernels: sums are taken in another order, so values differ by round-off (about 1e-12 m
after a demonstration's thousand chained contact projections). Where a sample has two valid
answers (a snap past a corner, a corner on a corner, a statically indeterminate force split)
the simulator picks one by a rule that round-off cannot flip (:mod:`pbd.sim.quasistatic`), so
the sets agree to round-off and never by millimetres. This module says how closely two sets
agree, with the tolerances below: far above round-off, far below what any sensor resolves
(tracker noise 0.5 mm and 0.1 degrees, force noise 0.05 N, :class:`pbd.sim.sensors.SensorModel`).

Compared: the sample times, the measured and the true configurations (lengths y, z, delta [m],
the angle theta [rad]), every wrench column (forces f_* [N], moments m_* [N*m]), and, exactly,
the operator labels and the true states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.io.demo import Demonstration

#: columns of q that are lengths [m] (y, z, delta); theta [rad] is column 2
LENGTH_COLUMNS = [0, 1, 3]
ANGLE_COLUMN = 2


@dataclass(frozen=True)
class Tolerance:
    """Largest difference that counts as agreement: length [m], angle [rad], time [s],
    force [N], moment [N*m]."""

    length: float = 1e-6
    angle: float = 1e-6
    time: float = 1e-9
    force: float = 1e-4
    moment: float = 1e-5


@dataclass(frozen=True)
class Worst:
    """The largest difference of one kind: its value (in the kind's unit), demonstration and sample."""

    value: float = 0.0
    demo: str = ""
    sample: int = -1


@dataclass(frozen=True)
class Agreement:
    """How two demonstration sets compare.

    samples: samples compared; off: samples with any column beyond its tolerance;
    length, angle, force, moment: the largest differences [m, rad, N, N*m];
    mismatch: reasons the sets cannot be compared sample by sample (count, names, lengths),
    or disagree exactly (labels, states).
    """

    tolerance: Tolerance
    samples: int
    off: int
    length: Worst
    angle: Worst
    force: Worst
    moment: Worst
    mismatch: tuple[str, ...]

    @property
    def agrees(self) -> bool:
        return not self.mismatch and self.off == 0

    def describe(self, reference: str = "the embedded ones") -> str:
        """One line: what was compared with ``reference`` and how closely."""
        tol = self.tolerance
        sizes = (f"largest difference {self.length.value:.1e} m, {self.angle.value:.1e} rad, "
                 f"{self.force.value:.1e} N, {self.moment.value:.1e} N*m")
        bounds = (f"tolerance {tol.length * 1e6:g} um, {tol.angle * 1e6:g} urad, {tol.force:g} N, "
                  f"{tol.moment:g} N*m")
        if self.agrees:
            return (f"agree with {reference} over {self.samples} samples: {sizes}; labels and true states "
                    f"identical ({bounds})")
        where = "; ".join(self.mismatch[:3])
        if self.off:
            ratios = [(self.length, tol.length), (self.angle, tol.angle), (self.force, tol.force),
                      (self.moment, tol.moment)]
            w = max(ratios, key=lambda pair: pair[0].value / pair[1])[0]
            where = "; ".join(filter(None, [f"{self.off} of {self.samples} samples beyond the tolerance "
                                            f"(worst {w.demo} sample {w.sample})", where]))
        return f"DIFFER from {reference}: {where}; {sizes} ({bounds})"


def _worst(diff: np.ndarray, name: str, current: Worst) -> Worst:
    if diff.size == 0:
        return current
    k = int(np.argmax(diff))
    return Worst(float(diff[k]), name, k) if diff[k] > current.value else current


def _exact(kind: str, name: str, a: list[str] | None, b: list[str] | None) -> list[str]:
    if (a is None) != (b is None):
        return [f"{name}: {kind} in one set only"]
    if a is None or b is None:
        return []
    off = [k for k, (x, y) in enumerate(zip(a, b)) if x != y]
    return [f"{name}: {kind} differ at {len(off)} samples (first {off[0]})"] if off else []


def compare_sets(a: list[Demonstration], b: list[Demonstration], tol: Tolerance | None = None) -> Agreement:
    """How closely set ``a`` reproduces set ``b`` (same names, same sample count each)."""
    tol = tol or Tolerance()
    mismatch: list[str] = []
    if [d.name for d in a] != [d.name for d in b]:
        mismatch.append(f"demonstrations {[d.name for d in a]} against {[d.name for d in b]}")
    worst = {"length": Worst(), "angle": Worst(), "force": Worst(), "moment": Worst()}
    samples = off = 0
    for x, y in zip(a, b):
        if len(x) != len(y) or sorted(x.wrench) != sorted(y.wrench):
            mismatch.append(f"{x.name}: {len(x)} samples, columns {sorted(x.wrench)} against {len(y)}, "
                            f"{sorted(y.wrench)}")
            continue
        qs = [(x.q, y.q)] + ([(x.true_q, y.true_q)] if x.true_q is not None and y.true_q is not None else [])
        length = np.max([np.abs(p - r)[:, LENGTH_COLUMNS].max(axis=1) for p, r in qs], axis=0)
        angle = np.max([np.abs(p - r)[:, ANGLE_COLUMN] for p, r in qs], axis=0)
        cols = sorted(x.wrench)
        force = np.max([np.abs(x.wrench[c] - y.wrench[c]) for c in cols if c.startswith("f_")] or [np.zeros(len(x))],
                       axis=0)
        moment = np.max([np.abs(x.wrench[c] - y.wrench[c]) for c in cols if c.startswith("m_")] or [np.zeros(len(x))],
                        axis=0)
        late = np.abs(x.t - y.t) > tol.time
        bad = (late | (length > tol.length) | (angle > tol.angle) | (force > tol.force) | (moment > tol.moment))
        samples += len(x)
        off += int(np.count_nonzero(bad))
        for kind, diff in (("length", length), ("angle", angle), ("force", force), ("moment", moment)):
            worst[kind] = _worst(diff, x.name, worst[kind])
        mismatch += _exact("labels", x.name, x.label, y.label) + _exact("true states", x.name, x.true_state,
                                                                          y.true_state)
    return Agreement(tol, samples, off, **worst, mismatch=tuple(mismatch))
