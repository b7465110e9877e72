"""The motions a verification runs: the spindle pose the arm commands, over time.

- From a joint trajectory (pbd-trajectory/1): forward kinematics of its joints at the
  verification rate (robot.kinematics.RobotModel.cspace: the kinematic contract of
  ../shared/spec/formats.md, TCP pose and grasp back to (y, z, theta, delta)).
- From an execution log (drivers.execute's joints.csv): the same of the *measured* joints.
- Two baselines, retargeted and timed by the same code as the command (robot.retarget):
  copying the teacher, the demonstration of median length with only its tracker noise smoothed
  out (pbd.plan.smoothing.smooth_track); and the straight line, in C-space, between the
  command's via points (the plan's ``command_via_points``).

Units: t [s], lengths [m], angles [rad].
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from pbd.errors import InputError
from pbd.verify.trial import Motion


def resampled(t: np.ndarray, positions: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples of (t, positions) at about rate_hz [Hz], or faster: every k-th, k the ratio of the
    rates rounded down (a ratio within 1e-6 of a whole number is that number, so that the last
    bit of a time step cannot change k), at least 1; the last sample always kept."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    k = max(1, int(np.floor(1.0 / (rate_hz * dt) + 1e-6)))
    keep = np.unique(np.r_[np.arange(0, len(t), k), len(t) - 1])
    return t[keep] - t[0], positions[keep]


def joint_motion(name: str, t: np.ndarray, positions: np.ndarray, robot, rate_hz: float) -> Motion:
    """The spindle poses commanded by joint positions (n, n_joints) at times t [s]."""
    ts, qs = resampled(np.asarray(t, dtype=float), np.asarray(positions, dtype=float), rate_hz)
    q, _ = robot.cspace(qs)
    return Motion(name, ts, q)


def trajectory_motion(traj, robot, rate_hz: float, name: str = "command") -> Motion:
    """A trajectory's motion (pbd.io.trajectory.JointTrajectory; robot: its RobotModel)."""
    if list(traj.joints) != list(robot.joints):
        raise InputError(f"{traj.source or 'trajectory'}: joints {traj.joints} are not the robot's {robot.joints}")
    return joint_motion(name, traj.t, traj.positions, robot, rate_hz)


def read_measured_joints(log_dir: str | Path, joints: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """t [s] and measured positions (n, len(joints)) from an execution log's joints.csv; an
    InputError naming the file, the line and what is wrong if it does not hold them."""
    path = Path(log_dir) / "joints.csv"
    if not path.is_file():
        raise InputError(f"{path}: no execution log here (joints.csv, written by pbd execute --log)")
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    want = ["t"] + [f"{j}.meas" for j in joints]
    header = rows[0] if rows else []
    missing = [c for c in want if c not in header]
    if missing:
        raise InputError(f"{path}:1: the log lacks column(s) {', '.join(missing)} (its joints are not the robot's)")
    cols = [header.index(c) for c in want]
    data = []
    for n, row in enumerate(rows[1:], start=2):
        try:
            values = [float(row[c]) for c in cols]
        except (ValueError, IndexError):
            raise InputError(f"{path}:{n}: not a number in the measured positions") from None
        if not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{n}: a non-finite measured position")
        data.append(values)
    if len(data) < 2:
        raise InputError(f"{path}: fewer than two samples")
    arr = np.asarray(data)
    back = np.flatnonzero(np.diff(arr[:, 0]) <= 0)
    if len(back):
        raise InputError(f"{path}:{int(back[0]) + 3}: t does not increase ({arr[back[0] + 1, 0]:g} s after "
                         f"{arr[back[0], 0]:g} s)")
    return arr[:, 0], arr[:, 1:]


def log_motion(log_dir: str | Path, robot, rate_hz: float) -> Motion:
    """The motion of the measured joints of an execution log."""
    t, positions = read_measured_joints(log_dir, list(robot.joints))
    return joint_motion("measured", t, positions, robot, rate_hz)


def teacher_path(task, demos) -> tuple[np.ndarray, str]:
    """Copying the teacher: the demonstration of median length (the lower median of an even
    count) with its tracker noise smoothed out, (n, 4), and its name."""
    from pbd.plan.smoothing import smooth_track

    smooth = [smooth_track(d.q, keep_ends=False) for d in demos]  # its ends are tracker readings too
    lengths = [task.path_length(p) for p in smooth]
    k = int(np.argsort(lengths, kind="stable")[(len(lengths) - 1) // 2])
    return smooth[k], demos[k].name


def via_point_path(plan: dict) -> np.ndarray:
    """The straight line (C-space) between the command's via points, (n, 4): the plan's
    ``command_via_points``; an InputError if the plan has none (a plan written before them)."""
    via = plan.get("command_via_points")
    if not isinstance(via, list) or len(via) < 2:
        raise InputError("the plan lists no command_via_points (denoise it again to verify the via-point baseline)")
    ok = all(isinstance(p, list) and len(p) == 4 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                          and np.isfinite(v) for v in p) for p in via)
    if not ok:
        raise InputError("the plan's command_via_points must be [y, z, theta, delta] points of four finite numbers")
    return np.asarray(via, dtype=float)


def retargeted_motion(name: str, path: np.ndarray, task, robot, rate_hz: float, goal: str | None = None
                      ) -> tuple[Motion, float]:
    """A C-space path retargeted onto the robot as the command is (robot.retarget.retarget: IK,
    checks, Ruckig time law, the end pressed into the goal formation ``goal``), its motion and its
    duration [s]."""
    from robot.retarget import retarget

    res = retarget(np.asarray(path, dtype=float), task, robot, goal=goal)
    return joint_motion(name, res.timed.t, res.timed.positions, robot, rate_hz), float(res.timed.duration)
