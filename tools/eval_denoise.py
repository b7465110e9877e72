"""Figures of the denoising stage against ground truth.

    python tools/eval_denoise.py                            # the embedded default
    python tools/eval_denoise.py --seed 1                   # a set simulated with another seed
    python tools/eval_denoise.py --task FILE --demos DIR    # any task and demonstration set
    python tools/eval_denoise.py --variant NAME --seed 1    # a simulator variant (pbd.sim.variants),
                                                            # judged against its real holder

Every path is judged along its whole length, at points at most 0.5 mm apart in the C-space
metric (pbd.plan.verify.check_path; the robot follows the edges, not only the vertices).
Prints: how many derived segments stay out of the supports (0.5 mm) and on their
C-surfaces (1.5 mm), judged against the true geometry where the demonstrations carry it
(else the nominal one), with the worst of each; the command's deepest penetration and
farthest distance from its states' surfaces; the goal the plan chose and why; on segments
with injected noise in states visited by >= 3 demonstrations the derived/demonstrated length
ratio, whether the straight-line baseline penetrates there, and the median share of the
excess over the true shortest path removed; the command's length from first contact to the
goal against the demonstrations' median over the same span (those that end in that goal).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from pbd.pipeline import demo_set
from pbd.learn.model import read_model, write_model
from pbd.learn.pipeline import learn
from pbd.plan.baselines import straight_line
from pbd.plan.oracle import true_shortest
from pbd.plan.planner import denoise, first_contact
from pbd.plan.report import command_check, judge_geometry
from pbd.plan.smoothing import smooth_track
from pbd.plan.verify import ON_SURFACE, PENETRATION, check_path, true_surface
from pbd.task.contacts import FREE
from pbd.task.geometry import load_default_task, load_task


def demonstrations(a: argparse.Namespace):
    """(task, demonstrations, what they are, the true geometry or None) from the command line."""
    if a.variant is not None:
        from pbd.sim.variants import variant_set

        vs = variant_set(a.variant, a.seed, jobs=2)
        return vs.task, vs.demos, f"{a.variant} seed {a.seed}", vs.truth
    if a.demos is not None:
        from pbd.io.demo import find_demos, read_demo

        task = load_task(a.task) if a.task else load_default_task()
        return task, [read_demo(f, task) for f in find_demos([a.demos])], f"{a.demos}", None
    if a.task is not None:
        raise SystemExit("--task needs --demos (the demonstrations recorded for that task)")
    task = load_default_task()
    return task, demo_set(task, a.seed), f"seed {a.seed}", None


def span_lengths(task, demos, labels, goal: str) -> tuple[list[float], list[float], list[float]]:
    """Length [m] of each demonstration that ends in ``goal`` from its first contact to its end,
    as recorded, with the tracker noise smoothed out, and (where known) the teacher's true path."""
    raw, smooth, true = [], [], []
    for d in demos:
        lab = labels[d.name]
        if not lab or lab[-1] != goal:
            continue
        k0 = next((k for k, st in enumerate(lab) if st != FREE), None)
        if k0 is None:
            continue
        raw.append(task.path_length(d.q[k0:]))
        smooth.append(task.path_length(smooth_track(d.q, keep_ends=False)[k0:]))
        if d.true_q is not None:
            true.append(task.path_length(d.true_q[k0:]))
    return raw, smooth, true


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0, help="simulate the reference set with this seed (0: embedded)")
    p.add_argument("--task", help="task TOML the demonstrations were recorded for (with --demos)")
    p.add_argument("--demos", help="directory of demonstrations (pbd-demo/1) to evaluate on")
    p.add_argument("--variant", help="a simulator variant of pbd.sim.variants (tools/make_variant.py --list)")
    p.add_argument("--drift", action="store_true", help="estimate the tracker's drift and fit without it, as pbd fit --drift")
    a = p.parse_args()
    logging.disable(logging.WARNING)
    task, demos, name, truth = demonstrations(a)
    from pbd.learn.drift import DriftSettings

    res = learn(task, demos, "refined", drift=DriftSettings() if a.drift else None)
    with tempfile.TemporaryDirectory() as tmp:  # through the file, as pbd denoise reads it
        model = read_model(write_model(res, Path(tmp) / "model.json"), task)
    t0 = time.perf_counter()
    plan = denoise(task, model, demos, res.labels)
    elapsed = time.perf_counter() - t0
    geo, judge = (truth, "true") if truth is not None else judge_geometry(task, demos)
    by_name = {d.name: d for d in demos}
    visits: dict[str, set] = {}
    for s in plan.segments:
        visits.setdefault(s.state, set()).add(s.demo)
    checks = {(s.demo, s.index): check_path(s.derived, task, geo, true_surface(geo, s.state)) for s in plan.segments}
    free_ok = sum(c.free(PENETRATION) for c in checks.values())
    on_ok = sum(c.on_surface(ON_SURFACE) for c in checks.values())
    worst_pen = max(plan.segments, key=lambda s: checks[(s.demo, s.index)].depth)
    worst_off = max(plan.segments, key=lambda s: checks[(s.demo, s.index)].off)
    n = len(plan.segments)
    print(f"{name}: denoise took {elapsed:.1f} s; goal {plan.goal} ({plan.goal_source})")
    print(f"{name}: {free_ok}/{n} derived segments obstacle-free along their whole length (<= 0.5 mm, {judge} "
          f"geometry, checked every 0.5 mm), {on_ok}/{n} within 1.5 mm of their {judge} C-surfaces; "
          f"{sum(s.method == 'roadmap' for s in plan.segments)} by the roadmap; deepest "
          f"{1e3 * checks[(worst_pen.demo, worst_pen.index)].depth:.2f} mm ({worst_pen.demo} #{worst_pen.index}), "
          f"farthest off {1e3 * checks[(worst_off.demo, worst_off.index)].off:.2f} mm "
          f"({worst_off.demo} #{worst_off.index})")
    for s in plan.segments:
        c = checks[(s.demo, s.index)]
        if not (c.free(PENETRATION) and c.on_surface(ON_SURFACE)):
            print(f"{name}:   {s.demo} #{s.index} {s.state} ({s.method}{'; ' + s.reason if s.reason else ''}): "
                  f"{1e3 * c.depth:.2f} mm deep at edge {c.depth_at:.2f}, {1e3 * c.off:.2f} mm off at {c.off_at:.2f}")
    for r in plan.refused:  # is a refused segment's label really wrong? (ground truth, evaluation only)
        wrong = np.mean(np.asarray(by_name[r.demo].true_state[r.start:r.stop]) != r.state) \
            if by_name[r.demo].true_state is not None else float("nan")
        print(f"{name}: refused {r.demo} #{r.index} (samples {r.start}-{r.stop}) {r.state}: {r.reason}; "
              f"its label is wrong on {100 * wrong:.0f} % of its samples (ground truth)")
    ratios, true_ratios, removed, ideal, straight_pen = [], [], [], [], 0
    rng = np.random.default_rng(0)
    for s in plan.segments:
        d = by_name[s.demo]
        noisy = d.true_noise is not None and bool(d.true_noise[s.start:s.stop].any())
        if not (noisy and len(visits[s.state]) >= 3 and s.state != FREE):
            continue
        derived = task.path_length(s.derived)
        ratios.append(derived / max(task.path_length(s.shown), 1e-12))
        taught = d.true_q[s.start:s.stop]
        shown = task.path_length(taught)  # what the teacher did, without sensor noise
        true_ratios.append(derived / max(shown, 1e-12))
        best = true_shortest(geo, s.state, taught[0], taught[-1], taught, rng)  # between the teacher's ends
        if np.isfinite(best) and shown > best:
            removed.append((shown - derived) / (shown - best))
            ideal.append(best / max(task.path_length(s.shown), 1e-12))
        line = straight_line(s.derived[0], s.derived[-1], task)
        straight_pen += not check_path(line, task, geo).free(PENETRATION)
    if ratios:
        print(f"{name}: segments with injected noise in states visited by >= 3 demonstrations: {len(ratios)}, "
              f"median derived/demonstrated length {np.median(ratios):.2f} (tracker noise smoothed out), "
              f"{np.median(true_ratios):.2f} (the teacher's true path); the straight line penetrates on "
              f"{straight_pen} of them")
        if removed:
            print(f"{name}: excess length over the true shortest path removed on them: median "
                  f"{100 * np.median(removed):.0f} %, per segment {', '.join(f'{100 * r:.0f}' for r in removed)} %; "
                  f"the true shortest paths (the oracle's) are {np.median(ideal):.2f} (median) of the demonstrated "
                  f"lengths")
    cc = command_check(task, plan, geo)
    print(f"{name}: command {len(plan.command)} points ({cc.points} checked): deepest penetration "
          f"{1e3 * cc.depth:.2f} mm along its length ({'within' if cc.depth <= PENETRATION else 'BEYOND'} 0.5 mm), "
          f"farthest from its state's {judge} C-surface {1e3 * cc.off:.2f} mm ({cc.off_state or '-'})")
    # the command as the robot follows it: its polyline from the first contact part on, the
    # edges where one state's part meets the next included
    contact_len = task.path_length(np.vstack(plan.info["parts"][first_contact(plan.sequence):]))
    raw, smooth, true = span_lengths(task, demos, res.labels, plan.sequence[-1])
    if raw:
        print(f"{name}: command from first contact to the goal {1e3 * contact_len:.0f} mm vs the median of the "
              f"{len(raw)} demonstrations ending there over the same span: {1e3 * np.median(smooth):.0f} mm "
              f"tracker noise smoothed out (ratio {contact_len / np.median(smooth):.2f}), "
              f"{1e3 * np.median(raw):.0f} mm as recorded (ratio {contact_len / np.median(raw):.2f})"
              + (f", {1e3 * np.median(true):.0f} mm the teachers' true paths (ratio "
                 f"{contact_len / np.median(true):.2f})" if true else ""))
    if judge == "true" and raw:
        bound = via_point_bound(task, plan, geo)
        print(f"{name}: the oracle's true shortest path between the command's own via points, state by state, "
              f"and the edges between them: {1e3 * bound:.0f} mm from first contact (the command is "
              f"{contact_len / bound:.2f} of it; against the demonstrations' median that is "
              f"{bound / np.median(smooth):.2f} at best along these via points)")


def via_point_bound(task, plan, geo) -> float:
    """Length [m, C-space metric] of the command from its first contact with each contact part
    replaced by the oracle's true shortest path between the part's own ends (where that is
    shorter), the edges between parts kept: how short a command through the same via points
    could be on the true geometry."""
    rng = np.random.default_rng(0)
    parts = plan.info["parts"]
    total = 0.0
    for k in range(first_contact(plan.sequence), len(parts)):
        part, state = parts[k], plan.sequence[k]
        length = task.path_length(part)
        if state != FREE and len(part) > 1:
            length = min(length, true_shortest(geo, state, part[0], part[-1], part, rng))
        total += length + (task.distance(part[-1], parts[k + 1][0]) if k + 1 < len(parts) else 0.0)
    return float(total)


if __name__ == "__main__":
    main()
