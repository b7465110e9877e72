"""Shared parts of tools/bench_fit.py and tools/bench_denoise.py: a demonstration set to time
(the embedded default, or a simulator variant written to disk by tools/make_variant.py),
warm timings (the command's main() in this process, imports already paid) and cold timings
(a fresh `pbd` process per run, wall time, interpreter start-up and imports included: what
a user waits for). Times in seconds; per-sample figures in milliseconds per 1000 samples.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pbd.pipeline import default_demos_dir

TOOLS = Path(__file__).resolve().parent


@dataclass(frozen=True)
class DemoSet:
    """A set of demonstrations on disk: its name, directory, task file (None: the embedded
    reference task), total samples and labelled segments."""

    name: str
    path: Path
    task: Path | None
    samples: int
    segments: int

    def task_args(self) -> list[str]:
        return ["--task", str(self.task)] if self.task else []


def describe(name: str, path: Path, task: Path | None) -> DemoSet:
    """Count a set's samples and labelled segments (pbd's own reader and segmentation of the labels)."""
    from pbd.io.demo import find_demos, read_demo
    from pbd.learn.datasets import segments_of
    from pbd.task.geometry import load_default_task, load_task

    geo = load_task(task) if task else load_default_task()
    demos = [read_demo(p, geo) for p in find_demos([str(path)])]
    segs = sum(len(segments_of(d.name, list(d.label))) for d in demos if d.label is not None)
    return DemoSet(name, path, task, sum(len(d.t) for d in demos), segs)


def default_set() -> DemoSet:
    return describe("default (6 embedded demonstrations)", default_demos_dir(), None)


def variant_set_on_disk(name: str, seed: int, out: Path) -> DemoSet:
    """Write variant ``name`` for ``seed`` with tools/make_variant.py into out/ (demonstrations
    and out/task.toml) and describe it."""
    subprocess.run([sys.executable, str(TOOLS / "make_variant.py"), name, "--seed", str(seed), "--out", str(out)],
                   check=True, capture_output=True)
    return describe(f"variant {name} (seed {seed})", out, out / "task.toml")


def pbd_command() -> list[str]:
    """The installed `pbd` entry point beside this interpreter (else `python -m pbd.cli`)."""
    exe = Path(sys.executable).parent / "pbd"
    found = str(exe) if exe.exists() else shutil.which("pbd")
    return [found] if found else [sys.executable, "-m", "pbd.cli"]


def cold(argv: list[str], repeat: int) -> list[float]:
    """Wall times [s] of `pbd ARGV` in a fresh process each run."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(pbd_command() + argv, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return times


def installed_main() -> Callable[[list[str]], int]:
    """The installed `pbd` command's function (pyproject's console script, found by name), to
    run it in this process as the shell would run it."""
    from importlib.metadata import entry_points

    (script,) = entry_points(group="console_scripts", name="pbd")
    return script.load()


def warm(argv: list[str], repeat: int) -> list[float]:
    """Wall times [s] of `pbd ARGV` run in this process (the installed command's function,
    installed_main; imports paid by a first, untimed run)."""
    main = installed_main()
    logging.disable(logging.WARNING)
    times = []
    for i in range(repeat + 1):  # run 0 untimed: imports, caches
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            t0 = time.perf_counter()
            rc = main(argv)
            dt = time.perf_counter() - t0
        if rc != 0:
            raise SystemExit(f"pbd {' '.join(argv)} exited {rc}")
        if i:
            times.append(dt)
    return times


def line(what: str, times: list[float], demo_set: DemoSet) -> str:
    """One result line: median and spread, and the median per 1000 samples and per segment."""
    med = statistics.median(times)
    return (f"{what}: median {med:.2f} s (min {min(times):.2f}, max {max(times):.2f}, {len(times)} runs); "
            f"{1e6 * med / max(demo_set.samples, 1):.1f} ms per 1000 samples ({demo_set.samples} samples), "
            f"{1e3 * med / max(demo_set.segments, 1):.0f} ms per segment ({demo_set.segments} segments)")


def header(demo_set: DemoSet) -> str:
    where = f"--task {demo_set.task}" if demo_set.task else "embedded task"
    return f"== {demo_set.name}: {demo_set.path} ({where})"


def arguments() -> argparse.Namespace:
    """The benchmarks' options: --repeat, --variant NAME, --seed S, --no-variant."""
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--variant", default="outside", help="simulator variant (pbd.sim.variants) timed beside the default")
    p.add_argument("--seed", type=int, default=0, help="the variant's seed")
    p.add_argument("--no-variant", action="store_true", help="time the default set only")
    a = p.parse_args()
    a.variant = None if a.no_variant else a.variant
    return a


def run_sets(bench_set: Callable, args: argparse.Namespace, **default_options) -> None:
    """bench_set(demo_set, repeat, workdir, **options) on the default set (with
    default_options), then on the variant of ``args`` unless there is none."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bench_set(default_set(), args.repeat, tmp, **default_options)
        if args.variant:
            bench_set(variant_set_on_disk(args.variant, args.seed, tmp / args.variant), args.repeat, tmp)
