"""Regenerate the embedded default demonstrations (pbd/data/demos/).

They are the six demonstrations of `pbd simulate --seed 0` on the embedded reference task;
run this after any change to the simulator, and commit the result:

    python tools/make_default_demos.py
"""

from __future__ import annotations

import os
import shutil
import sys

from pbd.pipeline import default_demos_dir, load_task, simulate, truth_checks

if __name__ == "__main__":
    out = default_demos_dir()
    shutil.rmtree(out, ignore_errors=True)
    demos = simulate(None, 6, 0, None, min(6, os.cpu_count() or 1), out=out)
    ok, lines = truth_checks(load_task(), demos)
    print("\n".join(lines))
    sys.exit(0 if ok else 1)
