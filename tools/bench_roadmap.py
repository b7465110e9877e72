"""Benchmark: roadmap construction time against the number of likely-free points
(1e2 .. 1e4 per region). Prints the time and time / (N log N), which should stay flat or
fall if construction is no worse than N log N.

    python tools/bench_roadmap.py
"""

from __future__ import annotations

import time

import numpy as np

from pbd.plan.csurface import CSurface
from pbd.plan.roadmap import Boundary, RoadmapSettings, build_roadmap
from pbd.sim.features import task_features
from pbd.task.contacts import parse_formation
from pbd.task.geometry import load_default_task


def main() -> None:
    task = load_default_task()
    y0 = task_features(task).q_assembled[0]
    (c,) = tuple(parse_formation("body.v0/bottom.e4", task))
    surf = CSurface(task, (c,), (c.truth_params(task),))
    ys = np.r_[np.linspace(y0, y0 - 0.004, 60), np.linspace(y0 - 0.004, y0 + 0.003, 90)]
    q, _ = surf.project(np.column_stack([ys, np.full_like(ys, 0.25), np.full_like(ys, 0.3), np.zeros_like(ys)]))
    corner = tuple(sorted(parse_formation("body.v0/bottom.e4+body.v0/bottom.e5", task)))
    bsurf = CSurface(task, corner, tuple(x.truth_params(task) for x in corner))
    near = q[55] + np.column_stack([np.full(40, -0.003), np.zeros(40), np.linspace(-0.1, 0.1, 40), np.zeros(40)])
    b, _ = bsurf.project(near)
    print(f"{'samples':>8s} {'free pts':>8s} {'edges':>8s} {'build [s]':>9s} {'us / (N log N)':>15s}")
    for n in (700, 2000, 7000, 20000, 70000):  # about 1e2 .. 1e4 of them are kept as likely-free
        t0 = time.perf_counter()
        rm = build_roadmap(task, surf, [q], [Boundary("corner", bsurf, [b])], {"body.v0/bottom.e5": 1e-4},
                           RoadmapSettings(samples=n), np.random.default_rng(0))
        dt = time.perf_counter() - t0
        nf = max(rm.info["n_free"], 2)
        print(f"{n:8d} {rm.info['n_free']:8d} {rm.info['n_edges']:8d} {dt:9.3f} {1e6 * dt / (nf * np.log(nf)):15.2f}")


if __name__ == "__main__":
    main()
