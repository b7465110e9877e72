"""Benchmark: wall time of simulating six demonstrations (pbd.pipeline.simulate, one process per
core as `pbd simulate --demos 6 --seed 0` does, files written) (requirement: <= 10 s here).

    python tools/bench_simulate.py [--repeat 3] [--task config/tasks/spindle.toml]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from pbd.pipeline import QUIET, simulate


def run(task: str | None, repeat: int) -> None:
    times = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            demos = simulate(task, 6, 0, None, min(6, os.cpu_count() or 1), QUIET, out)
            times.append(time.perf_counter() - t0)
            assert len(demos) == 6
    print(f"pbd simulate --demos 6 --seed 0: median {statistics.median(times):.2f} s, "
          f"min {min(times):.2f} s, max {max(times):.2f} s over {repeat} runs")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--task")
    a = p.parse_args()
    run(a.task, a.repeat)
