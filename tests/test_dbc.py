"""The MIT-mode frames' DBC (drivers/data/mit.dbc, written by drivers.mit.dbc) read by cantools:
it is what the generator writes for the shipped MIT config; every signal decodes what the codec
(drivers.mit.codec) packs to within half a quantisation step and encodes back to the same bytes;
the default run's bus.log on the MIT config decodes frame by frame, with python -m cantools
decode too, and agrees with its joints.csv (tools/eval_mit_dbc.py).

Steps are the codec's, (max - min) / (2^bits - 1) of a field over the config's [protocol.mit]
ranges, in motor units (rad, rad/s, N m/rad, N m s/rad, N m). The codec rounds to the nearest
raw value, so a packed value is within half a step; joints.csv keeps 9 significant digits, which
is far below a step (SLACK)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import can
import cantools
import pytest
from cantools.database.namedsignalvalue import NamedSignalValue
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.config import default_drives_path, load_drives_config
from drivers.mit import codec
from drivers.mit.dbc import SHIPPED, SPECIAL_NAMES, command_fields, dbc_text, main, reply_fields
from pbd import pipeline

ROOT = Path(__file__).resolve().parent.parent
MIT_DRIVES = ROOT / "config" / "drives" / "panda_mit.toml"
CONFIG = load_drives_config(MIT_DRIVES)
RANGES = CONFIG.protocol.mit
SLACK = 1e-3  # [steps] joints.csv's printed precision and float rounding, far below a step
HALF = 0.5 + SLACK  # [steps] the codec's rounding to the nearest raw value
COMMAND_STEP = {f.name: f.factor for f in command_fields(RANGES)}
REPLY_STEP = {f.name: f.factor for f in reply_fields(RANGES) if f.name in ("Position", "Velocity", "Torque")}


@lru_cache(maxsize=1)
def shipped_db():
    return cantools.database.load_file(SHIPPED)  # strict: no overlapping signals, each fits its frame


@pytest.fixture(scope="module")
def db():
    return shipped_db()


@pytest.fixture(scope="module")
def mit_log(default_trajectory_file, tmp_path_factory) -> Path:
    """The default trajectory executed on the MIT-mode config's virtual drives (lockstep): the
    log directory with bus.log and joints.csv."""
    out = tmp_path_factory.mktemp("mit_log")
    run = pipeline.execute(default_trajectory_file, pipeline.drives_config(MIT_DRIVES), log=out)
    assert pipeline.completed(run.result.stop)
    return out


@pytest.mark.parametrize("config", [MIT_DRIVES, default_drives_path("mit")], ids=["config", "package"])
def test_the_shipped_dbc_is_what_drivers_mit_dbc_writes_for_the_shipped_mit_config(config):
    assert SHIPPED.read_text(encoding="ascii") == dbc_text(load_drives_config(config)), \
        "regenerate: python -m drivers.mit.dbc drivers/data/panda_mit.toml --out drivers/data/mit.dbc"


def test_each_joint_has_a_command_message_at_its_node_id_and_a_reply_at_0x100_plus_it(db):
    ids = {m.frame_id: m for m in db.messages}
    assert set(ids) == {j.node_id for j in CONFIG.joints} | {codec.REPLY_BASE + j.node_id for j in CONFIG.joints}
    for j in CONFIG.joints:
        command, reply = ids[j.node_id], ids[codec.REPLY_BASE + j.node_id]
        assert (command.name, reply.name) == (f"{j.name}_command", f"{j.name}_reply")
        assert command.length == reply.length == 8 and not command.is_extended_frame
        assert {s.name: s.unit for s in command.signals} == {"Position": "rad", "Velocity": "rad/s", "Kp": "N m/rad",
                                                              "Kd": "N m s/rad", "Torque": "N m"}
        assert all(s.byte_order == "big_endian" and not s.is_signed for s in command.signals + reply.signals)
        assert command.cycle_time == round(1000 / CONFIG.protocol.rate_hz)


def _in(lo: float, hi: float):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False)


@settings(deadline=None)
@given(k=st.integers(0, len(CONFIG.joints) - 1), p=_in(-RANGES.p_max, RANGES.p_max), v=_in(-RANGES.v_max, RANGES.v_max),
       kp=_in(0.0, RANGES.kp_max), kd=_in(0.0, RANGES.kd_max), t=_in(-RANGES.t_max, RANGES.t_max))
def test_a_command_the_codec_packs_decodes_with_cantools_to_within_half_a_step_and_encodes_back_to_its_bytes(
        k, p, v, kp, kd, t):
    db = shipped_db()
    data = codec.pack_command(p, v, kp, kd, t, RANGES)
    message = db.get_message_by_frame_id(CONFIG.joints[k].node_id)
    decoded = message.decode(data, decode_choices=False)
    sent = {"Position": p, "Velocity": v, "Kp": kp, "Kd": kd, "Torque": t}
    by_codec = dict(zip(sent, codec.unpack_command(data, RANGES)))
    for name, value in sent.items():
        assert abs(decoded[name] - value) <= HALF * COMMAND_STEP[name], name
        assert abs(decoded[name] - by_codec[name]) <= 1e-9 * COMMAND_STEP[name], name
    assert message.encode(decoded) == data


@settings(deadline=None)
@given(k=st.integers(0, len(CONFIG.joints) - 1), state=st.integers(0, 15), p=_in(-RANGES.p_max, RANGES.p_max),
       v=_in(-RANGES.v_max, RANGES.v_max), t=_in(-RANGES.t_max, RANGES.t_max), t_mos=_in(0.0, 255.0),
       t_rotor=_in(0.0, 255.0))
def test_a_reply_the_codec_packs_decodes_with_cantools_to_within_half_a_step_and_encodes_back_to_its_bytes(
        k, state, p, v, t, t_mos, t_rotor):
    db = shipped_db()
    node = CONFIG.joints[k].node_id
    data = codec.pack_reply(node, state, p, v, t, t_mos, t_rotor, RANGES)
    message = db.get_message_by_frame_id(codec.REPLY_BASE + node)
    decoded = message.decode(data, decode_choices=False)
    by_codec = codec.unpack_reply(data, RANGES)
    for name, key, value in (("Position", "position", p), ("Velocity", "velocity", v), ("Torque", "torque", t)):
        assert abs(decoded[name] - value) <= HALF * REPLY_STEP[name], name
        assert abs(decoded[name] - by_codec[key]) <= 1e-9 * REPLY_STEP[name], name
    assert (decoded["State"], decoded["DriverId"]) == (state, node & 0xF) == (by_codec["state"], by_codec["id"])
    assert (decoded["MosfetTemperature"], decoded["RotorTemperature"]) == (int(t_mos), int(t_rotor))
    assert message.encode(decoded) == data


def test_the_special_frames_decode_with_their_names_on_every_command_id(db):
    for j in CONFIG.joints:
        for data, kind in codec.SPECIAL.items():
            decoded = db.decode_message(j.node_id, data)
            assert isinstance(decoded["Torque"], NamedSignalValue) and str(decoded["Torque"]) == SPECIAL_NAMES[kind]
    state = db.decode_message(codec.REPLY_BASE + 1, codec.pack_reply(1, codec.STATE_OVERLOAD, 0, 0, 0, 35, 30, RANGES))
    assert str(state["State"]) == codec.ERROR_TEXT[codec.STATE_OVERLOAD]


def test_every_frame_of_the_default_runs_mit_log_has_an_id_of_the_dbc_and_every_message_is_in_it(db, mit_log):
    seen = {msg.arbitration_id for msg in can.LogReader(str(mit_log / "bus.log"))}
    assert seen == {m.frame_id for m in db.messages}  # the MIT master sends no heartbeat or other frames


def test_cantools_decodes_the_default_runs_mit_log_to_within_half_a_step_of_joints_csv(mit_log):
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "eval_mit_dbc.py"), str(mit_log), "--json",
                          "--drives", str(MIT_DRIVES)], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    counts = result["counts"]
    cycles = json.loads((mit_log / "summary.json").read_text())["cycles"]
    assert counts["rows"] == cycles > 500 and counts["rows_without_command"] == 0
    assert counts["decoded"] == counts["frames"] > 2 * len(CONFIG.joints) * cycles
    assert {"enable frame", "disable frame"} <= set(counts["special"]) <= set(SPECIAL_NAMES.values())
    steps = result["steps"]
    assert set(steps) == {f"command.{name}" for name in COMMAND_STEP} | {"reply.Position"}
    for name in COMMAND_STEP:
        assert steps[f"command.{name}"] <= HALF, name
    assert steps["reply.Position"] <= SLACK  # the very value the master read, as joints.csv prints it


FRAME_LINE = re.compile(r"^\((?P<t>[\d.]+)\) \S+ (?P<id>[0-9A-F]+)#(?P<data>[0-9A-F]*) [RT] ::$")
EXCERPT = 400  # [frames] from the log's start and as many from its end (25 cycles each)
SIGNAL_LINE = re.compile(r"^    (?P<name>\w+): (?P<value>.*?),?$")


def _parse_decode(text: str) -> list[tuple[int, str, dict[str, str]]]:
    """python -m cantools decode's output: per frame (CAN id, message name, signal -> printed value)."""
    frames, lines = [], iter(text.splitlines())
    for line in lines:
        head = FRAME_LINE.match(line)
        assert head, line
        name = next(lines)
        assert name.endswith("("), name
        signals = {}
        for row in lines:
            if row == ")":
                break
            m = SIGNAL_LINE.match(row)
            signals[m["name"]] = m["value"]
        frames.append((int(head["id"], 16), name[:-1], signals))
    return frames


def _printed(value, unit: str | None) -> str:
    return str(value) if isinstance(value, NamedSignalValue) or not unit else f"{value} {unit}"


def test_the_documented_decode_command_shows_the_logs_frames_in_physical_units(db, mit_log, tmp_path):
    # The run's set-up (disable, enable), its first cycles and its end (the last cycles, disable):
    # cantools' command line takes some 0.3 ms a frame, the whole log is decoded above.
    lines = (mit_log / "bus.log").read_text().splitlines(keepends=True)
    excerpt = tmp_path / "bus.log"
    excerpt.write_text("".join(lines[:EXCERPT] + lines[-EXCERPT:]))
    with excerpt.open() as log:
        out = subprocess.run([sys.executable, "-m", "cantools", "decode", str(SHIPPED)], stdin=log,
                             capture_output=True, text=True, check=True)
    shown = _parse_decode(out.stdout)
    frames = list(can.LogReader(str(excerpt)))
    assert len(shown) == len(frames) == 2 * EXCERPT
    for (frame_id, name, signals), msg in zip(shown, frames):
        message = db.get_message_by_frame_id(msg.arbitration_id)
        assert (frame_id, name) == (msg.arbitration_id, message.name)
        decoded = message.decode(msg.data)
        assert signals == {s.name: _printed(decoded[s.name], s.unit) for s in message.signals}


def test_the_generator_refuses_a_cia402_config_in_one_line_with_exit_code_2(capsys, tmp_path):
    assert main([str(default_drives_path("cia402")), "--out", str(tmp_path / "x.dbc")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'cia402'" in err[0] and not (tmp_path / "x.dbc").exists()
    assert main([str(MIT_DRIVES), "--out", str(tmp_path / "mit.dbc")]) == 0
    assert (tmp_path / "mit.dbc").read_text(encoding="ascii") == SHIPPED.read_text(encoding="ascii")
