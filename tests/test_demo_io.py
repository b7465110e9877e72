"""Demonstration files (pbd-demo/1): round trip and every rejection of the validating reader."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pbd.errors import DemoFormatError
from pbd.io.demo import (
    FORCE_LIMIT,
    RATE_RANGE,
    Demonstration,
    find_demos,
    read_demo,
    truth_geometry,
    write_demo,
)
from pbd.task import load_task

REPO = Path(__file__).resolve().parent.parent
TASK = load_task(REPO / "config" / "tasks" / "spindle.toml")
RATE = 120.0
N = 300
PAIR = "body.v0/bottom.e4+body.v1/bottom.e4"


def make_demo(n: int = N, name: str = "demo1", seed: int = 0) -> Demonstration:
    """A small synthetic demonstration: swing-in then seating, labelled, with wrench and truth."""
    rng = np.random.default_rng(seed)
    t = 0.25 + np.arange(n) / RATE
    s = np.linspace(0.0, 1.0, n)
    true_q = np.column_stack([
        0.40 + 0.155 * s,                 # y [m]
        0.30 - 0.087 * s,                 # z [m]
        0.35 * np.cos(np.pi * s) * (1 - s),  # theta [rad], ~20 deg at the start
        0.02 * np.sin(np.pi * s),         # delta [m]
    ])
    q = true_q + rng.normal(0.0, [2e-4, 2e-4, 2e-3, 1e-4], size=(n, 4))
    q[:, 3] = np.clip(q[:, 3], -0.001, None)
    third, gap = n // 3, n // 30
    label = ["free"] * third + [""] * gap + ["body.v0/bottom.e4"] * (third - gap) + [PAIR] * (n - 2 * third)
    true_state = ["free"] * third + ["body.v0/bottom.e4"] * third + [PAIR] * (n - 2 * third)
    true_noise = np.zeros(n, dtype=int)
    true_noise[50:70] = 1
    wrench = {
        "f_bottom_y": rng.normal(0.0, 0.5, n),
        "f_bottom_z": -np.abs(rng.normal(3.0, 1.0, n)),
        "m_bottom_x": rng.normal(0.0, 0.05, n),
        "f_top_z": rng.normal(0.0, 0.1, n),
    }
    return Demonstration(
        name=name, t=t, q=q, wrench=wrench, label=label, true_q=true_q, true_state=true_state,
        true_noise=true_noise, rate_hz=RATE, source="simulator", seed=seed,
        truth_geometry=truth_geometry(TASK), extra_columns={"grip_force": rng.uniform(0, 5, n)},
        meta={"task": TASK.name, "operator": "synthetic", "truth": {"strategy": "swing-in"}},
    )


@pytest.fixture
def written(tmp_path):
    demo = make_demo()
    csv_path, json_path = write_demo(demo, tmp_path)
    return demo, csv_path, json_path


# --- helpers to damage a written file ---------------------------------------------------------


def csv_lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def set_cell(path: Path, line: int, column: str, value: str) -> None:
    """Replace the cell of ``column`` on 1-based ``line`` of a CSV file."""
    lines = csv_lines(path)
    col = lines[0].split(",").index(column)
    cells = lines[line - 1].split(",")
    cells[col] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def map_column(path: Path, column: str, fn) -> None:
    lines = csv_lines(path)
    col = lines[0].split(",").index(column)
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[col] = repr(float(fn(float(cells[col]))))
        out.append(",".join(cells))
    path.write_text("\n".join(out) + "\n")


def edit_sidecar(path: Path, **changes) -> None:
    side = json.loads(path.read_text())
    for key, value in changes.items():
        if value is ...:
            side.pop(key, None)
        else:
            side[key] = value
    path.write_text(json.dumps(side))


def rejected(path, match: list[str]) -> DemoFormatError:
    with pytest.raises(DemoFormatError) as info:
        read_demo(path, TASK)
    message = str(info.value)
    for part in match:
        assert part in message, f"{part!r} not in {message!r}"
    return info.value


# --- round trip -------------------------------------------------------------------------------


def assert_same(a: Demonstration, b: Demonstration, tol: float = 1e-9) -> None:
    assert a.name == b.name
    np.testing.assert_allclose(b.t, a.t, atol=tol, rtol=0)
    np.testing.assert_allclose(b.q, a.q, atol=tol, rtol=0)
    assert sorted(b.wrench) == sorted(a.wrench)
    for k in a.wrench:
        np.testing.assert_allclose(b.wrench[k], a.wrench[k], atol=tol, rtol=0)
    assert b.label == a.label and b.true_state == a.true_state
    if a.true_q is None:
        assert b.true_q is None
    else:
        np.testing.assert_allclose(b.true_q, a.true_q, atol=tol, rtol=0)
    if a.true_noise is None:
        assert b.true_noise is None
    else:
        np.testing.assert_array_equal(b.true_noise, a.true_noise)
    assert b.rate_hz == a.rate_hz and b.source == a.source and b.seed == a.seed
    assert b.truth_geometry == a.truth_geometry
    assert list(b.extra_columns) == list(a.extra_columns)
    for k in a.extra_columns:
        np.testing.assert_allclose(b.extra_columns[k], a.extra_columns[k], atol=tol, rtol=0)
    assert b.meta == a.meta


def test_round_trip(written):
    demo, csv_path, json_path = written
    assert (csv_path.name, json_path.name) == ("demo1.csv", "demo1.json")
    back = read_demo(csv_path, TASK)
    assert_same(demo, back)
    # repr is exact: not merely 1e-9
    assert np.array_equal(back.q, demo.q) and np.array_equal(back.t, demo.t)
    assert back.q.shape == (N, 4) and back.true_noise.dtype.kind == "i"


def test_column_order_and_sidecar(written):
    _, csv_path, json_path = written
    header = csv_lines(csv_path)[0].split(",")
    assert header == ["t", "y", "z", "theta", "delta", "f_bottom_y", "f_bottom_z", "f_top_z", "m_bottom_x",
                      "label", "true_y", "true_z", "true_theta", "true_delta", "true_state", "true_noise",
                      "grip_force"]
    side = json.loads(json_path.read_text())
    assert side["format"] == "pbd-demo/1" and side["samples"] == N and side["rate_hz"] == RATE
    assert side["units"] == {"length": "m", "angle": "rad", "force": "N"}
    assert side["task"] == "spindle-assembly" and side["seed"] == 0 and side["source"] == "simulator"
    assert side["truth"]["strategy"] == "swing-in"
    geo = side["truth"]["geometry"]
    assert [s["name"] for s in geo["supports"]] == ["bottom", "top"]
    assert geo["supports"][0]["polygon"][4] == [0.57, 0.213]
    assert geo["body"]["polygon"][2] == [0.011, 0.14]
    assert geo["head"]["origin"] == [0.0, 0.14] and geo["head"]["axis"] == [0.0, 1.0]
    assert geo["head"]["delta_max"] == 0.028 and len(geo["head"]["polygon"]) == 4


def test_path_may_be_json_or_stem(written):
    demo, csv_path, json_path = written
    assert_same(demo, read_demo(json_path, TASK))
    assert_same(demo, read_demo(csv_path.with_suffix(""), TASK))
    assert_same(demo, read_demo(str(csv_path), TASK))


def test_minimal_demo_without_optional_columns(tmp_path):
    demo = make_demo()
    minimal = Demonstration(name="bare", t=demo.t, q=demo.q, wrench={}, label=None, true_q=None,
                            true_state=None, true_noise=None, rate_hz=RATE, source="tracker")
    csv_path, json_path = write_demo(minimal, tmp_path)
    assert csv_lines(csv_path)[0] == "t,y,z,theta,delta"
    back = read_demo(csv_path, TASK)
    assert_same(minimal, back)
    assert back.label is None and back.true_q is None and back.truth_geometry is None


def test_jittered_time_steps_are_accepted(tmp_path):
    demo = make_demo()
    rng = np.random.default_rng(3)
    demo.t = np.cumsum(rng.uniform(0.85, 1.15, N) / RATE)
    back = read_demo(write_demo(demo, tmp_path)[0], TASK)
    np.testing.assert_array_equal(back.t, demo.t)


def test_writer_refuses_inconsistent_demo(tmp_path):
    demo = make_demo()
    demo.q = demo.q[:-1]
    with pytest.raises(ValueError, match="q must have shape"):
        write_demo(demo, tmp_path)
    demo = make_demo()
    demo.wrench["f_bottom_z"][7] = np.nan
    with pytest.raises(ValueError, match="f_bottom_z"):
        write_demo(demo, tmp_path)


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(2, 40),
    data=st.data(),
)
def test_round_trip_random_finite_values(n, data):
    unit = st.floats(0.0, 1.0)
    q = np.column_stack([
        data.draw(hnp.arrays(float, n, elements=st.floats(0.0, 1.0))),
        data.draw(hnp.arrays(float, n, elements=st.floats(0.0, 0.8))),
        data.draw(hnp.arrays(float, n, elements=st.floats(-1.5, 1.5))),
        data.draw(hnp.arrays(float, n, elements=st.floats(-0.005, TASK.head.delta_max))),
    ])
    steps = data.draw(hnp.arrays(float, n, elements=unit)) * 0.2 + 0.9  # within 10 % of 1/rate
    rate = data.draw(st.floats(*RATE_RANGE))
    t = data.draw(st.floats(-1e3, 1e3)) + np.cumsum(steps) / rate
    if np.any(np.diff(t) <= 0):  # rounding at extreme offsets
        return
    demo = Demonstration(
        name="h", t=t, q=q, wrench={"f_top_y": data.draw(hnp.arrays(float, n, elements=st.floats(
            -FORCE_LIMIT, FORCE_LIMIT)))},
        label=data.draw(st.lists(st.sampled_from(["", "free", "body.v0/bottom.e4", "top.v1/head.e3"]),
                                 min_size=n, max_size=n)),
        true_q=None, true_state=None,
        true_noise=data.draw(hnp.arrays(int, n, elements=st.integers(0, 1))),
        rate_hz=rate, source="robot", seed=data.draw(st.none() | st.integers(-2**63, 2**63 - 1)),
        extra_columns={"x": data.draw(hnp.arrays(float, n, elements=finite))},
    )
    with tempfile.TemporaryDirectory() as tmp:
        back = read_demo(write_demo(demo, tmp)[0], TASK)
    assert_same(demo, back, tol=0.0)


# --- sidecar rejections -----------------------------------------------------------------------


def test_missing_sidecar(written):
    _, csv_path, json_path = written
    json_path.unlink()
    rejected(csv_path, ["demo1.json", "sidecar JSON not found"])


def test_nothing_there(tmp_path):
    rejected(tmp_path / "nope.csv", ["nope.json", "neither nope.csv nor nope.json"])


def test_unparsable_sidecar(written):
    _, csv_path, json_path = written
    json_path.write_text('{"format": "pbd-demo/1",\n "rate_hz": 120,,\n}')
    rejected(csv_path, ["demo1.json:2:", "not valid JSON"])


def test_wrong_format(written):
    _, csv_path, json_path = written
    edit_sidecar(json_path, format="pbd-trajectory/1")
    rejected(csv_path, ["demo1.json", "'pbd-trajectory/1'", "expected \"pbd-demo/1\""])


@pytest.mark.parametrize("key", ["format", "rate_hz", "samples", "units"])
def test_missing_sidecar_key(written, key):
    _, csv_path, json_path = written
    edit_sidecar(json_path, **{key: ...})
    rejected(csv_path, ["demo1.json", f"no '{key}' key"])


@pytest.mark.parametrize("units, what", [
    ({"length": "mm", "angle": "rad", "force": "N"}, "units.length is 'mm'"),
    ({"length": "m", "angle": "deg", "force": "N"}, "units.angle is 'deg'"),
    ({"length": "m", "angle": "rad"}, "units.force is None"),
    ({"length": "m", "angle": "rad", "force": "kN"}, "units.force is 'kN'"),
])
def test_wrong_units(written, units, what):
    _, csv_path, json_path = written
    edit_sidecar(json_path, units=units)
    rejected(csv_path, ["demo1.json", what])


def test_force_unit_not_needed_without_wrench(tmp_path):
    demo = make_demo()
    demo.wrench = {}
    csv_path, json_path = write_demo(demo, tmp_path)
    edit_sidecar(json_path, units={"length": "m", "angle": "rad"})
    read_demo(csv_path, TASK)


@pytest.mark.parametrize("key, value, what", [
    ("rate_hz", -5, "rate_hz must be a positive number"),
    ("rate_hz", "120", "rate_hz must be a positive number"),
    ("samples", 12.5, "samples must be a non-negative integer"),
    ("source", "camera", "source is 'camera'"),
    ("seed", "zero", "seed must be an integer"),
    ("truth", {"geometry": {"supports": []}}, "truth.geometry.supports"),
])
def test_bad_sidecar_values(written, key, value, what):
    _, csv_path, json_path = written
    edit_sidecar(json_path, **{key: value})
    rejected(csv_path, ["demo1.json", what])


def test_a_truth_geometry_without_a_support_of_the_task_is_refused(written):
    """An evaluation against a holder that names only the bottom support would take the top
    from the CAD: the sidecar is refused, naming both lists of supports."""
    _, csv_path, json_path = written
    side = json.loads(json_path.read_text())
    geo = side["truth"]["geometry"]
    geo["supports"] = [s for s in geo["supports"] if s["name"] == "bottom"]
    edit_sidecar(json_path, truth=dict(side["truth"], geometry=geo))
    rejected(csv_path, ["demo1.json", "truth.geometry: its supports are ['bottom'], the task's ['bottom', 'top']"])


def test_a_truth_geometry_whose_support_runs_clockwise_is_refused(written):
    """Its points are finite and there are enough of them, but they make no support: the
    sidecar is refused where it is read, not where an evaluation first builds the holder."""
    _, csv_path, json_path = written
    side = json.loads(json_path.read_text())
    geo = side["truth"]["geometry"]
    geo["supports"][0]["polygon"] = geo["supports"][0]["polygon"][::-1]
    edit_sidecar(json_path, truth=dict(side["truth"], geometry=geo))
    rejected(csv_path, ["demo1.json", "truth.geometry: ", "counter-clockwise"])


# --- CSV structure ----------------------------------------------------------------------------


def test_missing_csv(written):
    _, csv_path, _ = written
    csv_path.unlink()
    rejected(csv_path, ["demo1.csv", "CSV file not found"])


def test_empty_csv(written):
    _, csv_path, _ = written
    csv_path.write_text("")
    rejected(csv_path, ["demo1.csv", "empty"])


def test_missing_column(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    col = lines[0].split(",").index("delta")
    csv_path.write_text("\n".join(",".join(c for i, c in enumerate(l.split(",")) if i != col) for l in lines))
    err = rejected(csv_path, ["demo1.csv:1:", "column 'delta'", "required column is missing"])
    assert (err.line, err.column) == (1, "delta")


def test_duplicated_column(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    lines[0] = lines[0].replace("grip_force", "z")
    csv_path.write_text("\n".join(lines) + "\n")
    rejected(csv_path, ["demo1.csv:1:", "column 'z'", "duplicated column name (columns 3 and 17)"])


def test_incomplete_true_configuration(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    lines[0] = lines[0].replace("true_theta", "true_angle")
    csv_path.write_text("\n".join(lines) + "\n")
    rejected(csv_path, ["demo1.csv:1:", "column 'true_theta'", "set of four"])


def test_wrench_of_unknown_support(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    lines[0] = lines[0].replace("f_top_z", "f_middle_z")
    csv_path.write_text("\n".join(lines) + "\n")
    rejected(csv_path, ["demo1.csv:1:", "column 'f_middle_z'", "support 'middle'"])


def test_truncated_copy(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    csv_path.write_text("\n".join(lines[:-7]) + "\n")  # keep the sidecar
    err = rejected(csv_path, ["demo1.csv:294:", "293 data lines", "samples = 300", "truncated"])
    assert err.line == 294


def test_truncated_mid_line(written):
    _, csv_path, _ = written
    text = csv_path.read_text()
    csv_path.write_text(text[:-40])  # cut in the middle of the last line
    rejected(csv_path, [f"demo1.csv:{N + 1}:", "fields, expected 17"])


def test_extra_line(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    csv_path.write_text("\n".join(lines + [lines[-1]]) + "\n")
    rejected(csv_path, ["demo1.csv", "301 data lines", "samples = 300"])


def test_trailing_blank_lines_are_not_samples(written):
    demo, csv_path, _ = written
    csv_path.write_text(csv_path.read_text() + "\n\n")
    assert len(read_demo(csv_path, TASK).t) == N


def test_wrong_number_of_fields(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    lines[19] += ",0.5"  # line 20
    csv_path.write_text("\n".join(lines) + "\n")
    err = rejected(csv_path, ["demo1.csv:20:", "18 fields, expected 17"])
    assert err.line == 20


def test_blank_line_inside(written):
    _, csv_path, _ = written
    lines = csv_lines(csv_path)
    lines[30] = ""  # line 31
    csv_path.write_text("\n".join(lines) + "\n")
    rejected(csv_path, ["demo1.csv:31:", "blank line"])


# --- values -----------------------------------------------------------------------------------


def test_nan(written):
    _, csv_path, _ = written
    set_cell(csv_path, 42, "theta", "nan")
    err = rejected(csv_path, ["demo1.csv:42:", "column 'theta'", "'nan' is not a finite number"])
    assert (err.line, err.column) == (42, "theta")


def test_infinity_in_wrench(written):
    _, csv_path, _ = written
    set_cell(csv_path, 7, "f_bottom_z", "-inf")
    rejected(csv_path, ["demo1.csv:7:", "column 'f_bottom_z'", "not a finite number"])


def test_not_a_number(written):
    _, csv_path, _ = written
    set_cell(csv_path, 100, "z", "abc")
    set_cell(csv_path, 120, "y", "")
    rejected(csv_path, ["demo1.csv:100:", "column 'z'", "'abc' is not a number"])


def test_empty_number(written):
    _, csv_path, _ = written
    set_cell(csv_path, 120, "grip_force", "")
    rejected(csv_path, ["demo1.csv:120:", "column 'grip_force'", "empty cell"])


def test_decimal_comma(written):
    _, csv_path, _ = written
    set_cell(csv_path, 5, "y", '"0,5"')
    rejected(csv_path, ["demo1.csv:5:", "column 'y'", "decimal point"])


def test_true_noise_only_0_1(written):
    _, csv_path, _ = written
    set_cell(csv_path, 9, "true_noise", "2")
    rejected(csv_path, ["demo1.csv:9:", "column 'true_noise'", "must be 0 or 1"])


@pytest.mark.parametrize("step, how", [(-0.5, "goes backwards"), (0.0, "repeats")])
def test_time_not_increasing(written, step, how):
    demo, csv_path, _ = written
    # line 101 holds sample 99: put its t before (or at) the previous sample's, on line 100
    set_cell(csv_path, 101, "t", repr(float(demo.t[98] + step / RATE)))
    err = rejected(csv_path, ["demo1.csv:101:", "column 't'", how, "line 100"])
    assert (err.line, err.column) == (101, "t")


def test_wrong_rate(written):
    _, csv_path, json_path = written
    edit_sidecar(json_path, rate_hz=60.0)
    err = rejected(csv_path, ["demo1.csv", "column 't'", "rate_hz = 60", "120 Hz", "demo1.json"])
    assert err.column == "t"


def test_theta_in_degrees(written):
    demo, csv_path, _ = written
    map_column(csv_path, "theta", np.rad2deg)
    first = int(np.flatnonzero(np.abs(np.rad2deg(demo.q[:, 2])) > 3.1416)[0])
    err = rejected(csv_path, [f"demo1.csv:{first + 2}:", "column 'theta'", "is outside [-3.1416, 3.1416] rad",
                              "is it in degrees?"])
    assert err.line == first + 2


def test_true_theta_in_degrees(written):
    _, csv_path, _ = written
    map_column(csv_path, "true_theta", np.rad2deg)
    rejected(csv_path, ["demo1.csv:2:", "column 'true_theta'", "is it in degrees?"])


def test_y_in_millimetres(written):
    _, csv_path, _ = written
    map_column(csv_path, "y", lambda v: v * 1000.0)
    rejected(csv_path, ["demo1.csv:2:", "column 'y'", "y = 400.", "outside [0, 1] m", "is it in millimetres?"])


def test_delta_in_millimetres(written):
    demo, csv_path, _ = written
    map_column(csv_path, "delta", lambda v: v * 1000.0)
    first = int(np.flatnonzero(demo.q[:, 3] * 1000 > 0.033)[0])
    rejected(csv_path, [f"demo1.csv:{first + 2}:", "column 'delta'", "outside [-0.005, 0.033] m",
                        "is it in millimetres?"])


def test_out_of_limits_without_unit_hint(written):
    _, csv_path, _ = written
    set_cell(csv_path, 60, "z", "0.95")
    rejected(csv_path, ["demo1.csv:60:", "column 'z'", "outside [0, 0.8] m", "limits of task 'spindle-assembly'"])


@pytest.mark.parametrize("column, bad, what", [
    ("label", "body.v7/bottom.e4", "no vertex 7"),
    ("label", "middle.v0/body.e1", "no part or support named 'middle'"),
    ("true_state", "body.v0/bottom.e9+body.v1/bottom.e4", "no edge 9"),
    ("label", "body.v0-bottom.e4", "'<vertex>/<edge>'"),
])
def test_label_naming_missing_feature(written, column, bad, what):
    _, csv_path, _ = written
    set_cell(csv_path, 250, column, bad)
    err = rejected(csv_path, ["demo1.csv:250:", f"column '{column}'", repr(bad), what])
    assert (err.line, err.column) == (250, column)


def test_unknown_label_is_allowed_empty(written):
    demo, csv_path, _ = written
    set_cell(csv_path, 3, "label", "")
    back = read_demo(csv_path, TASK)
    assert back.label[1] == "" and back.label[0] == "free"


@pytest.mark.parametrize("column", ["label", "true_state"])
def test_a_formation_written_in_another_order_is_read_as_the_same_state_and_said_so(written, column, caplog):
    """task-geometry.md sorts a formation's contacts as strings; a recorder that writes them in
    another order names the same state, which must not become a second one (a second set of
    segments, a second surface's worth of labels): it is read in the spec's order and a warning
    gives the first such line and how many there are."""
    demo, csv_path, _ = written
    reversed_pair = "+".join(reversed(PAIR.split("+")))
    lines = csv_lines(csv_path)
    col = lines[0].split(",").index(column)
    moved = [k for k in range(2, len(lines) + 1) if lines[k - 1].split(",")[col] == PAIR]
    assert len(moved) > 50
    for k in moved:
        set_cell(csv_path, k, column, reversed_pair)
    with caplog.at_level("WARNING", logger="pbd.io.demo"):
        back = read_demo(csv_path, TASK)
    assert getattr(back, column) == getattr(demo, column)
    (msg,) = [r.getMessage() for r in caplog.records]
    assert f"demo1.csv:{moved[0]}: column {column}: {len(moved)} formation(s)" in msg
    assert repr(reversed_pair) in msg and repr(PAIR) in msg


# --- find_demos -------------------------------------------------------------------------------


def test_find_demos(tmp_path):
    for name in ("b", "a", "c"):
        write_demo(make_demo(20, name), tmp_path / "set")
    single = write_demo(make_demo(20, "z"), tmp_path)[0]
    found = find_demos([tmp_path / "set", single, tmp_path / "set" / "a.csv", tmp_path / "z"])
    assert [p.name for p in found] == ["a.csv", "b.csv", "c.csv", "z.csv"]
    with pytest.raises(DemoFormatError, match="missing.csv.*no such file"):
        find_demos([tmp_path / "set", tmp_path / "missing.csv"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoFormatError, match="empty.*no demonstration"):
        find_demos([tmp_path / "empty"])
