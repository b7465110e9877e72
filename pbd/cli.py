"""The ``pbd`` command line.

Exit codes: 0 success, 1 a stage failed, 2 bad input (a bad file, option or config).
Errors are one line on stderr; ``--debug`` adds the traceback for developers.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

# One BLAS thread unless the user says otherwise (set before numpy loads OpenBLAS): the
# commands' matrices are small (at most about 10^4 x 60), and OpenBLAS's worker threads spin
# while they wait, which on a 2-core host shared with other work doubled pbd fit's wall time
# (2.7-4.0 s with one thread, 6.9-7.3 s with the default, the same model to 5e-11 in every
# parameter).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402  (after the thread setting)

from pbd.errors import InputError, PbdError

log = logging.getLogger("pbd")

EXAMPLES = {
    "simulate": "example:\n  pbd simulate --task config/tasks/spindle.toml --demos 6 --seed 0 --out demos/",
    "validate": "examples:\n  pbd validate demos/\n  pbd validate demos/demo1.csv --task config/tasks/spindle.toml",
    "fit": "examples:\n  pbd fit demos/ --out model.json --report model.md\n"
           "  pbd fit demos/demo1.csv demos/demo2.csv --out model.json --segmentation auto",
    "denoise": "example:\n  pbd denoise demos/ --model model.json --out plan.json",
    "retarget": "examples:\n  pbd retarget plan.json --robot config/robots/panda.toml --out traj.csv\n"
                "  pbd retarget plan.json --out traj.csv --reduced-speed --rate 1000",
    "execute": "examples:\n  pbd execute traj.csv --drives config/drives/panda_cia402.toml --log run-log/   # virtual drives\n"
               "  pbd execute traj.csv --bus socketcan --channel can0 --drives config/drives/panda_cia402.toml --approach",
    "drives": "examples:\n  pbd drives status --drives config/drives/panda_mit.toml\n"
              "  pbd drives status --bus socketcan --channel can0 --drives config/drives/panda_cia402.toml",
    "teach": "examples:\n  pbd teach --from tracker export.csv --length-unit mm --angle-unit deg --out demos/ --name demo7\n"
             "  pbd teach --from robot --drives my_arm.toml --bus socketcan --channel can0 --out demos/ --name demo8\n"
             "  pbd teach --from robot --follow demos/demo1.csv --out taught/   # dry run: virtual drives moved along demo1",
    "preview": "examples:\n  pbd preview traj.csv --html preview.html   # a self-contained page, works offline\n"
               "  pbd preview traj.csv                     # a live meshcat server: open the printed URL",
    "report": "example:\n  pbd report pbd-run/      # pbd-run/report/report.html and report.md",
    "run": "example:\n  pbd run            # the whole chain on the embedded default, files under ./pbd-run/",
}


def _say(msg: str = "") -> None:
    print(msg, flush=True)


def _progress(i: int, n: int, what: str) -> None:
    print(f"  [{i}/{n}] {what}", file=sys.stderr, flush=True)


def _task(path: str | None):
    from pbd.task.geometry import load_default_task, load_task

    return load_task(path) if path else load_default_task()


# --- simulate -----------------------------------------------------------------------------------


def _simulate_one(args):
    task_path, index, seed, config = args
    from pbd.sim.simulator import simulate_demo
    from pbd.task.geometry import load_default_task, load_task

    task = load_task(task_path) if task_path else load_default_task()
    return simulate_demo(task, index, seed, config)


def _leave_interrupts_to_the_parent() -> None:
    """A worker ignores Ctrl-C: the terminal sends it to the whole process group, and the parent
    alone reports it (one line, exit code 130) and ends the pool."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def simulate_set(task_path: str | None, demos: int, seed: int, config, jobs: int, progress=_progress):
    """Simulate demonstrations 0..demos-1, in parallel processes when jobs > 1."""
    work = [(task_path, i, seed, config) for i in range(demos)]
    out = []
    if jobs <= 1 or demos == 1:
        for i, w in enumerate(work, 1):
            d = _simulate_one(w)
            progress(i, demos, f"{d.name} ({d.meta['strategy']}): {len(d.t)} samples")
            out.append(d)
        return out
    from concurrent.futures import ProcessPoolExecutor  # only for parallel simulation: not on every command's start

    with ProcessPoolExecutor(max_workers=jobs, initializer=_leave_interrupts_to_the_parent) as pool:
        for i, d in enumerate(pool.map(_simulate_one, work), 1):
            progress(i, demos, f"{d.name} ({d.meta['strategy']}): {len(d.t)} samples")
            out.append(d)
    return out


def demo_set(task, seed: int = 0, demos: int = 6) -> list:
    """The reference task's demonstration set for a seed: the embedded default for seed 0
    (it is `pbd simulate --seed 0`), simulated afresh otherwise (for evaluation tools)."""
    from pbd.io.demo import read_demo
    from pbd.sim.simulator import SimulatorConfig

    if seed == 0 and demos == 6:
        return [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    return simulate_set(None, demos, seed, SimulatorConfig(), min(demos, os.cpu_count() or 1),
                        progress=lambda *a: None)


def _sim_config(args):
    from dataclasses import replace

    from pbd.sim.simulator import SimulatorConfig

    from pbd.io.demo import RATE_RANGE

    if not RATE_RANGE[0] <= args.rate <= RATE_RANGE[1]:  # NaN fails it too
        raise InputError(f"--rate {args.rate:g} Hz is outside the rates trackers and drives produce "
                         f"({RATE_RANGE[0]:g}-{RATE_RANGE[1]:g} Hz); pbd validate would refuse the files")
    cfg = SimulatorConfig(rate_hz=args.rate)
    if args.drift < 0 or not 0 <= args.outliers < 1:
        raise InputError("--drift must be >= 0 m and --outliers in [0, 1)")
    return replace(cfg, sensors=replace(cfg.sensors, drift=args.drift, outlier_rate=args.outliers))


def _print_checks(task, demos) -> bool:
    from pbd.sim.checks import check_set

    res = check_set(task, demos)
    _say("  truth checks (ground truth, for evaluation only):")
    _say(f"    {'demo':8s} {'samples':>7s} {'dur[s]':>6s} {'pen[mm]':>8s} {'assembled':>9s} "
         f"{'agree@1um':>9s} {'agree@tol':>9s} {'max|phi|':>9s} {'noise':>6s}  states")
    ok = True
    for c in res.demos:
        _say(f"    {c.name:8s} {c.samples:7d} {c.duration:6.1f} {c.max_penetration * 1e3:8.4f} "
             f"{'yes' if c.ends_assembled else 'NO':>9s} {c.agreement:9.4f} {c.agreement_task_tol:9.4f} "
             f"{c.max_phi:9.1e} {c.noise_fraction:6.2f}  {len(c.states)}")
        ok &= c.max_penetration <= 2e-4 and c.ends_assembled and c.agreement >= 0.99 and c.max_phi <= 1e-6
    many = res.states_visited_by(3)
    _say(f"    distinct primitive C-surfaces visited: {len(res.surfaces)}")
    _say(f"    contact states visited by >= 3 demonstrations: {len(many)}")
    return ok


def cmd_simulate(args) -> int:
    from pbd.io.demo import write_demo

    cfg = _sim_config(args)
    task = _task(args.task)
    if args.demos < 1:
        raise InputError(f"--demos must be at least 1, got {args.demos}")
    jobs = args.jobs or min(args.demos, os.cpu_count() or 1)
    t0 = time.perf_counter()
    demos = simulate_set(args.task, args.demos, args.seed, cfg, jobs)
    out = Path(args.out)
    for d in demos:
        write_demo(d, out)
    _say(f"simulated {len(demos)} demonstrations of '{task.name}' (seed {args.seed}) in "
         f"{time.perf_counter() - t0:.1f} s -> {out}/")
    for d in demos:
        _say(f"  {d.name}: {d.meta['strategy']}, {len(d.t)} samples, {d.t[-1]:.1f} s")
    if args.check:
        return 0 if _print_checks(task, demos) else 1
    return 0


# --- validate ------------------------------------------------------------------------------------


def validate_paths(paths, task) -> tuple[list, list[str]]:
    """Read every demonstration under paths; returns (good demos, error lines)."""
    from pbd.io.demo import find_demos, read_demo

    good, bad = [], []
    for p in find_demos(paths):
        try:
            good.append(read_demo(p, task))
        except InputError as exc:
            bad.append(str(exc))
    return good, bad


def _print_rejections(bad: list[str]) -> None:
    for line in bad:
        print(line, file=sys.stderr)


def cmd_validate(args) -> int:
    task = _task(args.task)
    good, bad = validate_paths(args.paths, task)
    for d in good:
        labelled = len({s for s in (d.label or []) if s})
        _say(f"ok  {d.name}: {len(d.t)} samples, {d.t[-1] - d.t[0]:.2f} s at {d.rate_hz:g} Hz, "
             f"{labelled} labelled states")
    _print_rejections(bad)
    if bad:
        _say(f"{len(bad)} of {len(good) + len(bad)} files rejected")
        return 2
    return 0


# --- fit -------------------------------------------------------------------------------------------


def fit_demos(task, demos, segmentation: str, joint: bool, out: Path, report: Path | None, drift: bool = False):
    from pbd.io.atomic import write_text
    from pbd.learn.model import write_model
    from pbd.learn.pipeline import learn
    from pbd.learn.report import markdown, terminal_table

    n = len(demos)
    done = []

    def progress(msg):
        if msg.startswith("segmented"):
            done.append(msg)
            _progress(len(done), n, msg)

    from pbd.learn.drift import DriftSettings

    res = learn(task, demos, segmentation, joint, progress=progress, drift=DriftSettings() if drift else None)
    unidentified = [f.contact.label for f in res.fits.values() if not f.identified]
    if unidentified:
        log.warning("%d surfaces not identified (the report says why): %s", len(unidentified), ", ".join(unidentified))
    write_model(res, out)
    if report is not None:
        write_text(report, markdown(res))
    return res, terminal_table(res)


def _demos_and_report(args):
    """The task, the demonstrations named on the command line (None if any is rejected: the
    rejections are printed) and the report path (default: next to --out, .md)."""
    task = _task(args.task)
    demos, bad = validate_paths(args.demos, task)
    _print_rejections(bad)
    report = Path(args.report) if args.report else Path(args.out).with_suffix(".md")
    return task, (None if bad else demos), report


def cmd_fit(args) -> int:
    task, demos, report = _demos_and_report(args)
    if demos is None:
        return 2
    t0 = time.perf_counter()
    res, table = fit_demos(task, demos, args.segmentation, not args.independent, Path(args.out), report,
                           args.drift)
    _say(table)
    unidentified = [f.contact.label for f in res.fits.values() if not f.identified]
    _say(f"fitted {len(res.fits)} primitive C-surfaces from {len(demos)} demonstrations in "
         f"{time.perf_counter() - t0:.1f} s; {len(unidentified)} not identified (later stages fall back to "
         f"the demonstrated path there)")
    _say(f"model -> {args.out}; report -> {report}")
    return 0


# --- denoise ---------------------------------------------------------------------------------------


def denoise_demos(task, demos, model_path: Path, out: Path, report: Path | None = None,
                  config: Path | None = None):
    from pbd.background import Background
    from pbd.io.atomic import write_text
    from pbd.learn.model import read_model
    from pbd.learn.pipeline import segment

    model = read_model(model_path, task)
    # the segmentation (numpy alone) on the other core while this one loads the planner
    # (scipy's interpolation, sparse graphs and k-d trees, networkx)
    with Background(segment, task, demos, model.segmentation) as seg:
        from pbd.plan.planner import denoise, settings_from_toml, write_plan
        from pbd.plan.report import labelled_figures, markdown

        settings = settings_from_toml(config) if config is not None else None
        labels = seg.result()
    # the report's figures that need the demonstrations alone (the oracle's true shortest
    # paths, the raw and Kaiser & Dillmann baselines) on the other core while this one plans
    with Background(labelled_figures, task, demos, labels, parallel=report is not None) as figures:
        plan = denoise(task, model, demos, labels, settings)
        write_plan(plan, out)
        if report is not None:
            write_text(report, markdown(task, plan, demos, figures.result()))
    return plan


def cmd_denoise(args) -> int:
    task, demos, report = _demos_and_report(args)
    if demos is None:
        return 2
    t0 = time.perf_counter()
    plan = denoise_demos(task, demos, Path(args.model), Path(args.out), report,
                         Path(args.config) if args.config else None)
    from pbd.plan.planner import goal_line  # loaded by denoise_demos (after its segmentation has started)
    from pbd.task.clearance import max_penetration
    _say(f"{'demo':6s} {'#':>2s} {'state':60s} {'method':12s} {'demo[mm]':>8s} {'derived[mm]':>11s} {'ratio':>5s}")
    for s in plan.segments:
        ld, lv = task.path_length(s.shown), task.path_length(s.derived)
        _say(f"{s.demo:6s} {s.index:2d} {s.state[:60]:60s} {s.method:12s} {1e3 * ld:8.1f} {1e3 * lv:11.1f} "
             f"{lv / ld if ld > 0 else float('nan'):5.2f}")
    for r in plan.refused:
        _say(f"{r.demo:6s} {r.index:2d} {r.state[:60]:60s} REFUSED: {r.reason}")
    pen = float(max_penetration(task, plan.command).max())  # clearance().max_depth, to the bit
    _say(f"sequence: {' -> '.join(plan.sequence)}")
    _say(goal_line(plan))
    _say(f"command: {len(plan.command)} points, {1e3 * task.path_length(plan.command):.1f} mm (C-space metric), "
         f"methods {', '.join(plan.command_methods)}; deepest penetration of the nominal geometry "
         f"{1e3 * pen:.2f} mm")
    refused = f" ({len(plan.refused)} refused: label contradicted by the data)" if plan.refused else ""
    _say(f"denoised {len(plan.segments)} segments{refused} in {time.perf_counter() - t0:.1f} s -> {args.out}; "
         f"report (with baselines) -> {report}")
    return 0


# --- retarget --------------------------------------------------------------------------------------


def _robot_config(path: str | None, rate: float | None = None, speed_factor: float | None = None):
    from dataclasses import replace

    from robot.config import load_default_robot, load_robot_config

    cfg = load_robot_config(path) if path else load_default_robot()
    if rate is not None:
        if not (np.isfinite(rate) and rate > 0):
            raise InputError(f"--rate must be a positive number of Hz, got {rate}")
        cfg = replace(cfg, timing=replace(cfg.timing, rate_hz=float(rate)))
    if speed_factor is not None:
        if not (np.isfinite(speed_factor) and 0 < speed_factor <= 1):
            raise InputError(f"--speed-factor must be in (0, 1], got {speed_factor}")
        cfg = replace(cfg, limits=replace(cfg.limits, speed_factor=float(speed_factor)))
    return cfg


def retarget_plan(task, plan_path: Path, robot_cfg, out: Path, reduced_speed: bool = False,
                  report: Path | None = None):
    """Plan file -> trajectory files (written only if every waypoint passed); returns the result."""
    from pbd.io.atomic import write_text
    from pbd.io.trajectory import JointTrajectory, write_trajectory
    from pbd.plan.planner import read_plan
    from robot.kinematics import RobotModel
    from robot.retarget import retarget

    plan = read_plan(plan_path)
    robot = RobotModel(robot_cfg)
    res = retarget(plan["command"], task, robot, reduced_speed=reduced_speed)
    cfg = robot.config
    meta = {
        "robot": {"model": cfg.model.name, "urdf": robot.urdf, "tcp_frame": cfg.model.tcp_frame},
        "limits": {"velocity": robot.velocity.tolist(), "acceleration": robot.acceleration.tolist(),
                   "jerk": robot.jerk.tolist()},
        "task_frame": cfg.placement.task_frame.tolist(), "grasp": cfg.placement.grasp.tolist(),
        "gripper": {"joint": robot.gripper_joint, "offset": cfg.gripper.offset, "scale": cfg.gripper.scale,
                    "mimic": list(cfg.gripper.mimic)},
        "source_plan": str(plan_path), "robot_config": cfg.source, "report": res.report.to_dict(),
    }
    traj = JointTrajectory(res.joints, cfg.timing.rate_hz, res.timed.t, res.timed.positions, res.timed.velocities, meta)
    write_trajectory(traj, out)
    if report is not None:
        write_text(report, "# Retargeting report\n\n" + f"plan `{plan_path}`, robot `{cfg.source}`\n\n"
                          + "\n".join(f"- {line}" for line in res.report.lines()) + "\n")
    return res


def cmd_retarget(args) -> int:
    task = _task(args.task)
    cfg = _robot_config(args.robot, args.rate, args.speed_factor)
    out = Path(args.out)
    report = Path(args.report) if args.report else out.with_suffix(".md")
    t0 = time.perf_counter()
    res = retarget_plan(task, Path(args.plan), cfg, out, args.reduced_speed, report)
    for line in res.report.lines():
        _say(line)
    _say(f"retargeted in {time.perf_counter() - t0:.1f} s -> {out.with_suffix('.csv')} (+ .json), report {report}")
    return 0


# --- execute / drives ------------------------------------------------------------------------------


def _drives_config(args):
    from dataclasses import replace

    from drivers.config import default_drives_path, load_drives_config

    cfg = load_drives_config(args.drives) if args.drives else load_drives_config(default_drives_path())
    bus = cfg.bus
    if args.bus:
        bus = replace(bus, interface=args.bus)
    if args.channel:
        bus = replace(bus, channel=args.channel)
    return replace(cfg, bus=bus)


def _dry_run_watchdog(cfg, lockstep: bool = False):
    """cfg for a run on it: in lockstep (drivers.lockstep: virtual time) the shipped watchdogs
    stand, as on hardware; drives simulated in this process on the wall clock get them widened
    (:func:`drivers.virtual.in_process_watchdogs`)."""
    from drivers.virtual import in_process_watchdogs

    return cfg if lockstep else in_process_watchdogs(cfg)


def _virtual_drives(cfg, positions, lockstep: bool = False):
    """Simulated drives on the same virtual channel, when the bus is python-can's virtual one
    (lockstep: stepped with the master on virtual time, drivers.lockstep; the context's value
    then has .lockstep for execute()); None on hardware."""
    from contextlib import nullcontext

    if cfg.bus.interface != "virtual":
        return nullcontext()
    from drivers.virtual import VirtualDrives

    return VirtualDrives(cfg, positions, lockstep=lockstep)


def cmd_execute(args) -> int:
    from drivers.execute import execute, prepare
    from pbd.io.trajectory import read_trajectory

    cfg = _dry_run_watchdog(_drives_config(args), lockstep=True)
    traj = read_trajectory(args.trajectory)
    log_dir = Path(args.log) if args.log else None
    start = prepare(traj, cfg)[0][0]
    if cfg.bus.interface == "virtual":
        _say(f"dry run: virtual {cfg.protocol.family} drives on python-can's virtual bus '{cfg.bus.channel}', "
             f"in lockstep with the streamer on virtual time (feedback watched over "
             f"{cfg.stream.feedback_timeout_cycles} cycles, setpoints over {cfg.protocol.command_timeout:g} s, "
             f"heartbeats over {cfg.protocol.heartbeat_timeout:g} s; no jitter by construction)")
    with _virtual_drives(cfg, start, lockstep=True) as drives:
        run = execute(traj, cfg, log_dir=log_dir, allow_approach=args.approach,
                      lockstep=getattr(drives, "lockstep", None))
    s = run.result.summary()
    ferr = float(np.nanmax(s["max_following_error"])) if s["max_following_error"] else float("nan")
    _say(f"stop reason: {s['stop_reason']} after {s['cycles']} cycles ({s['duration']:.2f} s at "
         f"{cfg.protocol.rate_hz:g} Hz{', after a %d-cycle approach' % run.approach_cycles if run.approach_cycles else ''})")
    timing = s["not_measured"]["reason"] if s["not_measured"] else (
        f"cycle jitter p50 {s['jitter_us']['p50']:.0f} us, p99 {s['jitter_us']['p99']:.0f} us, max "
        f"{s['jitter_us']['max']:.0f} us; {s['deadline_misses']} deadline misses; "
        f"command-to-feedback p50 {s['latency_ms']['p50']:.2f} ms")
    _say(f"max following error {ferr:.5f}; {timing}")
    load = s["bus_load"]
    measured = "not measured" if load["measured"] is None else f"{100 * load['measured']:.1f} %"
    _say(f"bus load: planned {100 * run.result.planned_load:.1f} % (worst case), measured {measured} over "
         f"{load['measured_over']}; at rest: {'yes' if s['at_rest'] else 'NOT CONFIRMED'}"
         + (f"; logs in {log_dir}/" if log_dir else ""))
    if _stopped_by_request(run.result):
        raise _interrupted(f"the arm was brought to a controlled stop after {s['cycles']} cycles", run.result.stop)
    return 0 if s["stop_reason"] == "completed" else 1


def cmd_drives(args) -> int:
    from drivers.arm import ArmDriver
    from drivers.bus import open_bus

    cfg = _drives_config(args)
    names = cfg.names
    with _virtual_drives(cfg, None):
        bus = open_bus(cfg.bus)
        try:
            with ArmDriver(cfg, bus) as arm:
                arm.request_feedback()
                time.sleep(0.05)
                st = arm.read_state()
                status = [f.status for f in arm.protocol.feedback]
        finally:
            bus.shutdown()
    _say(f"{cfg.protocol.family} drives on {cfg.bus.interface}:{cfg.bus.channel}")
    _say(f"{'joint':22s} {'node':>4s} {'state':26s} {'position':>10s} fault")
    for j, name in enumerate(names):
        fault = next((f"0x{c:04X} {t}" for n, c, t in st.faults if n == name), "-")
        _say(f"{name:22s} {cfg.joints[j].node_id:4d} {status[j][:26]:26s} {st.positions[j]:10.5f} {fault}")
    for e in st.events:
        _say(f"event: {e}")
    return 0 if not st.faults else 1


# --- teach ----------------------------------------------------------------------------------------


def cmd_teach(args) -> int:
    """A recording never replaces another: a name already in --out gets the next free one
    (pbd.io.demo.next_free_name). A session on the robot that Ctrl-C, a drive fault or a lost bus
    ended keeps what it recorded, says so in one line and exits 130 (interrupt) or 1."""
    from pbd.io.demo import read_demo, write_new_demo

    task = _task(args.task)
    out = Path(args.out)
    ended = None
    if args.source == "tracker":
        from pbd.teach.tracker import load_mapping, read_tracker_export

        if not args.export:
            raise InputError("--from tracker needs the export file: pbd teach --from tracker EXPORT.csv ...")
        mapping = load_mapping(args.mapping, time_unit=args.time_unit, length_unit=args.length_unit,
                               angle_unit=args.angle_unit)
        demo = read_tracker_export(args.export, task, mapping, name=args.name)
    else:
        demo, ended = _teach_from_robot(args, task)
    csv_path, _ = write_new_demo(demo, out)
    if csv_path.stem != demo.name:
        _say(f"{out} already holds a recording named {demo.name}: this one is {csv_path.stem}")
    again = read_demo(csv_path, task)  # what was written passes the reader (pbd validate)
    labelled = sum(bool(x) for x in (again.label or []))
    _say(f"recorded {len(again)} samples over {again.t[-1]:.2f} s ({again.rate_hz:.0f} Hz, source {again.source}), "
         f"{labelled} labelled -> {csv_path}")
    if ended is not None:
        from drivers.errors import DriverError
        from pbd.teach.robot import INTERRUPTED

        kept = f"the {len(again)} samples recorded over {again.t[-1]:.2f} s are kept in {csv_path}"
        if ended == INTERRUPTED:
            raise _interrupted(kept)
        raise DriverError(f"{ended}: {kept}")
    return 0


def _teach_from_robot(args, task):
    """Teaching on the drives of --drives. On python-can's virtual bus the simulated drives are
    stepped with the master on virtual time (drivers.lockstep), with the config's watchdogs;
    --follow has a Follower move them along a demonstration. On hardware: the wall clock."""
    import sys as _sys

    from drivers.arm import ArmDriver
    from drivers.bus import open_bus
    from pbd.teach.robot import Annotator, Follower, record
    from robot.config import load_default_robot, load_robot_config
    from robot.kinematics import RobotModel

    cfg = _drives_config(args)
    robot = RobotModel(load_robot_config(args.robot) if args.robot else load_default_robot())
    follower = None
    if args.follow:
        if cfg.bus.interface != "virtual":
            raise InputError("--follow moves virtual drives: it needs --bus virtual")
        from pbd.io.demo import read_demo

        follower = Follower(read_demo(args.follow, task), robot, cfg.names)
    else:
        _say("teaching: move the arm by hand; type the new contact formation's label and Enter at each change, "
             "q to finish")
    with _virtual_drives(cfg, follower.start_positions() if follower else None, lockstep=True) as drives:
        raw = open_bus(cfg.bus)
        bus = drives.master_bus(raw) if drives is not None else raw
        try:
            with ArmDriver(cfg, bus, drives.master_clock() if drives is not None else None) as arm:
                annot = Annotator(None if follower else _sys.stdin, clock=arm.clock.now)
                if follower is not None:
                    follower.start(drives, annot)
                where = " (virtual drives in lockstep, on virtual time)" if arm.clock.lockstep else ""
                _say(f"teaching: recording at {args.rate:g} Hz{where} (Ctrl-C ends it and keeps what was recorded)")
                rec = record(arm, robot, task, rate_hz=args.rate, annotator=annot, duration=args.duration,
                             name=args.name or (Path(args.follow).stem + "_taught" if args.follow else "taught"))
        finally:
            if bus is not raw:
                bus.shutdown()  # the lockstep wrapper only
            raw.shutdown()
    if rec.out_of_plane > 0.005:
        _say(f"warning: the spindle left the task plane by {1e3 * rec.out_of_plane:.1f} mm")
    return rec.demo, rec.ended


# --- preview --------------------------------------------------------------------------------------


def preview_trajectory(task, traj_path: Path, html: Path | None, plan_path: Path | None = None,
                       robot_path: str | None = None):
    """Build the meshcat scene for a trajectory; write the static page to html (if given).
    Returns (visualizer, frames)."""
    import meshcat

    from pbd.io.atomic import write_text
    from pbd.io.trajectory import read_trajectory
    from pbd.plan.planner import read_plan
    from robot.config import load_default_robot, load_robot_config
    from robot.kinematics import RobotModel
    from robot.preview import DEMO_COLOR, DERIVED_COLOR, build_scene

    traj = read_trajectory(traj_path)
    source = robot_path or traj.meta.get("robot_config")
    cfg = load_robot_config(source) if source and Path(source).is_file() else load_default_robot()
    robot = RobotModel(cfg)
    if traj.joints != robot.joints:
        raise InputError(f"{traj_path}: joints {traj.joints} are not the robot's {robot.joints}")
    paths = {}
    plan_file = plan_path or (Path(traj.meta["source_plan"]) if traj.meta.get("source_plan") else None)
    if plan_file is not None and Path(plan_file).is_file():
        plan = read_plan(plan_file)
        paths["derived"] = (plan["command"][:, :2], DERIVED_COLOR)
        for i, seg in enumerate(plan.get("segments", [])):
            pts = np.asarray(seg.get("demonstrated", []), dtype=float)
            if pts.ndim == 2 and len(pts) > 1 and np.all(np.isfinite(pts)):
                paths[f"demonstrated_{i}"] = (pts[:, :2], DEMO_COLOR)
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints its URL itself
        vis = meshcat.Visualizer()
    frames = build_scene(vis, robot, task, traj.positions, traj.rate_hz, paths)
    if html is not None:
        write_text(html, vis.static_html())
    return vis, frames


def cmd_preview(args) -> int:
    task = _task(args.task)
    html = Path(args.html) if args.html else None
    vis, frames = preview_trajectory(task, Path(args.trajectory), html, Path(args.plan) if args.plan else None,
                                     args.robot)
    if html is not None:
        _say(f"preview: {frames} animation frames -> {html} (self-contained, works offline)")
        return 0
    _say(f"preview: {frames} animation frames at {vis.url()} (Ctrl-C to stop the server)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return 0


# --- report ---------------------------------------------------------------------------------------


def cmd_report(args) -> int:
    from pbd.run_report import write_report

    page, md = write_report(Path(args.run), _task(args.task), Path(args.out) if args.out else None)
    _say(f"report: {page} (and {md})")
    return 0


# --- run -------------------------------------------------------------------------------------------


def default_demos_dir() -> Path:
    return Path(__file__).resolve().parent / "data" / "demos"


def cmd_run(args) -> int:
    from pbd.io.demo import write_demo
    from pbd.learn.report import summary_lines
    from pbd.sim.simulator import SimulatorConfig

    task = _task(None)
    out = Path(args.out)
    t0 = time.perf_counter()
    _say(f"pbd run: task '{task.name}' (embedded default)")
    embedded, bad = validate_paths([default_demos_dir()], task)
    if bad:
        _print_rejections(bad)
        return 2
    _say(f"1. validate: {len(embedded)} embedded demonstrations pass ({default_demos_dir()})")
    seed = int(embedded[0].seed or 0)
    demos = simulate_set(None, len(embedded), seed, SimulatorConfig(), min(len(embedded), os.cpu_count() or 1))
    for d in demos:
        write_demo(d, out / "demos")
    again, bad = validate_paths([out / "demos"], task)
    if bad:
        _print_rejections(bad)
        return 1
    from pbd.sim.reproduction import compare_sets

    agreement = compare_sets(again, embedded)
    _say(f"2. simulate: {len(demos)} demonstrations (seed {seed}) -> {out / 'demos'}/, {agreement.describe()}")
    if not agreement.agrees:
        # a cross-check of the simulator on this machine: the chain below runs on the embedded set
        log.warning("the simulator here does not reproduce the embedded set (step 2); the rest of the run "
                    "uses the embedded set and is not affected")
    _say("3. check:")
    ok = _print_checks(task, embedded)
    res, _ = fit_demos(task, embedded, "refined", True, out / "model.json", out / "model.md")
    ident = sum(f.identified for f in res.fits.values())
    _say(f"4. fit: {len(res.fits)} primitive C-surfaces ({ident} identified) -> {out / 'model.json'}, "
         f"report {out / 'model.md'}")
    for line in summary_lines(res):
        _say(f"     {line}")
    plan = denoise_demos(task, embedded, out / "model.json", out / "plan.json", out / "plan.md")
    demo_len = float(np.median([task.path_length(d.q) for d in embedded]))
    roadmap = sum(s.method == "roadmap" for s in plan.segments)
    refused = f", {len(plan.refused)} refused (label contradicted by the data)" if plan.refused else ""
    _say(f"5. denoise: {len(plan.segments)} segments ({roadmap} by the roadmap, the rest the projected "
         f"demonstration{refused}); sequence of {len(plan.sequence)} states; command {1e3 * task.path_length(plan.command):.0f} mm "
         f"vs median demonstration {1e3 * demo_len:.0f} mm -> {out / 'plan.json'}")
    from robot.config import load_default_robot

    res = retarget_plan(task, out / "plan.json", load_default_robot(), out / "trajectory.csv",
                        report=out / "trajectory.md")
    rep = res.report
    _say(f"6. retarget: {rep.waypoints} waypoints through IK, {rep.duration:.2f} s at {rep.rate_hz:g} Hz, "
         f"deviation {1e3 * rep.max_position_deviation:.3f} mm / {np.degrees(rep.max_angle_deviation):.3f} deg, "
         f"min clearance {1e3 * rep.min_clearance:.1f} mm -> {out / 'trajectory.csv'}")
    from drivers.config import default_drives_path, load_drives_config
    from drivers.execute import execute, prepare
    from pbd.io.trajectory import read_trajectory

    drives = _dry_run_watchdog(load_drives_config(default_drives_path("cia402")), lockstep=True)
    traj = read_trajectory(out / "trajectory.csv")
    with _virtual_drives(drives, prepare(traj, drives)[0][0], lockstep=True) as virtual:
        run = execute(traj, drives, log_dir=out / "execute", lockstep=getattr(virtual, "lockstep", None))
    sm = run.result.summary()
    _say(f"7. execute (virtual CiA 402 drives in lockstep, {drives.protocol.rate_hz:g} Hz, feedback watched over "
         f"{drives.stream.feedback_timeout_cycles} cycles): {sm['stop_reason']}, "
         f"{sm['cycles']} cycles, max following error {np.nanmax(sm['max_following_error']):.4f} rad, "
         + (sm["not_measured"]["reason"] if sm["not_measured"] else
            f"jitter p99 {sm['jitter_us']['p99']:.0f} us, {sm['deadline_misses']} deadline misses")
         + f" -> {out / 'execute'}/")
    if _stopped_by_request(run.result):  # the rest of the run is not wanted: keep what is written
        raise _interrupted(f"the arm was brought to a controlled stop after {sm['cycles']} cycles in step 7 "
                           f"(execute); the files written so far are kept in {out}/", run.result.stop)
    _, frames = preview_trajectory(task, out / "trajectory.csv", out / "preview.html", out / "plan.json")
    _say(f"8. preview: {frames} animation frames -> {out / 'preview.html'} (open it in a browser; works offline)")
    from pbd.run_report import write_report

    page, md = write_report(out, task)
    _say(f"9. report: {page} (and {md})")
    _say(f"done in {time.perf_counter() - t0:.1f} s; demonstrations in {out / 'demos'}/, model {out / 'model.json'}, "
         f"plan {out / 'plan.json'}, trajectory {out / 'trajectory.csv'}, execution logs {out / 'execute'}/")
    _say(f"report: {page}")
    _say(f"preview page: {out / 'preview.html'}")
    ok = ok and sm["stop_reason"] == "completed"
    return 0 if ok else 1


# --- entry point ------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbd", description="Programming by demonstration for the spindle assembly.")
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = p.add_subparsers(dest="command", required=True)
    fmt = argparse.RawDescriptionHelpFormatter

    s = sub.add_parser("simulate", help="simulate demonstrations with ground truth", epilog=EXAMPLES["simulate"],
                       formatter_class=fmt)
    s.add_argument("--task", help="task TOML (default: the embedded reference task)")
    s.add_argument("--demos", type=int, default=6, help="number of demonstrations (default 6)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--rate", type=float, default=120.0, help="sample rate [Hz] (default 120)")
    s.add_argument("--drift", type=float, default=0.0, help="tracker drift over a demonstration [m] (default 0)")
    s.add_argument("--outliers", type=float, default=0.0, help="fraction of tracker outliers (default 0)")
    s.add_argument("--jobs", type=int, default=0, help="parallel processes (default: one per core)")
    s.add_argument("--check", action="store_true", help="also print the ground-truth checks")
    s.set_defaults(func=cmd_simulate)

    v = sub.add_parser("validate", help="check demonstration files against the format", epilog=EXAMPLES["validate"],
                       formatter_class=fmt)
    v.add_argument("paths", nargs="+", help="demonstration files (.csv/.json/stem) or directories")
    v.add_argument("--task", help="task TOML (default: the embedded reference task)")
    v.set_defaults(func=cmd_validate)

    f = sub.add_parser("fit", help="learn the C-surfaces from demonstrations", epilog=EXAMPLES["fit"],
                       formatter_class=fmt)
    f.add_argument("demos", nargs="+", help="demonstration files or directories")
    f.add_argument("--out", required=True, help="model file to write (pbd-model/1 JSON)")
    f.add_argument("--task", help="task TOML: the nominal geometry (default: the embedded reference task)")
    f.add_argument("--segmentation", choices=["refined", "labels", "auto"], default="refined",
                   help="refined: operator labels moved to the force signal (default); labels: as given; "
                        "auto: no labels, nominal geometry and force")
    f.add_argument("--independent", action="store_true", help="report independent per-surface fits, not the joint fit")
    f.add_argument("--drift", action="store_true",
                   help="estimate each recording's slow tracker drift from its contacts and fit without it "
                        "(pbd denoise then estimates it again against the model and takes it out); see the README's limits")
    f.add_argument("--report", help="Markdown report (default: next to --out, .md)")
    f.set_defaults(func=cmd_fit)

    d = sub.add_parser("denoise", help="remove the teacher's noise: a plan in C-space", epilog=EXAMPLES["denoise"],
                       formatter_class=fmt)
    d.add_argument("demos", nargs="+", help="demonstration files or directories")
    d.add_argument("--model", required=True, help="C-space model from pbd fit (pbd-model/1)")
    d.add_argument("--out", required=True, help="plan file to write (pbd-plan/1 JSON)")
    d.add_argument("--task", help="task TOML (default: the embedded reference task)")
    d.add_argument("--report", help="Markdown report with the baselines (default: next to --out, .md)")
    d.add_argument("--config", help="TOML with a [denoise] table overriding the paper's parameters "
                                    "(see config/denoise/paper.toml)")
    d.set_defaults(func=cmd_denoise)

    rt = sub.add_parser("retarget", help="map a C-space plan onto the robot: IK, checks, timing",
                        epilog=EXAMPLES["retarget"], formatter_class=fmt)
    rt.add_argument("plan", help="plan from pbd denoise (pbd-plan/1)")
    rt.add_argument("--robot", help="robot TOML (default: the embedded config/robots/panda.toml)")
    rt.add_argument("--out", required=True, help="trajectory to write (pbd-trajectory/1: .csv + .json)")
    rt.add_argument("--task", help="task TOML (default: the embedded reference task)")
    rt.add_argument("--rate", type=float, help="control rate [Hz] (default from the robot config, 500)")
    rt.add_argument("--speed-factor", type=float, help="scale of the URDF velocity limits, (0, 1]")
    rt.add_argument("--reduced-speed", action="store_true",
                    help="limit the TCP to the reduced speed (0.25 m/s) everywhere, not only in contact")
    rt.add_argument("--report", help="Markdown report (default: next to --out, .md)")
    rt.set_defaults(func=cmd_retarget)

    ex = sub.add_parser("execute", help="stream a trajectory to the joint drives over CAN", epilog=EXAMPLES["execute"],
                        formatter_class=fmt)
    ex.add_argument("trajectory", help="trajectory from pbd retarget (pbd-trajectory/1)")
    ex.add_argument("--drives", help="drives TOML (default: the embedded config/drives/panda_cia402.toml)")
    ex.add_argument("--bus", help="python-can interface: virtual (simulated drives, the default) or socketcan, ...")
    ex.add_argument("--channel", help="bus channel, e.g. can0 (default from the drives config)")
    ex.add_argument("--log", help="directory for bus.log (candump), joints.csv and summary.json")
    ex.add_argument("--approach", action="store_true",
                    help="if the arm is not at the first point, move there first, slowly (else: refuse)")
    ex.set_defaults(func=cmd_execute)

    dr = sub.add_parser("drives", help="scan the drives: state, position, faults", epilog=EXAMPLES["drives"],
                        formatter_class=fmt)
    dr.add_argument("action", choices=["status"])
    dr.add_argument("--drives", help="drives TOML (default: the embedded config/drives/panda_cia402.toml)")
    dr.add_argument("--bus", help="python-can interface (default from the drives config)")
    dr.add_argument("--channel", help="bus channel (default from the drives config)")
    dr.set_defaults(func=cmd_drives)

    te = sub.add_parser("teach", help="record a demonstration: from a tracker export or from the robot",
                        epilog=EXAMPLES["teach"], formatter_class=fmt)
    te.add_argument("--from", dest="source", choices=["tracker", "robot"], required=True)
    te.add_argument("export", nargs="?", help="the tracker's CSV export (--from tracker)")
    te.add_argument("--out", required=True, help="directory for NAME.csv + NAME.json (a recording already "
                                                 "there is never replaced: the new one gets the next free name)")
    te.add_argument("--name", help="demonstration name (default: the export's stem, or 'taught')")
    te.add_argument("--task", help="task TOML (default: the embedded reference task)")
    te.add_argument("--mapping", help="tracker: TOML with a [tracker] table (column names, units)")
    te.add_argument("--time-unit", choices=["s", "ms", "us"], help="tracker: unit of the time column")
    te.add_argument("--length-unit", choices=["m", "mm"], help="tracker: unit of the positions")
    te.add_argument("--angle-unit", choices=["rad", "deg"], help="tracker: unit of the angle")
    te.add_argument("--drives", help="robot: drives TOML (default: the embedded panda_cia402.toml)")
    te.add_argument("--robot", help="robot: robot TOML (default: the embedded panda.toml)")
    te.add_argument("--bus", help="robot: python-can interface (default from the drives config)")
    te.add_argument("--channel", help="robot: bus channel")
    te.add_argument("--rate", type=float, default=200.0, help="robot: joints read at this rate [Hz] (100-2000)")
    te.add_argument("--duration", type=float, help="robot: stop after this many seconds")
    te.add_argument("--follow", help="robot, virtual bus: move the virtual drives along this demonstration "
                                     "(and type its labels), a dry run of teaching")
    te.set_defaults(func=cmd_teach)

    pv = sub.add_parser("preview", help="look before the motion: the robot, holder and spindle animated in meshcat",
                        epilog=EXAMPLES["preview"], formatter_class=fmt)
    pv.add_argument("trajectory", help="trajectory from pbd retarget (pbd-trajectory/1)")
    pv.add_argument("--html", help="write a self-contained HTML page instead of serving")
    pv.add_argument("--plan", help="plan whose demonstrated and derived paths are drawn (default: the trajectory's)")
    pv.add_argument("--task", help="task TOML (default: the embedded reference task)")
    pv.add_argument("--robot", help="robot TOML (default: the trajectory's, else the embedded panda.toml)")
    pv.set_defaults(func=cmd_preview)

    rp = sub.add_parser("report", help="one HTML page (and Markdown) over a run: tables and pictures",
                        epilog=EXAMPLES["report"], formatter_class=fmt)
    rp.add_argument("run", nargs="?", default="pbd-run", help="run directory (default ./pbd-run)")
    rp.add_argument("--out", help="output directory (default RUN/report)")
    rp.add_argument("--task", help="task TOML (default: the embedded reference task)")
    rp.set_defaults(func=cmd_report)

    r = sub.add_parser("run", help="the whole chain on the embedded default", epilog=EXAMPLES["run"],
                       formatter_class=fmt)
    r.add_argument("--out", default="pbd-run", help="working directory (default ./pbd-run)")
    r.set_defaults(func=cmd_run)
    return p


class Interrupted(PbdError):
    """The user interrupted a command (Ctrl-C) after it kept what it could: exit code 130
    (128 + SIGINT), as for an interrupt anywhere else; Terminated for SIGTERM."""

    exit_code = 130
    word = "interrupted (Ctrl-C)"


class Terminated(Interrupted):
    """A command ended by SIGTERM after it kept what it could: exit code 143 (128 + SIGTERM)."""

    exit_code = 143
    word = "terminated (SIGTERM)"


class TerminateRequest(KeyboardInterrupt):
    """What the SIGTERM handler of main() raises: a KeyboardInterrupt, so that whatever keeps
    its work on Ctrl-C (a teaching session, the atomic writers) keeps it on SIGTERM too."""


_signals_received: set[int] = set()  # SIGINT, SIGTERM received by this command (main())


def _on_sigterm(signum, frame):
    _signals_received.add(signum)
    raise TerminateRequest


def _stopped_by_request(result) -> bool:
    """Whether a stop request (Ctrl-C, SIGTERM; a second one is a quick stop) ended the motion."""
    from drivers.streaming import StopReason

    return result.stop.reason is StopReason.INTERRUPT


def _interrupted(what: str, stop=None) -> Interrupted:
    """The error for a command a signal ended after `what` (what it did, what it kept); stop: the
    streamer's Stop when the signal ended a motion (its handlers, not main()'s, took it)."""
    by_sigterm = signal.SIGTERM in _signals_received or (stop is not None and stop.signal == signal.SIGTERM)
    kind = Terminated if by_sigterm else Interrupted
    return kind(f"{kind.word}: {what}")


@contextmanager
def _terminate_as_interrupt():
    """SIGTERM raises TerminateRequest in the main thread while the command runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def main(argv: list[str] | None = None) -> int:
    """Run a command: its exit code; a PbdError is one line on stderr and its exit_code, an
    interrupt (Ctrl-C) anywhere one line and 130, SIGTERM one line and 143."""
    _signals_received.clear()
    with _terminate_as_interrupt():
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt as exc:
        kind = Terminated if isinstance(exc, TerminateRequest) else Interrupted
        print(f"pbd: {kind.word}", file=sys.stderr)
        return kind.exit_code
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except PbdError as exc:
        if args.debug:
            raise
        print(f"pbd {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        kind = Terminated if isinstance(exc, TerminateRequest) or signal.SIGTERM in _signals_received else Interrupted
        print(f"pbd {args.command}: {kind.word}", file=sys.stderr)
        return kind.exit_code
    except Exception as exc:  # an unexpected failure: one line, not a traceback
        if args.debug:
            raise
        print(f"pbd {args.command}: internal error: {type(exc).__name__}: {exc} (run with --debug for details)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
