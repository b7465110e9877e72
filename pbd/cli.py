"""The ``pbd`` command line: parsing, the chain's stages (pbd.pipeline), their results as
lines of text. Exit codes (pbd.exits): 0 success, 1 a stage failed, 2 bad input (a bad file,
option or config), 130 an interrupt (Ctrl-C), 143 SIGTERM. Errors are one line on stderr;
``--debug`` adds the traceback for developers."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from functools import partial
from pathlib import Path

# One BLAS thread unless the user says otherwise (before numpy loads OpenBLAS): the matrices are
# small, and OpenBLAS's spinning workers doubled pbd fit's wall time on a shared 2-core host.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pbd import pipeline  # noqa: E402
from pbd.errors import InputError  # noqa: E402
from pbd.exits import MotionStopped, one_line, terminate_as_interrupt  # noqa: E402
from pbd.verify import command as verify_command  # noqa: E402

EXAMPLES = {
    "simulate": "example:\n  pbd simulate --task config/tasks/spindle.toml --demos 6 --seed 0 --out demos/",
    "validate": "examples:\n  pbd validate demos/\n  pbd validate demos/demo1.csv --task config/tasks/spindle.toml",
    "fit": "examples:\n  pbd fit demos/ --out model.json --report model.md\n"
           "  pbd fit demos/demo1.csv demos/demo2.csv --out model.json --segmentation auto",
    "denoise": "example:\n  pbd denoise demos/ --model model.json --out plan.json",
    "retarget": "examples:\n  pbd retarget plan.json --robot config/robots/ur5.toml --out ur5.csv   # another arm than the Panda\n"
                "  pbd retarget plan.json --out traj.csv --reduced-speed --rate 1000",
    "execute": "examples:\n  pbd execute ur5.csv --drives config/drives/ur5_cia402.toml --log run-log/   # virtual drives\n"
               "  pbd execute traj.csv --bus socketcan --channel can0 --drives config/drives/panda_cia402.toml --approach",
    "export": "examples:\n  pbd export pbd-run/trajectory.csv --bag run.mcap --plan pbd-run/plan.json --log pbd-run/execute/\n"
              "  pbd export traj.csv --bag run-bag   # a rosbag2 directory (metadata.yaml + run-bag.mcap)",
    "drives": "examples:\n  pbd drives status --drives config/drives/panda_mit.toml\n"
              "  pbd drives status --bus socketcan --channel can0 --drives config/drives/panda_cia402.toml",
    "teach": "examples:\n  pbd teach --from tracker export.csv --length-unit mm --angle-unit deg --out demos/ --name demo7\n"
             "  pbd teach --from robot --drives my_arm.toml --bus socketcan --channel can0 --out demos/ --name demo8\n"
             "  pbd teach --from robot --follow demos/demo1.csv --out taught/   # dry run: virtual drives moved along demo1",
    "preview": "examples:\n  pbd preview traj.csv --html preview.html   # a self-contained page, works offline\n"
               "  pbd preview traj.csv                     # a live meshcat server: open the printed URL",
    "report": "example:\n  pbd report pbd-run/      # pbd-run/report/report.html and report.md",
    "verify": verify_command.EXAMPLES,
    "run": "example:\n  pbd run            # the whole chain on the embedded default, files under ./pbd-run/",
}


_say = partial(print, flush=True)  # a line on stdout
# a stage's summary lines on stdout, each item done on stderr
SAY = pipeline.Progress(step=_say, item=lambda i, n, what: print(f"  [{i}/{n}] {what}", file=sys.stderr, flush=True))


def _rejected(bad: list[str], exit_code: int = 2) -> int:
    if bad:
        print(*bad, sep="\n", file=sys.stderr)
    return exit_code


def _task_and_report(args):
    """The task and the report path."""
    report = Path(args.report) if args.report else Path(args.out).with_suffix(".md")
    return pipeline.load_task(args.task), report


def cmd_simulate(args) -> int:
    cfg = pipeline.simulator_config(args.rate, args.drift, args.outliers)
    task = pipeline.load_task(args.task)
    if args.demos < 1:
        raise InputError(f"--demos must be at least 1, got {args.demos}")
    t0 = time.perf_counter()
    demos = pipeline.simulate(args.task, args.demos, args.seed, cfg, args.jobs or min(args.demos, os.cpu_count() or 1),
                              SAY, args.out)
    _say(f"simulated {len(demos)} demonstrations of '{task.name}' (seed {args.seed}) in "
         f"{time.perf_counter() - t0:.1f} s -> {args.out}/")
    _say("\n".join(f"  {d.name}: {d.meta['strategy']}, {len(d.t)} samples, {d.t[-1]:.1f} s" for d in demos))
    if args.check:
        ok, lines = pipeline.truth_checks(task, demos)
        _say("\n".join(lines))
        return 0 if ok else 1
    return 0


def cmd_validate(args) -> int:
    good, bad = pipeline.validate_paths(args.paths, pipeline.load_task(args.task))
    for d in good:
        _say(f"ok  {d.name}: {len(d.t)} samples, {d.t[-1] - d.t[0]:.2f} s at {d.rate_hz:g} Hz, "
             f"{len({s for s in (d.label or []) if s})} labelled states")
    if bad:
        _rejected(bad)
        _say(f"{len(bad)} of {len(good) + len(bad)} files rejected")
        return 2
    return 0


def cmd_fit(args) -> int:
    from pbd.learn.report import terminal_table

    task, report = _task_and_report(args)
    t0 = time.perf_counter()
    # the files are read (RejectedDemos if any is refused) on the other core while the fitting loads
    res = pipeline.fit(task, args.demos, args.segmentation, not args.independent, args.drift, args.out, report, SAY)
    _say(terminal_table(res))
    unidentified = [f.contact.label for f in res.fits.values() if not f.identified]
    _say(f"fitted {len(res.fits)} primitive C-surfaces from {len(res.labels)} demonstrations in "
         f"{time.perf_counter() - t0:.1f} s; {len(unidentified)} not identified (later stages fall back to "
         f"the demonstrated path there)")
    _say(f"model -> {args.out}; report -> {report}")
    return 0


def cmd_denoise(args) -> int:
    task, report = _task_and_report(args)
    t0 = time.perf_counter()
    # the files are read (RejectedDemos if any is refused) on the other core while the planner loads
    plan = pipeline.denoise(task, args.demos, Path(args.model), Path(args.out), report, args.config)
    from pbd.plan.report import summary_lines  # loaded by the denoising

    _say("\n".join(summary_lines(task, plan)))
    refused = f" ({len(plan.refused)} refused: label contradicted by the data)" if plan.refused else ""
    _say(f"denoised {len(plan.segments)} segments{refused} in {time.perf_counter() - t0:.1f} s -> {args.out}; "
         f"report (with baselines) -> {report}")
    return 0


def cmd_retarget(args) -> int:
    task = pipeline.load_task(args.task)
    cfg = pipeline.robot_config(args.robot, args.rate, args.speed_factor)
    out = Path(args.out)
    report = Path(args.report) if args.report else out.with_suffix(".md")
    t0 = time.perf_counter()
    res = pipeline.retarget(task, Path(args.plan), cfg, out, args.reduced_speed, report)
    _say("\n".join(res.report.lines()))
    _say(f"retargeted in {time.perf_counter() - t0:.1f} s -> {out.with_suffix('.csv')} (+ .json), report {report}")
    return 0


def _drives(args):
    return pipeline.drives_config(args.drives, args.bus, args.channel)


def cmd_execute(args) -> int:
    cfg = _drives(args)
    log_dir = Path(args.log) if args.log else None
    try:
        run = pipeline.execute(Path(args.trajectory), cfg, log_dir, args.approach, SAY)
    except MotionStopped as exc:
        _say("\n".join(pipeline.execution_lines(exc.run, cfg, log_dir)))
        raise
    _say("\n".join(pipeline.execution_lines(run, cfg, log_dir)))
    return 0 if pipeline.completed(run.result.stop) else 1


def cmd_export(args) -> int:
    _say("\n".join(pipeline.export(args.trajectory, args.bag, plan=args.plan, log=args.log).lines()))
    return 0


def cmd_drives(args) -> int:
    cfg = _drives(args)
    st, status = pipeline.drives_status(cfg)
    _say("\n".join(pipeline.status_lines(cfg, st, status)))
    return 0 if not st.faults else 1


def cmd_teach(args) -> int:
    """A recording never replaces another. A session that Ctrl-C, a drive fault or a lost bus
    ended keeps what it recorded, says so in one line and exits 130 (interrupt) or 1."""
    task, ended = pipeline.load_task(args.task), None
    if args.source == "robot":
        rec = pipeline.teach_from_robot(task, _drives(args), args.robot, args.rate, args.duration, args.name,
                                        args.follow, SAY)
        demo, ended = rec.demo, rec.ended
    elif args.export:
        demo = pipeline.teach_from_tracker(task, args.export, args.mapping, args.name, time_unit=args.time_unit,
                                           length_unit=args.length_unit, angle_unit=args.angle_unit)
    else:
        raise InputError("--from tracker needs the export file: pbd teach --from tracker EXPORT.csv ...")
    csv_path, again = pipeline.save_recording(demo, args.out, task)
    if csv_path.stem != demo.name:
        _say(f"{args.out} already holds a recording named {demo.name}: this one is {csv_path.stem}")
    labelled = sum(bool(x) for x in (again.label or []))
    _say(f"recorded {len(again)} samples over {again.t[-1]:.2f} s ({again.rate_hz:.0f} Hz, source {again.source}), "
         f"{labelled} labelled -> {csv_path}")
    if ended is not None:
        raise pipeline.session_ended(ended, again, csv_path)
    return 0


def cmd_preview(args) -> int:
    html = Path(args.html) if args.html else None
    vis, frames = pipeline.preview(pipeline.load_task(args.task), Path(args.trajectory), html,
                                   Path(args.plan) if args.plan else None, args.robot)
    if html is not None:
        _say(f"preview: {frames} animation frames -> {html} (self-contained, works offline)")
        return 0
    _say(f"preview: {frames} animation frames at {vis.url()} (Ctrl-C to stop the server)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return 0


def cmd_report(args) -> int:
    page, md = pipeline.report(Path(args.run), pipeline.load_task(args.task), args.out)
    _say(f"report: {page} (and {md})")
    return 0


def cmd_run(args) -> int:
    t0 = time.perf_counter()
    res = pipeline.run(args.out, SAY)
    _say("\n".join(res.lines(time.perf_counter() - t0)))
    return 0 if res.ok else 1


def _shared_options() -> dict[str, argparse.ArgumentParser]:
    """Options several subcommands take (argparse parents): --task; --drives, --bus, --channel."""
    task = argparse.ArgumentParser(add_help=False)
    task.add_argument("--task", help="task TOML (default: the embedded reference task)")
    drives = argparse.ArgumentParser(add_help=False)
    drives.add_argument("--drives", help="drives TOML (default: the embedded config/drives/panda_cia402.toml)")
    drives.add_argument("--bus", help="python-can interface (default from the drives config): virtual "
                                      "(simulated drives) or socketcan, ...")
    drives.add_argument("--channel", help="bus channel, e.g. can0 (default from the drives config)")
    return {"task": task, "drives": drives}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbd", description="Programming by demonstration for the spindle assembly.")
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = p.add_subparsers(dest="command", required=True)
    shared = _shared_options()
    def command(name: str, func, help: str, *parents: str) -> argparse.ArgumentParser:
        c = sub.add_parser(name, help=help, epilog=EXAMPLES[name], parents=[shared[k] for k in parents],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        c.set_defaults(func=func)
        return c

    s = command("simulate", cmd_simulate, "simulate demonstrations with ground truth", "task")
    s.add_argument("--demos", type=int, default=6, help="number of demonstrations (default 6)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--rate", type=float, default=120.0, help="sample rate [Hz] (default 120)")
    s.add_argument("--drift", type=float, default=0.0, help="tracker drift over a demonstration [m] (default 0)")
    s.add_argument("--outliers", type=float, default=0.0, help="fraction of tracker outliers (default 0)")
    s.add_argument("--jobs", type=int, default=0, help="parallel processes (default: one per core)")
    s.add_argument("--check", action="store_true", help="also print the ground-truth checks")
    v = command("validate", cmd_validate, "check demonstration files against the format", "task")
    v.add_argument("paths", nargs="+", help="demonstration files (.csv/.json/stem) or directories")
    f = command("fit", cmd_fit, "learn the C-surfaces from demonstrations", "task")
    f.add_argument("demos", nargs="+", help="demonstration files or directories")
    f.add_argument("--out", required=True, help="model file to write (pbd-model/1 JSON)")
    f.add_argument("--segmentation", choices=["refined", "labels", "auto"], default="refined", help="refined: operator "
                   "labels moved to the force signal (default); labels: as given; auto: no labels, nominal geometry and force")
    f.add_argument("--independent", action="store_true", help="report independent per-surface fits, not the joint fit")
    f.add_argument("--drift", action="store_true", help="estimate each recording's slow tracker drift from its contacts "
                   "and fit without it (pbd denoise then estimates it again against the model and takes it out); see the README's limits")
    f.add_argument("--report", help="Markdown report (default: next to --out, .md)")
    d = command("denoise", cmd_denoise, "remove the teacher's noise: a plan in C-space", "task")
    d.add_argument("demos", nargs="+", help="demonstration files or directories")
    d.add_argument("--model", required=True, help="C-space model from pbd fit (pbd-model/1)")
    d.add_argument("--out", required=True, help="plan file to write (pbd-plan/1 JSON)")
    d.add_argument("--report", help="Markdown report with the baselines (default: next to --out, .md)")
    d.add_argument("--config", help="TOML with a [denoise] table overriding the paper's parameters "
                                    "(see config/denoise/paper.toml)")
    rt = command("retarget", cmd_retarget, "map a C-space plan onto the robot: IK, checks, timing", "task")
    rt.add_argument("plan", help="plan from pbd denoise (pbd-plan/1)")
    rt.add_argument("--robot", help="robot TOML (default: the embedded config/robots/panda.toml)")
    rt.add_argument("--out", required=True, help="trajectory to write (pbd-trajectory/1: .csv + .json)")
    rt.add_argument("--rate", type=float, help="control rate [Hz] (default from the robot config, 500)")
    rt.add_argument("--speed-factor", type=float, help="scale of the URDF velocity limits, (0, 1]")
    rt.add_argument("--reduced-speed", action="store_true",
                    help="limit the TCP to the reduced speed (0.25 m/s) everywhere, not only in contact")
    rt.add_argument("--report", help="Markdown report (default: next to --out, .md)")
    ex = command("execute", cmd_execute, "stream a trajectory to the joint drives over CAN", "drives")
    ex.add_argument("trajectory", help="trajectory from pbd retarget (pbd-trajectory/1)")
    ex.add_argument("--log", help="directory for bus.log (candump), joints.csv and summary.json")
    ex.add_argument("--approach", action="store_true",
                    help="if the arm is not at the first point, move there first, slowly (else: refuse)")
    xp = command("export", cmd_export, "a run as a ROS 2 bag (MCAP): for ros2 bag play, Foxglove, PlotJuggler")
    xp.add_argument("trajectory", help="trajectory from pbd retarget (pbd-trajectory/1)")
    xp.add_argument("--bag", required=True, help="bag to write: NAME.mcap (one file) or a directory name; never replaced")
    xp.add_argument("--plan", help="plan (pbd-plan/1): its command and segments' paths as task-frame paths")
    xp.add_argument("--log", help="execution log directory (pbd execute --log): measured joints, stop reason, figures")
    dr = command("drives", cmd_drives, "scan the drives: state, position, faults", "drives")
    dr.add_argument("action", choices=["status"])
    te = command("teach", cmd_teach, "record a demonstration: from a tracker export or from the robot", "task", "drives")
    te.add_argument("--from", dest="source", choices=["tracker", "robot"], required=True)
    te.add_argument("export", nargs="?", help="the tracker's CSV export (--from tracker)")
    te.add_argument("--out", required=True, help="directory for NAME.csv + NAME.json (a recording already "
                                                 "there is never replaced: the new one gets the next free name)")
    te.add_argument("--name", help="demonstration name (default: the export's stem, or 'taught')")
    te.add_argument("--mapping", help="tracker: TOML with a [tracker] table (column names, units)")
    te.add_argument("--time-unit", choices=["s", "ms", "us"], help="tracker: unit of the time column")
    te.add_argument("--length-unit", choices=["m", "mm"], help="tracker: unit of the positions")
    te.add_argument("--angle-unit", choices=["rad", "deg"], help="tracker: unit of the angle")
    te.add_argument("--robot", help="robot: robot TOML (default: the embedded panda.toml)")
    te.add_argument("--rate", type=float, default=200.0, help="robot: joints read at this rate [Hz] (100-2000)")
    te.add_argument("--duration", type=float, help="robot: stop after this many seconds")
    te.add_argument("--follow", help="robot, virtual bus: move the virtual drives along this demonstration "
                                     "(and type its labels), a dry run of teaching")
    pv = command("preview", cmd_preview, "look before the motion: the robot, holder and spindle animated in meshcat",
                 "task")
    pv.add_argument("trajectory", help="trajectory from pbd retarget (pbd-trajectory/1)")
    pv.add_argument("--html", help="write a self-contained HTML page instead of serving")
    pv.add_argument("--plan", help="plan whose demonstrated and derived paths are drawn (default: the trajectory's)")
    pv.add_argument("--robot", help="robot TOML (default: the trajectory's, else the embedded panda.toml)")
    rp = command("report", cmd_report, "one HTML page (and Markdown) over a run: tables and pictures", "task")
    rp.add_argument("run", nargs="?", default="pbd-run", help="run directory (default ./pbd-run)")
    rp.add_argument("--out", help="output directory (default RUN/report)")
    verify_command.add_arguments(command("verify", partial(verify_command.run, say=_say), "does the arm assemble "
                                         "it? closed loop in simulation, under holder placement error", "task"))
    r = command("run", cmd_run, "the whole chain on the embedded default")
    r.add_argument("--out", default="pbd-run", help="working directory (default ./pbd-run)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run a command: its exit code; a PbdError is one line on stderr and its exit_code, an
    interrupt (Ctrl-C) anywhere one line and 130, SIGTERM one line and 143."""
    with terminate_as_interrupt():
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt as exc:
        print(f"pbd: {one_line(exc)[0]}", file=sys.stderr)
        return one_line(exc)[1]
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except pipeline.RejectedDemos as exc:  # one line per file, as pbd validate gives them
        return _rejected(exc.lines, exc.exit_code)
    except KeyboardInterrupt as exc:
        text, code = one_line(exc)
    except Exception as exc:  # a PbdError is one line; an unexpected failure too, not a traceback
        if args.debug:
            raise
        text, code = one_line(exc)
    print(f"pbd {args.command}: {text}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
