"""Acceptance figures of the learning stage, against ground truth.

    python tools/eval_learning.py            # the embedded default (seed 0)
    python tools/eval_learning.py --seed 1   # a fresh set simulated with another seed
    python tools/eval_learning.py --variant outside --seed 0   # a simulator variant (pbd.sim.variants):
                                             # learnt from its task as given, judged by its true holder

Prints: boundary timing of the refined labels, per-sample accuracy of automatic labelling
from a nominal geometry mounted wrong (up to 5 mm, 2 degrees), the regression errors of
identified surfaces, joint vs independent vertex errors, and RMSE against the noise level.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from pbd.cli import demo_set
from pbd.learn.autolabel import auto_label_set, mounted_wrong
from pbd.learn.pipeline import learn
from pbd.learn.segmentation import boundary_errors
from pbd.task.geometry import load_default_task


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", help="a simulator variant of pbd.sim.variants (tools/make_variant.py --list)")
    a = p.parse_args()
    logging.disable(logging.WARNING)
    if a.variant:
        from pbd.sim.variants import variant_set

        vs = variant_set(a.variant, a.seed, jobs=2)
        task, demos = vs.task, vs.demos
    else:
        task = load_default_task()
        demos = demo_set(task, a.seed)
    res = learn(task, demos, "refined")
    seg = res.evaluation["segmentation"]
    raw = np.concatenate([boundary_errors(d.label, d.true_state) for d in demos])
    print(f"seed {a.seed}: label refinement: {100 * seg['within_2_samples']:.1f} % of {seg['boundaries']} "
          f"boundaries within 2 samples (operator labels: {100 * np.mean(raw <= 2):.1f} %); per-sample "
          f"accuracy {100 * seg['sample_accuracy']:.1f} % (operator {100 * seg['operator_sample_accuracy']:.1f} %)")
    nominal = mounted_wrong(task, np.random.default_rng(1000 + a.seed))
    labels, _ = auto_label_set(demos, nominal)
    acc = np.mean(np.concatenate([np.array(labels[d.name]) == np.array(d.true_state) for d in demos]))
    print(f"seed {a.seed}: automatic labelling from a holder mounted wrong: {100 * acc:.1f} % of samples right")
    ev = res.evaluation["surfaces"]
    ident = [k for k, f in res.fits.items() if f.identified]
    multi = [k for k in ident if len(res.fits[k].demos) >= 2]
    for k in ident:
        e = ev[k]
        print(f"  identified {k:22s} demos {len(res.fits[k].demos)}: vertex {1e3 * e['vertex_error']:.2f} mm, "
              f"normal {np.rad2deg(e['normal_error']):.2f} deg, offset {1e3 * e['offset_error']:.2f} mm")
    worst = max((ev[k]["vertex_error"] for k in ident), default=float("nan"))
    print(f"seed {a.seed}: {len(ident)} of {len(res.fits)} surfaces identified ({len(multi)} visited by >= 2 "
          f"demonstrations); largest vertex error among identified {1e3 * worst:.2f} mm")
    jv = np.array([e["vertex_error"] for e in ev.values()])
    iv = np.array([e["independent"]["vertex_error"] for e in ev.values()])
    poor = [k for k in ev if not res.independent[k].identified and res.fits[k].n_points >= 20]
    print(f"seed {a.seed}: median vertex error joint {1e3 * np.median(jv):.2f} mm vs independent "
          f"{1e3 * np.median(iv):.2f} mm; on {len(poor)} poorly identified (independently): joint "
          f"{1e3 * np.median([ev[k]['vertex_error'] for k in poor]):.2f} mm vs independent "
          f"{1e3 * np.median([ev[k]['independent']['vertex_error'] for k in poor]):.2f} mm")
    rmse = [f.rmse for f in res.fits.values() if f.n_points >= 20]
    print(f"seed {a.seed}: RMSE of fitted surfaces {1e3 * min(rmse):.3f} .. {1e3 * max(rmse):.3f} mm "
          f"(1.5 x 0.5 mm tracker noise = 0.75 mm)")


if __name__ == "__main__":
    main()
