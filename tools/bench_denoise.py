"""Benchmark: `pbd denoise` on the six embedded demonstrations and on one simulator variant,
each with its model fitted once beforehand: warm (the installed command run in this process, imports paid;
report included) and the denoising alone (roadmaps, paths, command: no reading, writing or
report), and cold (a fresh `pbd denoise` process per run, wall time with interpreter start-up
and imports: what a user waits for), with the time per 1000 samples and per segment of each
set, so that a set that costs more than its size explains shows. For the default set also
the cold `pbd fit` + `pbd denoise` total a user waits for.

    python tools/bench_denoise.py [--repeat 3] [--variant outside] [--seed 0] [--no-variant]

Requirement: cold `pbd fit` + cold `pbd denoise` on the default set at most 3 s in total on
the project's 2-core machine. Other work on the machine skews wall times: repeat and take
medians.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from bench_common import arguments, cold, header, line, run_sets, warm


def denoising_alone(demo_set, model: Path, repeat: int) -> list[float]:
    """Wall times [s] of pbd.plan.planner.denoise alone on a set (demonstrations read and
    segmented once, outside the timing)."""
    from pbd.io.demo import find_demos, read_demo
    from pbd.learn.model import read_model
    from pbd.learn.pipeline import segment
    from pbd.plan.planner import denoise
    from pbd.task.geometry import load_default_task, load_task

    task = load_task(demo_set.task) if demo_set.task else load_default_task()
    demos = [read_demo(f, task) for f in find_demos([str(demo_set.path)])]
    m = read_model(model, task)
    labels = segment(task, demos, m.segmentation)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        denoise(task, m, demos, labels)
        times.append(time.perf_counter() - t0)
    return times


def bench_set(demo_set, repeat: int, out: Path, total: bool = False) -> None:
    print(header(demo_set), flush=True)
    model = out / "m.json"
    fit_argv = ["fit", str(demo_set.path), "--out", str(model), *demo_set.task_args()]
    warm(fit_argv, 0)  # the model, once
    argv = ["denoise", str(demo_set.path), "--model", str(model), "--out", str(out / "p.json"),
            *demo_set.task_args()]
    print("  " + line("warm pbd denoise (report included)", warm(argv, repeat), demo_set), flush=True)
    print("  " + line("warm denoising alone", denoising_alone(demo_set, model, repeat), demo_set), flush=True)
    den = cold(argv, repeat)
    print("  " + line("cold pbd denoise", den, demo_set), flush=True)
    if total:
        fit = cold(fit_argv, repeat)
        print("  " + line("cold pbd fit", fit, demo_set), flush=True)
        print(f"  cold pbd fit + pbd denoise: {statistics.median(fit) + statistics.median(den):.2f} s "
              f"(sum of medians; requirement at most 3 s)", flush=True)


if __name__ == "__main__":
    run_sets(bench_set, arguments(), total=True)
