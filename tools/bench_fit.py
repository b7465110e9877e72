"""Benchmark: wall time of `pbd fit` on the six embedded demonstrations (acceptance: <= 5 s),
and of the automatic segmentation.

    python tools/bench_fit.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

from pbd.cli import default_demos_dir, main


def run(repeat: int) -> None:
    logging.disable(logging.WARNING)
    for seg in ("refined", "auto"):
        times = []
        for _ in range(repeat):
            with tempfile.TemporaryDirectory() as out:
                t0 = time.perf_counter()
                rc = main(["fit", str(default_demos_dir()), "--out", str(Path(out) / "m.json"),
                           "--segmentation", seg])
                times.append(time.perf_counter() - t0)
                assert rc == 0
        print(f"pbd fit (6 default demonstrations, --segmentation {seg}): median {statistics.median(times):.2f} s, "
              f"min {min(times):.2f} s over {repeat} runs")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    run(p.parse_args().repeat)
