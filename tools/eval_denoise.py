"""Figures of the denoising stage against ground truth.

    python tools/eval_denoise.py            # the embedded default
    python tools/eval_denoise.py --seed 1   # a set simulated with another seed

Prints: how many derived segments (and the command) stay out of the true supports (0.5 mm)
and on their true C-surfaces (1.5 mm); the derived/demonstrated length ratio on segments with
injected noise in states visited by >= 3 demonstrations; whether the straight-line baseline
penetrates there; the command's length from first contact to assembled against the
demonstrations' median over the same span.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from pbd.cli import demo_set
from pbd.learn.evaluation import truth_task
from pbd.learn.model import read_model, write_model
from pbd.learn.pipeline import learn
from pbd.plan.baselines import straight_line
from pbd.plan.oracle import true_shortest
from pbd.plan.planner import denoise
from pbd.task.clearance import clearance
from pbd.task.contacts import FREE, parse_formation
from pbd.task.geometry import load_default_task


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    logging.disable(logging.WARNING)
    task = load_default_task()
    demos = demo_set(task, a.seed)
    res = learn(task, demos, "refined")
    with tempfile.TemporaryDirectory() as tmp:  # through the file, as pbd denoise reads it
        model = read_model(write_model(res, Path(tmp) / "model.json"), task)
    t0 = time.perf_counter()
    plan = denoise(task, model, demos, res.labels)
    elapsed = time.perf_counter() - t0
    truth = truth_task(task, demos[0])
    by_name = {d.name: d for d in demos}
    free_ok = on_ok = 0
    visits = {}
    for s in plan.segments:
        visits.setdefault(s.state, set()).add(s.demo)
    ratios, true_ratios, removed, ideal, chords, straight_pen = [], [], [], [], [], 0
    rng = np.random.default_rng(0)
    for s in plan.segments:
        pen = float(clearance(truth, s.derived).max_depth.max())
        free_ok += pen <= 5e-4
        dist = max((float(np.abs(c.phi(truth, s.derived)).max()) for c in parse_formation(s.state, truth)),
                   default=0.0)
        on_ok += dist <= 1.5e-3
        d = by_name[s.demo]
        noisy = d.true_noise is not None and bool(d.true_noise[s.start:s.stop].any())
        if noisy and len(visits[s.state]) >= 3 and s.state != FREE:
            derived = task.path_length(s.derived)
            ratios.append(derived / max(task.path_length(s.shown), 1e-12))
            # no path between the segment's via points is shorter than the chord joining them
            chords.append(float(task.distance(s.derived[:1], s.derived[-1:])[0]) / max(task.path_length(s.shown), 1e-12))
            shown = task.path_length(d.true_q[s.start:s.stop])  # what the teacher did, without sensor noise
            true_ratios.append(derived / max(shown, 1e-12))
            taught = d.true_q[s.start:s.stop]
            best = true_shortest(truth, s.state, taught[0], taught[-1], taught, rng)  # between the teacher's ends
            if np.isfinite(best) and shown > best:
                removed.append((shown - derived) / (shown - best))
                ideal.append(best / max(task.path_length(s.shown), 1e-12))
            line = straight_line(s.derived[0], s.derived[-1], task)
            straight_pen += float(clearance(truth, line).max_depth.max()) > 5e-4
    n = len(plan.segments)
    print(f"seed {a.seed}: denoise took {elapsed:.1f} s; {free_ok}/{n} derived segments obstacle-free "
          f"(<= 0.5 mm in the true geometry), {on_ok}/{n} within 1.5 mm of their true C-surfaces; "
          f"{sum(s.method == 'roadmap' for s in plan.segments)} by the roadmap")
    for r in plan.refused:  # is a refused segment's label really wrong? (ground truth, evaluation only)
        wrong = np.mean(np.asarray(by_name[r.demo].true_state[r.start:r.stop]) != r.state) \
            if by_name[r.demo].true_state is not None else float("nan")
        print(f"seed {a.seed}: refused {r.demo} #{r.index} (samples {r.start}-{r.stop}) {r.state}: {r.reason}; "
              f"its label is wrong on {100 * wrong:.0f} % of its samples (ground truth)")
    if ratios:
        print(f"seed {a.seed}: segments with injected noise in states visited by >= 3 demonstrations: "
              f"{len(ratios)}, median derived/demonstrated length {np.median(ratios):.2f} (demonstrated path, "
              f"tracker noise smoothed out), "
              f"{np.median(true_ratios):.2f} (the teacher's true path); the straight line penetrates on "
              f"{straight_pen} of them")
        print(f"seed {a.seed}: per segment derived/demonstrated {', '.join(f'{r:.2f}' for r in ratios)}; the chord "
              f"between each segment's via points, shorter than any path between them: "
              f"{', '.join(f'{c:.2f}' for c in chords)} (median {np.median(chords):.2f})")
        if removed:
            print(f"seed {a.seed}: excess length over the true shortest path removed: median "
                  f"{100 * np.median(removed):.0f} %, per segment {', '.join(f'{100 * r:.0f}' for r in removed)} %; "
                  f"the true shortest paths (the oracle's) are {np.median(ideal):.2f} (median) of the demonstrated "
                  f"lengths")
    cmd = plan.command
    pen = float(clearance(truth, cmd).max_depth.max())
    # the command keeps the contacts of each state it passes, between the via points
    keep = max((float(np.abs(c.phi(truth, part[1:-1])).max()) for part, st in zip(plan.info["parts"], plan.sequence)
                if len(part) > 2 for c in parse_formation(st, truth)), default=0.0)
    first = next(k for k, st in enumerate(plan.sequence) if st != FREE)
    spans, true_spans = [], []
    for d in demos:
        lab = res.labels[d.name]
        k0 = next(k for k, st in enumerate(lab) if st != FREE)
        spans.append(task.path_length(d.q[k0:]))
        if d.true_q is not None:  # what the teacher did over that span, without tracker noise
            true_spans.append(task.path_length(d.true_q[k0:]))
    # the command's first contact: where it first reaches the first contact state's surface
    lengths = [task.path_length(x) for x in plan.info.get("parts", [])]
    contact_len = sum(lengths[first:]) if lengths else float("nan")
    print(f"seed {a.seed}: command {len(cmd)} points, deepest penetration {1e3 * pen:.2f} mm, farthest from a "
          f"contact of its state {1e3 * keep:.2f} mm; first contact to "
          f"assembled {1e3 * contact_len:.0f} mm vs median demonstration {1e3 * np.median(spans):.0f} mm "
          f"(ratio {contact_len / np.median(spans):.2f})")
    if true_spans:
        print(f"seed {a.seed}: the teachers' true paths over the same span: median {1e3 * np.median(true_spans):.0f} mm "
              f"(ratio {contact_len / np.median(true_spans):.2f})")


if __name__ == "__main__":
    main()
