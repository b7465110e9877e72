"""Work on the other core (pbd.background) and the denoising report's figures computed there
before the plan exists (pbd.plan.report.labelled_figures): the same figures as in-process."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from conftest import quiet_learn

from pbd.background import Background
from pbd.pipeline import default_demos_dir
from pbd.io.demo import read_demo


def _pid_and_norm(x: np.ndarray) -> tuple[int, float]:
    return os.getpid(), float(np.linalg.norm(x))


def _fails(x: float) -> float:
    if os.getpid() != PARENT:
        raise ValueError("only in the child")
    return 2.0 * x


PARENT = os.getpid()


def test_a_background_result_is_the_function_s_result_computed_in_another_process():
    x = np.arange(12.0).reshape(3, 4)
    with Background(_pid_and_norm, x) as job:
        pid, norm = job.result()
    assert pid != os.getpid()
    assert norm == _pid_and_norm(x)[1]  # bit for bit


def test_a_background_function_that_fails_in_the_child_is_computed_in_this_process():
    with Background(_fails, 1.5) as job:
        assert job.result() == 3.0


def test_without_parallel_work_the_function_runs_in_this_process():
    with Background(_pid_and_norm, np.ones(4), parallel=False) as job:
        pid, norm = job.result()
    assert pid == os.getpid() and norm == 2.0


def test_the_report_rows_from_figures_computed_before_the_plan_are_those_computed_after_it(task):
    """On the embedded default: every row of the denoising report is the same, field for
    field, whether its demonstration-only figures (raw and Kaiser & Dillmann baselines, the
    oracle's true shortest path) came from a forked child before the plan or were computed
    with it; and no derived path removes much more than all of the teacher's excess over the
    true shortest path (the derived path lies on the fitted surface, the oracle's on the
    true one: a little more than 100 % is round-off of the two, not 150 %)."""
    from pbd.learn.model import read_model, write_model
    from pbd.plan.planner import denoise
    from pbd.plan.report import labelled_figures, rows

    demos = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    res = quiet_learn(task, demos)
    with tempfile.TemporaryDirectory() as tmp:  # the model as pbd denoise reads it
        model = read_model(write_model(res, Path(tmp) / "m.json"), task)
    with Background(labelled_figures, task, demos, res.labels) as job:
        plan = denoise(task, model, demos, res.labels)
        known = job.result()
    before, judge = rows(task, plan, demos, known)
    after, judge_after = rows(task, plan, demos)
    assert judge == judge_after == "true"
    assert before == after
    oracle = [r for r in before if r.shortest is not None]
    assert oracle, "the default has noisy contact segments with ground truth"
    for r in oracle:
        assert 0.0 < r.shortest < r.derived + 1e-3  # [m]: within a millimetre of the derived path or shorter
        assert r.excess_removed is not None and r.excess_removed <= 1.5


def _in_a_pool_worker(x: np.ndarray) -> tuple[int, int, float]:
    with Background(_pid_and_norm, x) as job:  # a daemonic worker may have no children
        pid, norm = job.result()
    return os.getpid(), pid, norm


def test_in_a_daemonic_pool_worker_the_function_runs_in_the_worker():
    import multiprocessing

    with multiprocessing.get_context("fork").Pool(1) as pool:
        worker, ran_in, norm = pool.apply(_in_a_pool_worker, (np.full(4, 2.0),))
    assert worker == ran_in != os.getpid() and norm == 4.0


def test_learning_from_unlabelled_demonstrations_says_so_though_the_segmentation_ran_in_a_child(task):
    """The refinement runs in a forked child while the fitting modules load; a bad input there
    is still the one-line input error of the parent (exit code 2 on the command line)."""
    from dataclasses import replace

    import pytest

    from pbd.errors import InputError
    from pbd.learn.pipeline import learn

    d = read_demo(default_demos_dir() / "demo1.csv", task)
    with pytest.raises(InputError, match="no 'label' column"):
        learn(task, [replace(d, label=None)])
    with pytest.raises(InputError, match="segmentation must be one of"):
        learn(task, [d], segmentation="guess")


def test_the_segmentation_s_progress_messages_reach_the_caller_in_order(task):
    from pbd.learn.pipeline import learn

    demos = [read_demo(default_demos_dir() / f"demo{i}.csv", task) for i in (1, 2)]
    said = []
    learn(task, demos, progress=said.append)
    assert [m for m in said if m.startswith("segmented")] == ["segmented demo1", "segmented demo2"]


def _logs_its_pid(x: float) -> float:
    import logging

    logging.getLogger("pbd.test.background").warning("computed in process %d", os.getpid())
    return 2.0 * x


def _refuses(path: str) -> None:
    from pbd.errors import InputError

    raise InputError(f"{path}: not a demonstration")


def test_what_the_child_logs_reaches_this_process_once_when_its_result_is_read(caplog):
    """The record is kept in the child and handed to this process's loggers with the result:
    one record, the child's message (its pid), none before the result is taken."""
    with caplog.at_level("WARNING", logger="pbd.test.background"), Background(_logs_its_pid, 1.5) as job:
        before = list(caplog.records)
        assert job.result() == 3.0
    assert before == []
    msgs = [r.getMessage() for r in caplog.records if r.name == "pbd.test.background"]
    assert len(msgs) == 1 and msgs[0].startswith("computed in process ") and msgs[0] != f"computed in process {PARENT}"


def test_bad_input_in_the_child_is_this_process_s_error_with_no_word_of_the_child(caplog):
    """A child refusing its input is the function's result: the same InputError raised here,
    and no warning that the background failed (this process fails the same way)."""
    import pytest

    from pbd.errors import InputError

    with caplog.at_level("WARNING"), Background(_refuses, "x.csv") as job, \
            pytest.raises(InputError, match="x.csv: not a demonstration"):
        job.result()
    assert not [r for r in caplog.records if "background" in r.getMessage()]


def test_pbd_fit_reads_a_refused_file_on_the_other_core_and_says_so_in_one_line_after_one_warning(tmp_path):
    """pbd fit reads its files in a child while the fitting loads: a directory with a file whose
    labels warn and one that the reader refuses gives that warning once, then the refusal in
    one line, exit code 2."""
    import csv
    import shutil
    import subprocess
    import sys

    for name in ("demo1", "demo2"):
        for ext in (".csv", ".json"):
            shutil.copy(default_demos_dir() / f"{name}{ext}", tmp_path / f"{name}{ext}")
    rows = list(csv.reader(open(tmp_path / "demo1.csv")))
    col = rows[0].index("label")
    for r in rows[1:]:
        r[col] = "+".join(reversed(r[col].split("+")))
    with open(tmp_path / "demo1.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    lines = (tmp_path / "demo2.csv").read_text().splitlines()
    lines[4] = "abc," + lines[4].split(",", 1)[1]
    (tmp_path / "demo2.csv").write_text("\n".join(lines) + "\n")
    res = subprocess.run([sys.executable, "-m", "pbd.cli", "fit", str(tmp_path), "--out", str(tmp_path / "m.json")],
                         capture_output=True, text=True, timeout=120)
    err = res.stderr.strip().splitlines()
    assert res.returncode == 2 and not (tmp_path / "m.json").exists()
    assert len(err) == 2 and "not in the order" in err[0] and "demo1.csv" in err[0]
    assert err[1].startswith(f"{tmp_path / 'demo2.csv'}:5:") and "is not a number" in err[1]
