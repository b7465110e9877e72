"""Slow tracker drift: learning and denoising with and without its estimation (ground truth).

    python tools/eval_drift.py                      # seed 0, a 2 mm drift
    python tools/eval_drift.py --seed 1 --drift 0.002

Simulates six demonstrations whose tracker drifts (``pbd simulate --drift``), then for
``pbd fit`` without and with ``--drift``: how many derived segments stay out of the true
supports (0.5 mm) and on their true C-surfaces (1.5 mm), and how deep the command goes.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from pbd.pipeline import QUIET, simulate
from pbd.learn.drift import DriftSettings
from pbd.learn.evaluation import truth_task
from pbd.learn.model import read_model, write_model
from pbd.learn.pipeline import learn
from pbd.plan.planner import denoise
from pbd.sim.simulator import SimulatorConfig
from pbd.task.clearance import clearance
from pbd.task.contacts import parse_formation
from pbd.task.geometry import load_default_task


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drift", type=float, default=0.002, help="random-walk drift reached [m]")
    a = p.parse_args()
    logging.disable(logging.WARNING)
    task = load_default_task()
    cfg = SimulatorConfig()
    cfg = replace(cfg, sensors=replace(cfg.sensors, drift=a.drift))
    demos = simulate(None, 6, a.seed, cfg, 2, progress=QUIET)
    truth = truth_task(task, demos[0])
    for drift in (None, DriftSettings()):
        res = learn(task, demos, "refined", drift=drift)
        with tempfile.TemporaryDirectory() as tmp:  # through the file, as pbd denoise reads it
            model = read_model(write_model(res, Path(tmp) / "model.json"), task)
        plan = denoise(task, model, demos, res.labels)
        free = sum(clearance(truth, s.derived).max_depth.max() <= 5e-4 for s in plan.segments)
        on = sum(max((float(np.abs(c.phi(truth, s.derived)).max()) for c in parse_formation(s.state, truth)),
                     default=0.0) <= 1.5e-3 for s in plan.segments)
        pen = float(clearance(truth, plan.command).max_depth.max())
        largest = max((float(np.abs(o).max()) for o in res.offsets.values()), default=0.0)
        print(f"seed {a.seed}, drift {1e3 * a.drift:.1f} mm, pbd fit {'--drift' if drift else '(as recorded)'}: "
              f"{free}/{len(plan.segments)} derived segments obstacle-free, {on} within 1.5 mm of their true "
              f"C-surfaces; command {1e3 * pen:.2f} mm deep" + (f"; largest estimated drift {1e3 * largest:.2f} mm"
                                                                  if drift else ""))


if __name__ == "__main__":
    main()
