"""The run report's verification section (pbd.run_report over a run directory with verify.json):
the summaries' table, what was trusted, the success curve and the support forces; none without
verify.json; a verify.json that is not one said so with its name."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from test_cli import _run_dir

from pbd.errors import InputError


@pytest.fixture(scope="module")
def verified_run(tmp_path_factory, task, default_plan_file, default_trajectory_file) -> Path:
    """A run directory (test_cli's: the default plan and trajectory, a lockstep execution log)
    with verify.json: the command alone (no baselines), a two-level curve of one trial a level."""
    from pbd import pipeline
    from pbd.verify.stage import VerifySettings

    run = _run_dir(tmp_path_factory.mktemp("verified"), default_plan_file, default_trajectory_file, "lockstep")
    pipeline.verify(task, run / "trajectory.csv", plan=run / "plan.json",
                    settings=VerifySettings(baselines=False, curve_levels=2, curve_trials=1), out=run / "verify.json")
    return run


def test_a_verified_run_s_report_has_the_section_its_table_and_both_pictures(task, verified_run):
    from pbd.run_report import write_report

    page, md = write_report(verified_run, task)
    html, text = page.read_text(), md.read_text()
    command = next(s for s in json.loads((verified_run / "verify.json").read_text())["summaries"]
                   if s["motion"] == "command")
    assert "Verification (closed loop in simulation)" in html and "Verification (closed loop in simulation)" in text
    assert f"| command | {command['seated']} / {command['trials']} |" in text
    assert f"<td>{command['seated']} / {command['trials']}</td>" in html
    # no demonstrations or model given: the holder fit the plan carries, which its trajectory was pressed into
    assert "Holder: the holder fit the plan carries (its uncertainty comes with --model)." in text
    assert "the holder fit the plan carries" in html
    assert "](verify_curve.png)" in text and "](verify_forces.png)" in text
    assert html.count("data:image/png;base64,") == 3 + 2  # segments, configurations, joints (no jitter of
    # a lockstep log); the two here
    for name in ("verify_curve.png", "verify_forces.png"):
        assert (verified_run / "report" / name).stat().st_size > 5_000


def test_a_run_without_verify_json_has_no_verification_section_and_no_stale_pictures(
        tmp_path, task, verified_run):
    from pbd.run_report import write_report

    run = tmp_path / "run"
    shutil.copytree(verified_run, run)
    (run / "verify.json").unlink()
    (run / "report").mkdir(exist_ok=True)
    for name in ("verify_curve.png", "verify_forces.png"):  # pictures of an earlier verification
        (run / "report" / name).write_bytes(b"stale")
    page, md = write_report(run, task)
    html, text = page.read_text(), md.read_text()
    assert "Verification" not in html and "Verification" not in text and "verify_" not in text
    assert html.count("data:image/png;base64,") == 3
    assert not (run / "report" / "verify_curve.png").exists()
    assert not (run / "report" / "verify_forces.png").exists()


@pytest.mark.parametrize("content, why", [("{not json", "not JSON"),
                                           ('{"format": "pbd-plan/1"}', "expected 'pbd-verify/1'"),
                                           ("[1, 2]", "format 'list'"),
                                           ('{"format": "pbd-verify/1", "trace": {}}', "no summaries")])
def test_a_verify_json_that_is_not_one_is_an_input_error_naming_the_file_and_why(
        tmp_path, task, verified_run, content, why):
    from pbd.run_report import write_report

    run = tmp_path / "run"
    shutil.copytree(verified_run, run)
    (run / "verify.json").write_text(content)
    with pytest.raises(InputError) as got:
        write_report(run, task)
    assert str(run / "verify.json") in str(got.value) and why in str(got.value)
