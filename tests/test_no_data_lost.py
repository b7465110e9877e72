"""No data is lost, and bad input is one line: a recording never replaces another, a teaching
session that is interrupted keeps what it recorded, a write that fails or is killed midway leaves
the previous file, and each bad input gives exactly one line on stderr and exit code 2 (130 for
an interrupt) with nothing written."""

from __future__ import annotations

import csv
import errno
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pbd.pipeline import default_demos_dir
from command import main
from pbd.io.atomic import replacing, write_text
from pbd.io.demo import read_demo, write_demo, write_new_demo
from teaching_session import teach
from tracker_export import write_export

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def demo1(task):
    return read_demo(default_demos_dir() / "demo1.csv", task)


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())} if directory.exists() else {}


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# --- a recording never replaces another ----------------------------------------------------


def test_teaching_twice_into_one_directory_keeps_both_recordings(tmp_path, task, demo1):
    write_export(demo1, task, tmp_path / "export.csv")
    argv = ["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--time-unit", "ms", "--length-unit", "mm",
            "--angle-unit", "deg", "--out", str(tmp_path / "demos"), "--name", "demo1"]
    assert main(argv) == 0
    first = _files(tmp_path / "demos")
    assert main(argv) == 0
    after = _files(tmp_path / "demos")
    assert {k: after[k] for k in first} == first  # the first recording is untouched
    assert sorted(after) == ["demo1.csv", "demo1.json", "demo2.csv", "demo2.json"]
    assert main(["validate", str(tmp_path / "demos")]) == 0


def test_a_dangling_symbolic_link_named_demo1_csv_makes_the_recording_demo2(tmp_path, demo1):
    (tmp_path / "demos").mkdir()
    (tmp_path / "demos" / "demo1.csv").symlink_to(tmp_path / "gone.csv")
    done = []
    writer = threading.Thread(target=lambda: done.append(write_new_demo(demo1, tmp_path / "demos")), daemon=True)
    writer.start()
    writer.join(timeout=20)
    assert done, "write_new_demo did not return"
    assert done[0][0].name == "demo2.csv" and (tmp_path / "demos" / "demo1.csv").is_symlink()


def _no_hard_links(monkeypatch):
    """The file system has no hard links (FAT, exFAT, some network shares): os.link is EPERM."""

    def link(src, dst, *args, **kwargs):
        raise PermissionError(errno.EPERM, "Operation not permitted", str(src))

    monkeypatch.setattr(os, "link", link)


def test_on_a_file_system_without_hard_links_a_recording_is_written_and_never_replaces_another(
        tmp_path, monkeypatch, task, demo1):
    _no_hard_links(monkeypatch)
    first = write_new_demo(demo1, tmp_path / "demos")
    before = _files(tmp_path / "demos")
    second = write_new_demo(demo1, tmp_path / "demos")
    assert [p.name for p in first + second] == ["demo1.csv", "demo1.json", "demo2.csv", "demo2.json"]
    after = _files(tmp_path / "demos")
    assert {k: after[k] for k in before} == before and sorted(after) == sorted(p.name for p in first + second)
    assert read_demo(second[0], task).q.tolist() == demo1.q.tolist()


def test_a_recording_that_cannot_be_put_in_place_is_kept_and_named_in_one_line(tmp_path, capsys, monkeypatch,
                                                                              task, demo1):
    write_export(demo1, task, tmp_path / "export.csv")
    _no_hard_links(monkeypatch)
    replace = os.replace

    def failing(src, dst, *args, **kwargs):
        if Path(dst).parent == tmp_path / "demos":
            raise OSError(errno.EIO, "Input/output error", str(dst))
        return replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", failing)
    assert main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--time-unit", "ms", "--length-unit",
                 "mm", "--angle-unit", "deg", "--out", str(tmp_path / "demos"), "--name", "demo1"]) == 1
    line = _one_line(capsys)
    assert "internal error" not in line and "the content is kept in" in line, line
    kept = [Path(k) for k in line.split("the content is kept in ", 1)[1].split(", ")]
    assert [k.parent for k in kept] == [tmp_path / "demos"] * 2 and all(k.stat().st_size > 0 for k in kept)
    assert sorted(p.name for p in (tmp_path / "demos").iterdir()) == sorted(k.name for k in kept)  # no empty pair
    monkeypatch.setattr(os, "replace", replace)
    os.replace(kept[0], tmp_path / "demos" / "demo1.csv")
    os.replace(kept[1], tmp_path / "demos" / "demo1.json")
    assert len(read_demo(tmp_path / "demos" / "demo1.csv", task)) == len(demo1)


def test_ctrl_c_while_a_taught_session_is_written_keeps_it_and_interrupts_after(tmp_path, monkeypatch, task, demo1):
    import pbd.io.demo

    dump = json.dump

    def dump_interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C between the CSV and its sidecar
        time.sleep(0.05)
        return dump(*args, **kwargs)

    monkeypatch.setattr(pbd.io.demo.json, "dump", dump_interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_new_demo(demo1, tmp_path / "demos")
    monkeypatch.setattr(pbd.io.demo.json, "dump", dump)
    assert sorted(_files(tmp_path / "demos")) == ["demo1.csv", "demo1.json"]
    assert len(read_demo(tmp_path / "demos" / "demo1.csv", task)) == len(demo1)


# --- an interrupted teaching session keeps what it recorded ---------------------------------


@pytest.mark.slow
def test_a_teaching_session_interrupted_after_2_s_leaves_a_demonstration_that_pbd_validate_accepts(tmp_path, task):
    """A real SIGINT to `pbd teach --follow` (virtual drives in lockstep, virtual time kept from
    running ahead of the wall clock): what was recorded up to it is kept and validates. Virtual
    time never runs ahead of the wall clock, so the recording ends no later than the wall time
    from the start of recording to the end of the command; how much earlier (a busy host lets
    virtual time fall behind) is not asserted."""
    out = tmp_path / "taught"
    proc = subprocess.Popen([sys.executable, "-u", "-m", "pbd.cli", "teach", "--from", "robot", "--follow",
                             str(default_demos_dir() / "demo1.csv"), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        for line in proc.stdout:
            if line.startswith("teaching: recording"):
                break
        started = time.monotonic()
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        ended = time.monotonic() - started
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = err.strip().splitlines()
    assert proc.returncode == 130 and len(lines) == 1, err
    assert "interrupted (Ctrl-C)" in lines[0] and "are kept in" in lines[0]
    assert main(["validate", str(out)]) == 0
    got = read_demo(out / "demo1_taught.csv", task)
    assert len(got) > 0 and got.source == "robot"
    assert got.t[-1] <= ended  # nothing from after the interrupt


FAULT_AT = 1.0  # [s of virtual time] into the session


def _drive_fault(vd, arm, faulty):
    vd.lockstep.after(FAULT_AT, vd["panda_joint2"].raise_fault, 0x5000)


def _heartbeat_lost(vd, arm, faulty):
    vd.lockstep.after(FAULT_AT, lambda: vd["panda_joint2"].inject(no_heartbeat=True))


def _bus_off(vd, arm, faulty):
    vd.lockstep.after(FAULT_AT, faulty.bus_off)


def _silent(vd, arm, faulty):
    for d in vd.drives:
        vd.lockstep.after(FAULT_AT, lambda d=d: d.inject(silent=True))


@pytest.mark.parametrize("inject, ended", [
    (_drive_fault, r"drive fault: panda_joint2 0x5000 "),
    (_heartbeat_lost, r"drive fault: panda_joint2 0x8130 heartbeat lost \(1[0-2]\d ms\)"),
    (_bus_off, r"bus lost: bus-off: the controller left the bus"),
    (_silent, r"bus lost: no complete sample for 0\.5\d s"),
], ids=["drive fault", "heartbeat lost", "bus-off", "drives silent"])
def test_a_teaching_session_a_fault_ends_keeps_what_it_recorded_as_a_valid_demonstration(tmp_path, task, panda,
                                                                                       demo1, inject, ended):
    """In lockstep each fault ends the session at its own virtual time: the samples before it
    (FAULT_AT less the three first, to a heartbeat timeout after it) are the recording."""
    rec = teach(demo1, panda, task, inject=inject)
    assert rec.ended is not None and re.match(ended, rec.ended), rec.ended
    assert FAULT_AT - 0.05 < rec.demo.t[-1] < FAULT_AT + 0.15
    csv_path, _ = write_new_demo(rec.demo, tmp_path)
    assert main(["validate", str(tmp_path)]) == 0
    assert len(read_demo(csv_path, task)) == len(rec.demo)


def test_a_drive_fault_while_teaching_is_one_line_that_says_what_was_kept(tmp_path, task, capsys, monkeypatch):
    from pbd.teach.robot import Follower

    start = Follower.start

    def start_then_fault(self, drives, lines=None, delay=0.1):
        start(self, drives, lines, delay)
        drives.lockstep.after(FAULT_AT, drives["panda_joint2"].raise_fault, 0x5000)

    monkeypatch.setattr(Follower, "start", start_then_fault)
    out = tmp_path / "taught"
    assert main(["teach", "--from", "robot", "--follow", str(default_demos_dir() / "demo1.csv"),
                 "--out", str(out)]) == 1
    line = _one_line(capsys)
    assert re.match(r"pbd teach: drive fault: panda_joint2 0x5000 .*: the \d+ samples recorded over 0\.9\d s "
                    r"are kept in .*demo1_taught\.csv$", line), line
    assert main(["validate", str(out)]) == 0


# --- a write that fails or is killed midway leaves the previous file ------------------------


_SLOW_WRITER = """
import sys
import numpy as np
from pbd.io.demo import Demonstration, write_demo
n = 400_000
t = np.arange(n) / 120.0
q = np.tile([0.45, 0.30, 0.1, 0.01], (n, 1))
wrench = {f"f_bottom_{a}": np.full(n, 1.5) for a in "yz"}
demo = Demonstration(name="demo1", t=t, q=q, wrench=wrench, label=None, true_q=None, true_state=None,
                     true_noise=None, rate_hz=120.0, source="tracker", extra_columns={"x": np.random.rand(n)})
print("writing", flush=True)
write_demo(demo, sys.argv[1])
"""


def test_a_write_killed_midway_leaves_the_previous_file_intact(tmp_path, task, demo1):
    write_demo(demo1, tmp_path)
    before = _files(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "writing"
        deadline = time.monotonic() + 60
        # Kill it once the new content has started to land (a temporary, or the file itself).
        while time.monotonic() < deadline and proc.poll() is None:
            sizes = {p.name: p.stat().st_size for p in tmp_path.iterdir()}
            if set(sizes) != set(before) or any(sizes[k] != len(v) for k, v in before.items() if k in sizes):
                break
            time.sleep(0.002)
        assert proc.poll() is None, "the writer finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    after = {k: v for k, v in _files(tmp_path).items() if not k.startswith(".")}
    assert after == before
    assert len(read_demo(tmp_path / "demo1.csv", task)) == len(demo1)


def test_a_writer_raising_midway_leaves_the_previous_pair_intact(tmp_path, task, demo1, monkeypatch):
    write_demo(demo1, tmp_path)
    before = _files(tmp_path)

    def broken_dump(*args, **kwargs):  # the CSV is written by now; the sidecar fails
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("pbd.io.demo.json.dump", broken_dump)
    shorter = read_demo(tmp_path / "demo1.csv", task)
    shorter.t, shorter.q = shorter.t[:100], shorter.q[:100]
    shorter.wrench = {k: v[:100] for k, v in shorter.wrench.items()}
    shorter.label, shorter.true_q = shorter.label[:100], shorter.true_q[:100]
    shorter.true_state, shorter.true_noise = shorter.true_state[:100], shorter.true_noise[:100]
    with pytest.raises(OSError):
        write_demo(shorter, tmp_path)
    assert _files(tmp_path) == before  # no temporary left either
    with pytest.raises(RuntimeError):
        with replacing(tmp_path / "demo1.json") as (fh,):
            fh.write("{")
            raise RuntimeError("midway")
    assert _files(tmp_path) == before


def test_an_exclusive_write_never_replaces(tmp_path):
    write_text(tmp_path / "a.txt", "first")
    with pytest.raises(FileExistsError):
        write_text(tmp_path / "a.txt", "second", exclusive=True)
    assert _files(tmp_path) == {"a.txt": b"first"}


# --- bad input: one line, exit code 2 (130 for an interrupt), nothing written ---------------


def _demo_copy(tmp_path: Path, edit_row=None, edit_side=None) -> Path:
    d = tmp_path / "demos"
    d.mkdir()
    rows = list(csv.reader((default_demos_dir() / "demo1.csv").open()))
    if edit_row:
        edit_row(rows)
    with (d / "demo1.csv").open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
    side = json.loads((default_demos_dir() / "demo1.json").read_text())
    (d / "demo1.json").write_text(json.dumps({**side, **(edit_side or {})}))
    return d


def _huge_force(rows):
    rows[5][rows[0].index("f_bottom_z")] = "1e308"


@pytest.mark.parametrize("command", ["validate", "fit"])
def test_a_force_of_1e308_is_one_line_and_exit_code_2(tmp_path, capsys, command):
    demos = _demo_copy(tmp_path, edit_row=_huge_force)
    argv = [command, str(demos)] + (["--out", str(tmp_path / "model.json")] if command == "fit" else [])
    assert main(argv) == 2
    line = _one_line(capsys)
    assert "demo1.csv:6: column 'f_bottom_z'" in line and "1e+308 N is outside [-1000, 1000] N" in line
    assert not (tmp_path / "model.json").exists() and not (tmp_path / "model.md").exists()


def test_a_sample_rate_no_tracker_produces_is_one_line_and_exit_code_2(tmp_path, capsys):
    demos = _demo_copy(tmp_path, edit_side={"rate_hz": 120000.0})
    assert main(["validate", str(demos)]) == 2
    assert "rate_hz = 120000 Hz is outside the rates trackers and drives produce" in _one_line(capsys)


def test_times_in_seconds_declared_as_ms_are_one_line_and_exit_code_2(tmp_path, task, demo1, capsys):
    write_export(demo1, task, tmp_path / "export.csv", time_scale=1.0)
    rc = main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--time-unit", "ms", "--length-unit", "mm",
               "--angle-unit", "deg", "--out", str(tmp_path / "demos")])
    line = _one_line(capsys)
    assert rc == 2 and "declared ms; times look like seconds (120 Hz)" in line, line
    assert not (tmp_path / "demos").exists()


def test_a_tracker_export_with_a_byte_order_mark_is_read(tmp_path, task, demo1):
    write_export(demo1, task, tmp_path / "export.csv")
    text = (tmp_path / "export.csv").read_text()
    (tmp_path / "bom.csv").write_text("\ufeff" + text, encoding="utf-8")
    (tmp_path / "map.toml").write_text('\ufeff[tracker]\ntime_unit = "ms"\nlength_unit = "mm"\nangle_unit = "deg"\n',
                                       encoding="utf-8")
    assert main(["teach", "--from", "tracker", str(tmp_path / "bom.csv"), "--mapping", str(tmp_path / "map.toml"),
                 "--out", str(tmp_path / "demos")]) == 0
    assert np.allclose(read_demo(tmp_path / "demos" / "bom.csv", task).q, demo1.q, atol=1e-9)


def test_an_invisible_character_in_a_column_name_is_shown(tmp_path, task, demo1, capsys):
    write_export(demo1, task, tmp_path / "export.csv")
    text = (tmp_path / "export.csv").read_text()
    (tmp_path / "zw.csv").write_text("\u200b" + text, encoding="utf-8")
    assert main(["teach", "--from", "tracker", str(tmp_path / "zw.csv"), "--out", str(tmp_path / "demos")]) == 2
    assert "'\\u200btime'" in _one_line(capsys)
    assert not (tmp_path / "demos").exists()


@pytest.mark.parametrize("given", ["export", "mapping"])
def test_a_directory_given_as_the_tracker_export_or_mapping_is_one_line_and_exit_code_2(tmp_path, capsys, task,
                                                                                       demo1, given):
    write_export(demo1, task, tmp_path / "export.csv")
    (tmp_path / "a_directory").mkdir()
    export = tmp_path / ("a_directory" if given == "export" else "export.csv")
    argv = ["teach", "--from", "tracker", str(export), "--out", str(tmp_path / "demos"), "--time-unit", "ms",
            "--length-unit", "mm", "--angle-unit", "deg"]
    if given == "mapping":
        argv += ["--mapping", str(tmp_path / "a_directory")]
    assert main(argv) == 2
    line = _one_line(capsys)
    assert line.startswith(f"pbd teach: {tmp_path / 'a_directory'}: cannot read the tracker {given}"), line
    assert "IsADirectoryError" in line and "internal error" not in line
    assert not (tmp_path / "demos").exists()


def test_an_unreadable_sidecar_is_one_line_and_exit_code_2(tmp_path, capsys, monkeypatch, demo1):
    from pbd.io import jsonio

    write_demo(demo1, tmp_path)
    read_bytes = Path.read_bytes

    def no_permission(self):
        if self.suffix == ".json":
            raise PermissionError(13, "Permission denied", str(self))
        return read_bytes(self)

    monkeypatch.setattr(jsonio.Path, "read_bytes", no_permission)
    assert main(["validate", str(tmp_path / "demo1.csv")]) == 2
    line = _one_line(capsys)
    assert "sidecar cannot be read (PermissionError: Permission denied)" in line and "internal error" not in line, line


def test_an_interrupt_before_any_work_is_one_line_and_exit_code_130(tmp_path, capsys, monkeypatch):
    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr("pbd.pipeline.validate_paths", interrupted)
    assert main(["fit", str(default_demos_dir()), "--out", str(tmp_path / "model.json")]) == 130
    assert _one_line(capsys) == "pbd fit: interrupted (Ctrl-C)"
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_an_interrupt_while_streaming_is_one_line_and_exit_code_130(tmp_path, capsys, monkeypatch,
                                                                    default_trajectory_file):
    from drivers.streaming import Streamer

    run = Streamer.run

    def run_then_interrupted(self, *args, **kwargs):
        threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT)).start()
        return run(self, *args, **kwargs)

    monkeypatch.setattr(Streamer, "run", run_then_interrupted)
    assert main(["execute", str(default_trajectory_file), "--log", str(tmp_path / "log")]) == 130
    line = _one_line(capsys)
    assert line.startswith("pbd execute: interrupted (Ctrl-C): the arm was brought to a controlled stop"), line


def _signalled_while_streaming(monkeypatch, *signals):
    """Streamer.run receives `signals` (real ones, to this process) as it starts."""
    from drivers.streaming import Streamer

    run = Streamer.run

    def run_signalled(self, *args, **kwargs):
        for s in signals:
            os.kill(os.getpid(), s)
        return run(self, *args, **kwargs)

    monkeypatch.setattr(Streamer, "run", run_signalled)


def test_a_second_ctrl_c_while_streaming_makes_a_quick_stop_and_still_exits_130(tmp_path, capsys, monkeypatch,
                                                                               default_trajectory_file):
    _signalled_while_streaming(monkeypatch, signal.SIGINT, signal.SIGINT)
    assert main(["execute", str(default_trajectory_file), "--log", str(tmp_path / "log")]) == 130
    out, err = capsys.readouterr()
    assert "stop reason: interrupt; quick stop (second request)" in out
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith("pbd execute: interrupted (Ctrl-C): the arm was brought to a controlled stop")


def test_sigterm_while_streaming_is_one_line_that_says_terminated_and_exit_code_143(tmp_path, capsys, monkeypatch,
                                                                                  default_trajectory_file):
    _signalled_while_streaming(monkeypatch, signal.SIGTERM)
    assert main(["execute", str(default_trajectory_file), "--log", str(tmp_path / "log")]) == 143
    line = _one_line(capsys)
    assert line.startswith("pbd execute: terminated (SIGTERM): the arm was brought to a controlled stop"), line
    assert "Ctrl-C" not in line
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # main() leaves the handlers as it found them


def test_sigterm_before_any_work_is_one_line_that_says_terminated_and_exit_code_143(tmp_path, capsys, monkeypatch):
    def terminated(*args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises at once
        raise AssertionError("SIGTERM was not handled")

    monkeypatch.setattr("pbd.pipeline.validate_paths", terminated)
    assert main(["fit", str(default_demos_dir()), "--out", str(tmp_path / "model.json")]) == 143
    assert _one_line(capsys) == "pbd fit: terminated (SIGTERM)"
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_ctrl_c_in_the_execute_step_of_pbd_run_stops_the_run_there_in_one_line_with_exit_code_130(
        tmp_path, capsys, monkeypatch):
    _signalled_while_streaming(monkeypatch, signal.SIGINT)
    out = tmp_path / "work"
    assert main(["run", "--out", str(out)]) == 130
    stdout, err = capsys.readouterr()
    lines = [line for line in err.strip().splitlines() if line.startswith("pbd run")]  # not the progress
    assert len(lines) == 1 and lines[0].startswith("pbd run: interrupted (Ctrl-C): the arm was brought to a "
                                                    "controlled stop"), err
    assert err.strip().splitlines()[-1] == lines[0]
    assert f"kept in {out}/" in lines[0]
    assert "7. execute" in stdout and "8. verify" not in stdout and "9. preview" not in stdout
    assert "10. report" not in stdout
    assert (out / "trajectory.csv").is_file() and (out / "plan.json").is_file()
    assert (out / "execute" / "summary.json").is_file() and not (out / "preview.html").exists()


def test_a_stop_request_sets_its_event_instead_of_raising_says_which_signal_and_puts_the_handlers_back(monkeypatch):
    from pbd.exits import Interrupted, Terminated, kind_of, stop_requests

    monkeypatch.setattr("pbd.exits._received", set())
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with stop_requests() as stop:
        assert not stop.is_set()
        signal.raise_signal(signal.SIGINT)  # would be a KeyboardInterrupt here
        assert stop.is_set() and kind_of() is Interrupted
        signal.raise_signal(signal.SIGTERM)  # would end the process here
        assert kind_of() is Terminated
    assert {s: signal.getsignal(s) for s in before} == before
