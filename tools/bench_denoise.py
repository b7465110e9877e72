"""Benchmark: wall time of `pbd denoise` on the six embedded demonstrations (acceptance:
<= 5 s), the model fitted once beforehand; and of the denoising itself without reading,
writing and the report.

    python tools/bench_denoise.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import statistics
import tempfile
import time
from pathlib import Path

from pbd.cli import default_demos_dir, main


def run(repeat: int) -> None:
    logging.disable(logging.WARNING)
    from pbd.io.demo import read_demo
    from pbd.learn.model import read_model
    from pbd.learn.pipeline import segment
    from pbd.plan.planner import denoise
    from pbd.task.geometry import load_default_task

    with tempfile.TemporaryDirectory() as out:
        model = Path(out) / "m.json"
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            assert main(["fit", str(default_demos_dir()), "--out", str(model)]) == 0
        whole, core = [], []
        task = load_default_task()
        for _ in range(repeat):
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                rc = main(["denoise", str(default_demos_dir()), "--model", str(model), "--out",
                           str(Path(out) / "plan.json")])
            whole.append(time.perf_counter() - t0)
            assert rc == 0
        demos = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
        labels = segment(task, demos, "refined")
        m = read_model(model, task)
        for _ in range(repeat):
            t0 = time.perf_counter()
            denoise(task, m, demos, labels)
            core.append(time.perf_counter() - t0)
    print(f"pbd denoise (6 default demonstrations, report included): median {statistics.median(whole):.2f} s, "
          f"max {max(whole):.2f} s over {repeat} runs")
    print(f"denoising alone (roadmaps, paths, command): median {statistics.median(core):.2f} s")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    run(p.parse_args().repeat)
