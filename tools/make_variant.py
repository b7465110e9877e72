"""Write a simulator variant's demonstration set (pbd.sim.variants) to a directory.

    python tools/make_variant.py --list
    python tools/make_variant.py outside --seed 0 --out sets/outside
    pbd validate sets/outside --task sets/outside/task.toml
    pbd fit sets/outside --task sets/outside/task.toml --out m.json

DIR gets demo1.csv/demo1.json ... (pbd.io.demo's writer: true_* columns and the sidecar's truth
geometry are the REAL holder) and task.toml, the holder as the user gives it (its CAD, misplaced
where the variant says so), loadable with pbd.task.geometry.load_task.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from pbd.io.demo import write_demo
from pbd.sim.variants import VARIANTS, variant_set


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name", nargs="?", help="variant name (--list)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="directory to write (created; existing demo files of the same names replaced)")
    p.add_argument("--demos", type=int, default=None, help="number of demonstrations (default: the variant's)")
    p.add_argument("--jobs", type=int, default=None, help="processes (default: one per CPU, at most the demos)")
    p.add_argument("--list", action="store_true", help="list the variants with their descriptions")
    a = p.parse_args(argv)
    if a.list:
        width = max(len(n) for n in VARIANTS)
        for name, v in VARIANTS.items():
            print(f"{name:{width}s}  {v.n_demos} demos: {v.description}")
        return 0
    if not a.name or not a.out:
        p.error("give a variant name and --out DIR (or --list)")
    if a.name not in VARIANTS:
        print(f"make_variant: no variant {a.name!r} (known: {', '.join(VARIANTS)})", file=sys.stderr)
        return 2
    n = a.demos or VARIANTS[a.name].n_demos
    jobs = a.jobs or min(n, os.cpu_count() or 1)
    t0 = time.perf_counter()
    vs = variant_set(a.name, a.seed, n, jobs)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for d in vs.demos:
        write_demo(d, out)
    (out / "task.toml").write_text(vs.task_toml, encoding="utf-8")
    print(f"variant {vs.name} (seed {a.seed}): {len(vs.demos)} demonstrations in {time.perf_counter() - t0:.1f} s "
          f"-> {out}/, task as given -> {out / 'task.toml'}")
    for d in vs.demos:
        print(f"  {d.name}: {d.meta['strategy']}, {len(d.t)} samples at {d.rate_hz:g} Hz, {d.t[-1]:.1f} s, "
              f"ends {d.true_state[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
