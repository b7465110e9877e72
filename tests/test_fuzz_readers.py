"""The demonstration, plan and model readers under random and damaged files: every file either
reads or raises the reader's typed error (DemoFormatError, PlanFormatError, ModelFormatError)
naming the file -- never another exception. Random bytes, mutated valid files, extreme numbers,
a byte-order mark, NaN, 1e308, a missing sidecar, truncated rows."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbd.pipeline import default_demos_dir
from pbd.errors import DemoFormatError, FileFormatError, PlanFormatError
from pbd.io.demo import read_demo, write_demo
from pbd.learn.model import ModelFormatError, read_model
from pbd.plan.planner import read_plan
from pbd.task.contacts import parse_contact
from pbd.task.geometry import load_default_task

TASK = load_default_task()
FUZZ = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Cells and tokens that have broken readers before, or could.
NASTY = ["1e308", "-1e308", "1e400", "nan", "NaN", "inf", "-Infinity", "", " ", "1" * 400, "9" * 5000, "\ufeff",
         "\u200b", "0x10", "1,5", '"', '""', "\r", "\n", ",", "1e-400", "-0", "true", "null", "[", "{", "\x00", "é"]


def _base_demo(directory: Path) -> tuple[Path, Path]:
    demo = read_demo(default_demos_dir() / "demo1.csv", TASK)
    n = 60
    demo.t, demo.q = demo.t[:n], demo.q[:n]
    demo.wrench = {k: v[:n] for k, v in demo.wrench.items()}
    demo.label = demo.label[:n]
    demo.true_q, demo.true_state, demo.true_noise = demo.true_q[:n], demo.true_state[:n], demo.true_noise[:n]
    return write_demo(demo, directory)


def _base_plan() -> str:
    command = [[0.45, 0.30, 0.2, 0.0], [0.50, 0.28, 0.1, 0.01], [0.55, 0.21, 0.0, 0.02]]
    return json.dumps({"format": "pbd-plan/1", "sequence": ["free"], "command": command,
                       "segments": [{"state": "free", "demo": "demo1", "index": 0, "demonstrated": command,
                                     "derived": command, "method": "demonstrated"}]}, indent=1)


def _base_model() -> str:
    label = "body.v0/bottom.e4"
    params = {k: float(v) for k, v in parse_contact(label, TASK).truth_params(TASK).items()}
    surface = {"id": "c1", "contact": label, "type": "VE", "part": "body", "support": "bottom",
               "params": params, "rmse": 0.0004, "n_points": 120,
               "states": [label], "identified": True, "position_se": 0.0001}
    return json.dumps({"format": "pbd-model/1", "task": TASK.name, "segmentation": "refined",
                       "surfaces": [surface], "states": [{"label": label, "primitive_set": ["c1"], "visits": 2}]},
                      indent=1)


def _mutate(text: str, data) -> str:
    """A few edits of text: a span deleted, a nasty token inserted or put in place of a span."""
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(text)))
        j = min(len(text), i + data.draw(st.integers(0, 12)))
        token = data.draw(st.sampled_from(NASTY) | st.text(max_size=4))
        text = text[:i] + data.draw(st.sampled_from(["", token])) + text[j:]
    return text


def _prefix(text: str, data) -> str:
    return data.draw(st.sampled_from(["", "\ufeff"])) + text


def _expect_typed(read, path: Path, error: type[FileFormatError]) -> None:
    try:
        read(path)
    except error as exc:
        assert Path(exc.path).parent == path.parent, exc
        assert str(exc).startswith(exc.path), exc
        assert "\n" not in str(exc).strip(), exc


# --- demonstrations -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_text(tmp_path_factory) -> tuple[str, str]:
    csv_path, json_path = _base_demo(tmp_path_factory.mktemp("base"))
    return csv_path.read_text(), json_path.read_text()


def _read_demo_pair(csv_text: str | bytes, json_text: str | bytes | None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        csv_path, json_path = Path(tmp) / "demo1.csv", Path(tmp) / "demo1.json"
        for path, content in ((csv_path, csv_text), (json_path, json_text)):
            if isinstance(content, bytes):
                path.write_bytes(content)
            elif content is not None:
                path.write_text(content, encoding="utf-8")
        _expect_typed(lambda p: read_demo(p, TASK), csv_path, DemoFormatError)


def test_the_unmutated_demonstration_reads(demo_text):
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "d.csv").write_text(demo_text[0])
        (Path(tmp) / "d.json").write_text(demo_text[1])
        assert len(read_demo(Path(tmp) / "d.csv", TASK)) == 60


@FUZZ
@given(csv_bytes=st.binary(max_size=300), json_bytes=st.binary(max_size=100), data=st.data())
def test_demo_reader_random_bytes(demo_text, csv_bytes, json_bytes, data):
    csv_text, json_text = demo_text
    which = data.draw(st.sampled_from(["csv", "json", "both"]))
    _read_demo_pair(csv_bytes if which != "json" else csv_text, json_bytes if which != "csv" else json_text)


@FUZZ
@given(data=st.data())
def test_demo_reader_mutated_files(demo_text, data):
    csv_text, json_text = demo_text
    if data.draw(st.booleans()):
        csv_text = _mutate(csv_text, data)
    else:
        json_text = _mutate(json_text, data)
    _read_demo_pair(_prefix(csv_text, data), _prefix(json_text, data))


@FUZZ
@given(data=st.data())
def test_demo_reader_extreme_cells(demo_text, data):
    csv_text, json_text = demo_text
    lines = csv_text.split("\n")
    row = data.draw(st.integers(1, len(lines) - 2))
    cells = lines[row].split(",")
    col = data.draw(st.integers(0, len(cells) - 1))
    cells[col] = data.draw(st.sampled_from(NASTY) | st.floats().map(repr))
    lines[row] = ",".join(cells)
    _read_demo_pair("\n".join(lines), json_text)


@FUZZ
@given(data=st.data())
def test_demo_reader_truncated_or_without_sidecar(demo_text, data):
    csv_text, json_text = demo_text
    cut = data.draw(st.integers(0, len(csv_text)))
    _read_demo_pair(csv_text[:cut], data.draw(st.sampled_from([json_text, None])))


# --- plans and models -----------------------------------------------------------------------


def _read_json_file(read, text: str | bytes, error: type[FileFormatError]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "file.json"
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8")
        _expect_typed(read, path, error)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5)
    | st.sampled_from([10 ** 400, 1e308, -1e308]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
    max_leaves=6)


def _replace_leaf(value, data):
    """value with one of its parts (at a random depth) replaced by a random JSON value."""
    if isinstance(value, dict) and value and data.draw(st.booleans()):
        key = data.draw(st.sampled_from(sorted(value)))
        return {**value, key: _replace_leaf(value[key], data)}
    if isinstance(value, list) and value and data.draw(st.booleans()):
        i = data.draw(st.integers(0, len(value) - 1))
        return value[:i] + [_replace_leaf(value[i], data)] + value[i + 1:]
    return data.draw(JSON_VALUES)


def _dump(value) -> str:
    return json.dumps(value, allow_nan=True, default=str)


READERS = [(read_plan, _base_plan, PlanFormatError), (lambda p: read_model(p, TASK), _base_model, ModelFormatError)]


@pytest.mark.parametrize("read, base, error", READERS, ids=["plan", "model"])
def test_json_readers_accept_their_base_files(read, base, error):
    _read_json_file(read, base(), error)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "f.json").write_text(base())
        read(Path(tmp) / "f.json")


@pytest.mark.parametrize("read, base, error", READERS, ids=["plan", "model"])
@FUZZ
@given(raw=st.binary(max_size=200), data=st.data())
def test_json_readers_random_bytes_and_mutations(read, base, error, raw, data):
    kind = data.draw(st.sampled_from(["bytes", "text", "structure"]))
    if kind == "bytes":
        content = raw
    elif kind == "text":
        content = _prefix(_mutate(base(), data), data)
    else:
        content = _prefix(_dump(_replace_leaf(json.loads(base()), data)), data)
    _read_json_file(read, content, error)


# --- the trajectory sidecar: read as JSON the way the other readers read it ---------------------


def _trajectory(directory: Path) -> Path:
    import numpy as np

    from pbd.io.trajectory import JointTrajectory, write_trajectory

    t = np.arange(5) / 100.0
    traj = JointTrajectory(["a", "b"], 100.0, t, np.zeros((5, 2)), np.zeros((5, 2)))
    return write_trajectory(traj, directory / "trajectory.csv")[0]


@pytest.mark.parametrize("key, value", [("rate_hz", "NaN"), ("rate_hz", "Infinity"), ("note", "-Infinity"),
                                        ("rate_hz", "true"), ("rate_hz", '"100"')])
def test_a_trajectory_sidecar_with_nan_infinity_or_a_rate_that_is_not_a_number_is_refused(tmp_path, key, value):
    from pbd.errors import TrajectoryFormatError
    from pbd.io.trajectory import read_trajectory

    csv_path = _trajectory(tmp_path)
    side = csv_path.with_suffix(".json")
    meta = json.loads(side.read_text())
    meta[key] = "@@"
    side.write_text(json.dumps(meta).replace('"@@"', value))
    with pytest.raises(TrajectoryFormatError, match=str(side).replace("\\", "\\\\")) as err:
        read_trajectory(csv_path)
    assert ("rate_hz" if value in ("true", '"100"') else "not a JSON number") in str(err.value)


def test_a_trajectory_sidecar_that_is_a_json_number_per_formats_md_reads(tmp_path):
    from pbd.io.trajectory import read_trajectory

    csv_path = _trajectory(tmp_path)
    side = csv_path.with_suffix(".json")
    side.write_text(side.read_text().replace('"rate_hz": 100.0', '"rate_hz": 100'))
    assert read_trajectory(csv_path).rate_hz == 100.0
