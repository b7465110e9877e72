"""The learning stage's figures, against ground truth.

    python tools/eval_learning.py                          # the embedded default (seed 0)
    python tools/eval_learning.py --seed 1                 # a fresh set simulated with another seed
    python tools/eval_learning.py --variant outside --seed 2   # a variant of pbd.sim.variants
    python tools/eval_learning.py --auto                   # also automatic labelling (slow)

Prints: boundary timing and per-sample accuracy of the refined labels against the operator's;
the holder's placement against its CAD, its error and SD; how many surfaces with data are
within 2 mm / 1 degree / 2 mm of the truth (holder model and the paper's independent fits);
identified surfaces and the largest errors among them (which must stay within 5 mm / 2
degrees); the position error where touched against the SD the fit gives; RMSE.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from pbd.pipeline import demo_set
from pbd.learn.autolabel import auto_label_set, mounted_wrong
from pbd.learn.pipeline import learn
from pbd.learn.report import placement_line, within_tolerance
from pbd.learn.segmentation import boundary_errors
from pbd.task.geometry import load_default_task


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", help="a simulator variant of pbd.sim.variants (tools/make_variant.py --list)")
    p.add_argument("--auto", action="store_true", help="also evaluate automatic labelling (slow)")
    p.add_argument("--drift", action="store_true", help="estimate the tracker's drift and fit without it, as pbd fit --drift")
    a = p.parse_args()
    logging.disable(logging.WARNING)
    if a.variant:
        from pbd.sim.variants import variant_set

        vs = variant_set(a.variant, a.seed, jobs=2)
        task, demos = vs.task, vs.demos
    else:
        task = load_default_task()
        demos = demo_set(task, a.seed)
    from pbd.learn.drift import DriftSettings

    res = learn(task, demos, "refined", drift=DriftSettings() if a.drift else None)
    name = f"{a.variant or 'default'} seed {a.seed}"
    seg = res.evaluation["segmentation"]
    raw = np.concatenate([boundary_errors(d.label, d.true_state) for d in demos])
    print(f"{name}: label refinement: {100 * seg['within_2_samples']:.1f} % of {seg['boundaries']} "
          f"boundaries within 2 samples (operator labels: {100 * np.mean(raw <= 2):.1f} %); per-sample "
          f"accuracy {100 * seg['sample_accuracy']:.1f} % (operator {100 * seg['operator_sample_accuracy']:.1f} %)")
    if a.auto:
        nominal = mounted_wrong(task, np.random.default_rng(1000 + a.seed))
        labels, _ = auto_label_set(demos, nominal)
        acc = np.mean(np.concatenate([np.array(labels[d.name]) == np.array(d.true_state) for d in demos]))
        print(f"{name}: automatic labelling from a holder mounted wrong: {100 * acc:.1f} % of samples right")
    if (line := placement_line(res)) is not None:
        print(f"{name}: {line}")
    ev = res.evaluation["surfaces"]
    touched = [k for k in ev if res.fits[k].n_points]
    within = [k for k in touched if within_tolerance(ev[k])]
    print(f"{name}: {len(within)} of {len(touched)} surfaces with data within 2 mm / 1 deg / 2 mm of the truth "
          f"({100 * len(within) / max(len(touched), 1):.0f} %); independent fits: "
          f"{sum(within_tolerance(ev[k]['independent']) for k in touched)}")
    for k in touched:
        e, f = ev[k], res.fits[k]
        pos = "-" if e["position_error"] is None else f"{1e3 * e['position_error']:.2f}"
        print(f"  {k:24s} n {f.n_points:5d} demos {len(f.demos)}: vertex {1e3 * e['vertex_error']:5.2f} mm, normal "
              f"{np.rad2deg(e['normal_error']):5.2f} deg, offset {1e3 * e['offset_error']:5.2f} mm; position where "
              f"touched {pos} mm (1 SD {1e3 * f.position_se:.2f}); {'identified' if f.identified else f.reason}"
              f"{'' if within_tolerance(e) else '  [beyond 2 mm / 1 deg / 2 mm]'}")
    ident = [k for k in touched if res.fits[k].identified]
    worst_v = max((ev[k]["vertex_error"] for k in ident), default=float("nan"))
    worst_n = max((ev[k]["normal_error"] for k in ident), default=float("nan"))
    beyond = [k for k in ident if ev[k]["vertex_error"] > 5e-3 or ev[k]["normal_error"] > np.deg2rad(2.0)]
    print(f"{name}: {len(ident)} of {len(touched)} identified; largest errors among them {1e3 * worst_v:.2f} mm, "
          f"{np.rad2deg(worst_n):.2f} deg; {len(beyond)} beyond 5 mm / 2 deg")
    ratio = [ev[k]["position_error"] / res.fits[k].position_se for k in touched
             if ev[k]["position_error"] is not None and res.fits[k].position_se > 0]
    if ratio:
        print(f"{name}: position error where touched / its SD: median {np.median(ratio):.1f}, largest "
              f"{max(ratio):.1f}, {sum(r > 3 for r in ratio)} of {len(ratio)} beyond 3")
    jv = np.array([ev[k]["vertex_error"] for k in touched])
    iv = np.array([ev[k]["independent"]["vertex_error"] for k in touched])
    print(f"{name}: median vertex error {res.method} {1e3 * np.median(jv):.2f} mm vs independent "
          f"{1e3 * np.median(iv):.2f} mm")
    rmse = [f.rmse for f in res.fits.values() if f.n_points >= 20]
    print(f"{name}: RMSE of fitted surfaces {1e3 * min(rmse):.3f} .. {1e3 * max(rmse):.3f} mm")


if __name__ == "__main__":
    main()
