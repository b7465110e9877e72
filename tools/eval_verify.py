"""Does the arm assemble it? The chain's command and its two baselines run closed loop in
simulation (pbd verify) under holder placement error, on the default or on a variant set.

    python tools/eval_verify.py                                  # the embedded default
    python tools/eval_verify.py --variant offset_narrow --seed 0 # offset rebates, three-contact seat
    python tools/eval_verify.py --error 1,0.5 --trials 100 --seed 0 --jobs 2

The chain runs as pbd run's does (fit, denoise, retarget onto the Panda) on the set; each motion
(the command; copying the teacher, the median-length demonstration smoothed of its tracker
noise; the straight line between the command's via points) is then verified once against the
true holder (the recordings' sidecars) and over ``--trials`` placements drawn uniformly within
``--error`` (MM,DEG) around it, the same placements for every motion. Prints per motion: seated
of trials, jams, peak force (median, 95 %, max) [N], median time to seat [s], motion duration
[s]; and the command's success rate and time against the teacher's.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

from pbd import pipeline
from pbd.verify.holder import parse_holder_error
from pbd.verify.stage import VerifySettings


def chain(a: argparse.Namespace, work: Path):
    """(task, demonstrations, trajectory file) of the set, the trajectory made as pbd run does."""
    if a.variant:
        from pbd.sim.variants import variant_set

        vs = variant_set(a.variant, a.seed, jobs=a.jobs)
        task, demos = vs.task, vs.demos
    else:
        task = pipeline.load_task()
        demos = pipeline.load_demos([pipeline.default_demos_dir()], task) if a.seed == 0 else \
            pipeline.demo_set(task, a.seed)
    pipeline.fit(task, demos, out=work / "model.json")
    pipeline.denoise(task, demos, work / "model.json", work / "plan.json")
    pipeline.retarget(task, work / "plan.json", out=work / "trajectory.csv")
    return task, demos, work / "trajectory.csv"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", help="a simulator variant (tools/make_variant.py --list); default: the embedded set")
    p.add_argument("--seed", type=int, default=0, help="the set's seed (0 with no variant: the embedded set)")
    p.add_argument("--error", default="1,0.5", help="placement error MM,DEG, uniform (default 1,0.5)")
    p.add_argument("--trials", type=int, default=100, help="trials per motion (default 100)")
    p.add_argument("--draw-seed", type=int, default=0, help="seed of the placement draws (default 0)")
    p.add_argument("--jobs", type=int, default=2, help="parallel processes (default 2)")
    a = p.parse_args()
    logging.disable(logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        task, demos, traj = chain(a, Path(tmp))
        print(f"set: {a.variant or 'default'} seed {a.seed}; chain {time.perf_counter() - t0:.1f} s")
        for settings in (VerifySettings(jobs=a.jobs),
                         VerifySettings(trials=a.trials, error=parse_holder_error(a.error), seed=a.draw_seed,
                                        jobs=a.jobs)):
            t0 = time.perf_counter()
            v = pipeline.verify(task, traj, Path(tmp) / "plan.json", demos, settings=settings)
            print("\n".join(v.lines()))
            cmd, teacher = v.summaries["command"], v.summaries.get("teacher")
            if teacher is not None:
                ratio = cmd.duration / teacher.duration
                seat = (f", time to seat {cmd.time_to_seat / teacher.time_to_seat:.2f} x"
                        if cmd.time_to_seat and teacher.time_to_seat else "")
                print(f"command vs teacher: success {100 * cmd.success_rate:.0f} % vs {100 * teacher.success_rate:.0f} %, "
                      f"motion {ratio:.2f} x the teacher's{seat}")
            print(f"({time.perf_counter() - t0:.1f} s)\n")


if __name__ == "__main__":
    main()
