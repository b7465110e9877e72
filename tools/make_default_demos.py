"""Regenerate the embedded default demonstrations (pbd/data/demos/).

They are the six demonstrations of `pbd simulate --seed 0` on the embedded reference task;
run this after any change to the simulator, and commit the result:

    python tools/make_default_demos.py
"""

from __future__ import annotations

import shutil
import sys

from pbd.cli import default_demos_dir, main

if __name__ == "__main__":
    out = default_demos_dir()
    shutil.rmtree(out, ignore_errors=True)
    sys.exit(main(["simulate", "--demos", "6", "--seed", "0", "--out", str(out), "--check"]))
