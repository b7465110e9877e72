"""Following error of a trajectory streamed to virtual drives, run after run, on both drive
families: how far the drives are from their setpoints, and on what share of the cycles the
streamer could pair a setpoint with the feedback that answers it (StreamResult.answered).

    pbd run --out /tmp/r
    python tools/eval_following_error.py /tmp/r/trajectory.csv [--runs 5] [--family cia402] [--log]

The virtual drives share this process, in lockstep with the streamer as in a dry run
(drivers.lockstep: every cycle paired, the same figures run after run, however busy the
machine); --timing runs them on the wall clock instead (watchdogs widened as for drives in this
process), and beside a load (e.g. ``../shared/tools/under-load 2 -- ...``) shows what a busy
machine does to the pairing. --log writes the candump and CSV logs as `pbd execute --log` does.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.bus import open_bus
from drivers.config import default_drives_path, load_drives_config
from drivers.execute import execute, prepare
from drivers.virtual import VirtualDrives, in_process_watchdogs
from pbd.io.trajectory import read_trajectory


def one_run(traj, family: str, log: bool, timing: bool = False) -> dict:
    cfg = load_drives_config(default_drives_path(family))
    cfg = replace(cfg, bus=replace(cfg.bus, channel=f"eval-{uuid.uuid4().hex[:8]}"))
    if timing:
        cfg = in_process_watchdogs(cfg)
    start = prepare(traj, cfg)[0][0]
    with tempfile.TemporaryDirectory() as tmp, VirtualDrives(cfg, start, lockstep=not timing) as drives:
        bus = open_bus(cfg.bus)
        try:
            res = execute(traj, cfg, bus=bus, signals=False, log_dir=Path(tmp) / "log" if log else None,
                          lockstep=drives.lockstep).result
        finally:
            bus.shutdown()
    arm = np.arange(len(cfg.joints) - 1)  # the gripper finger is in metres: its own line
    ferr = res.max_following_error()
    window = cfg.limits("following_error_window")
    share = res.answered()[res.lag:].mean(axis=0)
    return {"stop": res.stop_reason, "arm": float(np.nanmax(ferr[arm])),
            "arm_window": float(np.nanmax(ferr[arm] / window[arm])), "finger": float(ferr[-1]),
            "share": float(share.min()), "misses": res.deadline_misses,
            "p99": 1e6 * float(np.percentile(res.lateness, 99))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trajectory", type=Path, help="a trajectory.csv (pbd retarget / pbd run)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--family", choices=["cia402", "mit"], action="append", help="default: both")
    p.add_argument("--log", action="store_true", help="write the execution logs too")
    p.add_argument("--timing", action="store_true", help="the drives on the wall clock, not in lockstep")
    a = p.parse_args(argv)
    traj = read_trajectory(a.trajectory)
    for family in a.family or ["cia402", "mit"]:
        runs = [one_run(traj, family, a.log, a.timing) for _ in range(a.runs)]
        for i, r in enumerate(runs):
            print(f"{family:6s} run {i + 1}: {r['stop']}, max following error {r['arm']:.4f} rad "
                  f"({100 * r['arm_window']:.0f} % of the window), finger {1e3 * r['finger']:.3f} mm, "
                  f"paired on {100 * r['share']:.0f} % of the cycles (least joint), "
                  f"{r['misses']} deadline misses, jitter p99 {r['p99']:.0f} us")
        arm = [r["arm"] for r in runs]
        print(f"{family:6s} over {len(runs)} runs: max following error {max(arm):.4f} rad "
              f"(median {np.median(arm):.4f}), least share paired {100 * min(r['share'] for r in runs):.0f} %, "
              f"{sum(r['stop'] != 'completed' for r in runs)} not completed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
