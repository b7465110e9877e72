"""The order of the demonstration reader's checks (pbd.io.demo.read_demo): a file broken in two
ways is refused for the check that comes first (sidecar, CSV text, header, line counts,
numbers, wrench ranges [N, N*m], noise flags, time stamps [s] and rate [Hz], configuration
ranges [m, rad], formations), whichever line each fault is on."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pbd.errors import DemoFormatError
from pbd.io.demo import read_demo

DEMOS = Path(__file__).resolve().parents[1] / "pbd" / "data" / "demos"


@pytest.fixture
def demo_csv(tmp_path) -> Path:
    """A copy of the embedded demo1 (120 Hz, 930 samples, every optional column)."""
    for suffix in (".csv", ".json"):
        shutil.copy(DEMOS / f"demo1{suffix}", tmp_path / f"demo1{suffix}")
    return tmp_path / "demo1.csv"


def _break(path: Path, *cells: tuple[int, str, str]) -> None:
    """Set each (line, column, value) cell of the CSV (line 1 is the header)."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    for line, column, value in cells:
        row = lines[line - 1].split(",")
        row[header.index(column)] = value
        lines[line - 1] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")


def _refusal(path: Path, task) -> DemoFormatError:
    with pytest.raises(DemoFormatError) as info:
        read_demo(path, task)
    return info.value


@pytest.mark.parametrize("first, then, reason", [
    ((40, "y", "abc"), (5, "f_bottom_y", "5000"), "'abc' is not a number"),
    ((40, "f_bottom_y", "5000"), (5, "true_noise", "2"), "f_bottom_y = 5000 N is outside [-1000, 1000] N"),
    ((40, "true_noise", "2"), (5, "t", "0.5"), "true_noise = '2', must be 0 or 1"),
    ((40, "t", "0.0"), (5, "theta", "100"), "t goes backwards"),
    ((40, "theta", "100"), (5, "label", "garbage"), "theta = 100 is outside"),
])
def test_a_file_broken_twice_is_refused_for_the_check_that_comes_first(task, demo_csv, first, then, reason):
    _break(demo_csv, first, then)
    err = _refusal(demo_csv, task)
    assert reason in str(err)
    assert (err.line, err.column) == (first[0], first[1])


def test_within_one_check_the_earliest_line_then_the_leftmost_column_is_named(task, demo_csv):
    _break(demo_csv, (30, "y", "x"), (20, "delta", "x"), (20, "z", "x"))
    err = _refusal(demo_csv, task)
    assert (err.line, err.column) == (20, "z")


def test_each_fault_alone_is_named_at_its_own_line_and_column(task, demo_csv):
    for line, column, value in [(5, "f_bottom_y", "5000"), (5, "theta", "100"), (5, "label", "garbage")]:
        original = demo_csv.read_text()
        _break(demo_csv, (line, column, value))
        err = _refusal(demo_csv, task)
        assert (err.line, err.column) == (line, column)
        demo_csv.write_text(original)
    assert len(read_demo(demo_csv, task)) == 930
