"""Benchmark: wall time of reading and writing a long demonstration (target: read <= 0.3 s here).

A 20000-sample demonstration (the embedded demo1 repeated, 12 numeric columns, labels and three
extra columns, about 2.8 min at 120 Hz) is written once with pbd.io.demo.write_demo (atomic:
temporary, fsync, rename) and read back with read_demo (the validating reader), each timed
over a few repeats after a first read that warms the file cache.

    python tools/bench_io.py [--samples 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace

import numpy as np

from pbd.pipeline import default_demos_dir
from pbd.io.demo import read_demo, write_demo
from pbd.task.geometry import load_default_task


def long_demo(task, samples: int):
    """demo1 repeated to `samples` samples, with three extra columns of noise."""
    demo = read_demo(default_demos_dir() / "demo1.csv", task)
    idx = np.arange(samples) % len(demo)
    rng = np.random.default_rng(1)
    return replace(demo, name="long", t=np.arange(samples) / demo.rate_hz, q=demo.q[idx],
                   wrench={k: v[idx] for k, v in demo.wrench.items()},
                   label=[demo.label[i] for i in idx] if demo.label else None,
                   true_q=demo.true_q[idx] if demo.true_q is not None else None,
                   true_state=[demo.true_state[i] for i in idx] if demo.true_state else None,
                   true_noise=demo.true_noise[idx] if demo.true_noise is not None else None,
                   extra_columns={f"x{i}": rng.normal(size=samples) for i in range(3)})


def run(samples: int, repeat: int) -> None:
    task = load_default_task()
    demo = long_demo(task, samples)
    writes, reads = [], []
    with tempfile.TemporaryDirectory() as out:
        for _ in range(repeat):
            t0 = time.perf_counter()
            csv_path, _ = write_demo(demo, out)
            writes.append(time.perf_counter() - t0)
        read_demo(csv_path, task)  # warm the file cache
        for _ in range(repeat):
            t0 = time.perf_counter()
            read_demo(csv_path, task)
            reads.append(time.perf_counter() - t0)
    for what, times in (("read_demo", reads), ("write_demo", writes)):
        print(f"{what} ({samples} samples): median {statistics.median(times):.3f} s, min {min(times):.3f} s, "
              f"max {max(times):.3f} s over {repeat} runs")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--samples", type=int, default=20000)
    p.add_argument("--repeat", type=int, default=5)
    a = p.parse_args()
    run(a.samples, a.repeat)
