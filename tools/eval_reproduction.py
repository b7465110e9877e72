"""Evaluation: do the simulator's demonstrations hinge on rounding?

For each simulator seed, the set is simulated once as it is and again with every command
perturbed by ``--relative`` of its size (SimulatorConfig.round_off_probe, several probe seeds),
far more than another CPU's or BLAS kernel's rounding changes; each probed set is compared with
the unprobed one by pbd.sim.reproduction (1 um, 1 urad, 1e-4 N, 1e-5 N*m; labels and states
exact). With ``--embedded`` the unprobed seed-0 set is also compared with the committed default
(run it under OPENBLAS_CORETYPE=Sandybridge or =Haswell to change the kernel).

    python tools/eval_reproduction.py --seeds 0,1,2 --probes 1,2 --relative 1e-12 [--embedded]
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace

from pbd.pipeline import demo_set, QUIET, simulate
from pbd.sim.reproduction import compare_sets
from pbd.sim.simulator import SimulatorConfig
from pbd.task.geometry import load_default_task


def _set(seed: int, config: SimulatorConfig) -> list:
    return simulate(None, 6, seed, config, min(6, os.cpu_count() or 1), progress=QUIET)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2", help="simulator seeds, comma-separated")
    p.add_argument("--probes", default="1,2", help="probe seeds, comma-separated")
    p.add_argument("--relative", type=float, default=1e-12, help="relative size of the perturbation")
    p.add_argument("--embedded", action="store_true", help="also compare seed 0 with the embedded default")
    a = p.parse_args()
    base = SimulatorConfig()
    print(f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '')!s} perturbation {a.relative:g}")
    for seed in (int(s) for s in a.seeds.split(",")):
        plain = _set(seed, base)
        if a.embedded and seed == 0:
            print(f"seed 0 vs embedded: {compare_sets(plain, demo_set(load_default_task())).describe()}")
        for probe in (int(s) for s in a.probes.split(",")):
            probed = _set(seed, replace(base, round_off_probe=a.relative, probe_seed=probe))
            print(f"seed {seed} probe {probe}: {compare_sets(probed, plain).describe('the unprobed set')}")


if __name__ == "__main__":
    main()
