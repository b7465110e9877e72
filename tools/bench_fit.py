"""Benchmark: `pbd fit` on the six embedded demonstrations and on one simulator variant, warm
(the installed command run in this process, imports paid) and cold (a fresh `pbd fit` process per run,
wall time with interpreter start-up and imports: what a user waits for), with the time per
1000 samples and per segment of each set, so that a set that costs more than its size
explains shows. Also the automatic segmentation (--segmentation auto) warm on the default.

    python tools/bench_fit.py [--repeat 3] [--variant outside] [--seed 0] [--no-variant]

Requirement: cold `pbd fit` + cold `pbd denoise` (tools/bench_denoise.py) on the default set
at most 3 s in total on the project's 2-core machine. Other work on the machine skews wall
times: repeat and take medians.
"""

from __future__ import annotations

from pathlib import Path

from bench_common import arguments, cold, header, line, run_sets, warm


def bench_set(demo_set, repeat: int, out: Path, auto: bool = False) -> None:
    print(header(demo_set), flush=True)
    argv = ["fit", str(demo_set.path), "--out", str(out / "m.json"), *demo_set.task_args()]
    print("  " + line("warm pbd fit", warm(argv, repeat), demo_set), flush=True)
    if auto:
        print("  " + line("warm pbd fit --segmentation auto", warm(argv + ["--segmentation", "auto"], repeat),
                          demo_set), flush=True)
    print("  " + line("cold pbd fit", cold(argv, repeat), demo_set), flush=True)


if __name__ == "__main__":
    run_sets(bench_set, arguments(), auto=True)
