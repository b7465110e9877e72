"""Force/torque sensor bias, estimated from where a support carries nothing and taken out.

A support's sensor reads the reaction wrench of the contacts on that support
(``f_<support>_y``, ``f_<support>_z`` [N], ``m_<support>_x`` [N*m], formats.md). Where the
operator's label says the spindle does not touch the support (free space, or a formation
whose contacts are all on other supports), the true reading is zero up to noise and the
impact spikes of contacts forming elsewhere, so the median over those samples, per
demonstration and channel, is the sensor's bias (a real sensor's offset drifts with
temperature and is re-zeroed rarely). Samples within ``guard`` [s] of a label change are
left out, since an operator's change times are late or early by a fraction of a second; the
median is robust to the rest of the labels' errors.

The bias is subtracted before segmentation reads the force signal; the configurations are
left as they are.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from pbd.io.demo import Demonstration
from pbd.task.contacts import FREE, parse_formation
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)

#: fewest unloaded samples of a support that give a bias estimate (else none is taken out)
MIN_UNLOADED = 30


def _unloaded(task: TaskGeometry, labels: list[str], support: str) -> np.ndarray:
    """(N,) True where the label's formation has no contact on ``support``."""
    seen: dict[str, bool] = {}
    out = np.zeros(len(labels), dtype=bool)
    for i, label in enumerate(labels):
        if label not in seen:
            seen[label] = bool(label) and (label == FREE or all(
                c.support != support for c in parse_formation(label, task)))
        out[i] = seen[label]
    return out


#: [s] a sample this close to ``guard`` from a change counts as within it: at 120 Hz, 36 samples
#: are 0.3 s to the last bit, and which way such a tie went depended on how the times were
#: written (seconds from the start, or since 1970, which leaves 0.2 us of resolution)
TIE = 1e-6


def _away_from_changes(t: np.ndarray, labels: list[str], guard: float) -> np.ndarray:
    """(N,) True for samples more than ``guard`` [s] (and ``TIE``) from every change of label."""
    lab = np.asarray(labels, dtype=object)
    changes = t[1:][lab[1:] != lab[:-1]]
    if not len(changes):
        return np.ones(len(t), dtype=bool)
    k = np.clip(np.searchsorted(changes, t), 1, len(changes)) - 1
    nearest = np.minimum(np.abs(t - changes[k]), np.abs(t - changes[np.minimum(k + 1, len(changes) - 1)]))
    return nearest > guard + TIE


def sensor_bias(task: TaskGeometry, demo: Demonstration, labels: list[str], guard: float = 0.3
                ) -> dict[str, float]:
    """Per wrench column, the median reading [N or N*m] where its support carries nothing (by
    the labels, ``guard`` [s] away from their changes); columns without enough such samples
    are absent."""
    calm = _away_from_changes(demo.t, labels, guard)
    out = {}
    for s in task.supports:
        mask = calm & _unloaded(task, labels, s.name)
        if np.count_nonzero(mask) < MIN_UNLOADED:
            continue
        for col in (f"f_{s.name}_y", f"f_{s.name}_z", f"m_{s.name}_x"):
            if col in demo.wrench:
                out[col] = float(np.median(demo.wrench[col][mask]))
    return out


def without_sensor_bias(task: TaskGeometry, demos: list[Demonstration], labels: dict[str, list[str]],
                        guard: float = 0.3) -> list[Demonstration]:
    """The demonstrations with each wrench column's estimated bias (:func:`sensor_bias`)
    subtracted."""
    out = []
    for d in demos:
        bias = sensor_bias(task, d, labels[d.name], guard)
        if bias:
            log.info("%s: sensor bias taken out: %s", d.name, ", ".join(f"{k} {v:+.3g}" for k, v in bias.items()))
        out.append(replace(d, wrench={k: (v - bias[k] if k in bias else v) for k, v in d.wrench.items()}))
    return out
