"""The noise-removal report, in the spirit of the paper's Table 2, with the baselines.

Definitions (written into the report too):

- **obstacle-free**: the path never penetrates a support by more than 0.5 mm anywhere along
  it (every edge checked at points at most 0.5 mm apart in the C-space metric,
  :func:`pbd.plan.verify.check_path`: the robot follows the edges, not only the vertices),
  judged against the true geometry where the demonstrations carry it, else against the
  holder fit's (the model's estimate of where the supports are, which the planner verified
  the paths against), else against the nominal one (the task's CAD as given);
- **on surface**: the largest distance [m] of the derived path, along its whole length, from
  its formation's C-surface given by that same geometry (at most 1.5 mm counts as on it);
- **demonstrated length**: of the demonstrated path with the tracker's noise taken out
  (:func:`pbd.plan.smoothing.smooth_track`; white tracker noise alone makes a slow motion
  look many times longer than the teacher moved), the raw length beside it;
- **noise removed?** ``Yes``: the derived path is obstacle-free and at most 0.9 x the
  demonstrated length, or (ground truth) removes at least half the excess length;
  ``No noise``: the demonstration carries ground truth, none of the segment was injected
  suboptimal motion, and the derived path is not that much shorter; ``No``: otherwise
  (noise was there, or cannot be ruled out, and was not removed);
- **excess removed** (where the demonstrations carry ground truth, on contact segments with
  injected suboptimal motion): (teacher's true length - derived) / (teacher's true length -
  true shortest), the true shortest path on the true C-surface between the teacher's true
  end configurations through truly free ones (:func:`pbd.plan.oracle.true_shortest`), the
  teacher's true length that of the noise-free ``true_*`` path. Evaluation only.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pbd.io.demo import Demonstration
from pbd.learn.datasets import segments_of
from pbd.learn.evaluation import truth_task
from pbd.plan.baselines import kaiser_dillmann, most_consistent, straight_line
from pbd.plan.oracle import true_shortest
from pbd.plan.verify import ON_SURFACE, PENETRATION, SPACING, check_path, check_paths, true_surface
from pbd.task.contacts import FREE
from pbd.task.geometry import TaskGeometry

if TYPE_CHECKING:  # the planner's imports (networkx, scipy.interpolate) are not the report's
    from pbd.plan.planner import Plan

SHORTER = 0.9
EXCESS = 0.5  # share of the excess over the true shortest path that counts as removed
MIN_EXCESS = 1e-4  # [m] less excess than this is no excess to remove (no ratio of noise)

DEFINITIONS = (
    f"*obstacle-free*: no penetration of a support beyond {PENETRATION * 1e3:.1f} mm ({{judge}} geometry) anywhere "
    f"along the path (every edge checked at most {SPACING * 1e3:.1f} mm apart, C-space metric). "
    f"*off surface*: farthest the derived path comes, along its whole length, from its formation's C-surface in "
    f"that geometry (on it: at most {ON_SURFACE * 1e3:.1f} mm). "
    "*demonstrated*: length of the demonstrated path with the tracker noise smoothed out (raw: as measured, "
    "noise included; both without the estimated tracker drift where the model was fitted with --drift). "
    f"*noise removed?* Yes: derived path obstacle-free and at most {SHORTER} x the demonstrated length, or "
    f"removing at least {100 * EXCESS:.0f} % of the excess length (ground truth, below); "
    "No noise: ground truth says the segment had no injected suboptimal motion and the derived path is not "
    "that much shorter; No: otherwise. Baselines, each with its obstacle-freeness and noise removed? by the same "
    "rule: raw demonstration; Kaiser & Dillmann (ineffective actions "
    "under 1 mm dropped, loops closing within 1 mm cut, on the raw path); straight line between the segment's "
    "via-points; the most consistent demonstration (smoothed) of the same state between the same neighbours "
    "(Tso & Liu). *excess removed* (ground truth, contact segments with injected suboptimal motion): "
    "(teacher's true length - derived) / (teacher's true length - true shortest path on the true C-surface "
    "between the teacher's true ends); - where there is no ground truth, no injected motion, or no free path was "
    "found.")


@dataclass
class Row:
    demo: str
    index: int
    state: str
    method: str
    demonstrated: float
    raw: float
    derived: float
    free: bool
    off: float  # [m] farthest from its C-surface along its length (judge geometry)
    removed: str
    kd: float
    kd_free: bool
    line: float
    line_free: bool
    consistent: float
    consistent_free: bool
    raw_free: bool
    shortest: float | None = None  # true shortest path [m] (ground truth, noisy segments)
    excess_removed: float | None = None  # share of the teacher's excess over it the derived path removed
    kd_removed: str = ""  # noise removed? for each baseline, by the same rule
    line_removed: str = ""
    consistent_removed: str = ""


def judge_geometry(task: TaskGeometry, demos: list[Demonstration],
                   fitted: TaskGeometry | None = None) -> tuple[TaskGeometry, str]:
    """The geometry paths are judged against, and its name: the truth where the demonstrations
    carry it ('true'), else the holder fit's ``fitted`` where the model has one ('fitted
    holder': recordings without ground truth, whose CAD may be mounted millimetres off), else
    the task's own ('nominal')."""
    geo = next((truth_task(task, d) for d in demos if d.truth_geometry), None)
    if geo is not None:
        return geo, "true"
    return (task, "nominal") if fitted is None else (fitted, "fitted holder")


@dataclass(frozen=True)
class CommandCheck:
    """The command judged along its whole length: deepest penetration [m] and where (edge
    index + fraction, :func:`pbd.plan.verify.densify_at`), farthest from the C-surface of the
    state each part of it is in [m] and that state ('' if the parts are not known)."""

    depth: float
    depth_at: float
    off: float
    off_state: str
    points: int


def command_check(task: TaskGeometry, plan: Plan, geo: TaskGeometry) -> CommandCheck:
    """The command's deepest penetration of ``geo`` and its farthest distance from its states'
    C-surfaces in ``geo``, each along its whole length (:func:`pbd.plan.verify.check_path`)."""
    whole = check_path(plan.command, task, geo)
    off, where = 0.0, ""
    for part, state in zip(plan.info.get("parts", []), plan.sequence):
        c = check_path(part, task, None, true_surface(geo, state))
        if c.off > off:
            off, where = c.off, state
    return CommandCheck(whole.depth, whole.depth_at, off, where, whole.points)


@dataclass(frozen=True)
class DemonstrationFigures:
    """The figures of a report row that depend on the demonstrated segment alone, not on the
    plan: whether the raw path is obstacle-free, the Kaiser & Dillmann baseline's length [m]
    and whether it is, and (ground truth, contact segments with injected suboptimal motion)
    the true shortest path's length and the teacher's true length [m] (None elsewhere)."""

    raw_free: bool
    kd: float
    kd_free: bool
    shortest: float | None = None
    taught: float | None = None


def _free(path: np.ndarray, task: TaskGeometry, geo: TaskGeometry) -> bool:
    """No support of ``geo`` penetrated beyond PENETRATION [m] anywhere along ``path``."""
    return check_path(path, task, geo).free(PENETRATION)


def _free_each(paths: list[np.ndarray], task: TaskGeometry, geo: TaskGeometry) -> list[bool]:
    """:func:`_free` of each path, from one clearance evaluation over all their checked points
    (:func:`pbd.plan.verify.check_paths`: the same verdicts, at a fraction of the calls)."""
    return [c.free(PENETRATION) for c in check_paths(paths, task, geo, [None] * len(paths))]


def demonstration_figures(task: TaskGeometry, geo: TaskGeometry, d: Demonstration, demonstrated: np.ndarray,
                          state: str, index: int, start: int, stop: int) -> DemonstrationFigures:
    """The plan-independent figures of segment ``index`` of demonstration ``d`` (samples
    [start, stop), its points ``demonstrated`` (N, 4)), judged against ``geo``."""
    return _figures_of(task, geo, [(d, demonstrated, state, index, start, stop)])[0]


def _figures_of(task: TaskGeometry, geo: TaskGeometry, segs: list[tuple]) -> list[DemonstrationFigures]:
    """:func:`demonstration_figures` of each (demonstration, points, state, index, start, stop),
    every raw and Kaiser & Dillmann path checked in one evaluation (:func:`_free_each`)."""
    kds = [kaiser_dillmann(x, task, 1e-3, 1e-3) for _, x, *_ in segs]
    free = _free_each([x for _, x, *_ in segs] + kds, task, geo)
    return [DemonstrationFigures(free[k], task.path_length(kd), free[len(segs) + k],
                                 *_oracle_lengths(task, geo, d, state, index, start, stop))
            for k, ((d, _, state, index, start, stop), kd) in enumerate(zip(segs, kds))]


def _oracle_lengths(task: TaskGeometry, geo: TaskGeometry, d: Demonstration, state: str, index: int,
                    start: int, stop: int) -> tuple[float | None, float | None]:
    """(the true shortest path's length, the teacher's true length) [m] of a contact segment
    with injected suboptimal motion, between the teacher's own (true) ends; (None, None)
    elsewhere or where the teacher's path is not longer than the shortest by ``MIN_EXCESS``."""
    noisy = None if d.true_noise is None else bool(d.true_noise[start:stop].any())
    if not (noisy and d.true_q is not None and d.truth_geometry and state != FREE):
        return None, None
    taught = d.true_q[start:stop]
    rng = np.random.default_rng([zlib.crc32(d.name.encode()), index])  # the same figure every run
    best_len = true_shortest(geo, state, taught[0], taught[-1], taught, rng)
    if np.isfinite(best_len) and task.path_length(taught) > best_len + MIN_EXCESS:
        return best_len, task.path_length(taught)
    return None, None


def labelled_figures(task: TaskGeometry, demos: list[Demonstration], labels: dict[str, list[str]],
                     fitted: TaskGeometry | None = None) -> dict[tuple, DemonstrationFigures]:
    """:func:`demonstration_figures` of every labelled segment (the planner's segments, refused
    ones included, :func:`pbd.learn.datasets.segments_of`), on the recorded points, keyed by
    (demo, index, state, start, stop): what :func:`rows` needs of each before the plan is
    there (``pbd denoise`` computes them on the other core while it plans), in one batch
    (:func:`_figures_of`). fitted: the model's holder fit geometry, as the plan will carry it
    (:func:`judge_geometry`)."""
    geo, _ = judge_geometry(task, demos, fitted)
    segs = [(d, i, seg) for d in demos for i, seg in enumerate(segments_of(d.name, labels[d.name]))]
    figures = _figures_of(task, geo, [(d, d.q[seg.start:seg.stop], seg.state, i, seg.start, seg.stop)
                                      for d, i, seg in segs])
    return {(d.name, i, seg.state, seg.start, seg.stop): fig for (d, i, seg), fig in zip(segs, figures)}


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """The same array, bit for bit (shape, dtype and every value)."""
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def rows(task: TaskGeometry, plan: Plan, demos: list[Demonstration],
         known: dict[tuple, DemonstrationFigures] | None = None) -> tuple[list[Row], str]:
    """The table's rows, and which geometry judged obstacle-freeness (:func:`judge_geometry`
    with the plan's holder fit). known: :func:`labelled_figures` (given the same holder fit),
    used for a segment whose planned points are the recorded ones bit for bit (else its
    figures are computed here: the same either way)."""
    geo, judge = judge_geometry(task, demos, plan.geometry)
    by_name = {d.name: d for d in demos}

    # neighbours of each segment, for the most consistent demonstration of the same state pair
    # (a refused segment is nobody's neighbour: what happened there is not known)
    at = {(s.demo, s.index): s.state for s in plan.segments}
    key = {(s.demo, s.index): (at.get((s.demo, s.index - 1)), s.state, at.get((s.demo, s.index + 1)))
           for s in plan.segments}
    groups: dict[tuple, list] = {}
    for s in plan.segments:
        groups.setdefault(key[(s.demo, s.index)], []).append(s)
    best = {k: g[most_consistent([x.shown for x in g], task)] for k, g in groups.items()}
    lines = [straight_line(s.derived[0], s.derived[-1], task) for s in plan.segments]
    consistent = [best[key[(s.demo, s.index)]].shown for s in plan.segments]
    # each straight line and each distinct most consistent demonstration checked in one go
    distinct = list({id(mc): mc for mc in consistent}.values())
    verdicts = _free_each(lines + distinct, task, geo)
    lines_free = verdicts[:len(lines)]
    mc_free = dict(zip((id(mc) for mc in distinct), verdicts[len(lines):]))
    judged_all = check_paths([s.derived for s in plan.segments], task, geo,
                             [true_surface(geo, s.state) for s in plan.segments])
    out = []
    for s, line, mc, fl, judged in zip(plan.segments, lines, consistent, lines_free, judged_all):
        ld, lv = task.path_length(s.shown), task.path_length(s.derived)
        ok = judged.free(PENETRATION)
        d = by_name[s.demo]
        noisy = None if d.true_noise is None else bool(d.true_noise[s.start:s.stop].any())
        fig = (known or {}).get((s.demo, s.index, s.state, s.start, s.stop))
        if fig is None or not _same(s.demonstrated, d.q[s.start:s.stop]):
            fig = demonstration_figures(task, geo, d, s.demonstrated, s.state, s.index, s.start, s.stop)
        shortest, taught_len = fig.shortest, fig.taught

        def excess_of(length: float) -> float | None:
            return None if shortest is None else (taught_len - length) / (taught_len - shortest)

        def verdict(is_free: bool, length: float) -> str:
            ex = excess_of(length)
            if is_free and (length <= SHORTER * ld or (ex is not None and ex >= EXCESS)):
                return "Yes"
            return "No noise" if noisy is False else "No"

        lk, ll, lm = fig.kd, task.path_length(line), task.path_length(mc)
        fk, fm = fig.kd_free, mc_free[id(mc)]
        out.append(Row(s.demo, s.index, s.state, s.method, ld, task.path_length(s.demonstrated), lv, ok,
                       judged.off, verdict(ok, lv), lk, fk, ll, fl, lm, fm, fig.raw_free, shortest,
                       excess_of(lv), verdict(fk, lk), verdict(fl, ll), verdict(fm, lm)))
    return out, judge


def uncertainty_lines(plan: Plan) -> list[str]:
    """How well the surfaces the command moves on are known where it uses them (3 SD [mm])."""
    unc = plan.info.get("uncertainty") or {}
    if not unc:
        return []
    text = ", ".join(f"`{k}` {'-' if not np.isfinite(v) else f'{1e3 * v:.2f}'}" for k, v in sorted(unc.items()))
    return [f"Surfaces the command moves on, their position uncertainty over the stretch it uses them "
            f"(3 SD, mm): {text}.", ""]


def _yn(b: bool) -> str:
    return "yes" if b else "NO"


def markdown(task: TaskGeometry, plan: Plan, demos: list[Demonstration],
             known: dict[tuple, DemonstrationFigures] | None = None) -> str:
    """The report (Markdown); known: as for :func:`rows`."""
    rs, judge = rows(task, plan, demos, known)
    cc = command_check(task, plan, judge_geometry(task, demos, plan.geometry)[0])
    goal = f" Goal `{plan.goal}`: {plan.goal_source}." if plan.goal else ""
    lines = ["# Noise removal", "", DEFINITIONS.format(judge=judge), "",
             f"Sequence: {' -> '.join(f'`{s}`' for s in plan.sequence)}; command "
             f"{task.path_length(plan.command) * 1e3:.1f} mm (C-space metric), {len(plan.command)} points.{goal}", "",
             f"Command, along its whole length ({cc.points} points checked, {judge} geometry): deepest penetration "
             f"{cc.depth * 1e3:.2f} mm ({'within' if cc.depth <= PENETRATION else 'BEYOND'} "
             f"{PENETRATION * 1e3:.1f} mm); farthest from the C-surface of its state {cc.off * 1e3:.2f} mm"
             f"{f' (in `{cc.off_state}`)' if cc.off_state else ''}.", "",
             *uncertainty_lines(plan),
             "| demo | # | state | method | noise removed? | obstacle-free | off surface [mm] | demonstrated [mm] | "
             "raw [mm] | derived [mm] | "
             "K&D [mm] (free, removed?) | straight [mm] (free, removed?) | most consistent [mm] (free, removed?) | "
             "raw free | true shortest [mm] | excess removed |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        lines.append(f"| {r.demo} | {r.index} | `{r.state}` | {r.method} | {r.removed} | {_yn(r.free)} | "
                     f"{r.off * 1e3:.2f} | {r.demonstrated * 1e3:.1f} | {r.raw * 1e3:.1f} | {r.derived * 1e3:.1f} | "
                     f"{r.kd * 1e3:.1f} ({_yn(r.kd_free)}, {r.kd_removed}) | "
                     f"{r.line * 1e3:.1f} ({_yn(r.line_free)}, {r.line_removed}) | "
                     f"{r.consistent * 1e3:.1f} ({_yn(r.consistent_free)}, {r.consistent_removed}) | "
                     f"{_yn(r.raw_free)} | {'-' if r.shortest is None else f'{r.shortest * 1e3:.1f}'} | "
                     f"{'-' if r.excess_removed is None else f'{100 * r.excess_removed:.0f} %'} |")
    if plan.refused:
        lines += ["", "## Refused segments", "",
                  "Segments whose label the data contradict are neither denoised nor passed through at the "
                  "task level:", ""]
        lines += [f"- {r.demo} #{r.index} (samples {r.start}-{r.stop}) `{r.state}`: {r.reason}" for r in plan.refused]
    n = len(rs)
    lines += ["", "## Summary", "",
              f"- {sum(r.free for r in rs)}/{n} derived segments obstacle-free along their whole length, "
              f"{sum(r.off <= ON_SURFACE for r in rs)}/{n} on their C-surfaces ({judge} geometry); "
              f"{sum(r.removed == 'Yes' for r in rs)} "
              f"with noise removed, {sum(r.removed == 'No noise' for r in rs)} without noise, "
              f"{sum(r.removed == 'No' for r in rs)} not removed",
              f"- straight-line baseline obstacle-free on {sum(r.line_free for r in rs)}/{n}; Kaiser & Dillmann on "
              f"{sum(r.kd_free for r in rs)}/{n}; raw demonstrations on {sum(r.raw_free for r in rs)}/{n}",
              f"- noise removed (Yes) by the baselines: Kaiser & Dillmann {sum(r.kd_removed == 'Yes' for r in rs)}/{n}; "
              f"straight line {sum(r.line_removed == 'Yes' for r in rs)}/{n}; most consistent "
              f"{sum(r.consistent_removed == 'Yes' for r in rs)}/{n}",
              f"- median derived/demonstrated length {np.median([r.derived / max(r.demonstrated, 1e-12) for r in rs]):.2f}",
              f"- {len(plan.refused)} segment(s) refused (label contradicted by the data)",
              *([f"- excess over the true shortest path removed (ground truth, {len(ex)} contact segments with "
                 f"injected suboptimal motion): median {100 * np.median(ex):.0f} %"]
                if (ex := [r.excess_removed for r in rs if r.excess_removed is not None]) else []),
              ""]
    return "\n".join(lines)


def summary_lines(task: TaskGeometry, plan: Plan) -> list[str]:
    """``pbd denoise``'s table: per segment its method and lengths [mm] (C-space metric) as
    shown and derived, the refused ones, the sequence, the goal and the command's length and
    deepest penetration [mm] along its whole length (:func:`pbd.plan.verify.check_path`) of
    the holder fit's geometry it was verified against (where the plan has one: that check,
    ``info['verified']``) and of the nominal geometry (the task's CAD as given)."""
    from pbd.plan.planner import goal_line

    lines = [f"{'demo':6s} {'#':>2s} {'state':60s} {'method':12s} {'demo[mm]':>8s} {'derived[mm]':>11s} {'ratio':>5s}"]
    for s in plan.segments:
        ld, lv = task.path_length(s.shown), task.path_length(s.derived)
        lines.append(f"{s.demo:6s} {s.index:2d} {s.state[:60]:60s} {s.method:12s} {1e3 * ld:8.1f} {1e3 * lv:11.1f} "
                     f"{lv / ld if ld > 0 else float('nan'):5.2f}")
    lines += [f"{r.demo:6s} {r.index:2d} {r.state[:60]:60s} REFUSED: {r.reason}" for r in plan.refused]
    depth = f"of the nominal geometry {1e3 * check_path(plan.command, task, task).depth:.2f} mm"
    if plan.geometry is not None:  # the planner's own check of the command, against that holder
        depth = f"of the fitted holder {1e3 * plan.info['verified'].depth:.2f} mm, {depth} (the CAD as given)"
    return lines + [f"sequence: {' -> '.join(plan.sequence)}", goal_line(plan),
                    f"command: {len(plan.command)} points, {1e3 * task.path_length(plan.command):.1f} mm (C-space "
                    f"metric), methods {', '.join(plan.command_methods)}; deepest penetration {depth}"]
