"""The run report: one HTML page (pictures inline) and a Markdown twin over a run directory
(what ``pbd run`` writes): the regression table, the noise-removal table with its baselines, and
pictures -- each segment's demonstrated vs derived path, spindle configurations in the task
plane along the command, the joint trajectories against their limits, the streaming jitter.

The jitter is drawn for an execution log on the wall clock (the timing mode); a lockstep one
(summary.json's clock "lockstep": virtual time, nothing measured) gets a sentence saying so
instead of a histogram of zeros. Logs written before summary.json said which timing it had
(its timing figures as zeros, no not_measured) are read by their clock.

Where the run directory holds ``verify.json`` (``pbd verify``'s pbd-verify/1: the trajectory
run closed loop through the quasi-static contact model with the arm's compliance), a
verification section: each motion's summary (seated of trials, jams, the largest support force
[N], time to seat [s]), what was trusted (holder, goals, compliance, placement error), the
baselines left out and why, the success rate [%] against the placement error (position [mm],
angle [deg]) and one trial's support forces [N] over time [s]. Without it the report is as before.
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
from pbd.plan.seating import pushes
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
    """Small multiples: each segment's demonstrated (red) and derived (green) body-origin path,
    each at its own scale, titled with the larger extent of its paths [mm] (no tick labels:
    measuring every axes' tick labels took most of the report's time)."""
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
        pts = np.vstack([d[:, :2]] + ([v[:, :2]] if len(v) else []))
        width = 1e3 * float(np.ptp(pts, axis=0).max())
        ax.set_title(f"{s['demo']} #{s['index']} ({s['method'][0]}), {width:.1f} mm", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle("demonstrated (red) and derived (green) paths of the body origin in y-z, each at its own "
                 "scale (the paths' larger extent in the title)", fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=1.0 - 0.6 / (2.0 * rows), wspace=0.1, hspace=0.3)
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
    # fixed margins: tight_layout measures every tick label of every axes
    fig.subplots_adjust(left=0.08, right=0.99, bottom=0.6 / (1.4 * n), top=1.0 - 0.3 / (1.4 * n), wspace=0.18, hspace=0.12)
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


#: the verification's motions in the order drawn, each with its colour and line style (lines that
#: coincide stay visible)
MOTION_STYLES = {"command": ("#10a010", "-", 8), "teacher": ("#d02020", "--", 6), "via_points": ("#4060c0", ":", 4),
                 "measured": ("#806000", "-.", 6)}
VERIFY_PICTURES = {"success curve": "verify_curve.png", "support forces": "verify_forces.png"}


def read_verification(path: Path) -> dict | None:
    """verify.json (pbd-verify/1) as data, None if there is none; an InputError naming the file
    and why if it is not JSON or not that format."""
    from pbd.verify.stage import FORMAT

    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not JSON ({exc}); write it again with pbd verify") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"{path}: format {got!r}, expected {FORMAT!r}; write it again with pbd verify")
    missing = [k for k in ("summaries", "trace") if k not in data]
    if missing:
        raise InputError(f"{path}: no {', '.join(missing)} (a {FORMAT} file has them)")
    _check_parts(data, path)
    return data


#: what each part of verify.json must hold for the report
SUMMARY_KEYS = ("motion", "trials", "seated", "jammed", "success_rate", "force_median", "force_p95", "force_max",
                "time_to_seat", "duration")


def _check_parts(data: dict, path: Path) -> None:
    """The summaries, the trace and the curve rows hold what the report reads; else InputError."""
    for i, row in enumerate(data["summaries"] if isinstance(data["summaries"], list) else [None]):
        if not isinstance(row, dict) or any(k not in row for k in SUMMARY_KEYS):
            raise InputError(f"{path}: summaries[{i}] must hold {', '.join(SUMMARY_KEYS)}")
    trace = data["trace"]
    if not isinstance(trace, dict) or not isinstance(trace.get("t"), list) or not isinstance(trace.get("force"), dict):
        raise InputError(f"{path}: trace must hold t (a list) and force (per support)")
    for i, row in enumerate(data.get("curve") or []):
        if not isinstance(row, dict) or "position" not in row or "angle" not in row:
            raise InputError(f"{path}: curve[{i}] must hold position and angle")


def _curve_motions(curve: list[dict]) -> list[str]:
    """The motions a success curve has rows for, in MOTION_STYLES' order, then any others."""
    named = {k for row in curve for k, v in row.items() if isinstance(v, dict)}
    return [m for m in MOTION_STYLES if m in named] + sorted(named - set(MOTION_STYLES))


def plot_verify_curve(curve: list[dict], path: Path) -> Path:
    """Success rate [%] of each motion against the placement error (position [mm] / angle [deg])."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    x = [1e3 * row["position"] for row in curve]
    trials = max((row[m]["trials"] for row in curve for m in _curve_motions(curve) if m in row), default=0)
    for m in _curve_motions(curve):
        colour, style, size = MOTION_STYLES.get(m, (None, "-", 6))
        pts = [(xi, 100 * row[m]["success_rate"]) for xi, row in zip(x, curve) if m in row]
        ax.plot(*zip(*pts), marker="o", ms=size, ls=style, lw=1.2, color=colour, label=m)
    ax.set_xticks(x, [f"{xi:g} mm\n{np.degrees(row['angle']):.3g} deg" for xi, row in zip(x, curve)], fontsize=7)
    ax.set_ylim(-5, 105)
    ax.set_xlabel("placement error of the holder (largest: y and z [mm] / angle [deg])")
    ax.set_ylabel("success rate [%]")
    ax.legend(fontsize=7)
    ax.set_title(f"seated in simulation against the holder's placement error (up to {trials} trials a level)",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=110)


def plot_verify_forces(trace: dict, path: Path) -> Path:
    """Each support's contact force [N] against t [s] over one trial (verify.json's trace)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3))
    t = np.asarray(trace["t"], dtype=float)
    for support, force in trace["force"].items():
        ax.plot(t, np.asarray(force, dtype=float), lw=1.0, label=support)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("support force [N]")
    ax.legend(fontsize=7)
    dy, dz, angle = (list(trace.get("placement") or []) + [0.0, 0.0, 0.0])[:3]
    ax.set_title(f"support forces, {trace.get('motion', '?')} at placement ({1e3 * dy:g} mm, {1e3 * dz:g} mm, "
                 f"{np.degrees(angle):g} deg)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=110)


def _number(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def verification_table(summaries: list[dict]) -> list[str]:
    """The motions' summaries as a Markdown table (forces [N], times [s])."""
    out = ["| motion | seated / trials | success [%] | jammed | force median [N] | force p95 [N] | force max [N] "
           "| time to seat [s] | motion duration [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        out.append(f"| {s['motion']} | {s['seated']} / {s['trials']} | {100 * s['success_rate']:.0f} | {s['jammed']} "
                   f"| {_number(s['force_median'], 2)} | {_number(s['force_p95'], 2)} | {_number(s['force_max'], 2)} "
                   f"| {_number(s['time_to_seat'], 2)} | {_number(s['duration'], 2)} |")
    return out


def _holder_error_text(err: dict | None) -> str:
    from pbd.verify.holder import HolderError

    if err is None:
        return "none (the holder as trusted)"
    return f"{HolderError(err['position'], err['angle'], err['distribution']).describe()}, seed {err.get('seed')}"


def verification_lines(data: dict) -> list[str]:
    """The verification section's Markdown: what was trusted, the table, jams, baselines left out."""
    out = ["## Verification (closed loop in simulation)", "",
           f"Holder: {data.get('geometry', '?')}. Goal: {' or '.join(data.get('goals') or ['?'])}.", "",
           f"Compliance: {(data.get('compliance') or '?').rstrip('.')}.", "",
           f"Placement error: {_holder_error_text(data.get('holder_error'))}.", ""]
    out += verification_table(data["summaries"]) + [""]
    out += [f"Jams of {s['motion']}: {'; '.join(s['jams'])}." for s in data["summaries"] if s.get("jams")]
    out += [f"Baseline {name} left out: {why.rstrip('.')}." for name, why in (data.get("left_out") or {}).items()]
    if not data.get("curve"):
        out.append("No success curve: verify.json has none (pbd verify draws one with its curve option).")
    return out


def verification_section(data: dict | None, out_dir: Path) -> tuple[str, dict[str, Path]]:
    """The verification section's Markdown and its pictures for verify.json's data; ("", {})
    without one (and a picture of an earlier verification removed: it would mislead)."""
    if data is None:
        for name in VERIFY_PICTURES.values():
            (out_dir / name).unlink(missing_ok=True)
        return "", {}
    pics = {}
    if data.get("curve"):
        pics["success curve"] = plot_verify_curve(data["curve"], out_dir / VERIFY_PICTURES["success curve"])
    else:
        (out_dir / VERIFY_PICTURES["success curve"]).unlink(missing_ok=True)
    pics["support forces"] = plot_verify_forces(data["trace"], out_dir / VERIFY_PICTURES["support forces"])
    return "\n".join(verification_lines(data)), pics


def _md_images(pics: dict[str, Path]) -> str:
    """Markdown links to the pictures (beside report.md), one a line."""
    return "\n".join(f"![{k}]({p.name})" for k, p in pics.items())


def _html_images(pics: dict[str, Path]) -> str:
    """The pictures inline (base64 PNG), each under its name."""
    return "".join(f'<h3>{k}</h3><img alt="{k}" src="data:image/png;base64,'
                   f'{base64.b64encode(p.read_bytes()).decode()}" style="max-width:100%">' for k, p in pics.items())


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
    checks = read_verification(run_dir / "verify.json")
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = read_plan(run_dir / "plan.json", task)
    traj = read_trajectory(run_dir / "trajectory.csv")
    from robot.config import load_default_robot
    from robot.kinematics import RobotModel

    robot = RobotModel(load_default_robot())
    pics = {"segments": plot_segments(plan, out_dir / "segments.png"),
            "configurations": plot_configurations(plan["geometry"] or task, plan["command"],
                                                  out_dir / "configurations.png"),  # the holder as fitted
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
        press = rep.get("seat_forces", {})
        lines += [f"Trajectory: {rep['duration']:.2f} s at {rep['rate_hz']:g} Hz, deviation from the plan"
                  + (f" and its seating press ({pushes(press)})" if press else "")
                  + f" {1e3 * rep['max_position_deviation']:.3f} mm / {np.degrees(rep['max_angle_deviation']):.3f} deg, "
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
    checked, checked_pics = verification_section(checks, out_dir)
    checked_md = f"\n\n{checked}\n\n{_md_images(checked_pics)}" if checked else ""
    md = "\n".join(lines) + "\n" + "\n\n".join(body) + checked_md + "\n\n## Pictures\n\n" + _md_images(
        pics) + "\n" + "".join(f"\n### {k}\n\n{text}\n" for k, text in notes.items())
    write_text(out_dir / "report.md", md)
    checked_html = _md_tables_to_html(checked) + _html_images(checked_pics) if checked else ""
    imgs = _html_images(pics)
    imgs += "".join(f"<h3>{k}</h3><p>{html.escape(text)}</p>" for k, text in notes.items())
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>pbd run report</title><style>"
            "body{font-family:sans-serif;margin:2em;max-width:1400px} table{border-collapse:collapse;font-size:11px}"
            "td,th{border:1px solid #ccc;padding:2px 4px} code{font-size:10px}</style></head><body>"
            + _md_tables_to_html("\n".join(lines)) + "".join(_md_tables_to_html(b) for b in body)
            + checked_html + "<h2>Pictures</h2>" + imgs + "</body></html>")
    write_text(out_dir / "report.html", page)
    return out_dir / "report.html", out_dir / "report.md"
