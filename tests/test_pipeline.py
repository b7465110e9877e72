"""The chain as a library (pbd.pipeline): the README's script runs and does what `pbd run`
does, every stage is documented, and a stage given no path writes nothing."""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import pytest

from pbd import pipeline

ROOT = Path(__file__).resolve().parents[1]


def readme_script() -> str:
    """The Python block after the README's pipeline-script marker."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(r"<!-- pipeline-script -->\n```python\n(.*?)```", text, re.S)
    assert m, "README.md has no pipeline script"
    return m.group(1)


def test_the_readme_script_is_at_most_ten_lines():
    lines = [ln for ln in readme_script().splitlines() if ln.strip()]
    assert len(lines) <= 10, lines


@pytest.mark.slow
def test_the_readme_script_runs_the_chain_to_a_completed_motion_and_a_report(tmp_path, default_plan_file):
    cwd = os.getcwd()
    out = io.StringIO()
    os.chdir(tmp_path)
    try:
        with contextlib.redirect_stdout(out):
            exec(compile(readme_script(), "README.md", "exec"), {})
    finally:
        os.chdir(cwd)
    stop, page = out.getvalue().split()
    assert stop == "completed"
    run = tmp_path / "run"
    assert Path(page) == Path("run") / "report" / "report.html" and (run / "report" / "report.html").is_file()
    for name in ("model.json", "plan.json", "trajectory.csv", "trajectory.json", "preview.html",
                 "execute/joints.csv", "execute/summary.json", "execute/bus.log"):
        assert (run / name).is_file(), name
    # the same plan as the command line's (pbd fit + pbd denoise: conftest's default_plan_file)
    assert (run / "plan.json").read_bytes() == default_plan_file.read_bytes()


def test_help_documents_every_stage():
    import pydoc

    text = pydoc.render_doc(pipeline, renderer=pydoc.plaintext)
    for name in ["simulate", "load_demos", "fit", "denoise", "retarget", "execute", "preview", "report", "run"]:
        doc = getattr(pipeline, name).__doc__
        assert doc and len(doc.split()) >= 12, name  # a sentence or more, not a title
        assert f"{name}(" in text and doc.split()[0] in text, name


def test_a_model_in_memory_plans_as_its_file_does(tmp_path, task):
    demos = pipeline.load_demos([pipeline.default_demos_dir()], task)[:3]
    res = pipeline.fit(task, demos, out=tmp_path / "model.json", progress=pipeline.QUIET)
    from_memory = pipeline.load_model(res, task)
    from_file = pipeline.load_model(tmp_path / "model.json", task)
    assert from_memory.surfaces.keys() == from_file.surfaces.keys()
    for k, s in from_file.surfaces.items():
        assert (from_memory.surfaces[k].x == s.x).all()


def test_a_stage_given_no_path_writes_nothing(tmp_path, task):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        demos = pipeline.load_demos([pipeline.default_demos_dir()], task)[:2]
        pipeline.fit(task, demos, progress=pipeline.QUIET)
    finally:
        os.chdir(cwd)
    assert list(tmp_path.iterdir()) == []


def test_rejected_demonstrations_are_one_input_error_naming_the_file(tmp_path, task):
    bad = tmp_path / "demo1.csv"
    bad.write_text("not,a,demonstration\n")
    with pytest.raises(pipeline.RejectedDemos) as err:
        pipeline.load_demos([bad], task)
    assert err.value.exit_code == 2 and "demo1" in str(err.value) and "\n" not in str(err.value)


def test_stages_given_the_files_learn_and_plan_what_they_learn_and_plan_from_the_demonstrations(tmp_path, task):
    """pipeline.fit and pipeline.denoise given paths read them on the other core while the
    fitting and the planner load (pbd.background): the same model and the same plan, bit for
    bit, as from the demonstrations read first."""
    import json
    import shutil

    for name in ("demo1", "demo2", "demo3"):
        for ext in (".csv", ".json"):
            shutil.copy(pipeline.default_demos_dir() / f"{name}{ext}", tmp_path / f"{name}{ext}")
    demos = pipeline.load_demos([tmp_path], task)
    pipeline.fit(task, demos, out=tmp_path / "read.json", progress=pipeline.QUIET)
    pipeline.fit(task, [tmp_path], out=tmp_path / "paths.json", progress=pipeline.QUIET)
    assert (tmp_path / "read.json").read_bytes() == (tmp_path / "paths.json").read_bytes()
    a = pipeline.denoise(task, demos, tmp_path / "read.json", out=tmp_path / "plan_read.json")
    b = pipeline.denoise(task, tmp_path, tmp_path / "read.json", out=tmp_path / "plan_paths.json")
    assert json.loads((tmp_path / "plan_read.json").read_text()) == json.loads((tmp_path / "plan_paths.json").read_text())
    assert (a.command == b.command).all() and a.sequence == b.sequence
