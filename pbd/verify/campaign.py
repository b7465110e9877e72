"""Many trials: motions against holders placed with errors, the success rate and the forces.

Every motion meets the same placements (common random numbers: one seeded draw of
:class:`pbd.verify.holder.HolderError` per campaign), so that two motions' success rates differ
by what the motions do, not by which holders they met. Trials are independent and
deterministic, so they run in parallel processes (``jobs``) with the same results as one after
another. A curve repeats the campaign with the placement error scaled from 0 to its full size.

Units: forces [N], times [s], lengths [m], angles [rad].
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from pbd.plan.seating import Seating
from pbd.sim.quasistatic import GripModel
from pbd.task.geometry import TaskGeometry
from pbd.verify.holder import HolderError, placed
from pbd.verify.trial import Motion, SeatRule, Trial, TrialRunner


@dataclass(frozen=True)
class Setup:
    """What every trial shares: the holder trusted (truth, or the model's), the goal formations,
    the arm's grip (stiffnesses) and force limit [N], the seat rule, and the point [m]
    placements turn about (None: the seat rebate floor's centre)."""

    task: TaskGeometry
    goals: tuple[str, ...]
    grip: GripModel
    force_limit: float
    rule: SeatRule = SeatRule()
    pivot: tuple[float, float] | None = None


def grip_of(compliance, head: GripModel | None = None) -> GripModel:
    """The quasi-static model's stiffnesses for an arm's compliance (robot.config.ComplianceConfig);
    the head spring and its preload are the spindle's, those of ``head`` (default: GripModel's,
    the simulator's)."""
    head = head or GripModel()
    return GripModel(translation=compliance.translation, rotation=compliance.rotation, spring=head.spring,
                     preload=head.preload)


def seating_of(compliance, head: GripModel | None = None) -> Seating:
    """How an arm of that compliance (robot.config.ComplianceConfig) seats the spindle: its
    stiffness (:func:`grip_of`, the head spring that of ``head``), jam limit and placement
    tolerance (``seat_placement`` [m], ``seat_angle`` [deg]), seated by the seat rule's gap."""
    grip = grip_of(compliance, head)
    return Seating(grip.translation, grip.rotation, grip.spring, grip.preload, compliance.force_limit,
                   SeatRule().seat_gap,
                   (compliance.seat_placement, compliance.seat_placement, math.radians(compliance.seat_angle)))


def _one(setup: Setup, motion: Motion, placement, keep_trace: bool) -> Trial:
    trial = TrialRunner(placed(setup.task, placement, setup.pivot), list(setup.goals), setup.grip, setup.force_limit,
                        setup.rule).run(motion, placement)
    if not keep_trace:
        trial.t, trial.force, trial.q = trial.t[:0], trial.force[:0], trial.q[:0]
    return trial


def _star(args) -> Trial:
    return _one(*args)


def _map(work: list, jobs: int) -> list[Trial]:
    """The trials of work (argument tuples of _one), in order; in ``jobs`` processes if > 1."""
    if jobs > 1 and len(work) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            return list(pool.map(_star, work, chunksize=max(1, len(work) // (4 * jobs))))
    return [_star(w) for w in work]


def run_trials(setup: Setup, motions: list[Motion], placements: np.ndarray, jobs: int = 1) -> dict[str, list[Trial]]:
    """Each motion against each placement (n, 3); the first trial of each motion keeps its trace."""
    work = [(setup, m, tuple(p), i == 0) for m in motions for i, p in enumerate(placements)]
    done = _map(work, jobs)
    out: dict[str, list[Trial]] = {m.name: [] for m in motions}
    for trial in done:
        out[trial.motion].append(trial)
    return out


def default_jobs() -> int:
    return max(1, min(4, os.cpu_count() or 1))


@dataclass
class Summary:
    """A motion's trials: how many, seated, jammed; success rate; forces [N] (median, 95th
    percentile and largest of each trial's largest support force); time to seat [s] (median of the
    seated trials, None if none); the motion's duration [s]."""

    motion: str
    trials: int
    seated: int
    jammed: int
    force_median: float
    force_p95: float
    force_max: float
    time_to_seat: float | None
    duration: float
    jams: list[str] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.seated / self.trials if self.trials else 0.0

    def line(self) -> str:
        seat = f"time to seat {self.time_to_seat:.2f} s (median)" if self.time_to_seat is not None else "never seated"
        return (f"{self.motion}: seated {self.seated} of {self.trials} ({100 * self.success_rate:.0f} %), "
                f"jammed {self.jammed}; peak force median {self.force_median:.2f} N, 95 % {self.force_p95:.2f} N, "
                f"max {self.force_max:.2f} N; {seat}; motion {self.duration:.2f} s")

    def to_dict(self) -> dict:
        return {"motion": self.motion, "trials": self.trials, "seated": self.seated, "jammed": self.jammed,
                "success_rate": self.success_rate, "force_median": self.force_median, "force_p95": self.force_p95,
                "force_max": self.force_max, "time_to_seat": self.time_to_seat, "duration": self.duration,
                "jams": self.jams[:5]}


def summarise(motion: Motion, trials: list[Trial]) -> Summary:
    forces = np.array([t.max_force for t in trials]) if trials else np.zeros(1)
    times = [t.time_to_seat for t in trials if t.time_to_seat is not None]
    return Summary(motion.name, len(trials), sum(t.seated for t in trials), sum(t.jammed for t in trials),
                   float(np.median(forces)), float(np.percentile(forces, 95)), float(forces.max()),
                   float(np.median(times)) if times else None, motion.duration, [t.jam for t in trials if t.jam])


def campaign(setup: Setup, motions: list[Motion], error: HolderError | None, trials: int, seed: int,
             jobs: int = 1) -> tuple[np.ndarray, dict[str, list[Trial]]]:
    """The placements (one trial at the trusted holder when error is None) and every motion's trials."""
    placements = error.draw(trials, seed) if error is not None else np.zeros((1, 3))
    return placements, run_trials(setup, motions, placements, jobs)


def success_curve(setup: Setup, motions: list[Motion], full: HolderError, levels: int, trials: int, seed: int,
                  jobs: int = 1) -> list[dict]:
    """Success rate against the placement error, scaled from 0 to ``full`` in ``levels`` steps:
    one row per level (position [m], angle [rad], and per motion its success rate and median
    largest force [N]); the zero level is one trial (the trusted holder itself)."""
    unit = HolderError(1.0, 1.0, full.distribution).draw(trials, seed)
    rows, work, index = [], [], []
    for k, s in enumerate(np.linspace(0.0, 1.0, levels)):
        scaled = unit[:1] * 0.0 if s == 0.0 else unit * np.array([s * full.position, s * full.position, s * full.angle])
        for m in motions:
            for p in scaled:
                work.append((setup, m, tuple(p), False))
                index.append((k, m.name))
        rows.append({"position": float(s * full.position), "angle": float(s * full.angle)})
    done = _map(work, jobs)
    for m in motions:
        for k, row in enumerate(rows):
            got = [t for t, key in zip(done, index) if key == (k, m.name)]
            row[m.name] = {"success_rate": sum(t.seated for t in got) / len(got), "trials": len(got),
                           "force_median": float(np.median([t.max_force for t in got]))}
    return rows
