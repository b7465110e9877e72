"""The command line as a user meets it: one line per bad input, exit code 2, no traceback."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pbd.pipeline import default_demos_dir


def pbd(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pbd.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


@pytest.fixture()
def demo_copy(tmp_path):
    """A copy of the first embedded demonstration: (csv path, lines of the csv)."""
    src = default_demos_dir() / "demo1.csv"
    shutil.copy(src, tmp_path / "demo1.csv")
    shutil.copy(src.with_suffix(".json"), tmp_path / "demo1.json")
    return tmp_path / "demo1.csv", src.read_text().splitlines()


def _write(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


def _cell(lines, row, col, value):
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(col)] = value
    lines[row] = ",".join(cells)


def _truncate(lines):
    return lines[:-40]


def _nan(lines):
    _cell(lines, 120, "z", "nan")
    return lines


def _backwards(lines):
    _cell(lines, 300, "t", lines[298].split(",")[0])
    return lines


def _missing_column(lines):
    header = lines[0].split(",")
    k = header.index("delta")
    return [",".join(c for i, c in enumerate(line.split(",")) if i != k) for line in lines]


def _degrees(lines):
    header = lines[0].split(",")
    k = header.index("theta")
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[k] = repr(float(cells[k]) * 180 / 3.141592653589793)
        out.append(",".join(cells))
    return out


def _bad_label(lines):
    _cell(lines, 500, "label", "body.v7/bottom.e4")
    return lines


@pytest.mark.parametrize("corrupt, expect", [
    (_truncate, "samples"),
    (_nan, ":121: column 'z'"),
    (_backwards, ":301: column 't'"),
    (_missing_column, "delta"),
    (_degrees, "degrees"),
    (_bad_label, ":501: column 'label'"),
])
def test_validate_rejects_bad_files_with_one_line(demo_copy, corrupt, expect):
    path, lines = demo_copy
    _write(path, corrupt(list(lines)))
    res = pbd("validate", str(path))
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1, res.stderr
    assert "demo1.csv" in err[0] and expect in err[0], err[0]
    assert "Traceback" not in res.stderr + res.stdout


def test_validate_accepts_the_embedded_set():
    res = pbd("validate", str(default_demos_dir()))
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("ok  ") == 6


def test_validate_missing_file(tmp_path):
    res = pbd("validate", str(tmp_path / "nope.csv"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_bad_task_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[supports]]\nname = 'bottom'\npolygon = [[0, 0], [0, 1], [1, 1]]\n")  # clockwise
    res = pbd("simulate", "--task", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "bad.toml" in res.stderr


def test_sidecar_sample_count_checked(demo_copy):
    path, lines = demo_copy
    side = json.loads(path.with_suffix(".json").read_text())
    side["samples"] += 1
    path.with_suffix(".json").write_text(json.dumps(side))
    res = pbd("validate", str(path))
    assert res.returncode == 2 and "samples" in res.stderr


def test_run_on_the_embedded_default(tmp_path):
    res = pbd("run", "--out", str(tmp_path / "work"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "agree with the embedded ones over 6253 samples" in res.stdout and "DIFFER" not in res.stdout
    assert len(list((tmp_path / "work" / "demos").glob("*.csv"))) == 6
    work = tmp_path / "work"
    last = res.stdout.strip().splitlines()[-2:]
    assert last == [f"report: {work / 'report' / 'report.html'}", f"preview page: {work / 'preview.html'}"]
    # the execute step ran in lockstep: no timing figures, in the printed line nor in the report
    step7 = next(line for line in res.stdout.splitlines() if line.startswith("7. execute"))
    assert "lockstep (virtual time): no timing measured" in step7 and "jitter" not in step7
    page = (work / "report" / "report.html").read_text()
    assert page.count("<table>") >= 3 and page.count("data:image/png;base64,") == 5  # with verify's two
    assert "Verification" in page and "8. verify" in res.stdout
    assert "No jitter histogram (lockstep (virtual time): no timing measured)" in page
    md = (work / "report" / "report.md").read_text()
    for name in ("segments", "configurations", "joints", "verify_curve", "verify_forces"):
        assert f"]({name}.png)" in md and (work / "report" / f"{name}.png").stat().st_size > 10_000
    assert "](jitter.png)" not in md and not (work / "report" / "jitter.png").exists()
    assert (work / "preview.html").stat().st_size > 100_000
    summary = json.loads((work / "execute" / "summary.json").read_text())
    assert summary["stop_reason"] == "completed" and summary["clock"] == "lockstep"


def _run_dir(tmp_path, plan_file, trajectory_file, clock: str) -> Path:
    """A run directory with the default plan and trajectory and an execution log on `clock`
    (drivers.execute.write_logs of a made-up run: 400 cycles at 250 Hz, on the wall clock with
    lateness up to 180 us)."""
    import numpy as np

    from drivers.execute import write_logs
    from drivers.streaming import COMPLETED, StreamResult

    run = tmp_path / clock
    run.mkdir()
    shutil.copy(plan_file, run / "plan.json")
    shutil.copy(trajectory_file, run / "trajectory.csv")
    shutil.copy(trajectory_file.with_suffix(".json"), run / "trajectory.json")
    (run / "model.md").write_text("# model\n")
    (run / "plan.md").write_text("# plan\n")
    n = 400
    lateness = np.zeros(n) if clock == "lockstep" else np.random.default_rng(0).uniform(0.0, 1.8e-4, n)
    res = StreamResult(COMPLETED, None, 1.0 + np.arange(n) / 250.0, np.zeros((n, 2)), np.full((n, 2), 1e-4),
                       lateness, 0, np.full(n, 1e-3), True, clock=clock)
    write_logs(run / "execute", res, ["a", "b"], 0.4)
    return run


def test_the_report_draws_the_jitter_of_a_timing_mode_log_and_says_why_not_for_a_lockstep_one(
        tmp_path, task, default_plan_file, default_trajectory_file):
    """The run report's jitter histogram is a measurement: drawn for an execution on the wall
    clock, and for a lockstep one (virtual time) a sentence in its place, not a histogram of
    zeros; an old lockstep summary.json (zeros, no not_measured) reads the same way."""
    from pbd.run_report import write_report

    timed = _run_dir(tmp_path, default_plan_file, default_trajectory_file, "wall")
    page, md = write_report(timed, task)
    html, text = page.read_text(), md.read_text()
    assert html.count("data:image/png;base64,") == 4 and "](jitter.png)" in text
    assert (timed / "report" / "jitter.png").stat().st_size > 10_000
    p99 = json.loads((timed / "execute" / "summary.json").read_text())["jitter_us"]["p99"]
    assert 150 < p99 < 180 and f"jitter p99 {p99:.0f} us, 0 deadline misses." in text
    assert "No jitter histogram" not in text

    virtual = _run_dir(tmp_path, default_plan_file, default_trajectory_file, "lockstep")
    for old in (False, True):
        if old:  # a summary.json written before lockstep runs said which timing they had
            summary = json.loads((virtual / "execute" / "summary.json").read_text())
            del summary["not_measured"]
            summary.update(jitter_us={"p50": 0.0, "p99": 0.0, "max": 0.0}, deadline_misses=0)
            (virtual / "execute" / "summary.json").write_text(json.dumps(summary))
            shutil.copy(timed / "report" / "jitter.png", virtual / "report" / "jitter.png")  # a stale picture
        page, md = write_report(virtual, task)
        html, text = page.read_text(), md.read_text()
        assert html.count("data:image/png;base64,") == 3 and "](jitter.png)" not in text
        assert not (virtual / "report" / "jitter.png").exists()
        assert "No jitter histogram (lockstep (virtual time): no timing measured)" in html
        assert "max following error 0.0001, lockstep (virtual time): no timing measured." in text


def test_simulate_second_geometry_writes_valid_files(tmp_path):
    task = Path(__file__).resolve().parent.parent / "config" / "tasks" / "spindle_offset.toml"
    out = tmp_path / "offset"
    res = pbd("simulate", "--task", str(task), "--demos", "2", "--seed", "1", "--out", str(out), "--check")
    assert res.returncode == 0, res.stdout + res.stderr
    res = pbd("validate", str(out), "--task", str(task))
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("ok  ") == 2
