"""The denoising report's obstacle-freeness of many paths at once (pbd.plan.report._free_each)
gives each path the verdict of checking it alone (pbd.plan.verify.check_path)."""

from __future__ import annotations

import numpy as np

from pbd.pipeline import default_demos_dir
from pbd.io.demo import read_demo
from pbd.plan.report import _free, _free_each


def test_many_paths_checked_at_once_get_the_verdicts_of_each_checked_alone(task):
    d = read_demo(default_demos_dir() / "demo1.csv", task)
    rng = np.random.default_rng(5)
    paths = [d.q[a:a + n] for a, n in zip(rng.integers(0, len(d.q) - 200, 12), rng.integers(1, 200, 12))]
    pushed = d.q[400:420].copy()
    pushed[:, 1] -= 0.01  # 10 mm down: into the supports somewhere along it, or not
    paths += [pushed, d.q[:1], np.zeros((0, 4))]
    got = _free_each(paths, task, task)
    assert got == [_free(p, task, task) if len(p) else False for p in paths]
    assert any(got) and not got[-1]  # most demonstrated stretches are free; no points, no verdict of free
