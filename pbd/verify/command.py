"""The ``pbd verify`` subcommand: its options and what it prints (pbd.cli registers it).

Exit codes: 0 when the command's (or the measured motion's) success rate is at least
``--min-success`` (default 1: every trial seated), 1 when it is not, 2 for bad input.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from pbd.errors import InputError

EXAMPLES = ("examples:\n  pbd verify pbd-run/trajectory.csv --demos pbd-run/demos/   # the true holder, 1 trial\n"
            "  pbd verify traj.csv --demos demos/ --holder-error 1,0.5 --trials 100 --min-success 0.8\n"
            "  pbd verify traj.csv --model model.json --log run-log/   # the measured joints, the model's holder")


def add_arguments(c: argparse.ArgumentParser) -> None:
    """The subcommand's own options."""
    c.add_argument("trajectory", help="trajectory from pbd retarget (pbd-trajectory/1)")
    c.add_argument("--plan", help="plan (pbd-plan/1): goal and via points (default: the trajectory's source plan)")
    c.add_argument("--demos", nargs="+", help="demonstrations: the true holder if they carry it, and the teacher baseline")
    c.add_argument("--model", help="model from pbd fit: its holder fit when the truth is not known")
    c.add_argument("--log", help="execution log directory (pbd execute --log): verify the measured joints")
    c.add_argument("--robot", help="robot TOML (default: the trajectory's): its [compliance]")
    c.add_argument("--holder-error", metavar="MM,DEG", help="placement error of the holder, e.g. 1,0.5")
    c.add_argument("--distribution", choices=["uniform", "gaussian"], default="uniform",
                   help="of the placement error: uniform within +-MM, +-DEG, or Gaussian with those sigmas")
    c.add_argument("--trials", type=int, default=100, help="trials with --holder-error (default 100)")
    c.add_argument("--seed", type=int, default=0, help="seed of the placement draws (default 0)")
    c.add_argument("--rate", type=float, default=100.0, help="sample rate of the verification [Hz] (default 100)")
    c.add_argument("--jobs", type=int, default=0, help="parallel processes (default: up to 4, one per core)")
    c.add_argument("--curve", type=int, default=0, metavar="LEVELS",
                   help="also the success curve over 0-3 mm / 0-1.5 deg in LEVELS steps, --trials at each")
    c.add_argument("--no-baselines", action="store_true", help="verify the trajectory only")
    c.add_argument("--min-success", type=float, default=1.0, help="success rate for exit code 0 (default 1)")
    c.add_argument("--out", help="verify.json to write (pbd-verify/1)")


def settings_from(args):
    """VerifySettings from the parsed options; InputError (exit 2) for a value out of range."""
    from pbd.verify.campaign import default_jobs
    from pbd.verify.holder import parse_holder_error
    from pbd.verify.stage import VerifySettings

    if args.trials < 1:
        raise InputError(f"--trials {args.trials}: at least one trial")
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise InputError(f"--rate {args.rate}: must be a finite number > 0 Hz")
    if args.seed < 0 or args.jobs < 0:
        raise InputError(f"--seed {args.seed} / --jobs {args.jobs}: must be >= 0")
    if not 0.0 <= args.min_success <= 1.0:
        raise InputError(f"--min-success {args.min_success}: a fraction in [0, 1]")
    if args.curve < 0 or args.curve == 1:
        raise InputError(f"--curve {args.curve}: 0 (none) or at least 2 levels")
    error = parse_holder_error(args.holder_error, args.distribution) if args.holder_error else None
    return VerifySettings(trials=args.trials, error=error, seed=args.seed, rate_hz=args.rate,
                          jobs=args.jobs or default_jobs(), baselines=not args.no_baselines,
                          curve_levels=args.curve, curve_trials=args.trials)


def run(args, say) -> int:
    """pbd verify: the lines of the verification, and the exit code of its verdict."""
    from pbd import pipeline

    settings = settings_from(args)
    task = pipeline.load_task(args.task)
    demos = pipeline.load_demos(args.demos, task) if args.demos else None
    out = Path(args.out) if args.out else None
    v = pipeline.verify(task, Path(args.trajectory), args.plan, demos, args.model, args.log, args.robot, settings, out)
    for line in v.lines():
        say(line)
    if out is not None:
        say(f"-> {out}")
    return 0 if v.command.success_rate >= args.min_success else 1
