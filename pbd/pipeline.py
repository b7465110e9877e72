"""The chain as a Python API: what ``pbd simulate``, ``fit``, ``denoise``, ``retarget``,
``execute``, ``preview``, ``report`` and ``run`` do, for scripts, notebooks and a cell
controller.

Each stage takes and returns the project's objects and writes files only where it is given a
path. The method is Chen & Zelinsky's (demonstrations cut into contact states, each primitive
C-surface fitted, a roadmap per C-surface, the best state sequence across demonstrations;
pbd.learn, pbd.plan), then Pinocchio IK and a Ruckig time law (robot.retarget) and CAN drives
(drivers.execute). Units are SI: C-space points are (y [m], z [m], theta [rad], delta [m]),
joint positions [rad] or [m], times [s].

    task = load_task()                                   # the embedded reference task
    demos = load_demos([default_demos_dir()], task)
    model = fit(task, demos, out="model.json")
    plan = denoise(task, demos, model, out="plan.json")
    traj = retarget(task, plan, out="trajectory.csv").trajectory
    run = execute(traj, log="execute/")                   # virtual drives by default

Progress goes to a :class:`Progress` (two callables: a stage's summary lines, and one line per
item done), by default the ``pbd.pipeline`` logger at INFO and DEBUG; no stage prints.
Errors are pbd.errors.PbdError subclasses, each with its exit code (2: bad input).
"""

from __future__ import annotations

import json
import logging
import os
import signal
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pbd.errors import InputError
from pbd.exits import MotionStopped

log = logging.getLogger(__name__)

PathLike = str | os.PathLike


@dataclass(frozen=True)
class Progress:
    """Where the chain reports. step(line): a stage's summary line (``pbd run`` prints them);
    item(i, n, what): the i-th of n items done (a demonstration simulated or segmented)."""

    step: Callable[[str], None] = log.info
    item: Callable[[int, int, str], None] = lambda i, n, what: log.debug("[%d/%d] %s", i, n, what)


QUIET = Progress(step=lambda line: None, item=lambda i, n, what: None)


class RejectedDemos(InputError):
    """Demonstration files the reader refused; lines: one per file (what, where, why)."""

    def __init__(self, lines: list[str], exit_code: int = 2):
        self.lines, self.exit_code = list(lines), exit_code
        more = f" (and {len(lines) - 1} more files rejected)" if len(lines) > 1 else ""
        super().__init__(f"{lines[0]}{more}")


# --- task and demonstrations ------------------------------------------------------------------------


def load_task(path: PathLike | None = None):
    """The task geometry of a task TOML (pbd.task.geometry), the embedded reference task if None."""
    from pbd.task.geometry import load_default_task
    from pbd.task.geometry import load_task as load

    return load(path) if path else load_default_task()


def default_demos_dir() -> Path:
    """The embedded default demonstrations (``pbd simulate --seed 0``, six of them)."""
    return Path(__file__).resolve().parent / "data" / "demos"


def validate_paths(paths, task) -> tuple[list, list[str]]:
    """Read every demonstration under paths (files, stems or directories): (the demonstrations
    that pass, one error line per file refused)."""
    from pbd.io.demo import find_demos, read_demo

    good, bad = [], []
    for p in find_demos(paths):
        try:
            good.append(read_demo(p, task))
        except InputError as exc:
            bad.append(str(exc))
    return good, bad


def load_demos(paths, task) -> list:
    """Every demonstration (pbd.io.demo.Demonstration: samples of (y, z, theta, delta) [m, rad]
    with their forces, labels and times [s]) under paths (files, stems or directories), read
    and checked against the format; RejectedDemos (exit code 2) if the reader refuses any."""
    good, bad = validate_paths(paths, task)
    if bad:
        raise RejectedDemos(bad)
    return good


# --- simulate --------------------------------------------------------------------------------------


def _simulate_one(args):
    task_path, index, seed, config = args
    from pbd.sim.simulator import simulate_demo

    return simulate_demo(load_task(task_path), index, seed, config)


def _leave_interrupts_to_the_parent() -> None:
    """A worker ignores Ctrl-C: the terminal sends it to the whole process group, and the parent
    alone reports it (one line, exit code 130) and ends the pool."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def simulator_config(rate_hz: float = 120.0, drift: float = 0.0, outliers: float = 0.0):
    """The simulator's settings (pbd.sim.simulator.SimulatorConfig) for a sample rate [Hz], a
    tracker drift over a demonstration [m] and a fraction of tracker outliers, checked."""
    from pbd.io.demo import RATE_RANGE
    from pbd.sim.simulator import SimulatorConfig

    if not RATE_RANGE[0] <= rate_hz <= RATE_RANGE[1]:  # NaN fails it too
        raise InputError(f"--rate {rate_hz:g} Hz is outside the rates trackers and drives produce "
                         f"({RATE_RANGE[0]:g}-{RATE_RANGE[1]:g} Hz); pbd validate would refuse the files")
    if drift < 0 or not 0 <= outliers < 1:
        raise InputError("--drift must be >= 0 m and --outliers in [0, 1)")
    cfg = SimulatorConfig(rate_hz=rate_hz)
    return replace(cfg, sensors=replace(cfg.sensors, drift=drift, outlier_rate=outliers))


def simulate(task_path: PathLike | None = None, demos: int = 6, seed: int = 0, config=None, jobs: int = 1,
             progress: Progress | None = None, out: PathLike | None = None) -> list:
    """Simulate demonstrations 0..demos-1 of the task in task_path (None: the reference task)
    with pbd.sim.simulator (config: a SimulatorConfig, None: its defaults), in `jobs` parallel
    processes when jobs > 1; written into directory out if given. The same seed gives the same
    recordings."""
    from pbd.io.demo import write_demo
    from pbd.sim.simulator import SimulatorConfig

    progress = progress or Progress()
    work = [(task_path, i, seed, config or SimulatorConfig()) for i in range(demos)]
    if jobs <= 1 or demos == 1:
        done = [_noted(progress, i, demos, d) for i, d in enumerate(map(_simulate_one, work), 1)]
    else:
        from concurrent.futures import ProcessPoolExecutor  # only for parallel simulation: not on every start

        with ProcessPoolExecutor(max_workers=jobs, initializer=_leave_interrupts_to_the_parent) as pool:
            done = [_noted(progress, i, demos, d) for i, d in enumerate(pool.map(_simulate_one, work), 1)]
    for d in done if out is not None else ():
        write_demo(d, Path(out))
    return done


def _noted(progress: Progress, i: int, n: int, demo):
    progress.item(i, n, f"{demo.name} ({demo.meta['strategy']}): {len(demo.t)} samples")
    return demo


def demo_set(task, seed: int = 0, demos: int = 6) -> list:
    """The reference task's demonstration set for a seed: the embedded default for seed 0
    (it is ``pbd simulate --seed 0``), simulated afresh otherwise (for evaluation tools)."""
    if seed == 0 and demos == 6:
        return [_read(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    return simulate(None, demos, seed, None, min(demos, os.cpu_count() or 1), progress=QUIET)


def _read(path: Path, task):
    from pbd.io.demo import read_demo

    return read_demo(path, task)


def truth_checks(task, demos) -> tuple[bool, list[str]]:
    """The simulator's ground-truth checks of a set (pbd.sim.checks; for evaluation only):
    whether every demonstration passes (penetration <= 0.2 mm, ends assembled, labels agree
    with the truth on >= 99 % of samples, |phi| <= 1 um) and the table's lines."""
    from pbd.sim.checks import check_set

    res = check_set(task, demos)
    lines = ["  truth checks (ground truth, for evaluation only):",
             f"    {'demo':8s} {'samples':>7s} {'dur[s]':>6s} {'pen[mm]':>8s} {'assembled':>9s} "
             f"{'agree@1um':>9s} {'agree@tol':>9s} {'max|phi|':>9s} {'noise':>6s}  states"]
    ok = True
    for c in res.demos:
        lines.append(f"    {c.name:8s} {c.samples:7d} {c.duration:6.1f} {c.max_penetration * 1e3:8.4f} "
                     f"{'yes' if c.ends_assembled else 'NO':>9s} {c.agreement:9.4f} {c.agreement_task_tol:9.4f} "
                     f"{c.max_phi:9.1e} {c.noise_fraction:6.2f}  {len(c.states)}")
        ok &= c.max_penetration <= 2e-4 and c.ends_assembled and c.agreement >= 0.99 and c.max_phi <= 1e-6
    lines.append(f"    distinct primitive C-surfaces visited: {len(res.surfaces)}")
    lines.append(f"    contact states visited by >= 3 demonstrations: {len(res.states_visited_by(3))}")
    return ok, lines


# --- fit and denoise --------------------------------------------------------------------------------


def fit(task, demos, segmentation: str = "refined", joint: bool = True, drift: bool = False,
        out: PathLike | None = None, report: PathLike | None = None, progress: Progress | None = None):
    """Learn the C-surfaces from demonstrations (pbd.learn.pipeline.learn): a LearnResult.

    demos: the demonstrations, or the paths (files, stems or directories) to read them from
    (:func:`load_demos`): then they are read and segmented on the other core while this one
    loads the fitting modules (scipy.optimize), as ``pbd fit`` does. segmentation: "refined"
    (the operator's labels moved to the force signal), "labels" (as given) or "auto" (no
    labels); joint: one holder model fitted jointly (else each surface alone); drift: estimate
    each recording's slow tracker drift and fit without it. out: the model file (pbd-model/1)
    to write; report: its Markdown report."""
    from pbd.background import Background
    from pbd.io.atomic import write_text
    from pbd.learn.drift import DriftSettings
    from pbd.learn.model import write_model
    from pbd.learn.pipeline import import_fitting, learn
    from pbd.learn.report import markdown

    progress = progress or Progress()
    labels, said = None, []
    if _are_paths(demos):
        with Background(_read_and_segment, demos, task, segmentation) as ahead:
            import_fitting()
            demos, labels, said = ahead.result()
    done = []

    def segmented(msg: str) -> None:
        if msg.startswith("segmented"):
            done.append(msg)
            progress.item(len(done), len(demos), msg)

    for msg in said:  # the segmentation's, where it was made here (else learn() passes them on)
        segmented(msg)
    res = learn(task, demos, segmentation, joint, progress=segmented, drift=DriftSettings() if drift else None,
                labels=labels)
    unidentified = [f.contact.label for f in res.fits.values() if not f.identified]
    if unidentified:
        log.warning("%d surfaces not identified (the report says why): %s", len(unidentified), ", ".join(unidentified))
    if out is not None:
        write_model(res, out)
    if report is not None:
        write_text(report, markdown(res))
    return res


def _are_paths(demos) -> bool:
    """Whether demos name files (a path, or paths) rather than being demonstrations."""
    return isinstance(demos, (str, os.PathLike)) or (
        isinstance(demos, (list, tuple)) and bool(demos) and all(isinstance(d, (str, os.PathLike)) for d in demos))


def _demos_of(demos, task) -> list:
    """The demonstrations, read (:func:`load_demos`) where they are given as a path or paths."""
    if not _are_paths(demos):
        return demos
    return load_demos([demos] if isinstance(demos, (str, os.PathLike)) else list(demos), task)


def _read_and_segment(paths, task, mode: str) -> tuple[list, dict[str, list[str]], list[str]]:
    """The demonstrations under paths (:func:`load_demos`), their segmentation in ``mode``
    (pbd.learn.pipeline.segment) and its progress messages."""
    from pbd.learn.pipeline import segment_saying

    demos = _demos_of(paths, task)
    return (demos,) + segment_saying(task, demos, mode)


def _denoise_inputs(demos, model, task) -> tuple[list, object, dict[str, list[str]]]:
    """What denoising starts from: the demonstrations (read from paths where they are paths,
    :func:`_demos_of`), the model (:func:`load_model`) and the demonstrations' segmentation in
    the model's mode."""
    from pbd.learn.pipeline import segment

    demos = _demos_of(demos, task)
    model = load_model(model, task)
    return demos, model, segment(task, demos, model.segmentation)


def load_model(model, task):
    """A CSpaceModel from a model file (pbd-model/1), a fit's LearnResult (as its file would
    hold it) or a CSpaceModel itself."""
    from pbd.learn.model import CSpaceModel, model_dict, model_from_data, read_model

    if isinstance(model, CSpaceModel):
        return model
    if isinstance(model, (str, os.PathLike)):
        return read_model(model, task)
    data = json.loads(json.dumps(model_dict(model), allow_nan=False))  # exactly what the file holds
    return model_from_data(data, Path("<fitted model>"), task)


def denoise(task, demos, model, out: PathLike | None = None, report: PathLike | None = None,
            config: PathLike | None = None):
    """Remove the teacher's noise (pbd.plan.planner.denoise): a Plan with every segment's
    derived path, the chosen state sequence and the robot's command.

    demos: the demonstrations, or the paths (files, stems or directories) to read them from
    (:func:`load_demos`); model: a model file, a LearnResult or a CSpaceModel; out: the plan
    file (pbd-plan/1) to write; report: its Markdown report with the baselines; config: a TOML
    with a [denoise] table (config/denoise/paper.toml)."""
    from pbd.background import Background

    # reading (where demos are paths), the model and the segmentation (numpy alone) on the
    # other core while this one loads the report's modules (scipy's k-d trees and sparse graphs)
    with Background(_denoise_inputs, demos, model, task) as ahead:
        from pbd.plan.report import labelled_figures

        demos, model, labels = ahead.result()
    # the report's figures that need the demonstrations alone (the oracle's true shortest
    # paths, the raw and Kaiser & Dillmann baselines) on the other core while this one loads
    # the planner (networkx, scipy's interpolation) and plans
    with Background(labelled_figures, task, demos, labels, model.geometry(task), parallel=report is not None) as figures:
        from pbd.plan.planner import denoise as plan_demos
        from pbd.plan.planner import settings_from_toml

        settings = settings_from_toml(config) if config is not None else None
        plan = plan_demos(task, model, demos, labels, settings)
        _write_plan(task, plan, demos, out, report, figures)
    return plan


def _write_plan(task, plan, demos, out, report, figures) -> None:
    from pbd.io.atomic import write_text
    from pbd.plan.planner import write_plan
    from pbd.plan.report import markdown

    if out is not None:
        write_plan(plan, out)
    if report is not None:
        write_text(report, markdown(task, plan, demos, figures.result()))


# --- retarget -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Retargeting:
    """A retargeted plan: the trajectory (pbd.io.trajectory.JointTrajectory, joints [rad] or
    [m] at the control rate) and its report (robot.retarget.RetargetReport)."""

    trajectory: object
    report: object


def robot_config(path: PathLike | None = None, rate: float | None = None, speed_factor: float | None = None):
    """A robot config (robot.config; the embedded Panda if None), its control rate [Hz] and
    its velocity limits' scale (0, 1] replaced where given."""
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


def retarget(task, plan, robot=None, out: PathLike | None = None, reduced_speed: bool = False,
             report: PathLike | None = None) -> Retargeting:
    """Map a plan's command onto the robot (robot.retarget: IK, checks, Ruckig timing).

    plan: a plan file or a Plan; robot: a robot config (None: the embedded Panda); out: the
    trajectory to write (pbd-trajectory/1, .csv + .json), written only if every waypoint
    passed; reduced_speed: the TCP at the reduced speed (0.25 m/s) everywhere. The trajectory
    ends pressed into the plan's goal formation through the robot's ``[compliance]`` stiffness
    and placement tolerance (pbd.plan.seating). The press and the clearance checks use the
    holder fit the plan was verified against where it carries one (a CAD mounted millimetres
    off would press the spindle past its seat or short of it), else the task's CAD. A plan whose
    own check says its command goes deeper than 0.5 mm into those supports is refused
    (RetargetError, exit code 2): pbd denoise found no command within it."""
    from pbd.io.trajectory import JointTrajectory, write_trajectory
    from robot.kinematics import RobotModel
    from robot.retarget import retarget as solve

    command, goal, source, fitted, verified = _command(plan, task)
    _refuse_penetrating(command, verified)
    model = RobotModel(robot or robot_config())
    res = solve(command, fitted or task, model, reduced_speed=reduced_speed, goal=goal)
    traj = JointTrajectory(res.joints, model.config.timing.rate_hz, res.timed.t, res.timed.positions,
                           res.timed.velocities, _trajectory_meta(model, source, res.report))
    if out is not None:
        write_trajectory(traj, out)
    if report is not None:
        _write_retarget_report(report, source, model.config.source, res.report)
    return Retargeting(traj, res.report)


def _refuse_penetrating(command: np.ndarray, verified: tuple[float, float] | None) -> None:
    """RetargetError where the plan's own check (``verified``: its command's deepest penetration
    [m] of the geometry it was verified against and where, as edge index + fraction) goes
    beyond PENETRATION: ``pbd denoise`` found no command within it (it warned, and its report
    says where), and an arm driven along it would press a support by that much. None (a plan
    written by hand, or by an older pbd, without that check): taken as it is."""
    from pbd.errors import RetargetError
    from pbd.plan.verify import PENETRATION

    if verified is None or not verified[0] > PENETRATION:
        return
    depth, at = verified
    k = int(np.clip(int(at), 0, len(command) - 1))
    raise RetargetError(k, command[k], f"the plan's command goes {1e3 * depth:.2f} mm into the supports it was "
                                       f"verified against, at its edge {at:.2f} (more than {1e3 * PENETRATION:.1f} mm; "
                                       f"pbd denoise found no command within it, its report says where): not retargeted")


def _command(plan, task) -> tuple[np.ndarray, str | None, str | None, object, tuple[float, float] | None]:
    """A plan's command (n, 4), the formation it ends in (pbd.plan.planner.plan_goal: the label
    it ends pressed into), the file it came from (None for a Plan in memory), the holder fit
    it was verified against (the task with the fitted polygons; None where the plan has none:
    then the task's CAD) and that check's deepest penetration [m] and where (edge index +
    fraction; None where the plan does not say)."""
    from pbd.plan.planner import plan_goal, read_plan

    if isinstance(plan, (str, os.PathLike)):
        data = read_plan(plan, task)
        return data["command"], plan_goal(data), str(plan), data["geometry"], data["verified"]
    check = plan.info.get("verified")
    verified = (check.depth, check.depth_at) if check is not None else None
    return np.asarray(plan.command, dtype=float), plan_goal(plan), None, plan.geometry, verified


def _trajectory_meta(robot, source_plan: str | None, report) -> dict:
    cfg = robot.config
    return {
        "robot": {"model": cfg.model.name, "urdf": robot.urdf, "tcp_frame": cfg.model.tcp_frame},
        "limits": {"velocity": robot.velocity.tolist(), "acceleration": robot.acceleration.tolist(),
                   "jerk": robot.jerk.tolist()},
        "task_frame": cfg.placement.task_frame.tolist(), "grasp": cfg.placement.grasp.tolist(),
        "gripper": {"joint": robot.gripper_joint, "offset": cfg.gripper.offset, "scale": cfg.gripper.scale,
                    "mimic": list(cfg.gripper.mimic)},
        "source_plan": source_plan, "robot_config": _resolved(cfg.source),
        "report": report.to_dict(),
    }


def _resolved(source: str) -> str:
    """A config's source as an absolute path where it is a file (so that a trajectory's robot is
    found from any directory); as given otherwise (a config made in memory)."""
    return str(Path(source).resolve()) if Path(source).is_file() else source


def _write_retarget_report(path: PathLike, source_plan: str | None, robot_source, report) -> None:
    from pbd.io.atomic import write_text

    write_text(path, "# Retargeting report\n\n" + f"plan `{source_plan}`, robot `{robot_source}`\n\n"
               + "\n".join(f"- {line}" for line in report.lines()) + "\n")


# --- execute ----------------------------------------------------------------------------------------


def drives_config(path: PathLike | None = None, bus: str | None = None, channel: str | None = None):
    """A drives config (drivers.config; the embedded CiA 402 one if None), its python-can
    interface and channel replaced where given."""
    from drivers.config import default_drives_path, load_drives_config

    cfg = load_drives_config(path or default_drives_path())
    link = cfg.bus
    if bus:
        link = replace(link, interface=bus)
    if channel:
        link = replace(link, channel=channel)
    return replace(cfg, bus=link)


def virtual_drives(cfg, positions, lockstep: bool = False):
    """A context with simulated drives on the config's channel when its bus is python-can's
    virtual one (drivers.virtual.VirtualDrives; lockstep: stepped with the master on virtual
    time, drivers.lockstep), at joint positions [rad] or [m]; on hardware, a context of None."""
    if cfg.bus.interface != "virtual":
        return nullcontext()
    from drivers.virtual import VirtualDrives

    return VirtualDrives(cfg, positions, lockstep=lockstep)


def execute(trajectory, drives=None, log: PathLike | None = None, approach: bool = False,
            progress: Progress | None = None):
    """Stream a trajectory (a JointTrajectory or a pbd-trajectory/1 file) to the joint drives
    over CAN (drivers.execute): a drivers.execute.Execution. drives: a drives config (None: the
    embedded CiA 402 one); on python-can's virtual bus the drives are simulated, in lockstep
    with the streamer on virtual time (a dry run judged on the drives, not on the host's
    scheduler). log: the directory for bus.log, joints.csv and summary.json; approach: move
    slowly to the first point if the arm is not there (else refuse). MotionStopped if a
    stop request (Ctrl-C, SIGTERM) ended the motion (its .run: the Execution). A dry run says
    what it is (:func:`dry_run_line`) to progress.step once the trajectory passed its checks."""
    from drivers.execute import execute as stream
    from drivers.execute import prepare
    from drivers.streaming import StopReason

    traj = _trajectory(trajectory)
    cfg = drives or drives_config()
    start = prepare(traj, cfg)[0][0]
    if cfg.bus.interface == "virtual":
        (progress or Progress()).step(dry_run_line(cfg))
    with virtual_drives(cfg, start, lockstep=True) as virtual:
        run = stream(traj, cfg, log_dir=Path(log) if log is not None else None, allow_approach=approach,
                     lockstep=getattr(virtual, "lockstep", None))
    if run.result.stop.reason is StopReason.INTERRUPT:
        cycles = run.result.summary()["cycles"]
        raise MotionStopped(f"the arm was brought to a controlled stop after {cycles} cycles", run.result.stop, run)
    return run


def _trajectory(trajectory):
    if isinstance(trajectory, (str, os.PathLike)):
        from pbd.io.trajectory import read_trajectory

        return read_trajectory(trajectory)
    return trajectory


def drives_status(cfg, settle: float = 0.05):
    """Scan the drives of a drives config: (their state, drivers.arm's ArmState: positions
    [rad] or [m], faults, events; each drive's status text), after asking for feedback and
    waiting settle [s] for it. On python-can's virtual bus the drives are simulated."""
    import time

    from drivers.arm import ArmDriver
    from drivers.bus import open_bus

    with virtual_drives(cfg, None):
        bus = open_bus(cfg.bus)
        try:
            with ArmDriver(cfg, bus) as arm:
                arm.request_feedback()
                time.sleep(settle)
                return arm.read_state(), [f.status for f in arm.protocol.feedback]
        finally:
            bus.shutdown()


def status_lines(cfg, state, status: list[str]) -> list[str]:
    """``pbd drives status``'s table of :func:`drives_status`: per joint its node, state,
    position [rad] or [m] and fault; then the events."""
    lines = [f"{cfg.protocol.family} drives on {cfg.bus.interface}:{cfg.bus.channel}",
             f"{'joint':22s} {'node':>4s} {'state':26s} {'position':>10s} fault"]
    for j, name in enumerate(cfg.names):
        fault = next((f"0x{c:04X} {t}" for n, c, t in state.faults if n == name), "-")
        lines.append(f"{name:22s} {cfg.joints[j].node_id:4d} {status[j][:26]:26s} {state.positions[j]:10.5f} {fault}")
    return lines + [f"event: {e}" for e in state.events]


def dry_run_line(cfg) -> str:
    """What a dry run on virtual drives is, in one line (the drives config's watchdogs)."""
    return (f"dry run: virtual {cfg.protocol.family} drives on python-can's virtual bus '{cfg.bus.channel}', "
            f"in lockstep with the streamer on virtual time (feedback watched over "
            f"{cfg.stream.feedback_timeout_cycles} cycles, setpoints over {cfg.protocol.command_timeout:g} s, "
            f"heartbeats over {cfg.protocol.heartbeat_timeout:g} s; no jitter by construction)")


def execution_lines(run, cfg, log_dir: PathLike | None = None) -> list[str]:
    """``pbd execute``'s summary of an Execution: stop reason, following error [rad or m],
    timing [us, ms], bus load [%]."""
    s = run.result.summary()
    ferr = float(np.nanmax(s["max_following_error"])) if s["max_following_error"] else float("nan")
    approach = f", after a {run.approach_cycles}-cycle approach" if run.approach_cycles else ""
    timing = s["not_measured"]["reason"] if s["not_measured"] else (
        f"cycle jitter p50 {s['jitter_us']['p50']:.0f} us, p99 {s['jitter_us']['p99']:.0f} us, max "
        f"{s['jitter_us']['max']:.0f} us; {s['deadline_misses']} deadline misses; "
        f"command-to-feedback p50 {s['latency_ms']['p50']:.2f} ms")
    load = s["bus_load"]
    measured = "not measured" if load["measured"] is None else f"{100 * load['measured']:.1f} %"
    return [f"stop reason: {s['stop_reason']} after {s['cycles']} cycles ({s['duration']:.2f} s at "
            f"{cfg.protocol.rate_hz:g} Hz{approach})",
            f"max following error {ferr:.5f}; {timing}",
            f"bus load: planned {100 * run.result.planned_load:.1f} % (worst case), measured {measured} over "
            f"{load['measured_over']}; at rest: {'yes' if s['at_rest'] else 'NOT CONFIRMED'}"
            + (f"; logs in {log_dir}/" if log_dir else "")]


def export(trajectory: PathLike, bag: PathLike, plan: PathLike | None = None, log: PathLike | None = None,
           start_ns: int = 0):
    """Write a run as a ROS 2 bag (pbd.io.rosbag.write_bag: rosbags, MCAP storage, no ROS
    installation): the trajectory (pbd-trajectory/1) as one JointTrajectory and one commanded
    JointState per sample, world -> task on /tf_static; with plan (pbd-plan/1) its command as a
    nav_msgs Path of body poses in the task frame [m, rad] and its segments' demonstrated and
    derived paths as MarkerArrays; with log (the directory of pbd execute --log) the measured
    JointStates [rad or m], summary.json as JSON and a DiagnosticArray with the stop reason.
    bag: ``*.mcap`` for one MCAP file, any other name for a rosbag2 directory; never replaced.
    Stamps: start_ns [ns] plus t [s] (default 0: the same inputs give the same bytes). Returns
    a pbd.io.rosbag.BagSummary (topics, message counts, duration [s]); bad input is an
    InputError (exit code 2)."""
    from pbd.io.rosbag import write_bag

    return write_bag(trajectory, bag, plan_path=plan, log_dir=log, start_ns=start_ns)


# --- preview and report -----------------------------------------------------------------------------


def preview(task, trajectory: PathLike, html: PathLike | None = None, plan: PathLike | None = None,
            robot: PathLike | None = None):
    """The meshcat scene of a trajectory file: the robot, holder and spindle animated, with the
    plan's demonstrated and derived paths (plan: default the trajectory's source plan) and its
    holder fit in place of the task's CAD where it carries one; the self-contained page written
    to html if given. Returns (the meshcat Visualizer, frames)."""
    import contextlib
    import io

    import meshcat

    from pbd.io.atomic import write_text
    from robot.kinematics import RobotModel
    from robot.preview import build_scene

    traj = _trajectory(trajectory)
    model = RobotModel(_preview_robot(traj, robot))
    if traj.joints != model.joints:
        raise InputError(f"{trajectory}: joints {traj.joints} are not the robot's {model.joints}")
    paths, holder = _drawn_paths(plan or traj.meta.get("source_plan"), task)
    with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints its URL itself
        vis = meshcat.Visualizer()
    frames = build_scene(vis, model, holder or task, traj.positions, traj.rate_hz, paths)
    if html is not None:
        write_text(html, vis.static_html())
    return vis, frames


def _preview_robot(traj, robot: PathLike | None):
    """The robot config a preview draws: robot if given, else the trajectory's file, else the
    embedded config of the trajectory's robot model (by name), else the Panda."""
    from robot.config import embedded_robot_path, load_default_robot, load_robot_config

    if robot is not None and not Path(robot).is_file():
        raise InputError(f"{robot}: robot config not found (no such file)")
    source = robot or traj.meta.get("robot_config")
    if source and Path(source).is_file():
        return load_robot_config(source)
    named = embedded_robot_path(str(traj.meta.get("robot", {}).get("model", "")))
    return load_robot_config(named) if named else load_default_robot()


def _drawn_paths(plan_file, task) -> tuple[dict, object]:
    """The plan's command (derived) and demonstrated paths in (y, z) [m] with their colours, and
    the holder fit it carries (the task with the fitted polygons, drawn in place of the CAD;
    None where it has none or there is no plan)."""
    from pbd.plan.planner import read_plan
    from robot.preview import DEMO_COLOR, DERIVED_COLOR

    if plan_file is None or not Path(plan_file).is_file():
        return {}, None
    plan = read_plan(plan_file, task)
    paths = {"derived": (plan["command"][:, :2], DERIVED_COLOR)}
    for i, seg in enumerate(plan.get("segments", [])):
        pts = np.asarray(seg.get("demonstrated", []), dtype=float)
        if pts.ndim == 2 and len(pts) > 1 and np.all(np.isfinite(pts)):
            paths[f"demonstrated_{i}"] = (pts[:, :2], DEMO_COLOR)
    return paths, plan["geometry"]


def verify(task, trajectory, plan: PathLike | None = None, demos=None, model=None, log: PathLike | None = None,
           robot: PathLike | None = None, settings=None, out: PathLike | None = None):
    """Closed-loop execution in simulation (pbd.verify): the trajectory's motion (or, with log, the
    measured joints of its execution) run through the quasi-static contact model with the arm's
    compliance, against the true holder where the demonstrations carry it, else the model's fit
    (model: a file or CSpaceModel), the holder fit the plan carries or the task's CAD; with settings.error, settings.trials
    placements drawn around it. Also the two baselines (copying the teacher from demos, the
    straight line between the plan's via points). A pbd.verify.stage.Verification; verify.json
    written to out if given."""
    from pbd.plan.planner import read_plan
    from pbd.verify.stage import VerifySettings, truth_of, verify_trajectory, write_verification
    from robot.kinematics import RobotModel

    traj = _trajectory(trajectory)
    plan_file = _source_plan(traj, plan)
    plan_data = read_plan(plan_file, task) if plan_file is not None else None
    fitted = load_model(model, task) if model is not None else None
    settings = settings or VerifySettings()
    arm = RobotModel(_preview_robot(traj, robot))
    _same_placement(traj, arm.config)
    result = verify_trajectory(task, traj, arm, plan_data, demos, truth_of(task, demos), fitted, log, settings)
    if out is not None:
        write_verification(result, out, str(trajectory) if not hasattr(trajectory, "joints") else traj.source,
                           settings.seed)
    return result


def _same_placement(traj, cfg) -> None:
    """Warn where the robot config puts the task or holds the spindle elsewhere than the
    trajectory was made for (its sidecar's task_frame and grasp): forward kinematics uses the
    config's, so the motion verified is shifted by the difference."""
    for key, mine in (("task_frame", cfg.placement.task_frame), ("grasp", cfg.placement.grasp)):
        theirs = np.asarray(traj.meta.get(key, mine), dtype=float)
        if theirs.shape == (4, 4) and not np.allclose(theirs, mine, atol=1e-9):
            log.warning("the robot config's %s differs from the trajectory's (by up to %.2f mm): verifying with "
                        "the config's", key, 1e3 * float(np.abs(theirs[:3, 3] - mine[:3, 3]).max()))


def _source_plan(traj, plan: PathLike | None) -> Path | None:
    """The plan given, else the trajectory's source plan where it is found (as written, or
    beside the trajectory); None if neither is there."""
    if plan is not None:
        return Path(plan)
    named = traj.meta.get("source_plan")
    if not named:
        return None
    for path in (Path(named), Path(traj.source).parent / Path(named).name):
        if path.is_file():
            return path
    return None


def report(run_dir: PathLike, task=None, out: PathLike | None = None) -> tuple[Path, Path]:
    """One HTML page and its Markdown over a run directory (pbd.run_report): their paths."""
    from pbd.run_report import write_report

    return write_report(Path(run_dir), task or load_task(), Path(out) if out else None)


# --- run ----------------------------------------------------------------------------------------------


@dataclass
class RunResult:
    """What ``pbd run`` did: ok (every check passed and the motion completed), the files."""

    ok: bool
    out: Path
    report: Path
    stop: object  # the motion's drivers.streaming.Stop (its .reason a StopReason)

    def lines(self, seconds: float) -> list[str]:
        """Where everything is, after seconds [s] of work."""
        out = self.out
        return [f"done in {seconds:.1f} s; demonstrations in {out / 'demos'}/, model {out / 'model.json'}, "
                f"plan {out / 'plan.json'}, trajectory {out / 'trajectory.csv'}, execution logs {out / 'execute'}/",
                f"report: {self.report}", f"preview page: {out / 'preview.html'}"]


def run(out: PathLike = "pbd-run", progress: Progress | None = None) -> RunResult:
    """The whole chain on the embedded default, files under out: validate, simulate (a
    cross-check of the simulator), truth checks, fit, denoise, retarget, execute on virtual
    CiA 402 drives in lockstep, verify (closed loop in simulation against the true holder, with
    the baselines and a success curve), preview, report. Each step's line goes to progress.step;
    ok only if the checks pass, the motion completed and the spindle seated."""
    from pbd.sim.reproduction import compare_sets

    progress = progress or Progress()
    say = progress.step
    out, task = Path(out), load_task()
    say(f"pbd run: task '{task.name}' (embedded default)")
    embedded = load_demos([default_demos_dir()], task)
    say(f"1. validate: {len(embedded)} embedded demonstrations pass ({default_demos_dir()})")
    seed = int(embedded[0].seed or 0)
    simulate(None, len(embedded), seed, None, min(len(embedded), os.cpu_count() or 1), progress, out / "demos")
    again, bad = validate_paths([out / "demos"], task)
    if bad:
        raise RejectedDemos(bad, exit_code=1)
    agreement = compare_sets(again, embedded)
    say(f"2. simulate: {len(again)} demonstrations (seed {seed}) -> {out / 'demos'}/, {agreement.describe()}")
    if not agreement.agrees:
        # a cross-check of the simulator on this machine: the chain below runs on the embedded set
        log.warning("the simulator here does not reproduce the embedded set (step 2); the rest of the run "
                    "uses the embedded set and is not affected")
    say("3. check:")
    ok, lines = truth_checks(task, embedded)
    for line in lines:
        say(line)
    _run_fit_and_denoise(task, embedded, out, progress)
    stop, seated = _run_on_the_robot(task, embedded, out, say)
    page, md = report(out, task)
    say(f"10. report: {page} (and {md})")
    return RunResult(ok and completed(stop) and seated, out, page, stop)


def completed(stop) -> bool:
    """Whether a motion's Stop (drivers.streaming) is the trajectory run to its end."""
    from drivers.streaming import StopReason

    return stop.reason is StopReason.COMPLETED


def _run_fit_and_denoise(task, demos, out: Path, progress: Progress) -> None:
    """pbd run's steps 4 and 5: the model and the plan, with their reports."""
    from pbd.learn.report import summary_lines

    res = fit(task, demos, out=out / "model.json", report=out / "model.md", progress=progress)
    ident = sum(f.identified for f in res.fits.values())
    progress.step(f"4. fit: {len(res.fits)} primitive C-surfaces ({ident} identified) -> {out / 'model.json'}, "
                  f"report {out / 'model.md'}")
    for line in summary_lines(res):
        progress.step(f"     {line}")
    plan = denoise(task, demos, out / "model.json", out / "plan.json", out / "plan.md")
    demo_len = float(np.median([task.path_length(d.q) for d in demos]))
    roadmap = sum(s.method == "roadmap" for s in plan.segments)
    refused = f", {len(plan.refused)} refused (label contradicted by the data)" if plan.refused else ""
    progress.step(f"5. denoise: {len(plan.segments)} segments ({roadmap} by the roadmap, the rest the projected "
                  f"demonstration{refused}); sequence of {len(plan.sequence)} states; command "
                  f"{1e3 * task.path_length(plan.command):.0f} mm vs median demonstration {1e3 * demo_len:.0f} mm "
                  f"-> {out / 'plan.json'}")


def _run_on_the_robot(task, demos, out: Path, say: Callable[[str], None]) -> tuple[object, bool]:
    """pbd run's steps 6 to 9: retarget, execute on virtual CiA 402 drives, verify, preview; the
    motion's Stop and whether the verification seated the spindle."""
    from pbd.plan.seating import pushes

    rep = retarget(task, out / "plan.json", out=out / "trajectory.csv", report=out / "trajectory.md").report
    say(f"6. retarget: {rep.waypoints} waypoints through IK, {rep.duration:.2f} s at {rep.rate_hz:g} Hz, "
        f"deviation {1e3 * rep.max_position_deviation:.3f} mm / {np.degrees(rep.max_angle_deviation):.3f} deg, "
        f"min clearance {1e3 * rep.min_clearance:.1f} mm"
        + (f", ends pressed into the goal ({pushes(rep.seat_forces)}; margin {rep.seat_margin:.2f} N over the "
           f"placement tolerance)" if rep.seat_forces else "")
        + f" -> {out / 'trajectory.csv'}")
    drives = drives_config()
    try:
        run = execute(out / "trajectory.csv", drives, log=out / "execute", progress=QUIET)
    except MotionStopped as exc:  # the rest of the run is not wanted: keep what is written
        say(_execute_step_line(exc.run, drives, out))
        exc.what = f"{exc.what} in step 7 (execute); the files written so far are kept in {out}/"
        raise
    say(_execute_step_line(run, drives, out))
    seated = _verify_step(task, demos, out, say)
    _, frames = preview(task, out / "trajectory.csv", out / "preview.html", out / "plan.json")
    say(f"9. preview: {frames} animation frames -> {out / 'preview.html'} (open it in a browser; works offline)")
    return run.result.stop, seated


#: pbd run's success curve: placement error 0, 1, 2 and 3 mm (0 to 1.5 deg), 2 trials a level (a picture;
#: pbd verify --curve gives it with more)
RUN_CURVE = {"curve_levels": 4, "curve_trials": 2}


def _verify_step(task, demos, out: Path, say: Callable[[str], None]) -> bool:
    """pbd run's step 8: the trajectory and the baselines against the true holder, once each, and
    the success curve -> out/verify.json; whether the trajectory seated the spindle."""
    from pbd.verify.campaign import default_jobs
    from pbd.verify.stage import VerifySettings

    settings = VerifySettings(jobs=default_jobs(), **RUN_CURVE)
    v = verify(task, out / "trajectory.csv", out / "plan.json", demos, settings=settings, out=out / "verify.json")
    say(f"8. verify (closed loop in simulation, {v.geometry}): {v.command.line()} -> {out / 'verify.json'}")
    for line in v.lines()[2:]:
        if not line.startswith("command:"):
            say(f"     {line}")
    return v.command.seated == v.command.trials


def _execute_step_line(run, drives, out: Path) -> str:
    sm = run.result.summary()
    return (f"7. execute (virtual CiA 402 drives in lockstep, {drives.protocol.rate_hz:g} Hz, feedback watched over "
            f"{drives.stream.feedback_timeout_cycles} cycles): {sm['stop_reason']}, "
            f"{sm['cycles']} cycles, max following error {np.nanmax(sm['max_following_error']):.4f} rad, "
            + (sm["not_measured"]["reason"] if sm["not_measured"] else
               f"jitter p99 {sm['jitter_us']['p99']:.0f} us, {sm['deadline_misses']} deadline misses")
            + f" -> {out / 'execute'}/")


# --- teach --------------------------------------------------------------------------------------------


def save_recording(demo, out: PathLike, task):
    """Write a recording into directory out under its name, or the next free one if a
    recording of that name is there (pbd.io.demo.write_new_demo: never replaced), and read it
    back as pbd validate would: (the CSV written, the demonstration read back)."""
    from pbd.io.demo import read_demo, write_new_demo

    csv_path, _ = write_new_demo(demo, Path(out))
    return csv_path, read_demo(csv_path, task)


def session_ended(ended: str, demo, csv_path: Path):
    """The error for a teaching session that ended early (ended: why), the recording kept in
    csv_path: an Interrupted (exit code 130) for Ctrl-C, else a drivers.errors.DriverError."""
    from drivers.errors import DriverError
    from pbd.exits import interrupted
    from pbd.teach.robot import INTERRUPTED

    kept = f"the {len(demo)} samples recorded over {demo.t[-1]:.2f} s are kept in {csv_path}"
    return interrupted(kept) if ended == INTERRUPTED else DriverError(f"{ended}: {kept}")


def teach_from_tracker(task, export: PathLike, mapping: PathLike | None = None, name: str | None = None,
                       **units):
    """A demonstration from a tracker's CSV export (pbd.teach.tracker): mapping is a TOML with a
    [tracker] table (column names, units); units: time_unit ("s", "ms", "us"), length_unit
    ("m", "mm"), angle_unit ("rad", "deg"), overriding it."""
    from pbd.teach.tracker import load_mapping, read_tracker_export

    return read_tracker_export(export, task, load_mapping(mapping, **units), name=name)


def teach_from_robot(task, drives=None, robot: PathLike | None = None, rate_hz: float = 200.0,
                     duration: float | None = None, name: str | None = None, follow: PathLike | None = None,
                     progress: Progress | None = None):
    """A demonstration recorded from the arm's joints (pbd.teach.robot.record) at rate_hz [Hz]
    for at most duration [s]: a pbd.teach.robot.Recording (its .demo, and .ended: None, or why
    the session ended early, its samples kept). On python-can's virtual bus the simulated drives
    are stepped with the master on virtual time (drivers.lockstep), with the config's
    watchdogs; follow (a demonstration file) has a Follower move them along it and type its
    labels, a dry run of teaching. On hardware: the wall clock, labels typed on stdin."""
    import sys

    from drivers.arm import ArmDriver
    from drivers.bus import open_bus
    from pbd.teach.robot import Annotator, Follower, record
    from robot.kinematics import RobotModel

    say = (progress or Progress()).step
    cfg, model = drives or drives_config(), RobotModel(robot_config(robot))
    if follow and cfg.bus.interface != "virtual":
        raise InputError("--follow moves virtual drives: it needs --bus virtual")
    follower = Follower(_read(follow, task), model, cfg.names) if follow else None
    if follower is None:
        say("teaching: move the arm by hand; type the new contact formation's label and Enter at each change, "
            "q to finish")
    with virtual_drives(cfg, follower.start_positions() if follower else None, lockstep=True) as drives_sim:
        raw = open_bus(cfg.bus)
        bus = drives_sim.master_bus(raw) if drives_sim is not None else raw
        try:
            with ArmDriver(cfg, bus, drives_sim.master_clock() if drives_sim is not None else None) as arm:
                annot = Annotator(None if follower else sys.stdin, clock=arm.clock.now)
                if follower is not None:
                    follower.start(drives_sim, annot)
                where = " (virtual drives in lockstep, on virtual time)" if arm.clock.lockstep else ""
                say(f"teaching: recording at {rate_hz:g} Hz{where} (Ctrl-C ends it and keeps what was recorded)")
                rec = record(arm, model, task, rate_hz=rate_hz, annotator=annot, duration=duration,
                             name=name or (Path(follow).stem + "_taught" if follow else "taught"))
        finally:
            if bus is not raw:
                bus.shutdown()  # the lockstep wrapper only
            raw.shutdown()
    if rec.out_of_plane > 0.005:
        say(f"warning: the spindle left the task plane by {1e3 * rec.out_of_plane:.1f} mm")
    return rec
