"""Benchmark: wall time of `pbd simulate --demos 6 --seed 0` (acceptance: <= 10 s here).

    python tools/bench_simulate.py [--repeat 3] [--task config/tasks/spindle.toml]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from pbd.cli import main


def run(task: str | None, repeat: int) -> None:
    times = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as out:
            argv = ["simulate", "--demos", "6", "--seed", "0", "--out", out]
            if task:
                argv += ["--task", task]
            t0 = time.perf_counter()
            rc = main(argv)
            times.append(time.perf_counter() - t0)
            assert rc == 0
    print(f"pbd simulate --demos 6 --seed 0: median {statistics.median(times):.2f} s, "
          f"min {min(times):.2f} s, max {max(times):.2f} s over {repeat} runs")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--task")
    a = p.parse_args()
    run(a.task, a.repeat)
