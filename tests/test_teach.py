"""Teaching: tracker exports with units checked, and kinesthetic teaching on the robot over the
virtual bus, compared with the demonstration the virtual arm was moved along. The sessions on
the robot run in lockstep (drivers.lockstep: drives, master and the Follower on virtual time,
the shipped watchdogs), so what they assert does not hang on the host's scheduling."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import LockstepTimeout
from pbd.pipeline import default_demos_dir
from command import main
from pbd.io.demo import read_demo
from teaching_session import teach
from tracker_export import write_export

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def demo1(task):
    return read_demo(default_demos_dir() / "demo1.csv", task)


def test_tracker_export_in_mm_deg_ms(tmp_path, task, demo1):
    write_export(demo1, task, tmp_path / "export.csv")
    assert main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--time-unit", "ms", "--length-unit", "mm",
                 "--angle-unit", "deg", "--out", str(tmp_path / "demos"), "--name", "tracked"]) == 0
    got = read_demo(tmp_path / "demos" / "tracked.csv", task)
    assert got.source == "tracker" and got.rate_hz == pytest.approx(120.0)
    assert np.allclose(got.q, demo1.q, atol=1e-9)
    assert np.allclose(got.t, demo1.t - demo1.t[0], atol=1e-9)
    assert got.label == demo1.label
    assert np.allclose(got.wrench["f_bottom_z"], demo1.wrench["f_bottom_z"])
    assert main(["validate", str(tmp_path / "demos")]) == 0


@pytest.mark.parametrize("declared, match", [
    (["--length-unit", "m", "--angle-unit", "deg"], r"column 'body_y': .* outside the task's range .*length unit m"),
    (["--length-unit", "mm", "--angle-unit", "rad"], r"column 'body_theta': .* outside .*angle unit rad"),
])
def test_tracker_units_declared_wrongly(tmp_path, task, demo1, capsys, declared, match):
    write_export(demo1, task, tmp_path / "export.csv")
    rc = main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--time-unit", "ms", *declared,
               "--out", str(tmp_path / "demos")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    import re

    assert re.search(match, err[0]), err[0]
    assert not (tmp_path / "demos").exists()


def test_tracker_radians_declared_as_degrees(tmp_path, task, demo1, capsys):
    """Small angles read as degrees stay inside the box; the head then lies beside the spindle."""
    write_export(demo1, task, tmp_path / "export.csv", angle=1.0)
    rc = main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--time-unit", "ms", "--length-unit", "mm",
               "--angle-unit", "deg", "--out", str(tmp_path / "demos")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "off the spindle axis" in err[0] and "angles really in deg" in err[0]


def test_tracker_mapping_file_renames_columns(tmp_path, task, demo1):
    write_export(demo1, task, tmp_path / "export.csv", with_force=False)
    text = (tmp_path / "export.csv").read_text().replace("body_theta", "rz", 1)
    (tmp_path / "export.csv").write_text(text)
    (tmp_path / "map.toml").write_text('[tracker]\nbody_theta = "rz"\ntime_unit = "ms"\nlength_unit = "mm"\n'
                                       'angle_unit = "deg"\n')
    assert main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--mapping", str(tmp_path / "map.toml"),
                 "--out", str(tmp_path / "d")]) == 0
    (tmp_path / "bad.toml").write_text('[tracker]\nangle_units = "deg"\n')
    assert main(["teach", "--from", "tracker", str(tmp_path / "export.csv"), "--mapping", str(tmp_path / "bad.toml"),
                 "--out", str(tmp_path / "d")]) == 2


def _nearest(points, path):
    """Per point: distance in (y, z) [m], |theta| [rad] and |delta| [m] gaps to the nearest
    point of the polyline `path` (metric y, z, 0.1 theta, delta), by projection on every segment."""
    w = np.array([1.0, 1.0, 0.1, 1.0])
    a, b = path[:-1] * w, path[1:] * w
    p = points[:, None, :] * w
    d = b - a
    t = np.clip(((p - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-30), 0, 1)
    near = a + t[..., None] * d
    k = np.linalg.norm(p - near, axis=-1).argmin(axis=1)
    best = near[np.arange(len(points)), k] / w
    gap = np.abs(points - best)
    return np.hypot(gap[:, 0], gap[:, 1]), gap[:, 2], gap[:, 3]


@pytest.mark.slow
def test_teaching_on_the_robot_reproduces_the_demonstration(tmp_path, task, demo1):
    """Virtual CiA 402 drives moved along demo1 (through IK), read compliantly at 200 Hz."""
    assert main(["teach", "--from", "robot", "--follow", str(default_demos_dir() / "demo1.csv"),
                 "--drives", str(ROOT / "config" / "drives" / "panda_cia402.toml"), "--out", str(tmp_path)]) == 0
    assert main(["validate", str(tmp_path)]) == 0
    got = read_demo(tmp_path / "demo1_taught.csv", task)
    assert got.source == "robot" and got.rate_hz >= 100
    dpos, dang, ddelta = _nearest(got.q, demo1.q)
    assert dpos.max() <= 0.5e-3 and math.degrees(dang.max()) <= 0.2 and ddelta.max() <= 0.5e-3
    # It covers the whole demonstration, start to end.
    assert np.linalg.norm(got.q[0, :2] - demo1.q[0, :2]) < 1e-3
    assert np.linalg.norm(got.q[-1, :2] - demo1.q[-1, :2]) < 1e-3
    # The operator's keypresses came in the demonstration's order.
    seq = [lab for k, lab in enumerate(got.label) if lab and (k == 0 or got.label[k - 1] != lab)]
    want = [lab for k, lab in enumerate(demo1.label) if lab and (k == 0 or demo1.label[k - 1] != lab)]
    assert seq == want


@pytest.fixture(scope="module")
def taught(task, demo1, panda):
    """demo1 taught in lockstep at 200 Hz (pbd.teach.robot.record), as fast as the host goes."""
    return teach(demo1, panda, task)


def test_a_teaching_dry_run_records_the_same_samples_run_after_run(task, demo1, panda, taught):
    again = teach(demo1, panda, task)
    assert taught.ended is None and again.ended is None
    assert np.array_equal(again.demo.t, taught.demo.t) and np.array_equal(again.demo.q, taught.demo.q)
    assert again.demo.label == taught.demo.label
    # One sample every period from start to end, and demo1 reproduced.
    assert np.allclose(np.diff(taught.demo.t), 1 / 200.0, rtol=0, atol=1e-9)
    assert taught.demo.t[-1] == pytest.approx(demo1.t[-1], abs=0.1)
    dpos, dang, ddelta = _nearest(taught.demo.q, demo1.q)
    assert dpos.max() <= 0.5e-3 and math.degrees(dang.max()) <= 0.2 and ddelta.max() <= 0.5e-3


HOST_STALL = 0.3  # [s, wall] twice: beyond the 0.1 s heartbeat timeout and, together, LOST_AFTER


def test_a_stalled_teaching_loop_trips_nothing_in_lockstep(task, demo1, panda, taught):
    """The teaching loop's thread held up for HOST_STALL of wall time at two samples in a row:
    no virtual time passes meanwhile, so nothing trips and every sample is the one an
    unstalled session takes (on the wall clock the Follower moves on meanwhile and the
    session ends: no complete sample for 0.6 s)."""

    def stall(vd, arm, faulty):
        sample, calls = arm.sample_compliant, [0]

        def stalled():
            calls[0] += 1
            if calls[0] in (100, 101):
                time.sleep(HOST_STALL)
            sample()

        arm.sample_compliant = stalled

    got = teach(demo1, panda, task, inject=stall)
    assert got.ended is None
    assert np.array_equal(got.demo.t, taught.demo.t) and np.array_equal(got.demo.q, taught.demo.q)
    assert got.demo.label == taught.demo.label


def test_a_stuck_drive_thread_is_a_lockstep_timeout_not_an_end_of_the_session(task, demo1, panda):
    """A drive whose lock is held elsewhere handles no SYNC: the sample's wait ends after the
    lockstep's timeout with a LockstepTimeout (the simulation is stuck), not with a recording
    that blames the bus."""
    release = threading.Event()

    def stick(vd, arm, faulty):
        sample, calls = arm.sample_compliant, [0]

        def hold():
            with vd.drives[1].lock:
                release.wait(10.0)

        def stuck():
            calls[0] += 1
            if calls[0] == 100:
                threading.Thread(target=hold, daemon=True).start()
                while not release.is_set() and vd.drives[1].lock.acquire(blocking=False):
                    vd.drives[1].lock.release()  # until the holder has it
            sample()

        arm.sample_compliant = stuck

    start = time.monotonic()
    try:
        with pytest.raises(LockstepTimeout, match="virtual drives handled"):
            teach(demo1, panda, task, inject=stick, lockstep_timeout=0.3)
    finally:
        release.set()
    assert time.monotonic() - start < 8  # the 0.3 s timeout, not the 10 s hold


def test_a_ctrl_c_while_a_sample_is_taken_keeps_every_column_of_the_recording_as_long(task, demo1, panda,
                                                                                    monkeypatch, tmp_path):
    """The interrupt lands while the 300th sample is being put together (its label looked up):
    that sample is left out whole, and the recording's times, positions and labels stay the
    same length, so it is written and passes the reader (before: 'label' one value short)."""
    from pbd.io.demo import write_demo
    from pbd.teach.robot import INTERRUPTED, Annotator

    real, calls = Annotator.label_at, []

    def label_at(self, t):
        calls.append(t)
        if len(calls) == 300:
            raise KeyboardInterrupt
        return real(self, t)

    monkeypatch.setattr(Annotator, "label_at", label_at)
    rec = teach(demo1, panda, task)
    assert rec.ended == INTERRUPTED
    d = rec.demo
    assert len(d.t) == len(d.q) == len(d.label) == 299
    write_demo(d, tmp_path)
    assert len(read_demo(tmp_path / f"{d.name}.csv", task).t) == 299


def test_a_ctrl_c_while_the_drives_are_read_ends_the_recording_after_that_sample_never_inside_it(task, demo1, panda):
    """A real SIGINT arrives while the 300th request goes out to the drives: the handler only asks
    for a stop, so that sample is taken whole and the loop ends before the next one (before, the
    KeyboardInterrupt landed wherever the loop was, once inside a lock's release: 'cannot release
    un-acquired lock', exit code 1 instead of 130)."""
    import signal

    from pbd.teach.robot import INTERRUPTED

    calls, completed = [0], []

    def interrupt(vd, arm, faulty):
        sample = arm.sample_compliant

        def interrupted():
            calls[0] += 1
            if calls[0] == 300:
                signal.raise_signal(signal.SIGINT)
            sample()
            completed.append(calls[0])

        arm.sample_compliant = interrupted

    rec = teach(demo1, panda, task, inject=interrupt)
    assert rec.ended == INTERRUPTED
    assert calls[0] == 300 and completed[-1] == 300  # the 300th sample finished, no 301st began
    assert len(rec.demo.t) == 300 - 3  # the first three samples are never kept
    assert np.allclose(np.diff(rec.demo.t), 1 / 200.0, rtol=0, atol=1e-9)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers put back
