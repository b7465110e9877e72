"""The run report: one HTML page (pictures inline) and a Markdown twin over a run directory
(what ``pbd run`` writes): the regression table, the noise-removal table with its baselines, and
pictures -- each segment's demonstrated vs derived path, spindle configurations in the task
plane along the command, the joint trajectories against their limits, the streaming jitter.

The jitter is drawn for an execution log on the wall clock (the timing mode); a lockstep one
(summary.json's clock "lockstep": virtual time, nothing measured) gets a sentence saying so
instead of a histogram of zeros. Logs written before summary.json said which timing it had
(its timing figures as zeros, no not_measured) are read by their clock.
"""

from __future__ import annotations

import base64
import html
import json
import logging
from pathlib import Path

import numpy as np

from pbd.errors import InputError
from pbd.io.atomic import replacing, write_text
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int) -> Path:
    """The figure as a PNG at path, written atomically (pbd.io.atomic); closes the figure."""
    try:
        with replacing(path, binary=True) as (fh,):
            fig.savefig(fh, format="png", dpi=dpi)
    finally:
        _plt().close(fig)
    return path


def plot_segments(plan: dict, path: Path, limit: int = 48) -> Path:
    """Small multiples: each segment's demonstrated (red) and derived (green) body-origin path."""
    plt = _plt()
    segs = plan["segments"][:limit]
    n = len(segs)
    cols = 8
    rows = max(1, int(np.ceil(n / cols)))
    fig, axes = plt.subplots(rows, cols, figsize=(2.0 * cols, 2.0 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, s in zip(axes.flat, segs):
        d, v = np.asarray(s["demonstrated"]), np.asarray(s["derived"])
        ax.set_axis_on()
        ax.plot(1e3 * d[:, 0], 1e3 * d[:, 1], color="#d02020", lw=0.8)
        if len(v):
            ax.plot(1e3 * v[:, 0], 1e3 * v[:, 1], color="#10a010", lw=1.2)
        ax.set_title(f"{s['demo']} #{s['index']} ({s['method'][0]})", fontsize=7)
        ax.tick_params(labelsize=5)
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle("demonstrated (red) and derived (green) paths of the body origin, y-z [mm]", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=110)


def plot_configurations(task: TaskGeometry, command: np.ndarray, path: Path, count: int = 14) -> Path:
    """The supports and the spindle (body and head) at configurations along the command."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 5))
    for s in task.supports:
        v = np.vstack([s.polygon.vertices, s.polygon.vertices[:1]])
        ax.fill(1e3 * v[:, 0], 1e3 * v[:, 1], color="#e07020", alpha=0.6)
    idx = np.unique(np.linspace(0, len(command) - 1, count).astype(int))
    cmap = plt.get_cmap("viridis")
    for n, k in enumerate(idx):
        c = cmap(n / max(len(idx) - 1, 1))
        for part in ("body", "head"):
            v = task.part_vertices(command[k], part)
            v = np.vstack([v, v[:1]])
            ax.plot(1e3 * v[:, 0], 1e3 * v[:, 1], color=c, lw=1.0)
    ax.plot(1e3 * command[:, 0], 1e3 * command[:, 1], color="#10a010", lw=0.8, label="command (body origin)")
    ax.set_aspect("equal")
    ax.set_xlabel("y [mm]")
    ax.set_ylabel("z [mm]")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("spindle configurations along the command, first (dark) to last (light)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=110)


def plot_joints(traj, path: Path, lower: np.ndarray, upper: np.ndarray) -> Path:
    """Each joint's position against its limits, and its velocity against its limit."""
    plt = _plt()
    n = len(traj.joints)
    vmax = np.asarray(traj.meta.get("limits", {}).get("velocity", [np.nan] * n))
    fig, axes = plt.subplots(n, 2, figsize=(10, 1.4 * n), squeeze=False, sharex=True)
    for j in range(n):
        a, b = axes[j]
        a.plot(traj.t, traj.positions[:, j], lw=1)
        a.axhline(lower[j], color="k", ls="--", lw=0.7)
        a.axhline(upper[j], color="k", ls="--", lw=0.7)
        a.set_ylabel(traj.joints[j].replace("panda_", ""), fontsize=7)
        b.plot(traj.t, traj.velocities[:, j], lw=1, color="#c06000")
        b.axhline(vmax[j], color="k", ls="--", lw=0.7)
        b.axhline(-vmax[j], color="k", ls="--", lw=0.7)
        for ax in (a, b):
            ax.tick_params(labelsize=6)
    axes[0, 0].set_title("position (limits dashed)", fontsize=8)
    axes[0, 1].set_title("velocity (limits dashed)", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.tight_layout()
    return _save(fig, path, dpi=100)


def plot_jitter(lateness_us: np.ndarray, period_us: float, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.hist(lateness_us, bins=60, color="#4060c0")
    ax.set_yscale("log")
    ax.axvline(period_us, color="r", ls="--", lw=0.8, label="one period")
    ax.set_xlabel("cycle start after its deadline [us]")
    ax.set_ylabel("cycles")
    ax.legend(fontsize=7)
    ax.set_title("streaming jitter", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=110)


def timing_measured(summary: dict) -> bool:
    """Whether an execution's summary.json has measured timing: not in lockstep (its clock; a
    log from before the clock was recorded ran on the wall clock)."""
    return summary.get("clock", "wall") != "lockstep" and not summary.get("not_measured")


def _md_tables_to_html(md: str) -> str:
    """Markdown (headings, paragraphs, pipe tables, `code`) to HTML: enough for our reports."""
    out, table = [], []

    def inline(text):
        parts = html.escape(text).split("`")
        return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))

    def flush():
        if table:
            rows = [r for r in table if not set(r.replace("|", "").strip()) <= {"-", ":", " "}]
            cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows]
            out.append("<table><tr>" + "".join(f"<th>{inline(c)}</th>" for c in cells[0]) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in cells[1:])
                       + "</table>")
            table.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level + 1}>{inline(line.lstrip('#').strip())}</h{level + 1}>")
        elif line.strip():
            out.append(f"<p>{inline(line)}</p>")
    flush()
    return "\n".join(out)


def write_report(run_dir: Path, task: TaskGeometry, out_dir: Path | None = None) -> tuple[Path, Path]:
    """report.html and report.md (with PNGs) for a run directory; returns their paths."""
    from pbd.io.trajectory import read_trajectory
    from pbd.plan.planner import read_plan

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir else run_dir / "report"
    need = ["model.md", "plan.json", "plan.md", "trajectory.csv"]
    missing = [n for n in need if not (run_dir / n).exists()]
    if missing:
        raise InputError(f"{run_dir}: not a run directory (missing {', '.join(missing)}); run pbd run first")
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = read_plan(run_dir / "plan.json")
    traj = read_trajectory(run_dir / "trajectory.csv")
    from robot.config import load_default_robot
    from robot.kinematics import RobotModel

    robot = RobotModel(load_default_robot())
    pics = {"segments": plot_segments(plan, out_dir / "segments.png"),
            "configurations": plot_configurations(task, plan["command"], out_dir / "configurations.png"),
            "joints": plot_joints(traj, out_dir / "joints.png", robot.lower, robot.upper)}
    summary = None
    exe = run_dir / "execute"
    if (exe / "joints.csv").exists() and (exe / "summary.json").exists():
        summary = json.loads((exe / "summary.json").read_text())
        data = np.genfromtxt(exe / "joints.csv", delimiter=",", names=True)
        if timing_measured(summary) and "lateness_us" in data.dtype.names:
            period = 1e6 * float(np.median(np.diff(data["t"]))) if len(data) > 1 else 0.0
            pics["jitter"] = plot_jitter(data["lateness_us"], period, out_dir / "jitter.png")
    rep = traj.meta.get("report", {})
    lines = [f"# pbd run: {task.name}", ""]
    if rep:
        lines += [f"Trajectory: {rep['duration']:.2f} s at {rep['rate_hz']:g} Hz, deviation from the plan "
                  f"{1e3 * rep['max_position_deviation']:.3f} mm / {np.degrees(rep['max_angle_deviation']):.3f} deg, "
                  f"min clearance {1e3 * rep['min_clearance']:.1f} mm, min manipulability "
                  f"{rep['min_manipulability']:.3f}.", ""]
    notes = {}  # pictures not drawn: name -> the sentence in their place
    if summary:
        if timing_measured(summary):
            timing = (f"jitter p99 {summary['jitter_us']['p99']:.0f} us, {summary['deadline_misses']} deadline "
                      f"misses.")
        else:
            from drivers.streaming import NOT_MEASURED

            reason = (summary.get("not_measured") or {}).get("reason", NOT_MEASURED)
            timing = f"{reason}."
            notes["jitter"] = (f"No jitter histogram ({reason}): the execution was stepped on virtual time, one "
                               f"period per cycle, so its cycle times say nothing about the host; the timing "
                               f"mode (tools/bench_streaming.py) measures them.")
            (out_dir / "jitter.png").unlink(missing_ok=True)  # a histogram of an earlier run would mislead
        lines += [f"Execution on virtual drives: {summary['stop_reason']}, {summary['cycles']} cycles, max following "
                  f"error {np.nanmax(summary['max_following_error']):.4f}, {timing}", ""]
    body = [(run_dir / "model.md").read_text(), (run_dir / "plan.md").read_text()]
    md = "\n".join(lines) + "\n" + "\n\n".join(body) + "\n\n## Pictures\n\n" + "\n".join(
        f"![{k}]({p.name})" for k, p in pics.items()) + "\n" + "".join(
        f"\n### {k}\n\n{text}\n" for k, text in notes.items())
    write_text(out_dir / "report.md", md)
    imgs = "".join(f'<h3>{k}</h3><img alt="{k}" src="data:image/png;base64,'
                   f'{base64.b64encode(p.read_bytes()).decode()}" style="max-width:100%">' for k, p in pics.items())
    imgs += "".join(f"<h3>{k}</h3><p>{html.escape(text)}</p>" for k, text in notes.items())
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>pbd run report</title><style>"
            "body{font-family:sans-serif;margin:2em;max-width:1400px} table{border-collapse:collapse;font-size:11px}"
            "td,th{border:1px solid #ccc;padding:2px 4px} code{font-size:10px}</style></head><body>"
            + _md_tables_to_html("\n".join(lines)) + "".join(_md_tables_to_html(b) for b in body)
            + "<h2>Pictures</h2>" + imgs + "</body></html>")
    write_text(out_dir / "report.html", page)
    return out_dir / "report.html", out_dir / "report.md"
