"""Pre-flight of the trajectory file as written and of the stream the drives get, the messages
that name the file's lines, and the trajectory reader under random and mutated files."""

from __future__ import annotations

import json
import math
import re
import uuid
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from drivers.config import load_drives_config
from drivers.execute import prepare
from drivers.preflight import TrajectoryCheckError
from command import main
from pbd.errors import InputError, TrajectoryFormatError
from pbd.io.trajectory import JointTrajectory, read_trajectory, write_trajectory

ROOT = Path(__file__).resolve().parent.parent
CIA402 = ROOT / "config" / "drives" / "panda_cia402.toml"
Q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02])
GRIPPER = {"joint": "panda_finger_joint1", "offset": 0.03, "scale": -0.5, "mimic": ["panda_finger_joint2"]}
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def drives(rate_hz: float = 250.0):
    cfg = load_drives_config(CIA402)
    return replace(cfg, protocol=replace(cfg.protocol, rate_hz=rate_hz))


def slow_motion(rate: float = 500.0, seconds: float = 1.0) -> JointTrajectory:
    """Every arm joint moving 0.1 rad on a cosine profile at `rate`, at rest at both ends, with
    the sidecar's gripper entry (so units are known)."""
    names = drives().names
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    s = 0.5 * (1 - np.cos(np.pi * t / seconds))
    sd = 0.5 * np.pi / seconds * np.sin(np.pi * t / seconds)
    amp = np.r_[np.full(7, 0.1), 0.005]
    return JointTrajectory(names, rate, t, Q0 + s[:, None] * amp, sd[:, None] * amp, {"gripper": GRIPPER})


def written(tmp_path: Path, edit=None, rate: float = 500.0, name: str = "trajectory") -> Path:
    """A trajectory file, edit(P, V) applied to its positions and velocities first."""
    tr = slow_motion(rate)
    if edit is not None:
        edit(tr.positions, tr.velocities)
    csv, _ = write_trajectory(tr, tmp_path / f"{name}.csv")
    return csv


# --- the file as written ----------------------------------------------------------------------------


def test_a_position_beyond_its_limit_on_a_sample_the_stream_steps_over_is_named_by_its_file_line(tmp_path):
    csv = written(tmp_path, lambda P, V: P.__setitem__((99, 0), 3.0))
    traj = read_trajectory(csv)
    with pytest.raises(TrajectoryCheckError) as info:
        prepare(traj, drives(250.0))
    assert str(info.value) == f"{csv} line 101 (t = 0.198 s): panda_joint1 position 3.0 rad above its upper limit 2.8973"
    assert info.value.lines == (101, 101) and info.value.t == pytest.approx(0.198) and info.value.cycle is None


def bump(j: int, k: int, size: float):
    def edit(P, V):
        P[k, j] += size
    return edit


@pytest.mark.parametrize("edit, expect", [
    (lambda P, V: V.__setitem__((99, 1), -2.5),
     r"line 101 \(t = 0.198 s\): panda_joint2 velocity -2.5 rad/s \(column panda_joint2.v\) beyond its limit \+-2.175"),
    (bump(0, 99, 4e-5),
     r"lines 100-102 \(t = 0.196-0.2 s\): panda_joint1 acceleration -?(19|2\d)\.\d+ rad/s\^2 \(divided differences of the file\) "
     r"beyond its limit \+-15.0"),
    (bump(0, 99, 2.5e-5),
     r"lines 99-102 \(t = 0.194-0.2 s\): panda_joint1 jerk -?9\d{3}\.\d+ rad/s\^3 \(divided differences of the file\) "
     r"beyond its limit \+-7500.0"),
    (lambda P, V: P.__setitem__((slice(201, None), 7), P[201:, 7] + 0.0005),
     r"lines 202-203 \(t = 0.4-0.402 s\): panda_finger_joint1 velocity 0.2\d+ m/s \(divided differences of the file\) "
     r"beyond its limit \+-0.2"),
], ids=["velocity column", "acceleration", "jerk", "gripper velocity"])
def test_every_limit_is_checked_on_every_sample_of_the_file_at_its_own_time_stamps(tmp_path, edit, expect):
    csv = written(tmp_path, edit)
    with pytest.raises(TrajectoryCheckError, match=f"^{re.escape(str(csv))} {expect}$"):
        prepare(read_trajectory(csv), drives(250.0))


def test_a_file_planned_at_its_limits_passes_though_its_written_digits_are_rounded(tmp_path):
    """Joint 1 near its upper limit on steps of jerk at exactly the limit in a 1 kHz file: the
    file's 12 digits move third differences by up to 0.04 rad/s^3, more than TOL (1e-6) of the
    limit; the rounding bound lets it pass."""
    rate, jerk = 1000.0, 7500.0
    tr = slow_motion(rate, seconds=0.5)
    j = np.zeros(len(tr.t))
    for k in range(0, 90, 15):
        j[k], j[k + 6], j[k + 7], j[k + 13] = jerk, -jerk, -jerk, jerk
    a = np.cumsum(j) / rate
    v = np.cumsum(a) / rate
    digits = 1e-11 * np.sqrt(np.arange(len(v)) + 100.0)  # varied last digits, no jerk to speak of (1e-13)
    tr.positions[:, 0] = 2.84 + np.cumsum(v) / rate + digits
    tr.velocities[:, 0] = v
    csv, _ = write_trajectory(tr, tmp_path / "edge.csv")
    traj = read_trajectory(csv)
    third = np.abs(np.diff(traj.positions[:, 0], 3)) * rate ** 3
    assert third.max() > jerk * (1 + 1e-6)  # the rounding alone is beyond TOL
    P, _ = prepare(traj, drives(1000.0))
    assert len(P) == len(tr.t)


def test_a_blank_line_in_the_file_moves_the_named_line_with_it(tmp_path):
    csv = written(tmp_path, lambda P, V: P.__setitem__((99, 0), 3.0))
    lines = csv.read_text().split("\n")
    csv.write_text("\n".join(lines[:50] + [""] + lines[50:]))
    with pytest.raises(TrajectoryCheckError, match=r"line 102 \(t = 0.198 s\): panda_joint1 position 3.0 rad"):
        prepare(read_trajectory(csv), drives(250.0))


# --- the resampled stream ----------------------------------------------------------------------------


@pytest.mark.parametrize("edit, expect", [
    # the velocity column disagrees with positions at rest: the spline bulges between samples
    (lambda P, V: V.__setitem__((101, 0), 2.0),
     r"panda_joint1 acceleration -?\d+\.\d+ rad/s\^2 \(finite differences at 300 Hz\) beyond its limit \+-15.0"),
    # at the upper limit, moving on: the spline overshoots the limit between samples
    (lambda P, V: (P.__setitem__((slice(None), 3), np.minimum(P[:, 3] + 2.3, -0.0698)),
                   V.__setitem__((slice(None), 3), np.where(P[:, 3] >= -0.0698, 0.5, V[:, 3]))),
     r"panda_joint4 position -0.069\d+ rad above its upper limit -0.0698"),
], ids=["velocity column bulge", "overshoot past a limit"])
def test_the_stream_resampled_for_the_drives_is_checked_and_named_by_time_cycle_and_file_lines(tmp_path, edit, expect):
    csv = written(tmp_path, edit)
    prepare(read_trajectory(csv), drives(250.0))  # at 250 Hz every cycle is a sample of the file: it passes
    with pytest.raises(TrajectoryCheckError) as info:
        prepare(read_trajectory(csv), drives(300.0))
    msg = str(info.value)
    m = re.match(rf"the 300 Hz stream at t = (\S+?)(-\S+)? s \(cycles? (\d+)(-\d+)?; {re.escape(str(csv))} lines? "
                 rf"(\d+)(-\d+)?\): (.*); the file's time law resampled for the drives: retarget at --rate 300 ", msg)
    assert m, msg
    assert re.fullmatch(expect, m.group(7)), msg
    t0, cycle, first_line = float(m.group(1)), int(m.group(3)), int(m.group(5))
    assert t0 == pytest.approx(cycle / 300.0, abs=1e-6) and info.value.cycle == cycle
    assert (first_line - 2) / 500.0 <= t0 + 1e-9  # the file line named is at or before the cycle's time


def test_a_trajectory_in_memory_whose_times_are_not_its_rates_cycles_is_refused_before_it_is_streamed():
    """At the drives' rate the samples go out one a cycle, at k / rate: a JointTrajectory
    declaring 250 Hz with samples 8 ms apart would be streamed at twice its speed. Within its
    limits over its own t, at the times it would be sent it is beyond them: it is refused,
    naming the first sample off its rate's cycles; the samples at the times they are sent are
    checked too (the cycles of the stream)."""
    slow = slow_motion(125.0, seconds=0.4)  # 4 times the accelerations once sent at 250 Hz
    ok = replace(slow, rate_hz=125.0)
    prepare(ok, drives(125.0))  # on its own time: within the limits
    squeezed = replace(slow, rate_hz=250.0)  # t still 8 ms apart
    with pytest.raises(TrajectoryCheckError) as info:
        prepare(squeezed, drives(250.0))
    assert str(info.value) == ("sample 1 (t = 0.008 s): time 0.008 s is not sample 1 of 250 Hz (0.004 s): "
                               "samples must be 1/rate_hz = 0.004 s apart from 0")
    assert info.value.quantity == "time" and info.value.t == pytest.approx(0.008)
    # the stream as sent, at k / 250 Hz, is what the drives would follow: beyond the limits
    from drivers.preflight import check_stream
    with pytest.raises(TrajectoryCheckError, match=r"the 250 Hz stream at t = .*finite differences at 250 Hz"):
        check_stream(squeezed.positions, squeezed.t, drives(250.0), resampled=False)


# --- no numpy reprs ---------------------------------------------------------------------------------------


def test_no_trajectory_or_preflight_message_holds_a_numpy_repr(tmp_path):
    messages = []
    csv = written(tmp_path)
    text = csv.read_text().split("\n")
    cells = text[99].split(",")
    cells[0] = "0.194"  # sample 97's time on sample 98's line
    text[99] = ",".join(cells)
    csv.write_text("\n".join(text))
    with pytest.raises(TrajectoryFormatError) as info:
        read_trajectory(csv)
    messages.append(str(info.value))
    assert "t = 0.194 but samples must be 1/rate_hz = 0.002 s apart" in messages[-1]
    for k, edit in enumerate([lambda P, V: P.__setitem__((99, 0), 3.0), lambda P, V: V.__setitem__((99, 1), -2.5),
                              bump(0, 99, 4e-5), bump(0, 99, 2.5e-5), lambda P, V: V.__setitem__((101, 0), 2.0)]):
        for rate in (250.0, 300.0):
            try:
                prepare(read_trajectory(written(tmp_path, edit, name=f"t{k}")), drives(rate))
            except InputError as exc:
                messages.append(str(exc))
    assert len(messages) >= 8
    for msg in messages:
        assert "np." not in msg and "array(" not in msg and "float64" not in msg, msg


# --- the command line ------------------------------------------------------------------------------------


def _garbage(csv: Path) -> None:
    csv.write_bytes(b"t,panda_joint1\xff\xfe\x00\n\x80\x81")


def _huge_rate(csv: Path) -> None:
    side = csv.with_suffix(".json")
    side.write_text(side.read_text().replace('"rate_hz": 500.0', '"rate_hz": 1' + "0" * 400))


@pytest.mark.parametrize("spoil, expect", [
    (lambda csv: written(csv.parent, lambda P, V: P.__setitem__((99, 0), 3.0)),
     "{csv} line 101 (t = 0.198 s): panda_joint1 position 3.0 rad above its upper limit 2.8973"),
    (_huge_rate, "{json}: sidecar JSON is not valid JSON: an integer of 401 digits does not fit a double "
                 "(at most about 1.8e308)"),
    (_garbage, "{csv}:1: not UTF-8 text (byte 0xff at offset 14)"),
    (lambda csv: written(csv.parent, lambda P, V: V.__setitem__((7, 2), 3.0)),
     "{csv} line 9 (t = 0.014 s): panda_joint3 velocity 3.0 rad/s (column panda_joint3.v) beyond its limit +-2.175"),
], ids=["limit", "huge rate", "not text", "velocity column"])
def test_a_bad_trajectory_on_the_command_line_is_one_line_exit_2_nothing_written_nothing_sent(
        tmp_path, capsys, spoil, expect):
    channel = f"pftest-{uuid.uuid4().hex[:8]}"
    cfg = tmp_path / "drives.toml"
    cfg.write_text(CIA402.read_text().replace('channel = "pbd-can0"', f'channel = "{channel}"'))
    csv = written(tmp_path)
    spoil(csv)
    out = tmp_path / "log"
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        code = main(["execute", str(csv), "--drives", str(cfg), "--log", str(out)])
        assert listener.recv(timeout=0.2) is None
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert code == 2
    assert err == "pbd execute: " + expect.format(csv=csv, json=csv.with_suffix(".json")) + "\n"
    assert not out.exists()


# --- the reader under random and mutated files ------------------------------------------------------------


def _small(tmp_path: Path) -> tuple[Path, bytes, bytes]:
    tr = slow_motion(50.0, seconds=0.2)
    csv, side = write_trajectory(tr, tmp_path / "small.csv")
    return csv, csv.read_bytes(), side.read_bytes()


def _read_typed(csv: Path) -> None:
    """Read and pre-flight: either passes or raises one of the project's input errors, on one line."""
    try:
        traj = read_trajectory(csv)
        prepare(traj, drives(250.0))
    except InputError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and "np." not in msg and "array(" not in msg, msg


@FUZZ
@given(st.binary(max_size=300))
@example(b"\xef\xbb\xbf" + b"t\n0\n")
@example(b"\xff\xfe")
def test_random_bytes_as_the_csv_give_a_typed_error_never_a_traceback(tmp_path, data):
    csv, _, _ = _small(tmp_path)
    csv.write_bytes(data)
    with pytest.raises(TrajectoryFormatError):
        read_trajectory(csv)


@FUZZ
@given(st.binary(max_size=300))
@example(b'{"format": "pbd-trajectory/1", "joints": ["a"], "rate_hz": ' + b"9" * 400 + b"}")
@example(b'{"format": "pbd-trajectory/1", "joints": ["a"], "rate_hz": 1' + b"0" * 5000 + b"}")
@example(b"[" * 100000)
def test_random_bytes_as_the_sidecar_give_a_typed_error_never_a_traceback(tmp_path, data):
    csv, _, _ = _small(tmp_path)
    csv.with_suffix(".json").write_bytes(data)
    with pytest.raises(TrajectoryFormatError):
        read_trajectory(csv)


MUTATIONS = st.sampled_from(["", ",", "\n", "\r\n", "nan", "inf", "-", "1e308", "-1e308", "1e-308", "\ufeff", "e",
                             " ", "0x1", "\x00", "9" * 30, ",,", "\u2028", "\x0c", "true", '"', "{", "]", "\ud800"])


@FUZZ
@given(st.booleans(), st.lists(st.tuples(st.floats(0, 1), st.integers(0, 6), MUTATIONS), min_size=1, max_size=4))
@example(False, [(0.0, 0, "\ufeff")])
@example(False, [(0.5, 0, "\ud800")])
def test_a_mutated_valid_file_is_read_or_refused_with_a_typed_error(tmp_path, in_sidecar, edits):
    csv, good_csv, good_side = _small(tmp_path)
    target = csv.with_suffix(".json") if in_sidecar else csv
    text = (good_side if in_sidecar else good_csv).decode()
    for where, cut, insert in edits:
        i = int(where * len(text))
        text = text[:i] + insert + text[i + cut:]
    target.write_bytes(text.encode("utf-8", "surrogatepass"))
    _read_typed(csv)


@FUZZ
@given(st.integers(1, 9), st.integers(0, 16),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 5e-324, 0.0])))
@example(1, 1, 1e308)
@example(2, 3, math.nan)
def test_extreme_numbers_in_any_cell_give_a_typed_error_or_a_checked_trajectory(tmp_path, line, column, value):
    csv, good_csv, _ = _small(tmp_path)
    lines = good_csv.decode().split("\n")
    cells = lines[line].split(",")
    cells[column] = repr(value)
    lines[line] = ",".join(cells)
    csv.write_text("\n".join(lines))
    _read_typed(csv)


def test_a_byte_order_mark_is_read_and_a_missing_sidecar_is_named(tmp_path):
    csv, good_csv, _ = _small(tmp_path)
    csv.write_bytes(b"\xef\xbb\xbf" + good_csv)
    assert read_trajectory(csv).joints[0] == "panda_joint1"
    csv.with_suffix(".json").unlink()
    with pytest.raises(TrajectoryFormatError, match=r"small.json: sidecar JSON not found"):
        read_trajectory(csv)


def test_a_sidecar_sample_count_that_is_not_a_count_is_refused(tmp_path):
    csv, _, side = _small(tmp_path)
    meta = json.loads(side)
    meta["samples"] = True
    csv.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(TrajectoryFormatError, match="'samples' must be the number of data lines, got true"):
        read_trajectory(csv)
